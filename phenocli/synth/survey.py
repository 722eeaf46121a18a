"""The survey drive: a serpentine through every aisle, odometry (with optional drift), LiDAR
scans, and the bag that holds them."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from phenocli.errors import InputError
from phenocli.log import progress
from phenocli.ros.writer import BagFormat, BagWriter
from phenocli.synth.lidar import LidarModel, Raycaster
from phenocli.synth.scene import Scene

__all__ = ["DriveParams", "RobotTrajectory", "plan_survey", "write_survey_bag"]

F64 = npt.NDArray[np.float64]
T0_NS = 1_700_000_000_000_000_000  # a fixed epoch keeps bags byte-identical for a seed


@dataclass
class DriveParams:
    speed: float = 1.0
    odom_rate_hz: float = 50.0
    drift: float = 0.0
    """Odometry drift: heading random walk (rad per sqrt(m)) and the same fraction of scale error."""
    lidar_height: float = 0.9
    lidar_forward: float = 0.2
    lidar_pitch_deg: float = 10.0
    """Downward tilt of the LiDAR, so the ground the robot drives over is seen ahead of it."""
    end_margin: float = 2.5
    """How far past the row ends (and their posts) the aisles are driven."""

    def __post_init__(self) -> None:
        if not self.speed > 0 or not self.odom_rate_hz > 0 or self.drift < 0:
            raise InputError("the drive needs speed > 0, odom_rate_hz > 0 and drift >= 0")


@dataclass
class RobotTrajectory:
    """True and odometry poses of base_link in the map frame at the odometry stamps."""

    stamps_ns: npt.NDArray[np.int64]
    T_map_base: F64  # (n, 4, 4) truth
    T_odom_base: F64  # (n, 4, 4) as the odometry reports (drifted)


def _serpentine(scene: Scene, margin: float) -> F64:
    """(n, 2) local-frame polyline sampled every 2 cm."""
    u_a = scene.row_u[0] - margin
    u_b = scene.row_u[1] + margin
    pts: list[F64] = []
    aisles = scene.aisles_v()
    for k, v in enumerate(aisles):
        a, b = (u_a, u_b) if k % 2 == 0 else (u_b, u_a)
        n = max(int(abs(b - a) / 0.02), 2)
        pts.append(np.column_stack([np.linspace(a, b, n), np.full(n, v)]))
        if k + 1 < len(aisles):
            r = (aisles[k + 1] - v) / 2
            c = np.array([b, v + r])
            m = max(int(math.pi * r / 0.02), 8)
            th = np.linspace(-math.pi / 2, math.pi / 2, m)[1:-1]
            sign = 1.0 if k % 2 == 0 else -1.0
            pts.append(np.column_stack([c[0] + sign * r * np.cos(th), c[1] + r * np.sin(th)]))
    out = np.vstack(pts)
    if scene.curve is not None:  # curved rows: the aisles follow them
        out[:, 1] += scene.row_offset(out[:, 0])
    return out


def _pose_on_terrain(scene: Scene, uv: F64, yaw: F64) -> F64:
    """(n, 4, 4) local-frame poses: on the ground, pitched and rolled with the terrain."""
    h = 0.3
    z = scene.terrain.height(uv[:, 0], uv[:, 1])
    dzu = (scene.terrain.height(uv[:, 0] + h, uv[:, 1]) - scene.terrain.height(uv[:, 0] - h, uv[:, 1])) / (2 * h)
    dzv = (scene.terrain.height(uv[:, 0], uv[:, 1] + h) - scene.terrain.height(uv[:, 0], uv[:, 1] - h)) / (2 * h)
    nrm = np.column_stack([-dzu, -dzv, np.ones(len(uv))])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    fwd = np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(len(uv))])
    fwd -= np.einsum("ij,ij->i", fwd, nrm)[:, None] * nrm
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.cross(nrm, fwd)
    T = np.tile(np.eye(4), (len(uv), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = fwd, left, nrm
    T[:, :3, 3] = np.column_stack([uv, z])
    return T


def plan_survey(scene: Scene, drive: DriveParams, rng: np.random.Generator) -> RobotTrajectory:
    path = _serpentine(scene, drive.end_margin)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    duration = s[-1] / drive.speed
    n = int(duration * drive.odom_rate_hz) + 1
    t = np.arange(n) / drive.odom_rate_hz
    st = np.minimum(t * drive.speed, s[-1])
    uv = np.column_stack([np.interp(st, s, path[:, 0]), np.interp(st, s, path[:, 1])])
    tang = np.gradient(uv, axis=0)
    yaw = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    T_local = _pose_on_terrain(scene, uv, yaw)
    T_map = scene.T_map_local()[None] @ T_local
    T_odom = T_map.copy()
    if drive.drift > 0:
        ds = np.concatenate([[0.0], np.diff(st)])
        dpsi = np.cumsum(rng.normal(0, drive.drift, n) * np.sqrt(ds))
        step = np.diff(T_map[:, :3, 3], axis=0)
        c, sn = np.cos(dpsi[1:]), np.sin(dpsi[1:])
        step_d = np.column_stack([c * step[:, 0] - sn * step[:, 1], sn * step[:, 0] + c * step[:, 1],
                                  step[:, 2]]) * (1 + drive.drift)
        T_odom[1:, :3, 3] = T_map[0, :3, 3] + np.cumsum(step_d, axis=0)
        Rz = Rotation.from_euler("z", dpsi[:, None]).as_matrix()
        T_odom[:, :3, :3] = Rz @ T_map[:, :3, :3]
    stamps = T0_NS + np.round(t * 1e9).astype(np.int64)
    return RobotTrajectory(stamps, T_map, T_odom)


def write_survey_bag(path: Path, fmt: BagFormat, scene: Scene, traj: RobotTrajectory,
                     lidar: LidarModel, drive: DriveParams, rng: np.random.Generator) -> int:
    """Write the survey bag; return the number of scans."""
    from phenocli.geometry.se3 import Trajectory, invert, to_quat_trans

    caster = Raycaster(scene)
    T_base_lidar = np.eye(4)
    T_base_lidar[:3, :3] = Rotation.from_euler("y", drive.lidar_pitch_deg, degrees=True).as_matrix()
    T_base_lidar[:3, 3] = [drive.lidar_forward, 0.0, drive.lidar_height]
    T_local_map = invert(scene.T_map_local())
    truth = Trajectory(traj.stamps_ns, traj.T_map_base)
    # scans between odometry samples (offset 3 ms), so the pose must be interpolated
    span = traj.stamps_ns[-1] - traj.stamps_ns[0]
    scan_stamps = traj.stamps_ns[0] + 3_000_000 + np.arange(0, span - 3_000_000, int(1e9 / lidar.rate_hz))
    T_map_base_scan = truth.interpolate(scan_stamps)
    q_odom, t_odom = to_quat_trans(traj.T_odom_base)
    events = [(int(s) + 2_000_000, 0, k) for k, s in enumerate(traj.stamps_ns)]
    events += [(int(s) + 25_000_000, 1, k) for k, s in enumerate(scan_stamps)]  # driver latency
    events.sort()
    q_bl, t_bl = to_quat_trans(T_base_lidar)
    with BagWriter(path, fmt) as bw:
        static = bw.tf_message([bw.transform_stamped(int(traj.stamps_ns[0]), "base_link", "lidar", q_bl, t_bl)])
        bw.write("/tf_static", "tf2_msgs/msg/TFMessage", static, int(traj.stamps_ns[0]), latching=True)
        n_scans = len(scan_stamps)
        for rec, kind, k in progress(events, len(events), "survey bag"):
            if kind == 0:
                msg = bw.odometry(int(traj.stamps_ns[k]), "map", "base_link", q_odom[k], t_odom[k])
                bw.write("/odom", "nav_msgs/msg/Odometry", msg, rec)
            else:
                T_local_lidar = T_local_map @ T_map_base_scan[k] @ T_base_lidar
                pts = caster.scan(lidar, T_local_lidar, rng)
                bw.write("/lidar/points", "sensor_msgs/msg/PointCloud2",
                         bw.pointcloud2(int(scan_stamps[k]), "lidar", pts), rec)
    return n_scans
