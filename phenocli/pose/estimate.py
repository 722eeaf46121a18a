"""``pheno pose``: camera poses and intrinsics of a plant's frames, as a ``transforms.json``.

Sources, by ``method``:

- ``odometry``: the bag's odometry or /tf at each image's ``header.stamp`` (slerp), chained
  through /tf_static to the image's optical frame.
- ``colmap``: pycolmap SfM on the images; when the bag has odometry too, the SfM result is
  aligned to it by a similarity (metric scale, map frame).
- ``auto``: odometry when the bag has it for the frames, else SfM.

``refine`` (odometry only): triangulate points from the odometry poses and bundle-adjust
(``pose_source`` "odometry+colmap"). Intrinsics come from CameraInfo (ROS pixel centres at
integers; shifted by half a pixel to the nerfstudio/COLMAP convention), or ``intrinsics`` given
by the user in the same ROS/OpenCV convention. A plain folder of images (no frames.json) works
too, with SfM.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple, get_args

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError, RunError
from phenocli.io.frames import FrameSet, read_frames
from phenocli.io.transforms import CV_TO_GL, CameraFrame, Intrinsics, Transforms, write_transforms
from phenocli.log import get_logger

__all__ = ["PoseReport", "PoseSettings", "estimate_poses", "intrinsics_from_camera_info", "parse_intrinsics"]

log = get_logger(__name__)
F64 = npt.NDArray[np.float64]
Method = Literal["auto", "odometry", "colmap"]
Matching = Literal["auto", "sequential", "exhaustive"]
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass
class PoseSettings:
    bag: Path | None = None
    """Default: the bag named in frames.json."""
    method: Method = "auto"
    """odometry (odometry/tf at each stamp), colmap (pycolmap SfM), or auto (odometry when there is some)."""
    refine: bool = False
    """Triangulate from the odometry poses and bundle-adjust them (pycolmap)."""
    intrinsics: Intrinsics | None = None
    """Camera intrinsics when the bag has no CameraInfo."""
    fisheye: bool = False
    """The intrinsics are equidistant fisheye (k1..k4)."""
    odom_topic: str | None = None
    """Odometry topic (found when there is only one)."""
    info_topic: str | None = None
    """CameraInfo topic (found when there is only one)."""
    camera_frame: str | None = None
    """Default: the images' header.frame_id, as frames.json records it."""
    map_frame: str | None = None
    matching: Matching = "auto"
    """SfM matching: sequential for video-like frames, exhaustive for small sets; auto picks."""
    pose_tolerance: float = 0.05
    """Seconds a frame may lie outside the pose data and still get a pose (clamped)."""
    sparse_ply: bool = True
    align: bool = True
    """colmap: align the SfM result to the odometry (metric scale, map frame) when the bag has it."""
    seed: int = 0
    threads: int = -1
    """pycolmap threads (-1: all cores)."""

    def __post_init__(self) -> None:
        for name, choices in (("method", Method), ("matching", Matching)):
            if getattr(self, name) not in get_args(choices):
                raise InputError(f"{name} must be one of {', '.join(get_args(choices))}, got {getattr(self, name)!r}")
        if self.refine and self.method == "colmap":
            raise InputError("--refine refines odometry poses; it does not go with --method colmap")
        if self.pose_tolerance < 0:
            raise InputError(f"pose_tolerance must not be negative, got {self.pose_tolerance}")


