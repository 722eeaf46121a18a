"""Structure from motion with pycolmap (SIFT on the CPU), and the similarity alignment of its
result to metric poses (odometry).

pycolmap is imported on first use, with a clear error when it is missing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import DependencyError, RunError
from phenocli.io.transforms import Intrinsics
from phenocli.log import get_logger

__all__ = ["SfmResult", "refine_with_known_poses", "run_sfm", "sift_peak_threshold", "umeyama"]

log = get_logger(__name__)
F64 = npt.NDArray[np.float64]


def _pycolmap() -> Any:
    try:
        import pycolmap
    except ImportError as exc:  # pragma: no cover - a dependency of the package
        raise DependencyError("pycolmap is needed for SfM (pip install pycolmap)") from exc
    return pycolmap


@dataclass
class SfmResult:
    T_world_cam: dict[str, F64]
    """Image name -> (4, 4) camera-to-world, OpenCV camera convention, SfM (arbitrary) frame."""
    intrinsics: Intrinsics
    camera_model: str
    points: F64
    """(n, 3) sparse points in the same frame."""
    colors: npt.NDArray[np.uint8]
    mean_reprojection_error: float = 0.0
    seconds: dict[str, float] = field(default_factory=dict)


def _camera_args(k: Intrinsics | None, fisheye: bool) -> tuple[str, str]:
    """COLMAP camera model and parameter string (COLMAP's pixel convention equals ours)."""
    if k is None:
        return "SIMPLE_RADIAL", ""
    if fisheye:
        return "OPENCV_FISHEYE", ",".join(str(v) for v in (k.fl_x, k.fl_y, k.cx, k.cy, k.k1, k.k2, k.k3, k.k4))
    if k.has_distortion():
        return "OPENCV", ",".join(str(v) for v in (k.fl_x, k.fl_y, k.cx, k.cy, k.k1, k.k2, k.p1, k.p2))
    return "PINHOLE", ",".join(str(v) for v in (k.fl_x, k.fl_y, k.cx, k.cy))


SIFT_PEAK_THRESHOLD_1MP = 0.02 / 3
"""COLMAP's default SIFT peak (contrast) threshold, made for photos of a megapixel and more."""


def sift_peak_threshold(width: int, height: int) -> float:
    """The SIFT contrast threshold for images of ``width`` x ``height``: COLMAP's default from a
    megapixel up, lowered in proportion to the image's linear size below (down to a third of it),
    so small frames (a 320x240 robot camera gives a few hundred features at the default) still
    give about a thousand features, enough to bridge the weakly textured stretches of a sequence.
    ``max_num_features`` caps the count on large images either way."""
    lin = ((width * height) / 1.0e6) ** 0.5
    return SIFT_PEAK_THRESHOLD_1MP * float(np.clip(lin, 1.0 / 3.0, 1.0))


def _image_size(image_dir: Path, names: list[str], k: Intrinsics | None) -> tuple[int, int]:
    if k is not None and k.w > 0 and k.h > 0:
        return int(k.w), int(k.h)
    import cv2

    for n in names[:1]:
        img = cv2.imread(str(image_dir / n), cv2.IMREAD_GRAYSCALE)
        if img is not None:
            return int(img.shape[1]), int(img.shape[0])
    return 1000, 1000


def _database(pc: Any, work: Path, image_dir: Path, names: list[str], k: Intrinsics | None, fisheye: bool,
              matching: str, threads: int) -> tuple[Path, dict[str, float]]:
    """A fresh COLMAP database in ``work`` with features and matches (auto: exhaustive up to 40
    images, sequential beyond); returns it and the time taken."""
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    db.unlink(missing_ok=True)
    if matching == "auto":
        matching = "exhaustive" if len(names) <= 40 else "sequential"
    t0 = time.perf_counter()
    _features(pc, db, image_dir, names, k, fisheye, matching, threads)
    return db, {"features_and_matching": time.perf_counter() - t0}


def _features(pc: Any, db: Path, image_dir: Path, names: list[str], k: Intrinsics | None, fisheye: bool,
              matching: str, threads: int) -> None:
    reader = pc.ImageReaderOptions()
    reader.camera_model, reader.camera_params = _camera_args(k, fisheye)
    ext = pc.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.use_gpu = False
    ext.sift.max_num_features = 4096
    ext.sift.peak_threshold = sift_peak_threshold(*_image_size(image_dir, names, k))
    pc.extract_features(db, image_dir, image_names=names, camera_mode=pc.CameraMode.SINGLE,
                        reader_options=reader, extraction_options=ext, device=pc.Device.cpu)
    mopt = pc.FeatureMatchingOptions()
    mopt.num_threads = threads
    mopt.use_gpu = False
    if matching == "sequential":
        pair = pc.SequentialPairingOptions()
        pair.overlap = 12
        pc.match_sequential(db, matching_options=mopt, pairing_options=pair, device=pc.Device.cpu)
    else:
        pc.match_exhaustive(db, matching_options=mopt, device=pc.Device.cpu)


def _intrinsics_of(cam: Any, w: int, h: int) -> tuple[Intrinsics, str]:
    p = [float(x) for x in cam.params]
    model = str(cam.model.name) if hasattr(cam.model, "name") else str(cam.model)
    if model == "SIMPLE_PINHOLE":
        return Intrinsics(p[0], p[0], p[1], p[2], w, h), "OPENCV"
    if model == "SIMPLE_RADIAL":
        return Intrinsics(p[0], p[0], p[1], p[2], w, h, k1=p[3]), "OPENCV"
    if model == "RADIAL":
        return Intrinsics(p[0], p[0], p[1], p[2], w, h, k1=p[3], k2=p[4]), "OPENCV"
    if model == "PINHOLE":
        return Intrinsics(p[0], p[1], p[2], p[3], w, h), "OPENCV"
    if model == "OPENCV":
        return Intrinsics(p[0], p[1], p[2], p[3], w, h, k1=p[4], k2=p[5], p1=p[6], p2=p[7]), "OPENCV"
    if model == "OPENCV_FISHEYE":
        return Intrinsics(p[0], p[1], p[2], p[3], w, h, k1=p[4], k2=p[5], k3=p[6], k4=p[7]), "OPENCV_FISHEYE"
    raise RunError(f"COLMAP camera model {model} is not supported")


def _T(rigid: Any) -> F64:
    M = np.eye(4)
    M[:3, :4] = np.asarray(rigid.matrix(), dtype=np.float64)
    return M


def run_sfm(image_dir: Path, names: list[str], work: Path, intrinsics: Intrinsics | None = None,
            fisheye: bool = False, matching: str = "auto", seed: int = 0, threads: int = -1) -> SfmResult:
    """Incremental SfM over ``names`` (relative to ``image_dir``). Known intrinsics are kept
    fixed; without them COLMAP estimates a SIMPLE_RADIAL camera. ``matching``: sequential
    (video-like frames in time order), exhaustive, or auto (exhaustive up to 40 images)."""
    pc = _pycolmap()
    db, secs = _database(pc, work, image_dir, names, intrinsics, fisheye, matching, threads)
    opts = pc.IncrementalPipelineOptions()
    opts.num_threads = threads
    opts.random_seed = seed
    opts.multiple_models = False
    if intrinsics is not None:
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
    t1 = time.perf_counter()
    recs = pc.incremental_mapping(db, image_dir, work / "sparse", opts)
    secs["mapping"] = time.perf_counter() - t1
    if not recs:
        raise RunError(f"SfM registered no images ({len(names)} given): too little texture or overlap")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    cam = next(iter(rec.cameras.values()))
    k, model = _intrinsics_of(cam, int(cam.width), int(cam.height))
    poses: dict[str, F64] = {}
    for img in rec.images.values():
        if img.has_pose:
            poses[str(img.name)] = np.asarray(np.linalg.inv(_T(img.cam_from_world())), dtype=np.float64)
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    cols = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8).reshape(-1, 3)
    return SfmResult(poses, k, model, pts, cols, float(rec.compute_mean_reprojection_error()), secs)


