"""The phenotyping drive: the robot circles a few chosen plants with a side-mounted camera.

The route follows the planner's ``plan.json`` trajectory (read by ``io.plan``: ``t`` in ns, ``x, y,
yaw`` in the map frame, and its sampling windows; the plan's start is the bag's first stamp) when
one is given; otherwise
a scripted route drives a U round the nearer row end of each chosen plant, so the camera (on the
left, looking left) sees the plant from one aisle, the row end and the other aisle, with transits
between plants. The bag holds ``/camera/image_raw/compressed`` (JPEG), ``/camera/camera_info``,
``/odom`` (map -> base_link) and ``/tf_static`` base_link -> camera_link -> camera_optical_frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from phenocli.errors import InputError
from phenocli.log import progress
from phenocli.ros.writer import BagFormat, BagWriter
from phenocli.synth.camera import CameraModel, CameraRenderer
from phenocli.synth.scene import Scene
from phenocli.synth.survey import T0_NS, _pose_on_terrain

__all__ = ["CAMERA_FRAME", "PhenoParams", "PhenoRoute", "T_base_camera", "plan_phenotyping",
           "write_phenotyping_bag"]

F64 = npt.NDArray[np.float64]
CAMERA_FRAME = "camera_optical_frame"
IMAGE_TOPIC = "/camera/image_raw/compressed"
INFO_TOPIC = "/camera/camera_info"
T0_PHENO_NS = T0_NS + 3_600 * 10**9  # an hour after the survey
# camera_link (x forward, y left, z up) -> optical (x right, y down, z forward), REP-103
Q_LINK_OPTICAL = (-0.5, 0.5, -0.5, 0.5)


@dataclass
class PhenoParams:
    plants: list[int] | None = None
    """Chosen plant ids; default the two end plants of the middle row."""
    plan: Path | None = None
    """The planner's plan.json; its trajectory is driven when the file exists."""
    speed_sample: float = 0.4
    speed_transit: float = 1.0
    odom_rate_hz: float = 50.0
    camera_height: float | None = None
    """Height of camera_link above base_link (m); scene default (orchard 1.1, greenhouse 0.95)."""
    camera_pitch_deg: float | None = None
    """Upward tilt of the camera (negative looks down); scene default (orchard 8, greenhouse -25)."""
    camera_side: float = 0.25
    """How far left of base_link the camera sits (m)."""
    lead: float = 1.5
    """How far along the aisle past the plant each U starts and ends (m)."""
    camera: CameraModel = field(default_factory=CameraModel)

    def mount(self, scene: Scene) -> tuple[float, float]:
        gh = scene.params.kind == "greenhouse"
        h = self.camera_height if self.camera_height is not None else (0.95 if gh else 1.1)
        p = self.camera_pitch_deg if self.camera_pitch_deg is not None else (-25.0 if gh else 8.0)
        return h, p


@dataclass
class PhenoRoute:
    """The robot's true poses at the odometry stamps and the sampling windows."""

    stamps_ns: npt.NDArray[np.int64]
    T_map_base: F64
    windows: list[dict[str, int]]  # {"instance", "start_ns", "stop_ns"}
    plants: list[int]
    source: str  # "plan" | "scripted"
    pose_at: Callable[[npt.NDArray[np.int64]], F64] | None = None
    """True T_map_base at any stamps (the continuous route, not the odometry samples)."""


def T_base_camera(params: PhenoParams, scene: Scene) -> tuple[F64, F64]:
    """(T_base_link_camera_link, T_camera_link_optical), each (4, 4)."""
    h, pitch = params.mount(scene)
    T_bl = np.eye(4)
    # looking left (yaw +90 deg), tilted up by ``pitch`` (a negative rotation about link y)
    T_bl[:3, :3] = Rotation.from_euler("ZY", [90.0, -pitch], degrees=True).as_matrix()
    T_bl[:3, 3] = [0.0, params.camera_side, h]
    T_lo = np.eye(4)
    T_lo[:3, :3] = Rotation.from_quat(Q_LINK_OPTICAL).as_matrix()
    return T_bl, T_lo


