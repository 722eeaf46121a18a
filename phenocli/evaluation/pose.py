"""Camera poses of a transforms.json against the synthetic truth (``pheno eval pose``).

Frames are matched to the true camera poses by ``stamp_ns`` (the truth's ``camera_poses.npz``,
optical frame, map). Errors per frame: rotation angle of R_est^T R_true (degrees) and distance of
the camera centres, both directly in the map frame ("raw", meaningful for odometry poses) and
after a similarity alignment of the estimated centres to the true ones (Umeyama); ATE is the RMSE
of the aligned centres, also given relative to the extent of the true camera path (the diagonal
of its bounding box).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.npz import read_npz
from phenocli.io.transforms import CV_TO_GL, Transforms
from phenocli.io.truth import Truth

__all__ = ["evaluate_poses", "rotation_errors_deg", "true_camera_poses"]

F64 = npt.NDArray[np.float64]


def true_camera_poses(truth: Truth) -> tuple[npt.NDArray[np.int64], F64, npt.NDArray[np.bool_]]:
    """(stamps_ns, T_map_cam optical (n, 4, 4), blurred) from the truth's phenotyping section."""
    ph = truth.meta.get("phenotyping")
    if not isinstance(ph, dict) or "camera_poses" not in ph:
        raise InputError("the truth has no camera poses (made without the phenotyping bag?)", truth.root)
    z = read_npz(truth.root / str(ph["camera_poses"]), ("stamps_ns", "T_map_cam"))
    blurred = z.get("blurred", np.zeros(len(z["stamps_ns"]), dtype=bool))
    return z["stamps_ns"].astype(np.int64), z["T_map_cam"].astype(np.float64), blurred.astype(bool)


def rotation_errors_deg(Ra: F64, Rb: F64) -> F64:
    """(n,) angle of Ra^T Rb for (n, 3, 3) rotations, degrees."""
    R = np.einsum("nji,njk->nik", Ra, Rb)
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)))


def _stats(x: F64) -> dict[str, float]:
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "max": float(np.max(x)),
            "rmse": float(np.sqrt(np.mean(x**2)))}


def evaluate_poses(tr: Transforms, truth: Truth, tolerance_ns: int = 1_000_000) -> dict[str, Any]:
    from phenocli.pose.sfm import umeyama

    stamps, T_true, blurred = true_camera_poses(truth)
    order = np.argsort(stamps)
    stamps, T_true, blurred = stamps[order], T_true[order], blurred[order]
    est, ref, names, blur_sel = [], [], [], []
    for f in tr.frames:
        st = f.extra.get("stamp_ns")
        if st is None:
            raise InputError(f"frame {f.file_path} has no stamp_ns: cannot match it to the truth")
        k = int(np.clip(np.searchsorted(stamps, int(st)), 1, len(stamps) - 1))
        k = k if abs(stamps[k] - int(st)) <= abs(stamps[k - 1] - int(st)) else k - 1
        if abs(int(stamps[k]) - int(st)) > tolerance_ns:
            continue
        est.append(np.asarray(f.transform_matrix) @ CV_TO_GL)  # back to the optical convention
        ref.append(T_true[k])
        names.append(f.file_path)
        blur_sel.append(bool(blurred[k]))
    if len(est) < 3:
        raise InputError(f"only {len(est)} frames match the truth's camera stamps")
    E, G = np.array(est), np.array(ref)
    rot_raw = rotation_errors_deg(E[:, :3, :3], G[:, :3, :3])
    tr_raw = np.linalg.norm(E[:, :3, 3] - G[:, :3, 3], axis=1)
    s, R, t = umeyama(E[:, :3, 3], G[:, :3, 3])
    c_al = s * E[:, :3, 3] @ R.T + t
    tr_al = np.linalg.norm(c_al - G[:, :3, 3], axis=1)
    rot_al = rotation_errors_deg(np.einsum("ij,njk->nik", R, E[:, :3, :3]), G[:, :3, :3])
    extent = float(np.linalg.norm(G[:, :3, 3].max(0) - G[:, :3, 3].min(0)))
    ate = float(np.sqrt(np.mean(tr_al**2)))
    return {
        "schema": "phenocli.metrics.pose/1",
        "pose_source": tr.pose_source,
        "frames": len(tr.frames), "frames_matched": len(est),
        "blurred_frames_used": int(sum(blur_sel)),
        "rotation_error_deg": _stats(rot_raw), "translation_error_m": _stats(tr_raw),
        "aligned": {"scale": s, "rotation_error_deg": _stats(rot_al), "translation_error_m": _stats(tr_al)},
        "ate_m": ate, "path_extent_m": extent, "ate_relative": ate / extent if extent > 0 else float("nan"),
        "per_frame": [{"file_path": n, "rotation_error_deg": float(a), "translation_error_m": float(b),
                       "aligned_translation_error_m": float(c)}
                      for n, a, b, c in zip(names, rot_raw, tr_raw, tr_al, strict=True)],
    }


def write_metrics(path: Path, m: dict[str, Any]) -> None:
    from phenocli.io.atomic import write_json

    write_json(path, m)