@dataclass
class PoseReport:
    pose_source: str = ""
    frames_in: int = 0
    frames_posed: int = 0
    registered_fraction: float = 1.0
    map_frame: str = ""
    intrinsics_source: str = ""
    sim3: dict[str, Any] = field(default_factory=dict)
    sparse_points: int = 0
    seconds: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def parse_intrinsics(text: str, width: int | None = None, height: int | None = None) -> Intrinsics:
    """``fx,fy,cx,cy[,k1,k2,p1,p2]`` or ``fx,fy,cx,cy,w,h[,...]`` in the ROS/OpenCV pixel
    convention; returned in ours (half a pixel added)."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError as exc:
        raise InputError(f"--intrinsics needs numbers fx,fy,cx,cy[,k1,k2,p1,p2], got {text!r}") from exc
    if len(v) not in (4, 8, 6, 10):
        raise InputError(f"--intrinsics needs fx,fy,cx,cy[,w,h][,k1,k2,p1,p2], got {len(v)} numbers")
    w, h = width, height
    if len(v) in (6, 10):
        w, h = int(v[4]), int(v[5])
        v = v[:4] + v[6:]
    if w is None or h is None:
        w, h = round(2 * v[2] + 1), round(2 * v[3] + 1)
    d = v[4:] + [0.0] * (4 - len(v[4:]))
    if v[0] <= 0 or v[1] <= 0:
        raise InputError("--intrinsics: focal lengths must be positive")
    return Intrinsics(v[0], v[1], v[2] + 0.5, v[3] + 0.5, int(w), int(h), k1=d[0], k2=d[1], p1=d[2], p2=d[3])


def intrinsics_from_camera_info(msg: Any) -> tuple[Intrinsics, bool]:
    """(intrinsics in our convention, fisheye?) from a CameraInfo message (ROS1 or ROS2 names)."""
    K = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(3, 3)
    D = [float(x) for x in (msg.d if hasattr(msg, "d") else msg.D)]
    model = str(msg.distortion_model).lower()
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError("CameraInfo has no calibration (K is zero)")
    w, h = int(msg.width), int(msg.height)
    base = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5, w, h)
    D += [0.0] * (5 - len(D))
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        return Intrinsics(*base, k1=D[0], k2=D[1], k3=D[2], k4=D[3]), True
    if model not in ("plumb_bob", "rational_polynomial", ""):
        log.warning(f"CameraInfo distortion model {model!r} is not supported; distortion ignored")
        return Intrinsics(*base), False
    return Intrinsics(*base, k1=D[0], k2=D[1], p1=D[2], p2=D[3], k3=D[4]), False


@dataclass
class _Frames:
    names: list[str]
    """Relative to image_dir."""
    image_dir: Path
    stamps: npt.NDArray[np.int64] | None
    fs: FrameSet | None


def _load_input(folder: Path) -> _Frames:
    if not folder.exists():
        raise InputError("no such folder", folder)
    fj = folder / "frames.json" if folder.is_dir() else folder
    if fj.is_file() and fj.suffix == ".json":
        fs = read_frames(fj)
        missing = [f.file for f in fs.frames if not fs.image_path(f).is_file()]
        if missing:
            raise InputError(f"{len(missing)} images listed in frames.json are missing (first: {missing[0]})", fj)
        return _Frames([f.file for f in fs.frames], fs.root, np.array([f.stamp_ns for f in fs.frames]), fs)
    d = folder / "images" if (folder / "images").is_dir() else folder
    names = sorted(p.name for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not names:
        raise InputError("no frames.json and no images (*.jpg, *.png) here", folder)
    return _Frames(names, d, None, None)


def _camera_info(reader: Any, info: Any, topic: str | None, frame: str) -> Any | None:
    from phenocli.ros.bag import iter_messages, pick_topic

    t = pick_topic(info, INFO_TYPES, topic, "CameraInfo", "--info-topic", required=False)
    if t is None:
        cands = [c for c, ty in info.topics.items() if ty in INFO_TYPES]
        if len(cands) > 1:  # several cameras: the one whose frame is the images'
            for c in cands:
                for _t, _r, msg in iter_messages(reader, [c], info.path):
                    if msg.header.frame_id.lstrip("/") == frame:
                        return msg
                    break
        return None
    for _t, _r, msg in iter_messages(reader, [t], info.path):
        return msg
    return None


def _image_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("cannot read image", path)
    return int(img.shape[1]), int(img.shape[0])


class _BagData(NamedTuple):
    """What the bag gives the frames: intrinsics (if CameraInfo), and odometry camera poses."""

    K: Intrinsics | None
    fisheye: bool
    T_odom: F64 | None
    """(n, 4, 4) T_map_cam per frame, or None without odometry."""
    valid: npt.NDArray[np.bool_] | None
    """(n,) frames within the odometry's time span."""


class _Posed(NamedTuple):
    poses: dict[str, F64]
    points: F64
    colors: npt.NDArray[np.uint8]
    K: Intrinsics
    camera_model: str