def _chaikin(pts: F64, iterations: int = 4) -> F64:
    """Corner cutting with the ends kept: a smooth curve through a polyline's corners."""
    for _ in range(iterations):
        a, b = pts[:-1], pts[1:]
        q, r = 0.75 * a + 0.25 * b, 0.25 * a + 0.75 * b
        mid = np.empty((2 * len(a), 2))
        mid[0::2], mid[1::2] = q, r
        pts = np.vstack([pts[:1], mid[1:-1], pts[-1:]])
    return pts


def _densify(pts: F64, step: float = 0.02) -> F64:
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return pts[:1]
    n = max(int(s[-1] / step), 2)
    q = np.linspace(0, s[-1], n)
    return np.column_stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])])


def _u_round_end(scene: Scene, pid: int, lead: float) -> F64:
    """(n, 2) local-frame path: a counter-clockwise U round the nearer end of the plant's row,
    from one aisle to the other, the plant always on the robot's left."""
    pt = next(p for p in scene.plants if p.id == pid)
    v_r = scene.row_v[pt.row]
    R = scene.params.row_spacing / 2
    gap = 1.0 if scene.params.kind == "orchard" else 0.6  # the posts stand this far past the ends
    u_p = pt.stem_uv[0]
    at_min = abs(u_p - scene.row_u[0]) <= abs(u_p - scene.row_u[1])
    th = np.linspace(0, math.pi, max(int(math.pi * R / 0.02), 16))
    if at_min:  # aisle v_r + R heading -u, round the min end, back along v_r - R heading +u
        u_c = scene.row_u[0] - gap
        u_far = u_p + lead
        arc = np.column_stack([u_c - R * np.sin(th), v_r + R * np.cos(th)])
        a = _densify(np.array([[u_far, v_r + R], [u_c, v_r + R]]))
        b = _densify(np.array([[u_c, v_r - R], [u_far, v_r - R]]))
    else:  # aisle v_r - R heading +u, round the max end, back along v_r + R heading -u
        u_c = scene.row_u[1] + gap
        u_far = u_p - lead
        arc = np.column_stack([u_c + R * np.sin(th), v_r - R * np.cos(th)])
        a = _densify(np.array([[u_far, v_r - R], [u_c, v_r - R]]))
        b = _densify(np.array([[u_c, v_r + R], [u_far, v_r + R]]))
    return np.vstack([a[:-1], arc, b[1:]])


def _transit(scene: Scene, a: F64, b: F64) -> F64:
    """A path between two aisle points: along the aisle if they share it, else via the headland
    beyond the row ends, corners rounded."""
    if abs(a[1] - b[1]) < 1e-6:
        return _densify(np.array([a, b]))
    R = scene.params.row_spacing / 2
    gap = 1.0 if scene.params.kind == "orchard" else 0.6
    lo, hi = scene.row_u[0] - gap - R, scene.row_u[1] + gap + R
    u_h = lo if (a[0] + b[0]) / 2 < (scene.row_u[0] + scene.row_u[1]) / 2 else hi
    return _densify(_chaikin(np.array([a, [u_h, a[1]], [u_h, b[1]], b])))


def _default_plants(scene: Scene) -> list[int]:
    row = len(scene.row_v) // 2
    ends = sorted((p for p in scene.plants if p.row == row), key=lambda p: p.slot)
    return [ends[0].id, ends[-1].id]


def _scripted(scene: Scene, params: PhenoParams, plants: list[int]) -> tuple[F64, F64, list[tuple[int, int, int]]]:
    """Local (n, 2) path, (n,) speed per point, and (instance, first, last) index ranges."""
    pieces: list[tuple[F64, int]] = []
    for k, pid in enumerate(plants):
        u = _u_round_end(scene, pid, params.lead)
        if k:
            prev = pieces[-1][0][-1]
            pieces.append((_transit(scene, prev, u[0])[1:-1], -1))
        pieces.append((u, pid))
    path, speed, ranges, n0 = [], [], [], 0
    for pts, inst in pieces:
        if len(pts) == 0:
            continue
        path.append(pts)
        speed.append(np.full(len(pts), params.speed_sample if inst >= 0 else params.speed_transit))
        if inst >= 0:
            ranges.append((inst, n0, n0 + len(pts) - 1))
        n0 += len(pts)
    return np.vstack(path), np.concatenate(speed), ranges