def umeyama(src: F64, dst: F64, with_scale: bool = True) -> tuple[float, F64, F64]:
    """Similarity (s, R, t) minimising |dst - (s R src + t)|^2 over (n, 3) point pairs."""
    if len(src) < 3:
        raise RunError("a similarity needs at least 3 point pairs")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale and var_s > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def refine_with_known_poses(image_dir: Path, names: list[str], T_world_cam: dict[str, F64], work: Path,
                            intrinsics: Intrinsics, fisheye: bool = False, matching: str = "auto",
                            threads: int = -1, max_change_deg: float = 0.5, max_change_m: float = 0.03,
                            min_points: int = 30) -> SfmResult:
    """Triangulate points from known camera poses, then bundle-adjust poses and points (intrinsics
    fixed); the result is brought back to the input frame by a similarity on the camera centres.
    A frame whose adjusted pose moves by more than ``max_change_deg`` / ``max_change_m``, or that
    sees fewer than ``min_points`` points, keeps its input pose."""
    pc = _pycolmap()
    db, secs = _database(pc, work, image_dir, names, intrinsics, fisheye, matching, threads)
    database = pc.Database.open(db)
    try:
        cams = database.read_all_cameras()
        imgs = database.read_all_images()
    finally:
        database.close()
    rec = pc.Reconstruction()
    for c in cams:
        rec.add_camera_with_trivial_rig(c)
    for im in imgs:
        T = np.linalg.inv(T_world_cam[str(im.name)])
        new = pc.Image(name=str(im.name), camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(new, pc.Rigid3d(pc.Rotation3d(T[:3, :3]), T[:3, 3]))
    t1 = time.perf_counter()
    opts = pc.IncrementalPipelineOptions()
    opts.num_threads = threads
    rec = pc.triangulate_points(rec, db, image_dir, work / "tri", options=opts)
    ba = pc.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    ba.refine_extra_params = False
    ba.refine_principal_point = False
    ba.print_summary = False
    pc.bundle_adjustment(rec, ba)
    secs["triangulate_and_adjust"] = time.perf_counter() - t1
    poses = {str(img.name): np.linalg.inv(_T(img.cam_from_world())) for img in rec.images.values() if img.has_pose}
    common = [n for n in names if n in poses]
    s, R, t = umeyama(np.array([poses[n][:3, 3] for n in common]),
                      np.array([T_world_cam[n][:3, 3] for n in common]))
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = R, t
    out = {}
    kept = 0
    n_obs = {str(img.name): int(img.num_points3D) for img in rec.images.values()}
    for n, T in poses.items():
        M = T.copy()
        M[:3, 3] *= s
        M = S @ M
        # refinement corrects small odometry errors; a frame that moved far or saw few points keeps
        # its odometry pose (weakly constrained frames drift in an unconstrained adjustment)
        dR = M[:3, :3].T @ T_world_cam[n][:3, :3]
        ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        dt = float(np.linalg.norm(M[:3, 3] - T_world_cam[n][:3, 3]))
        if ang <= max_change_deg and dt <= max_change_m and n_obs.get(n, 0) >= min_points:
            out[n] = np.asarray(M, dtype=np.float64)
        else:
            out[n] = T_world_cam[n]
            kept += 1
    secs["frames_kept_at_odometry"] = float(kept)
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    pts = s * pts @ R.T + t
    cols = np.array([p.color for p in rec.points3D.values()], dtype=np.uint8).reshape(-1, 3)
    return SfmResult(out, intrinsics, "OPENCV_FISHEYE" if fisheye else "OPENCV", pts, cols,
                     float(rec.compute_mean_reprojection_error()), secs)
