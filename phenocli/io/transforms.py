"""``transforms.json``: posed images in the nerfstudio / instant-ngp format.

Camera-to-world ``transform_matrix`` in the OpenGL camera convention (x right, y up, looking down
-z), world z up. Reading accepts what nerfstudio and instant-ngp write: intrinsics at the top
level or per frame, ``camera_angle_x`` instead of focal lengths, ``file_path`` with or without
an extension; a frame whose image is missing is skipped with a warning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.artefact import load_json
from phenocli.io.atomic import write_json
from phenocli.log import get_logger

__all__ = ["CV_TO_GL", "CameraFrame", "Intrinsics", "Transforms", "read_transforms", "write_transforms"]

log = get_logger(__name__)
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
# c2w_gl = c2w_cv @ CV_TO_GL: OpenCV cameras look down +z with y down; OpenGL down -z with y up.
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Intrinsics:
    fl_x: float
    fl_y: float
    cx: float
    cy: float
    w: int
    h: int
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0

    def K(self) -> npt.NDArray[np.float64]:
        return np.array([[self.fl_x, 0, self.cx], [0, self.fl_y, self.cy], [0, 0, 1.0]])

    def has_distortion(self) -> bool:
        return any(abs(v) > 0 for v in (self.k1, self.k2, self.p1, self.p2, self.k3, self.k4))

    def to_json(self) -> dict[str, Any]:
        return {"fl_x": self.fl_x, "fl_y": self.fl_y, "cx": self.cx, "cy": self.cy, "w": int(self.w),
                "h": int(self.h), "k1": self.k1, "k2": self.k2, "p1": self.p1, "p2": self.p2}


@dataclass
class CameraFrame:
    file_path: str
    """As written in the file (relative to the JSON's folder)."""
    transform_matrix: npt.NDArray[np.float64]
    """(4, 4) camera-to-world, OpenGL convention."""
    intrinsics: Intrinsics | None = None
    """Per-frame intrinsics when they differ from the top-level ones."""
    image: Path | None = None
    """Resolved image path (None until read)."""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class Transforms:
    intrinsics: Intrinsics | None
    frames: list[CameraFrame]
    camera_model: str = "OPENCV"
    pose_source: str = "odometry"
    extra: dict[str, Any] = field(default_factory=dict)
    root: Path = Path()

    def intrinsics_of(self, frame: CameraFrame) -> Intrinsics:
        k = frame.intrinsics or self.intrinsics
        if k is None:
            raise InputError(f"no intrinsics for frame {frame.file_path}")
        return k


def _intrinsics(d: dict[str, Any], inherit: Intrinsics | None, path: Path) -> Intrinsics | None:
    """Intrinsics from the keys in ``d``, falling back on ``inherit`` key by key."""
    vals: dict[str, Any] = dict(vars(inherit)) if inherit is not None else {}
    for k in INTRINSIC_KEYS:
        if k in d:
            vals[k] = d[k]
    if "w" in vals and "h" in vals:
        w, h = float(vals["w"]), float(vals["h"])
        if "fl_x" not in vals and "camera_angle_x" in d:
            vals["fl_x"] = 0.5 * w / math.tan(0.5 * float(d["camera_angle_x"]))
        if "fl_y" not in vals and "camera_angle_y" in d:
            vals["fl_y"] = 0.5 * h / math.tan(0.5 * float(d["camera_angle_y"]))
        if "fl_x" in vals and "fl_y" not in vals:
            vals["fl_y"] = vals["fl_x"]
        if "fl_y" in vals and "fl_x" not in vals:
            vals["fl_x"] = vals["fl_y"]
        vals.setdefault("cx", w / 2)
        vals.setdefault("cy", h / 2)
    need = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    if not all(k in vals for k in need):
        return None
    try:
        dist = {k: float(vals.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3", "k4")}
        out = Intrinsics(float(vals["fl_x"]), float(vals["fl_y"]), float(vals["cx"]), float(vals["cy"]),
                         int(vals["w"]), int(vals["h"]), **dist)
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad intrinsics: {exc}", path) from exc
    if out.fl_x <= 0 or out.fl_y <= 0 or out.w <= 0 or out.h <= 0:
        raise InputError("intrinsics must be positive (fl_x, fl_y, w, h)", path)
    return out


def _resolve_image(root: Path, file_path: str) -> Path | None:
    p = (root / file_path) if not Path(file_path).is_absolute() else Path(file_path)
    if p.is_file():
        return p
    if not p.suffix or p.suffix not in IMAGE_SUFFIXES:
        for s in IMAGE_SUFFIXES:  # Blender-style datasets omit the extension
            q = p.with_name(p.name + s)
            if q.is_file():
                return q
    return None


def read_transforms(path: str | Path, require_images: bool = True) -> Transforms:
    """Read a transforms.json (ours, nerfstudio's or instant-ngp's). A folder means its
    ``transforms.json``. Frames whose image is missing are skipped with a warning."""
    p = Path(path)
    if p.is_dir():
        p = p / "transforms.json"
    data = load_json(p)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError("not a transforms.json (no 'frames' list)", p)
    root = p.parent
    top = _intrinsics(data, None, p)
    frames: list[CameraFrame] = []
    missing = 0
    for k, fr in enumerate(data["frames"]):
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise InputError(f"frames[{k}] needs file_path and transform_matrix", p)
        M = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if M.shape == (3, 4):
            M = np.vstack([M, [0, 0, 0, 1]])
        if M.shape != (4, 4) or not np.isfinite(M).all():
            raise InputError(f"frames[{k}].transform_matrix must be a finite 4x4 matrix", p)
        own = _intrinsics(fr, top, p) if any(key in fr for key in INTRINSIC_KEYS) else None
        if top is None and own is None:
            raise InputError(f"frames[{k}] has no intrinsics and the file has none at the top level", p)
        image = _resolve_image(root, str(fr["file_path"]))
        if image is None and require_images:
            missing += 1
            log.warning(f"{p}: image {fr['file_path']} is missing; frame skipped")
            continue
        extra = {kk: v for kk, v in fr.items() if kk not in ("file_path", "transform_matrix", *INTRINSIC_KEYS)}
        frames.append(CameraFrame(str(fr["file_path"]), M, own, image, extra))
    if not frames:
        raise InputError("no usable frames" + (f" ({missing} images missing)" if missing else ""), p)
    skip = {"frames", "camera_model", "pose_source", "camera_angle_x", "camera_angle_y", *INTRINSIC_KEYS}
    return Transforms(top, frames, str(data.get("camera_model", "OPENCV")), str(data.get("pose_source", "unknown")),
                      {k: v for k, v in data.items() if k not in skip}, root)


def write_transforms(path: str | Path, t: Transforms) -> None:
    data: dict[str, Any] = {"camera_model": t.camera_model}
    if t.intrinsics is not None:
        data.update(t.intrinsics.to_json())
    data["pose_source"] = t.pose_source
    data.update(t.extra)
    frames = []
    for f in t.frames:
        d: dict[str, Any] = {"file_path": f.file_path,
                             "transform_matrix": np.asarray(f.transform_matrix, float).tolist()}
        if f.intrinsics is not None:
            d.update(f.intrinsics.to_json())
        d.update(f.extra)
        frames.append(d)
    data["frames"] = frames
    write_json(path, data)
