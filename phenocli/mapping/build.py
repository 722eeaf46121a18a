"""``pheno map``: accumulate PointCloud2 scans in the map frame.

Each scan is placed with T_map_sensor at its ``header.stamp``: the timed edges (Odometry, /tf)
are interpolated there with slerp and chained through /tf_static to the scan's frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from phenocli.errors import InputError
from phenocli.io.pointcloud import Cloud
from phenocli.log import get_logger, progress
from phenocli.mapping.voxel import VoxelAccumulator, voxel_downsample
from phenocli.ros import pointcloud2
from phenocli.ros.bag import iter_messages, open_bag, pick_topic, stamp_ns
from phenocli.ros.tf import ODOM_TYPES, TF_TYPES, TfBuffer

__all__ = ["MapReport", "MapSettings", "clean_cloud", "map_from_bag"]

log = get_logger(__name__)
CLOUD_TYPES = ("sensor_msgs/msg/PointCloud2",)
INTENSITY_FIELDS = ("intensity", "intensities", "reflectivity", "i", "remission")


@dataclass
class MapSettings:
    voxel: float = 0.05
    """Voxel side in metres (0 keeps every point)."""
    cloud_topic: str | None = None
    """PointCloud2 topic (found when there is only one)."""
    odom_topic: str | None = None
    """Odometry topic (found when there is only one; else /tf)."""
    map_frame: str | None = None
    """Frame of the output; default the root of the tree the poses live in (e.g. map, odom)."""
    min_range: float = 0.5
    """Returns closer than this to the sensor are dropped (the robot's own body)."""
    max_range: float = 80.0
    """Returns farther than this from the sensor are dropped."""
    crop: tuple[float, float, float, float, float, float] | None = None
    """Keep only xmin, ymin, zmin, xmax, ymax, zmax in the map frame."""
    pose_tolerance: float = 0.05
    """Seconds a scan stamp may lie outside the pose data and still be used (clamped)."""
    min_points: int = 1
    """Voxels with fewer points are dropped (removes stray returns)."""
    drop_nan: bool = True
    """Drop NaN returns in scans (no-return points of organised clouds)."""
    clock_offset: float | None = None
    """Seconds added to every pose stamp. None: automatic, only when scans and poses do not
    overlap at all and their clocks differ by more than an hour (sim time vs wall time)."""

    def __post_init__(self) -> None:
        if self.voxel < 0:
            raise InputError(f"voxel must not be negative (0 keeps every point), got {self.voxel}")
        if self.min_range < 0 or not self.max_range > self.min_range:
            raise InputError(f"need 0 <= min_range < max_range, got {self.min_range} and {self.max_range}")
        if self.min_points < 1:
            raise InputError(f"min_points must be at least 1, got {self.min_points}")
        if self.pose_tolerance < 0:
            raise InputError(f"pose_tolerance must not be negative, got {self.pose_tolerance}")
        if self.crop is not None and (len(self.crop) != 6 or any(self.crop[k] >= self.crop[k + 3] for k in range(3))):
            raise InputError(f"crop needs xmin,ymin,zmin,xmax,ymax,zmax with min < max, got {self.crop}")


@dataclass
class MapReport:
    cloud_topic: str = ""
    pose_source: str = ""
    map_frame: str = ""
    sensor_frame: str = ""
    scans_read: int = 0
    scans_used: int = 0
    scans_without_pose: int = 0
    points_in: int = 0
    points_kept: int = 0
    nan_points: int = 0
    points_out: int = 0
    seconds_reading: float = 0.0
    """Time inside rosbags: reading and deserialising messages."""
    seconds_processing: float = 0.0
    """Our part: decoding PointCloud2, filtering, transforming, voxelising."""
    extra: dict[str, Any] = field(default_factory=dict)


def _load_tf(reader: Any, info: Any, settings: MapSettings) -> tuple[TfBuffer, str]:
    odom = pick_topic(info, ODOM_TYPES, settings.odom_topic, "odometry", "--odom-topic", required=False)
    tf_topics = [t for t, ty in info.topics.items() if ty in TF_TYPES]
    buf = TfBuffer()
    odom_child: str | None = None
    topics = ([odom] if odom else []) + tf_topics
    for topic, _rec, msg in iter_messages(reader, topics, info.path):
        ty = info.topics[topic]
        if ty in ODOM_TYPES:
            odom_child = msg.child_frame_id.lstrip("/") or "base_link"
            buf.add_message(ty, msg)
        elif topic.endswith("tf_static"):
            buf.add_message(ty, msg, static=True)
        else:
            if odom_child is not None:  # odometry is the pose source for its own edge
                msg.transforms = [t for t in msg.transforms if t.child_frame_id.lstrip("/") != odom_child]
            buf.add_message(ty, msg)
    source = f"odometry {odom}" if odom else ("tf" if tf_topics else "")
    return buf, source


def _intensity(arr: np.ndarray) -> np.ndarray | None:
    names = arr.dtype.names or ()
    return next((arr[n] for n in INTENSITY_FIELDS if n in names), None)


def _first_scan_checks(buf: TfBuffer, s: MapSettings, map_frame: str, frame: str, stamp: int,
                       report: MapReport) -> str:
    """Clock alignment and a missing sensor extrinsic, decided once on the first scan."""
    span = buf.timed_span()
    if s.clock_offset is not None:
        buf.shift_timed(int(s.clock_offset * 1e9))
    elif span is not None and not (span[0] - 3_600 * 10**9 <= stamp <= span[1] + 3_600 * 10**9):
        offset = stamp - span[0]
        log.warning(f"scan stamps and pose stamps use different clocks ({offset / 1e9:.1f} s apart); "
                    "aligning the first pose with the first scan (set --clock-offset to override)")
        buf.shift_timed(offset)
        report.extra["clock_offset_s"] = offset / 1e9
    if frame != map_frame and frame not in buf.frames():
        base = next((c for c in buf.timed_children() if buf.root_of(c) == map_frame), None)
        if base is not None:
            log.warning(f"no transform from {base!r} to the scan frame {frame!r} in /tf_static; "
                        f"taking the sensor to sit at {base!r}")
            report.extra["sensor_frame_alias"] = base
            return base
    return frame


def _scan_points(msg: Any, T: np.ndarray, stamp: int, s: MapSettings, report: MapReport,
                 p: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """One scan's points in the map frame ((n, 3) float64) and intensities, range- and crop-filtered."""
    arr = pointcloud2.decode(msg)
    xyz_s = pointcloud2.xyz_view(arr)  # sensor frame, as stored (float32 mostly)
    inten = _intensity(arr)
    report.points_in += len(xyz_s)
    if not msg.is_dense:  # the driver says there may be NaN returns
        n_bad = int((~np.isfinite(xyz_s).all(axis=1)).sum())
        report.nan_points += n_bad
        if n_bad and not s.drop_nan:
            raise InputError(f"scan at {stamp} ns has {n_bad} NaN points", p)
    r2 = np.einsum("ij,ij->i", xyz_s, xyz_s)
    keep = (r2 >= s.min_range**2) & (r2 <= s.max_range**2)  # NaN fails both: dropped
    xyz = xyz_s[keep].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    inten = None if inten is None else inten[keep].astype(np.float32)
    if s.crop is not None:
        c = np.asarray(s.crop)
        inside = ((xyz >= c[:3]) & (xyz <= c[3:])).all(axis=1)
        xyz, inten = xyz[inside], None if inten is None else inten[inside]
    report.points_kept += len(xyz)
    return xyz, inten


def _check_report(report: MapReport, cloud_topic: str, p: Path) -> None:
    """Refuse a bag that gave no map, saying why."""
    if report.scans_read == 0:
        raise InputError(f"topic {cloud_topic!r} has no scans", p)
    if report.scans_used == 0:
        span = ""
        if report.scans_without_pose:
            span = f"; all {report.scans_without_pose} scans fall outside the pose data"
        raise InputError(f"no scan could be placed in the map{span}", p)
    if report.points_kept == 0:
        raise InputError("every point was filtered out (check min_range, max_range, --crop)", p)


def map_from_bag(path: str | Path, settings: MapSettings | None = None) -> tuple[Cloud, MapReport]:
    """Build the map of a survey bag. Raises InputError for a bag that cannot give one."""
    s = settings or MapSettings()
    report = MapReport()
    p = Path(path)
    with open_bag(p) as (reader, info):
        cloud_topic = pick_topic(info, CLOUD_TYPES, s.cloud_topic, "PointCloud2", "--cloud-topic")
        assert cloud_topic is not None
        report.cloud_topic = cloud_topic
        t0 = time.perf_counter()
        buf, report.pose_source = _load_tf(reader, info, s)
        report.seconds_reading += time.perf_counter() - t0
        tol = int(s.pose_tolerance * 1e9)
        acc = VoxelAccumulator(s.voxel) if s.voxel > 0 else None
        kept: list[tuple[np.ndarray, np.ndarray | None]] = []
        map_frame = s.map_frame
        it = iter_messages(reader, [cloud_topic], p)
        t_read = time.perf_counter()
        for _topic, rec_ns, msg in progress(it, info.counts[cloud_topic], "mapping"):
            t_got = time.perf_counter()
            report.seconds_reading += t_got - t_read
            report.scans_read += 1
            frame = msg.header.frame_id.lstrip("/")
            report.sensor_frame = report.sensor_frame or frame
            stamp = stamp_ns(msg.header) or rec_ns  # some drivers leave the stamp at zero
            if map_frame is None:
                roots = buf.roots_with_timed_edges()
                if not roots:
                    raise InputError(
                        f"no poses: the bag has no odometry or /tf for the scans in {frame!r}; "
                        + info.listing(), p)
                map_frame = roots[0]
            if report.scans_read == 1:
                frame = _first_scan_checks(buf, s, map_frame, frame, stamp, report)
            frame = report.extra.get("sensor_frame_alias", frame)
            if frame == map_frame:
                T = np.eye(4)
            else:
                if not buf.coverage(map_frame, frame, [stamp], tol)[0]:
                    report.scans_without_pose += 1
                    t_read = time.perf_counter()
                    continue
                T = buf.lookup(map_frame, frame, [stamp])[0]
            xyz, inten = _scan_points(msg, T, stamp, s, report, p)
            report.scans_used += 1
            if acc is not None:
                acc.add(xyz, inten)
            else:
                kept.append((xyz, inten))
            t_read = time.perf_counter()
            report.seconds_processing += t_read - t_got
        t1 = time.perf_counter()
        report.map_frame = map_frame or ""
        _check_report(report, cloud_topic, p)
        if acc is not None:
            cloud = acc.result(s.min_points, report.map_frame)
        else:
            xyz = np.concatenate([k[0] for k in kept])
            has_i = all(k[1] is not None for k in kept)
            cloud = Cloud(xyz, np.concatenate([k[1] for k in kept]) if has_i else None,  # type: ignore[misc]
                          frame=report.map_frame)
        report.seconds_processing += time.perf_counter() - t1
    if report.scans_without_pose:
        log.warning(f"{report.scans_without_pose} of {report.scans_read} scans lie outside the pose data "
                    "and were skipped")
    report.points_out = len(cloud)
    return cloud, report


def clean_cloud(cloud: Cloud, voxel: float, crop: tuple[float, ...] | None = None,
                min_points: int = 1) -> Cloud:
    """A map file passed through: cropped and voxel-downsampled."""
    if crop is not None:
        c = np.asarray(crop, dtype=np.float64)
        cloud = cloud.select(np.all((cloud.xyz >= c[:3]) & (cloud.xyz <= c[3:]), axis=1))
        if len(cloud) == 0:
            raise InputError("no point lies inside --crop")
    if voxel > 0:
        cloud = voxel_downsample(cloud, voxel, min_points)
    return cloud