def _windows_from_flags(stamps: npt.NDArray[np.int64], inst: npt.NDArray[np.int64]) -> list[dict[str, int]]:
    """Contiguous runs of the same instance >= 0 as time windows."""
    out: list[dict[str, int]] = []
    k = 0
    while k < len(inst):
        if inst[k] < 0:
            k += 1
            continue
        j = k
        while j + 1 < len(inst) and inst[j + 1] == inst[k]:
            j += 1
        out.append({"instance": int(inst[k]), "start_ns": int(stamps[k]), "stop_ns": int(stamps[j])})
        k = j + 1
    return out


def plan_phenotyping(scene: Scene, params: PhenoParams) -> PhenoRoute:
    T_map_local = scene.T_map_local()
    rate = params.odom_rate_hz
    windows: list[dict[str, int]] | None = None
    if params.plan is not None and params.plan.is_file():
        from phenocli.io.plan import read_plan

        pl = read_plan(params.plan)
        if len(pl.t_ns) < 2 or pl.elapsed_ns[-1] <= 0:
            raise InputError("the plan's trajectory needs at least two points over a positive time", params.plan)
        t_plan = pl.elapsed_ns.astype(np.float64) * 1e-9
        t = np.arange(0.0, t_plan[-1], 1.0 / rate)
        xy_map = np.column_stack([np.interp(t, t_plan, pl.x), np.interp(t, t_plan, pl.y)])
        yaw = np.interp(t, t_plan, np.unwrap(pl.yaw)) - scene.yaw
        c, s = math.cos(-scene.yaw), math.sin(-scene.yaw)
        d = xy_map - np.asarray(scene.params.origin[:2])
        uv = np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]])
        windows = [{"instance": w.instance, "start_ns": T0_PHENO_NS + w.start_ns, "stop_ns": T0_PHENO_NS + w.stop_ns}
                   for w in pl.windows()]
        plants = pl.targets or sorted({w["instance"] for w in windows})
        source = "plan"
    else:
        plants = params.plants or _default_plants(scene)
        known = {p.id for p in scene.plants}
        bad = [p for p in plants if p not in known]
        if bad:
            raise InputError(f"no plant {bad[0]} in the scene (ids 0..{max(known)})")
        path, speed, ranges = _scripted(scene, params, plants)
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        ts = np.concatenate([[0.0], np.cumsum(seg / speed[1:])])
        t = np.arange(0.0, ts[-1], 1.0 / rate)
        uv = np.column_stack([np.interp(t, ts, path[:, 0]), np.interp(t, ts, path[:, 1])])
        tang = np.gradient(uv, axis=0)
        yaw = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
        inst = np.full(len(t), -1, dtype=np.int64)
        for pid, a, b in ranges:
            inst[(t >= ts[a]) & (t <= ts[b])] = pid
        source = "scripted"
    stamps = T0_PHENO_NS + np.round(t * 1e9).astype(np.int64)
    key_t, key_uv, key_yaw = t, uv, yaw
    if source == "scripted":  # the dense path itself, finer than the odometry samples
        key_t, key_uv = ts, path
        tang_k = np.gradient(path, axis=0)
        key_yaw = np.unwrap(np.arctan2(tang_k[:, 1], tang_k[:, 0]))

    def pose_at(stamps_ns: npt.NDArray[np.int64]) -> F64:
        tt = (np.asarray(stamps_ns, dtype=np.int64) - T0_PHENO_NS).astype(np.float64) * 1e-9
        q_uv = np.column_stack([np.interp(tt, key_t, key_uv[:, 0]), np.interp(tt, key_t, key_uv[:, 1])])
        return T_map_local[None] @ _pose_on_terrain(scene, q_uv, np.interp(tt, key_t, key_yaw))

    if windows is None:
        windows = _windows_from_flags(stamps, inst)
    return PhenoRoute(stamps, pose_at(stamps), windows, plants, source, pose_at)