def _from_bag(bag: Path, fr: _Frames, s: PoseSettings, rep: PoseReport) -> _BagData:
    """CameraInfo intrinsics (unless given) and the odometry/tf camera pose at each frame's stamp."""
    from phenocli.pose.tfposes import camera_poses, load_tf
    from phenocli.ros.bag import open_bag

    assert fr.stamps is not None
    K, fisheye = s.intrinsics, s.fisheye
    T_odom: F64 | None = None
    valid: npt.NDArray[np.bool_] | None = None
    frame = s.camera_frame or (fr.fs.camera_frame if fr.fs is not None else "")
    with open_bag(bag) as (reader, info):
        if K is None:
            msg = _camera_info(reader, info, s.info_topic, frame)
            if msg is not None:
                K, fisheye = intrinsics_from_camera_info(msg)
                rep.intrinsics_source = "CameraInfo"
        if s.method != "colmap" or s.align:  # odometry also scales and orients SfM
            try:
                buf, src = load_tf(reader, info, s.odom_topic)
                if buf.roots_with_timed_edges():
                    cp = camera_poses(buf, frame, fr.stamps, src, s.map_frame, int(s.pose_tolerance * 1e9))
                    T_odom, valid = cp.T_map_cam, cp.valid
                    rep.map_frame = cp.map_frame
                    if cp.alias:
                        rep.notes.append(f"camera frame {frame!r} not in the tree; taken at {cp.alias!r}")
            except InputError as exc:
                if s.method == "odometry":
                    raise
                log.warning(f"{bag}: no odometry poses ({exc})")
    return _BagData(K, fisheye, T_odom, valid)


def _odometry_posed(fr: _Frames, b: _BagData, bag: Path | None, work: Path, s: PoseSettings,
                    rep: PoseReport) -> _Posed:
    """The odometry poses of the frames within its span; refined by pycolmap when asked."""
    assert b.T_odom is not None and b.valid is not None and b.K is not None
    if not b.valid.any():
        raise InputError("no frame lies within the odometry's time span", bag)
    poses = {n: b.T_odom[k] for k, n in enumerate(fr.names) if b.valid[k]}
    points, colors = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    rep.pose_source = "odometry"
    if s.refine:
        from phenocli.pose.sfm import refine_with_known_poses

        res = refine_with_known_poses(fr.image_dir, list(poses), poses, work, b.K, b.fisheye, s.matching, s.threads)
        poses = {n: res.T_world_cam.get(n, T) for n, T in poses.items()}
        points, colors = res.points, res.colors
        rep.pose_source = "odometry+colmap"
        rep.seconds.update(res.seconds)
        rep.notes.append(f"refined: mean reprojection error {res.mean_reprojection_error:.3f} px")
    return _Posed(poses, points, colors, b.K, "OPENCV_FISHEYE" if b.fisheye else "OPENCV")


def _sfm_posed(fr: _Frames, b: _BagData, work: Path, s: PoseSettings, rep: PoseReport) -> _Posed:
    """pycolmap SfM, aligned (Sim(3), Umeyama) to the odometry where at least 3 frames have both."""
    from phenocli.pose.sfm import run_sfm, umeyama

    res = run_sfm(fr.image_dir, fr.names, work, b.K, b.fisheye, s.matching, s.seed, s.threads)
    rep.seconds.update(res.seconds)
    if rep.intrinsics_source == "":
        rep.intrinsics_source = "colmap"
    poses, points = res.T_world_cam, res.points
    rep.pose_source = "colmap"
    if b.T_odom is not None and b.valid is not None:
        idx = {n: k for k, n in enumerate(fr.names)}
        common = [n for n in poses if b.valid[idx[n]]]
        if len(common) >= 3:
            T_odom = b.T_odom
            sc, R, t = umeyama(np.array([poses[n][:3, 3] for n in common]),
                               np.array([T_odom[idx[n]][:3, 3] for n in common]))
            S = np.eye(4)
            S[:3, :3], S[:3, 3] = R, t
            for n in list(poses):
                M = poses[n].copy()
                M[:3, 3] *= sc
                poses[n] = S @ M
            points = sc * points @ R.T + t
            resid = [float(np.linalg.norm(poses[n][:3, 3] - T_odom[idx[n]][:3, 3])) for n in common]
            rep.sim3 = {"scale": sc, "aligned_to": "odometry", "frames": len(common),
                        "rmse_m": float(np.sqrt(np.mean(np.square(resid))))}
    rep.notes.append(f"SfM: mean reprojection error {res.mean_reprojection_error:.3f} px")
    return _Posed(poses, points, res.colors, res.intrinsics, res.camera_model)


