"""Posed images from a ``transforms.json`` as rays: undistortion, downscaling, split, scene box.

Pixel rays go through the pixel centres and are undistorted exactly (``cv2.undistortPoints`` on
the pixel grid), so the images are never resampled except by ``--downscale``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from phenocli.errors import InputError
from phenocli.io.transforms import Intrinsics, Transforms, read_transforms
from phenocli.log import get_logger

__all__ = ["CAMERA_MODELS", "RayBank", "SceneBox", "View", "camera_dirs", "load_views", "scene_box", "split"]

log = get_logger(__name__)
# COLMAP / nerfstudio model names we can undistort (fisheye: k1..k4; the others: k1 k2 p1 p2 [k3])
CAMERA_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV_FISHEYE")


@dataclass
class View:
    name: str
    """The frame's ``file_path``."""
    image: npt.NDArray[np.float32]
    """(h, w, 3 or 4) RGB(A) in [0, 1]."""
    c2w: npt.NDArray[np.float64]
    """(4, 4) camera-to-world, OpenGL convention."""
    K: Intrinsics
    """Intrinsics of ``image`` (after downscaling)."""
    fisheye: bool = False


@dataclass
class SceneBox:
    """The cube the field lives in: world ``x`` ↦ ``(x - lo) / side`` in ``[0, 1]^3``."""

    lo: npt.NDArray[np.float64]
    side: float

    @property
    def hi(self) -> npt.NDArray[np.float64]:
        return self.lo + self.side

    def to_unit(self, x: Tensor) -> Tensor:
        return (x - torch.as_tensor(self.lo, dtype=x.dtype, device=x.device)) / self.side

    def to_dict(self) -> dict[str, list[float] | float]:
        return {"min": [float(v) for v in self.lo], "max": [float(v) for v in self.hi], "side": float(self.side)}


def _read_image(path: Path) -> npt.NDArray[np.float32]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("cannot read the image", path)
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    img = img.astype(np.float32) / scale
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, 2).astype(np.float32)
    if img.shape[2] == 4:
        return np.ascontiguousarray(img[:, :, [2, 1, 0, 3]])
    return np.ascontiguousarray(img[:, :, 2::-1])


def _scaled(K: Intrinsics, sx: float, sy: float, w: int, h: int) -> Intrinsics:
    return Intrinsics(K.fl_x * sx, K.fl_y * sy, K.cx * sx, K.cy * sy, w, h, K.k1, K.k2, K.p1, K.p2, K.k3, K.k4)


def load_views(source: str | Path | Transforms, downscale: float = 1.0) -> list[View]:
    """Read the frames of a transforms.json (path or already read) as images with their cameras."""
    import cv2

    tf = source if isinstance(source, Transforms) else read_transforms(source)
    where = tf.root / "transforms.json" if isinstance(source, Transforms) else Path(source)
    if where.is_dir():
        where = where / "transforms.json"
    model = tf.camera_model.upper()
    if model not in CAMERA_MODELS:
        raise InputError(f"camera_model {tf.camera_model!r} is not supported (use one of {', '.join(CAMERA_MODELS)})",
                         where)
    if not downscale >= 1.0:
        raise InputError(f"--downscale must be >= 1, got {downscale}")
    views = []
    for fr in tf.frames:
        assert fr.image is not None
        K = tf.intrinsics_of(fr)
        img = _read_image(fr.image)
        h, w = img.shape[:2]
        if (w, h) != (K.w, K.h):
            if abs(w / K.w - h / K.h) > 0.02:
                raise InputError(f"image is {w}x{h} but the intrinsics say {K.w}x{K.h}", fr.image)
            K = _scaled(K, w / K.w, h / K.h, w, h)
        if downscale > 1.0:
            nw, nh = max(1, round(w / downscale)), max(1, round(h / downscale))
            img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA).astype(np.float32)
            K = _scaled(K, nw / w, nh / h, nw, nh)
        c2w = np.asarray(fr.transform_matrix, np.float64)
        if not np.isfinite(c2w).all():
            raise InputError(f"frame {fr.file_path}: transform_matrix has NaN or inf")
        views.append(View(fr.file_path, img, c2w, K, fisheye=model == "OPENCV_FISHEYE"))
    return views


def camera_dirs(K: Intrinsics, fisheye: bool = False) -> npt.NDArray[np.float32]:
    """(h * w, 3) ray directions through the pixel centres in the OpenGL camera frame
    (x right, y up, looking down -z), undistorted, row-major over the image, not normalised."""
    import cv2

    u, v = np.meshgrid(np.arange(K.w, dtype=np.float64) + 0.5, np.arange(K.h, dtype=np.float64) + 0.5)
    pts = np.stack([u.ravel(), v.ravel()], -1)
    if fisheye:
        D = np.array([K.k1, K.k2, K.k3, K.k4], np.float64)
        xy = cv2.fisheye.undistortPoints(pts[:, None, :], K.K(), D)[:, 0, :]
    elif K.has_distortion():
        D = np.array([K.k1, K.k2, K.p1, K.p2, K.k3], np.float64)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        xy = cv2.undistortPoints(pts[:, None, :], K.K(), D, None, None, None, crit)[:, 0, :]
    else:
        xy = np.stack([(pts[:, 0] - K.cx) / K.fl_x, (pts[:, 1] - K.cy) / K.fl_y], -1)
    # OpenCV camera (x right, y down, +z forward) to OpenGL (x right, y up, -z forward)
    return np.stack([xy[:, 0], -xy[:, 1], -np.ones(len(xy))], -1).astype(np.float32)


