"""Density on a grid over the region of interest, in chunks, then marching cubes (scikit-image)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from phenocli.errors import RunError
from phenocli.meshing.field import RadianceField

__all__ = ["SURFACE_SIGMA", "DensityGrid", "auto_threshold", "check_level", "marching_cubes", "sample_grid",
           "surface_threshold", "visible_surface_threshold"]

# The default surface: where a 2 cm layer of matter blocks 15 % of the light, σ = -ln(0.85) / 0.02 m.
# A physical density (per metre), so it does not depend on the grid; a leaf layer is that opaque.
SURFACE_SIGMA = 8.1


@dataclass
class DensityGrid:
    sigma: npt.NDArray[np.float32]  # (nx, ny, nz)
    lo: npt.NDArray[np.float64]
    hi: npt.NDArray[np.float64]
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def spacing(self) -> npt.NDArray[np.float64]:
        return (self.hi - self.lo) / (np.array(self.sigma.shape) - 1)


def sample_grid(f: RadianceField, lo: npt.ArrayLike, hi: npt.ArrayLike, resolution: int,
                chunk: int = 1 << 18) -> DensityGrid:
    """σ at the nodes of a grid with ``resolution`` nodes along the longest side of the box."""
    lo_, hi_ = np.asarray(lo, float), np.asarray(hi, float)
    ext = hi_ - lo_
    if np.any(ext <= 0):
        raise RunError(f"empty region of interest {lo_.tolist()}..{hi_.tolist()}")
    step = ext.max() / (resolution - 1)
    n = np.maximum(np.round(ext / step).astype(int) + 1, 2)
    hi_ = lo_ + (n - 1) * step
    t0 = time.perf_counter()
    axes = [lo_[a] + step * np.arange(n[a]) for a in range(3)]
    out = np.empty(int(np.prod(n)), np.float32)
    # one z-column slab at a time keeps memory bounded
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 2)
    per_x = len(yz)
    xs_per_chunk = max(1, chunk // per_x)
    for i0 in range(0, n[0], xs_per_chunk):
        xs = axes[0][i0:i0 + xs_per_chunk]
        pts = np.empty((len(xs) * per_x, 3))
        pts[:, 0] = np.repeat(xs, per_x)
        pts[:, 1:] = np.tile(yz, (len(xs), 1))
        out[i0 * per_x:(i0 + len(xs)) * per_x] = f.density(pts)
    grid = DensityGrid(out.reshape(n), lo_, hi_)
    grid.timings["grid_query"] = time.perf_counter() - t0
    return grid


def auto_threshold(grid: DensityGrid) -> float:
    """σ threshold between empty space and matter: Otsu's split of log σ over occupied-ish nodes.

    NeRF densities span orders of magnitude, so the split is taken in log space."""
    s = grid.sigma[grid.sigma > 1e-3]
    if s.size < 100:
        raise RunError("the region holds no surface (density is empty everywhere)")
    from skimage.filters import threshold_otsu

    return float(np.exp(threshold_otsu(np.log(s))))


def surface_threshold(grid: DensityGrid, sigma: float = SURFACE_SIGMA) -> float:
    """``sigma`` when the region's density reaches it, else the histogram split (a field whose
    densities never get that high, e.g. a very soft NeRF)."""
    if grid.sigma.max() > sigma > grid.sigma.min():
        return sigma
    return auto_threshold(grid)


def visible_surface_threshold(grid: DensityGrid, camera_centers: npt.NDArray[np.float64], rays_per_camera: int = 1500,
                              max_cameras: int = 16, seed: int = 0) -> float | None:
    """σ where the training cameras see the surface: rays from camera centres through the region,
    marched through the density grid; the density where transmittance falls to 0.5 (the median
    depth of volume rendering), over rays that end opaque, median of those.

    Self-calibrating: a soft NeRF gets a low threshold, a sharp one a high one, and either way the
    iso-surface lies near where the renders put the surface. None when no ray hits anything."""
    from scipy.ndimage import map_coordinates

    if len(camera_centers) == 0:
        return None
    rng = np.random.default_rng(seed)
    cams = camera_centers[np.linspace(0, len(camera_centers) - 1, min(max_cameras, len(camera_centers))).astype(int)]
    lo, hi = grid.lo, grid.hi
    step = float(grid.spacing.min())
    n_s = int(np.ceil(np.linalg.norm(hi - lo) / step)) + 1
    found: list[npt.NDArray[np.float32]] = []
    for c in cams:
        target = lo + rng.random((rays_per_camera, 3)) * (hi - lo)
        d = target - c
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (lo - c) / d, (hi - c) / d
        t0 = np.nanmax(np.minimum(ta, tb), axis=1).clip(min=0)
        t1 = np.nanmin(np.maximum(ta, tb), axis=1)
        ok = t1 > t0
        if not ok.any():
            continue
        t = t0[ok, None] + step * np.arange(n_s)[None]
        pts = c + d[ok, None, :] * t[..., None]
        idx = ((pts - lo) / grid.spacing).reshape(-1, 3).T
        sig = map_coordinates(grid.sigma, idx, order=1, mode="constant", cval=0.0).reshape(t.shape)
        sig = np.where(t <= t1[ok, None], sig, 0.0)
        trans = np.exp(-np.cumsum(sig * step, axis=1))
        opaque = trans[:, -1] < 0.1
        k = np.argmax(trans < 0.5, axis=1)
        found.append(sig[np.flatnonzero(opaque), k[opaque]].astype(np.float32))
    vals = np.concatenate(found) if found else np.zeros(0, np.float32)
    if len(vals) < 50:
        return None
    return float(np.median(vals))


def check_level(grid: DensityGrid, level: float) -> None:
    """A clear error when the density never crosses ``level`` in the region."""
    if not (grid.sigma.min() < level < grid.sigma.max()):
        raise RunError(f"the density threshold {level:g} gives no surface "
                       f"(density in the region spans {grid.sigma.min():.3g}..{grid.sigma.max():.3g})")


def marching_cubes(grid: DensityGrid, level: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Vertices (n, 3) in world coordinates and faces (m, 3), oriented outward."""
    from skimage.measure import marching_cubes as mc

    t0 = time.perf_counter()
    check_level(grid, level)
    v, f, _n, _ = mc(grid.sigma, level=level, spacing=tuple(grid.spacing), allow_degenerate=False)
    grid.timings["marching_cubes"] = time.perf_counter() - t0
    # skimage orients faces towards increasing values (inside); flip to point outward
    return v + grid.lo, f[:, ::-1].astype(np.int64)
