"""Space the training cameras never saw, closed as matter (space carving with the NeRF's depth maps).

A NeRF only constrains what its views see. Inside a crown and under a crown that the camera looks
down on, the field holds whatever training left there: nothing (the mesh is an open shell with
holes where the underside should be) or stray blobs (surfaces inside the plant). Space carving
(Kutulakos and Seitz's photo hull) takes the other side: every point that some camera sees through
is empty, and what no camera sees through, though it lies in their view, is kept as matter.

Each camera's depth map is marched through the density grid (the median depth of volume
rendering, where transmittance falls to 0.5). A grid node is *seen empty* when some camera has it
in view and in front of its depth there. A node in view of cameras but never seen empty is filled
only when those cameras surround it: seen from the node, their directions on the ground leave no
gap of half a turn (12 sectors of 30 degrees, at most 5 empty in a row). Inside a crown and under
it, the robot's passes along both aisles and round the row's end surround the node; the far side
of a plant seen from one aisle only, or the shadow a crown casts towards the end of the row the
robot never drove round, is not surrounded and stays as the NeRF has it.

Hand-written: no library carves a volume against depth maps of a radiance field (open3d's TSDF
integration keeps the surface, not the unseen space behind it, and needs depth images).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from phenocli.io.transforms import Intrinsics
from phenocli.meshing.extract import DensityGrid

__all__ = ["Camera", "fill_unseen", "unseen_mask"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Camera:
    c2w: F64
    """(4, 4) camera-to-world, OpenGL convention (x right, y up, looking down -z)."""
    K: Intrinsics


def _scaled(K: Intrinsics, max_side: int) -> tuple[float, float, float, float, int, int]:
    s = min(1.0, max_side / max(K.w, K.h))
    w, h = max(2, round(K.w * s)), max(2, round(K.h * s))
    sx, sy = w / K.w, h / K.h
    return K.fl_x * sx, K.fl_y * sy, K.cx * sx, K.cy * sy, w, h


def _depth_map(grid: DensityGrid, cam: Camera, max_side: int, step: float, need: npt.NDArray[np.bool_] | None = None,
               chunk: int = 1 << 21) -> tuple[F64, tuple[float, ...]]:
    """Distance along each pixel's ray (pinhole, a ``max_side``-pixel image) to where transmittance
    through the grid falls to 0.5, interpolated between samples ``step`` apart; inf where the ray
    leaves the region (or misses it) still clear, and where ``need`` (h, w) is False (not marched)."""
    from scipy.ndimage import map_coordinates

    fx, fy, cx, cy, w, h = _scaled(cam.K, max_side)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dc = np.stack([(u.ravel() - cx) / fx, -(v.ravel() - cy) / fy, -np.ones(u.size)], -1)
    d = dc @ cam.c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = cam.c2w[:3, 3]
    lo, hi = grid.lo, grid.hi
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - c) / d, (hi - c) / d
    t0 = np.nanmax(np.minimum(ta, tb), axis=1).clip(min=0)
    t1 = np.nanmin(np.maximum(ta, tb), axis=1)
    depth = np.full(len(d), np.inf)
    hit = np.flatnonzero((t1 > t0) & (True if need is None else need.ravel()))
    if len(hit) == 0:
        return depth.reshape(h, w), (fx, fy, cx, cy, w, h)
    n_s = int(np.ceil(float((t1[hit] - t0[hit]).max()) / step)) + 1
    rays_per_chunk = max(1, chunk // n_s)
    ks = np.arange(n_s)
    half = np.log(2.0)  # optical depth where transmittance is 0.5
    for i in range(0, len(hit), rays_per_chunk):
        r = hit[i:i + rays_per_chunk]
        t = t0[r, None] + step * ks[None]
        pts = c + d[r, None, :] * t[..., None]
        idx = ((pts - lo) / grid.spacing).reshape(-1, 3).T
        sig = map_coordinates(grid.sigma, idx, order=1, mode="constant", cval=0.0).reshape(t.shape)
        sig = np.where(t <= t1[r, None], sig, 0.0)
        tau = np.cumsum(sig * step, axis=1)
        first = np.argmax(tau > half, axis=1)
        rows = np.arange(len(r))
        got = tau[rows, first] > half
        prev = np.where(first > 0, tau[rows, np.maximum(first - 1, 0)], 0.0)
        frac = (half - prev) / np.maximum(tau[rows, first] - prev, 1e-12)
        depth[r[got]] = (t[rows, first] - step * (1.0 - frac))[got]
    return depth.reshape(h, w), (fx, fy, cx, cy, w, h)


_SECTORS = 12


def _surrounding_table(sectors: int = _SECTORS) -> npt.NDArray[np.bool_]:
    """For each bit mask of occupied azimuth sectors: do they leave no gap of half a turn or more?"""
    masks = np.arange(1 << sectors)
    bits = (masks[:, None] >> np.arange(sectors)[None]) & 1
    ring = np.concatenate([bits, bits], axis=1)
    # longest run of empty sectors round the circle
    run = np.zeros(len(masks), int)
    best = np.zeros(len(masks), int)
    for k in range(2 * sectors):
        run = np.where(ring[:, k] == 0, run + 1, 0)
        best = np.maximum(best, run)
    return (bits.sum(axis=1) > 0) & (np.minimum(best, sectors) < sectors // 2)


def unseen_mask(grid: DensityGrid, cameras: list[Camera], factor: int = 2, max_cameras: int = 24,
                depth_side: int = 128, margin_nodes: float = 1.5) -> tuple[npt.NDArray[np.bool_], float]:
    """Unseen space that the cameras surround, on a grid ``factor`` times coarser than ``grid`` (see the module
    docstring), and that grid's node spacing."""
    lo = grid.lo
    step = float(grid.spacing.max()) * factor
    n = np.maximum(np.floor((grid.hi - lo) / step + 1e-9).astype(int) + 1, 2)
    axes = [lo[a] + step * np.arange(n[a]) for a in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    sectors = np.zeros(len(P), np.int32)  # azimuth sectors, seen from the node, of the cameras that have it in view
    seen = np.zeros(len(P), bool)
    margin = margin_nodes * step
    pick = np.linspace(0, len(cameras) - 1, min(max_cameras, len(cameras))).astype(int) if cameras else ()
    todo = np.arange(len(P))  # nodes no camera has seen yet: a seen node stays empty whatever the others see
    for k in pick:
        cam = cameras[k]
        fx, fy, cx, cy, w, h = _scaled(cam.K, depth_side)
        c = cam.c2w[:3, 3]
        q = (P[todo] - c) @ cam.c2w[:3, :3]  # camera frame (OpenGL)
        z = -q[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = np.floor(fx * q[:, 0] / z + cx)
            py = np.floor(-fy * q[:, 1] / z + cy)
        ok = (z > 1e-3) & (px >= 0) & (px < w) & (py >= 0) & (py < h)
        i = todo[ok]
        xi, yi = px[ok].astype(int), py[ok].astype(int)
        need = np.zeros((h, w), bool)
        need[yi, xi] = True
        # march at the fine grid's spacing: a coarser step can pass through a leaf without seeing it;
        # only the pixels that nodes still unseen fall in
        depth, _ = _depth_map(grid, cam, depth_side, float(grid.spacing.min()), need)
        rel = c - P[i]
        dist = np.linalg.norm(rel, axis=1)
        az = np.arctan2(rel[:, 1], rel[:, 0])
        sec = np.floor((az + np.pi) / (2 * np.pi) * _SECTORS).astype(np.int32) % _SECTORS
        sectors[i] |= np.left_shift(1, sec)
        seen[i[dist < depth[yi, xi] - margin]] = True
        todo = todo[~seen[todo]]
    surrounded = _surrounding_table()[sectors]
    return (surrounded & ~seen).reshape(n), step


def fill_unseen(grid: DensityGrid, cameras: list[Camera], level: float, **kw: float) -> float:
    """Raise σ in ``grid`` (in place) to above ``level`` through the unseen space the cameras
    surround (:func:`unseen_mask`), so marching cubes closes the surface there. Returns the filled
    fraction of the region's volume."""
    from scipy.ndimage import map_coordinates

    t0 = time.perf_counter()
    mask, step = unseen_mask(grid, cameras, **kw)  # type: ignore[arg-type]
    if mask.any():
        nx, ny, nz = grid.sigma.shape
        # full-grid nodes in coarse-grid units, trilinear: the filled boundary is smooth, not blocky
        scale = grid.spacing / step
        m = mask.astype(np.float32)
        for i in range(nx):
            yy, zz = np.meshgrid(np.arange(ny) * scale[1], np.arange(nz) * scale[2], indexing="ij")
            idx = np.stack([np.full(yy.shape, i * scale[0]), yy, zz])
            u = map_coordinates(m, idx, order=1, mode="nearest")
            np.maximum(grid.sigma[i], (2.0 * level * u).astype(np.float32), out=grid.sigma[i])
    grid.timings["fill_unseen"] = time.perf_counter() - t0
    return float(mask.mean())