def view_rays(view: View, box: SceneBox) -> tuple[Tensor, Tensor]:
    """Unit-cube origins and unit directions ``(h * w, 3)`` float32 of every pixel of a view."""
    dc = camera_dirs(view.K, view.fisheye).astype(np.float64)
    dw = dc @ view.c2w[:3, :3].T
    dw /= np.linalg.norm(dw, axis=1, keepdims=True)
    o = (view.c2w[:3, 3] - box.lo) / box.side
    return (torch.from_numpy(np.broadcast_to(o, dw.shape).astype(np.float32).copy()),
            torch.from_numpy(dw.astype(np.float32)))


def split(n: int, holdout: int) -> tuple[list[int], list[int]]:
    """Train and test frame indices: every ``holdout``-th frame (0, holdout, 2 holdout...) is
    held out; 0 holds none out. Fewer than two frames: nothing is held out."""
    if holdout <= 0 or n < 2:
        return list(range(n)), []
    test = list(range(0, n, holdout))
    return [i for i in range(n) if i % holdout], test


def scene_box(c2w: npt.NDArray[np.float64], scale: float = 0.7,
              box: tuple[float, float, float, float, float, float] | None = None) -> SceneBox:
    """The cube of the field: around ``box`` (xmin, ymin, zmin, xmax, ymax, zmax, world) when
    given, enlarged by ``max(scale, 1.1)``; else centred where the cameras look (the point nearest to all
    optical axes) with half-side ``scale`` times the median camera distance to it."""
    if box is not None:
        # around a given box the cube always holds it (with a 10 % margin): scales below 1 are
        # for the poses' cube, which would otherwise reach the cameras
        lo, hi = np.asarray(box[:3], float), np.asarray(box[3:], float)
        c, half = (lo + hi) / 2, float(np.max(hi - lo)) / 2 * max(scale, 1.1)
        return SceneBox(c - half, 2 * half)
    o = c2w[:, :3, 3]
    f = -c2w[:, :3, 2]
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    P = np.eye(3)[None] - f[:, :, None] * f[:, None, :]
    A, b = P.sum(0), np.einsum("nij,nj->i", P, o)
    # axes nearly parallel (a single view, a straight pass): a point ahead of the cameras
    c = np.linalg.solve(A, b) if len(o) >= 2 and np.linalg.cond(A) < 1e6 else o.mean(0) + f.mean(0)
    r = float(np.median(np.linalg.norm(o - c, axis=1)))
    if not np.isfinite(r) or r <= 0:
        r = 1.0
    half = scale * r
    return SceneBox(c - half, 2 * half)


class RayBank:
    """Every pixel of the training views as a ray, for random batches.

    Holds ``(P, 3)`` unit-cube directions, ``(P,)`` view indices and ``(P, 3 or 4)`` colours.
    """

    def __init__(self, views: list[View], box: SceneBox, device: torch.device) -> None:
        dirs, rgbs, vid, origins = [], [], [], []
        alpha = any(v.image.shape[2] == 4 for v in views)
        for k, v in enumerate(views):
            o, d = view_rays(v, box)
            dirs.append(d)
            img = v.image.reshape(-1, v.image.shape[2])
            if alpha and img.shape[1] == 3:
                img = np.concatenate([img, np.ones((len(img), 1), np.float32)], 1)
            rgbs.append(torch.from_numpy(np.ascontiguousarray(img)))
            vid.append(torch.full((len(d),), k, dtype=torch.int64))
            origins.append(o[0])
        self.dirs = torch.cat(dirs).to(device)
        self.rgb = torch.cat(rgbs).to(device)
        self.view = torch.cat(vid).to(device)
        self.origins = torch.stack(origins).to(device)
        self.has_alpha = alpha

    def __len__(self) -> int:
        return int(self.dirs.shape[0])

    def sample(self, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
        """``n`` random rays: origins, directions ``(n, 3)`` and colours ``(n, 3 or 4)``."""
        o, d, rgb, _ = self.sample_views(n, generator)
        return o, d, rgb

    def sample_views(self, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``sample`` and the index ``(n,)`` of the view each ray comes from."""
        i = torch.randint(0, len(self), (n,), generator=generator, device=self.dirs.device)
        v = self.view[i]
        return self.origins[v], self.dirs[i], self.rgb[i], v


def plant_box(instances: str | Path, transforms: str | Path,
              plant: int | None = None) -> tuple[float, float, float, float, float, float]:
    """The world box of a plant from ``instances.json``: ``plant``, or the instance id that
    ``pheno extract-frames`` wrote into the ``transforms.json``."""
    from phenocli.io.instances import read_instance

    if plant is None:
        t = read_transforms(transforms)
        pid = t.extra.get("instance")
        if not isinstance(pid, int):
            raise InputError("--instances needs --plant ID (the transforms.json names no instance)", transforms)
        plant = pid
    return read_instance(instances, plant).bounds()