@dataclass
class PhenoResult:
    bag: Path
    n_images: int
    stamps_ns: npt.NDArray[np.int64]
    T_map_cam: F64
    """(n, 4, 4) true camera poses at the image stamps, optical frame (OpenCV convention)."""
    blurred: npt.NDArray[np.bool_]


def write_phenotyping_bag(path: Path, fmt: BagFormat, scene: Scene, route: PhenoRoute,
                          params: PhenoParams, rng: np.random.Generator) -> PhenoResult:
    """Render the camera along ``route`` and write the bag; return the true camera poses."""
    import cv2

    from phenocli.geometry.se3 import Trajectory, invert, to_quat_trans

    cam = params.camera
    renderer = CameraRenderer(scene)
    T_bl, T_lo = T_base_camera(params, scene)
    T_base_opt = T_bl @ T_lo
    # images between odometry samples (7 ms after), so the pose must be interpolated
    span = int(route.stamps_ns[-1] - route.stamps_ns[0])
    step = round(1e9 / cam.rate_hz)
    img_stamps = route.stamps_ns[0] + 7_000_000 + np.arange(0, span - 7_000_000, step, dtype=np.int64)
    pose_at = route.pose_at or Trajectory(route.stamps_ns, route.T_map_base).interpolate
    T_map_cam = pose_at(img_stamps) @ T_base_opt
    blurred = rng.random(len(img_stamps)) < cam.blur_fraction
    shakes = [renderer.shake_for(cam, rng) for _ in range(len(img_stamps))]
    T_local_map = invert(scene.T_map_local())
    q_odom, t_odom = to_quat_trans(route.T_map_base)
    dt = np.gradient(route.stamps_ns.astype(np.float64) * 1e-9)
    v_map = np.gradient(route.T_map_base[:, :3, 3], axis=0) / dt[:, None]
    v_base = np.einsum("nji,nj->ni", route.T_map_base[:, :3, :3], v_map)  # twist in the child frame
    yaw = np.unwrap(np.arctan2(route.T_map_base[:, 1, 0], route.T_map_base[:, 0, 0]))
    w_z = np.gradient(yaw) / dt
    events = [(int(s) + 2_000_000, 0, k) for k, s in enumerate(route.stamps_ns)]
    events += [(int(s) + 30_000_000, 1, k) for k, s in enumerate(img_stamps)]  # driver latency
    events.sort()
    K = cam.K_ros()
    with BagWriter(path, fmt) as bw:
        q_bl, t_bl = to_quat_trans(T_bl)
        q_lo, t_lo = to_quat_trans(T_lo)
        s0 = int(route.stamps_ns[0])
        static = bw.tf_message([bw.transform_stamped(s0, "base_link", "camera_link", q_bl, t_bl),
                                bw.transform_stamped(s0, "camera_link", CAMERA_FRAME, q_lo, t_lo)])
        bw.write("/tf_static", "tf2_msgs/msg/TFMessage", static, s0, latching=True)
        for rec, kind, k in progress(events, len(events), "phenotyping bag"):
            if kind == 0:
                msg = bw.odometry(int(route.stamps_ns[k]), "map", "base_link", q_odom[k], t_odom[k],
                                  lin_vel=v_base[k], ang_vel=(0.0, 0.0, w_z[k]))
                bw.write("/odom", "nav_msgs/msg/Odometry", msg, rec)
                continue
            T_local_cam = T_local_map @ T_map_cam[k]
            rgb = renderer.render(T_local_cam, cam, shakes[k] if blurred[k] else None)
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, int(cam.jpeg_quality)])
            assert ok
            stamp = int(img_stamps[k])
            bw.write(IMAGE_TOPIC, "sensor_msgs/msg/CompressedImage",
                     bw.compressed_image(stamp, CAMERA_FRAME, jpg.tobytes()), rec)
            bw.write(INFO_TOPIC, "sensor_msgs/msg/CameraInfo",
                     bw.camera_info(stamp, CAMERA_FRAME, cam.width, cam.height, K), rec)
    return PhenoResult(path, len(img_stamps), img_stamps, T_map_cam, blurred)