def estimate_poses(folder: str | Path, output: str | Path, settings: PoseSettings | None = None) -> PoseReport:
    """Write ``output`` (a transforms.json) for the frames in ``folder``; return a report.

    Stages: the bag's intrinsics and odometry poses (``_from_bag``), the method (auto: odometry
    when at least half the frames have a pose), then odometry poses (optionally refined) or SfM.
    """
    import time

    s = settings or PoseSettings()
    rep = PoseReport()
    fr = _load_input(Path(folder))
    out = Path(output)
    if out.suffix != ".json":
        out = out / "transforms.json"
    rep.frames_in = len(fr.names)
    bag = s.bag or (fr.fs.bag_path() if fr.fs is not None else None)
    rep.intrinsics_source = "--intrinsics" if s.intrinsics is not None else ""
    t0 = time.perf_counter()
    b = _BagData(s.intrinsics, s.fisheye, None, None)
    if bag is not None and fr.stamps is not None:
        b = _from_bag(bag, fr, s, rep)
    elif s.method == "odometry":
        raise InputError("--method odometry needs frames.json from extract-frames and the bag (--bag)", folder)
    rep.seconds["bag"] = time.perf_counter() - t0
    if b.K is None and fr.names:
        w, h = _image_size(fr.image_dir / fr.names[0])
        if s.method == "odometry" or (s.method == "auto" and b.T_odom is not None):
            raise InputError(f"no CameraInfo in the bag and no --intrinsics: give --intrinsics fx,fy,cx,cy "
                             f"for the {w}x{h} images", bag)
    method = s.method
    if method == "auto":
        method = "odometry" if b.T_odom is not None and b.valid is not None and b.valid.mean() >= 0.5 else "colmap"
    with tempfile.TemporaryDirectory(prefix="phenocli-sfm-") as tmpd:
        if method == "odometry":
            posed = _odometry_posed(fr, b, bag, Path(tmpd), s, rep)
        else:
            posed = _sfm_posed(fr, b, Path(tmpd), s, rep)
    if not posed.poses:
        raise RunError("no frame got a pose")
    rep.frames_posed = len(posed.poses)
    rep.registered_fraction = len(posed.poses) / max(1, rep.frames_in)
    _write(out, fr, posed.poses, posed.K, posed.camera_model, rep, posed.points, posed.colors, s)
    return rep


def _write(out: Path, fr: _Frames, poses: dict[str, F64], K: Intrinsics, camera_model: str, rep: PoseReport,
           points: F64, colors: npt.NDArray[np.uint8], s: PoseSettings) -> None:
    frames = []
    out.parent.mkdir(parents=True, exist_ok=True)
    rel = Path(os.path.relpath(fr.image_dir.resolve(), out.parent.resolve()))
    for k, n in enumerate(fr.names):
        if n not in poses:
            continue
        extra: dict[str, Any] = {}
        if fr.stamps is not None:
            extra["stamp_ns"] = int(fr.stamps[k])
        if fr.fs is not None:
            extra["sharpness"] = round(fr.fs.frames[k].sharpness, 3)
        frames.append(CameraFrame((rel / n).as_posix(), poses[n] @ CV_TO_GL, None, None, extra))
    top: dict[str, Any] = {}
    if K.k3 or K.k4:
        top.update({"k3": K.k3, "k4": K.k4})
    top["frame"] = rep.map_frame or ("sfm" if rep.pose_source == "colmap" else "")
    if fr.fs is not None:
        top["instance"] = fr.fs.instance
    if s.sparse_ply and len(points):
        ply = out.with_name("sparse_pc.ply")
        _write_ply(ply, points, colors)
        top["ply_file_path"] = ply.name
        rep.sparse_points = len(points)
    write_transforms(out, Transforms(K, frames, camera_model, rep.pose_source, top, out.parent))


def _write_ply(path: Path, xyz: F64, rgb: npt.NDArray[np.uint8]) -> None:
    """Binary PLY with float xyz and uchar colours (what nerfstudio's ply_file_path expects)."""
    from phenocli.io.atomic import atomic_path

    n = len(xyz)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                             ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\n" f"element vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with atomic_path(path) as tmp:
        tmp.write_bytes(header.encode() + rec.tobytes())
