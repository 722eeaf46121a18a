"""Per-cell traversability risk of a point-cloud map (paper III-B-3, "Feasibility checking").

- θ, collision risk: CSF separates ground from the rest (``perception.ground``); the highest
  non-ground point of a cell above the terrain model, relative to the robot's clearance, clipped
  to [0, 1]. Points higher than the robot (overhanging canopy) do not count.
- s, slope: an SVD plane fit to the map points in a cube of side l_s around each cell (points
  within l_s/2 of the terrain vertically, cells within l_s/2 horizontally); the angle between
  the plane normal and e_z. Computed for every cell at once from box-summed moments.
- λ, step: the largest height gap between a cell's surface height and its 8 neighbours'.
- unknown cells (no points) are negative obstacles: their cost is ``unknown_cost``.
- Υ = θ + α_s s/s_crit + α_λ λ/λ_crit.

Everything runs in a local frame (the map's lower-left corner subtracted), vectorised over points
and cells.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.grid import TraverseGrid
from phenocli.log import get_logger

__all__ = ["TraverseParams", "compute_traverse"]

F64 = npt.NDArray[np.float64]
log = get_logger("traverse")


@dataclass
class TraverseParams:
    resolution: float = 0.1
    """Grid cell side (m)."""
    clearance: float = 0.2
    """Ground clearance of the robot (m): a non-ground point this high makes θ = 1."""
    robot_height: float = 1.5
    """Points higher than this above the ground cannot hit the robot (overhang)."""
    slope_cube: float = 0.8
    """l_s: side of the cube the slope plane is fitted in (m); about the robot's length (smaller
    cubes let single grass tufts tilt the plane)."""
    slope_min_points: int = 8
    slope_ground_only: bool = True
    """Fit the plane to CSF ground points (and points below the terrain: a ditch's floor) only,
    so grass and stems inside the cube do not tilt it."""
    s_crit: float = math.radians(20.0)
    """Largest slope the robot drives (radians)."""
    step_crit: float = 0.15
    """λ_crit: largest height gap the robot drives over (m)."""
    alpha_s: float = 1.0
    alpha_step: float = 1.0
    obstacle: float = 1.0
    """Υ at or above this is an obstacle (polygons, planning)."""
    unknown_cost: float = 2.0
    """Υ of cells without points (negative obstacles); at least ``obstacle``."""
    fill_holes: int = 1
    """Unknown gaps up to 2 x this many cells wide between observed cells count as known
    (a morphological closing): sparse scans leave single empty cells on open ground that are
    no ditch. 0 keeps every empty cell a negative obstacle."""
    csf_resolution: float = 0.5
    csf_threshold: float = 0.15
    csf_rigidness: int = 3
    csf_slope_smooth: bool = False
    terrain_resolution: float = 0.25

    def check(self) -> None:
        for name in ("resolution", "clearance", "robot_height", "slope_cube", "s_crit", "step_crit",
                     "csf_resolution", "csf_threshold", "terrain_resolution"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"{name.replace('_', '-')} must be positive, got {v}")
        if self.unknown_cost < self.obstacle:
            raise InputError(f"unknown-cost ({self.unknown_cost}) must be at least obstacle ({self.obstacle})")
        if self.csf_rigidness not in (1, 2, 3):
            raise InputError(f"csf-rigidness must be 1, 2 or 3, got {self.csf_rigidness}")
        if self.fill_holes < 0:
            raise InputError(f"fill-holes must be >= 0, got {self.fill_holes}")


def _box_sum(a: F64, k: int) -> F64:
    """Sum of ``a`` (ny, nx, ...) over k x k windows centred on each cell (zero outside)."""
    h = k // 2
    pad = [(h + 1, h), (h + 1, h)] + [(0, 0)] * (a.ndim - 2)
    c = np.pad(a, pad).cumsum(axis=0).cumsum(axis=1)
    return np.asarray(c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k])


def _neighbour_gap(z: F64) -> F64:
    """(ny, nx) largest |z - z_neighbour| over the 8 neighbours, NaN-aware (0 when none)."""
    ny, nx = z.shape
    p = np.pad(z, 1, constant_values=np.nan)
    best = np.zeros_like(z)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = p[1 + dy:1 + dy + ny, 1 + dx:1 + dx + nx]
            d = np.abs(z - nb)
            best = np.fmax(best, np.where(np.isfinite(d), d, 0.0))
    return best


def compute_traverse(xyz_map: F64, params: TraverseParams | None = None,
                     ground_mask: npt.NDArray[np.bool_] | None = None) -> tuple[TraverseGrid, dict[str, Any]]:
    """The traversability grid of a map.

    xyz_map : (n, 3) float64, map frame (metres, z up)
    ground_mask : (n,) bool, CSF ground when already known; computed otherwise
    Returns the grid and timings/statistics.
    """
    from phenocli.perception.ground import CSFParams, ground_and_terrain

    p = params or TraverseParams()
    p.check()
    xyz_map = np.asarray(xyz_map, dtype=np.float64).reshape(-1, 3)
    if len(xyz_map) < 3:
        raise InputError(f"the map has {len(xyz_map)} points; traversability needs at least 3")
    if not np.isfinite(xyz_map).all():
        raise InputError("the map has non-finite coordinates")
    stats: dict[str, Any] = {"points": len(xyz_map)}
    t0 = time.perf_counter()
    lo = xyz_map[:, :2].min(axis=0)
    hi = xyz_map[:, :2].max(axis=0)
    res = p.resolution
    x0, y0 = (np.floor(lo / res) * res).tolist()
    nx, ny = (np.floor((hi - [x0, y0]) / res).astype(int) + 1).tolist()
    if nx * ny > 50_000_000:
        raise InputError(f"a grid of {nx} x {ny} cells at {res} m is too large; raise --resolution")
    z_ref = float(np.median(xyz_map[:, 2]))
    xyz = xyz_map - np.array([x0, y0, z_ref])

    csf = CSFParams(cloth_resolution=p.csf_resolution, class_threshold=p.csf_threshold,
                    rigidness=p.csf_rigidness, slope_smooth=p.csf_slope_smooth)
    ground, terrain = ground_and_terrain(xyz, csf, res=p.terrain_resolution)
    if ground_mask is not None:
        ground = np.asarray(ground_mask, dtype=bool)
    stats["ground_fraction"] = float(ground.mean())
    t1 = time.perf_counter()
    stats["csf_s"] = t1 - t0

    h = terrain.above(xyz)
    ix = np.minimum((xyz[:, 0] / res).astype(np.intp), nx - 1)
    iy = np.minimum((xyz[:, 1] / res).astype(np.intp), ny - 1)
    cell = iy * nx + ix
    n_cells = nx * ny
    count = np.bincount(cell, minlength=n_cells)
    known = (count > 0).reshape(ny, nx)
    if p.fill_holes > 0:
        from scipy.ndimage import binary_closing

        k = 2 * p.fill_holes + 1
        known = known | binary_closing(known, structure=np.ones((k, k), bool), border_value=0)

    # θ: the highest non-ground point below the robot's top, relative to the clearance
    ng = ~ground & (h > 0) & (h <= p.robot_height)
    hmax = np.zeros(n_cells)
    np.maximum.at(hmax, cell[ng], h[ng])
    theta = np.clip(hmax / p.clearance, 0.0, 1.0).reshape(ny, nx)

    # slope: plane fit in the cube of side l_s (points near the terrain; cells within l_s/2)
    near = np.abs(h) <= p.slope_cube / 2
    # the surface height of a cell (for steps): every point near the terrain, low obstacles too
    n_near = np.bincount(cell[near], minlength=n_cells).astype(np.float64)
    z_sum = np.bincount(cell[near], weights=xyz[near, 2], minlength=n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        z_surface = np.where(n_near > 0, z_sum / n_near, np.nan).reshape(ny, nx)
    if p.slope_ground_only:
        near &= ground | (h < 0)
    c_near = cell[near]
    # moments per cell, box-summed over the cube's cells: mean and scatter of its points (float64
    # in the local frame keeps the E[x²] - E[x]² cancellation far below a millimetre)
    gx, gy, gz = xyz[near, 0], xyz[near, 1], xyz[near, 2]
    cols = [np.ones_like(gx), gx, gy, gz, gx * gx, gx * gy, gx * gz, gy * gy, gy * gz, gz * gz]
    M = np.stack([np.bincount(c_near, weights=c, minlength=n_cells) for c in cols], axis=1)
    k = max(3, 2 * round(p.slope_cube / (2 * res)) + 1)
    S = _box_sum(M.reshape(ny, nx, 10).astype(np.float64), k).reshape(-1, 10)
    n = S[:, 0]
    ok = n >= p.slope_min_points
    slope = np.zeros(n_cells)
    if ok.any():
        Sk = S[ok]
        m = Sk[:, 1:4] / Sk[:, :1]
        C = np.empty((len(Sk), 3, 3))
        C[:, 0, 0] = Sk[:, 4] / Sk[:, 0] - m[:, 0] ** 2
        C[:, 0, 1] = C[:, 1, 0] = Sk[:, 5] / Sk[:, 0] - m[:, 0] * m[:, 1]
        C[:, 0, 2] = C[:, 2, 0] = Sk[:, 6] / Sk[:, 0] - m[:, 0] * m[:, 2]
        C[:, 1, 1] = Sk[:, 7] / Sk[:, 0] - m[:, 1] ** 2
        C[:, 1, 2] = C[:, 2, 1] = Sk[:, 8] / Sk[:, 0] - m[:, 1] * m[:, 2]
        C[:, 2, 2] = Sk[:, 9] / Sk[:, 0] - m[:, 2] ** 2
        # the singular vector of the smallest singular value of the centred points is the
        # eigenvector of the smallest eigenvalue of their scatter matrix
        w, V = np.linalg.eigh(C)
        normal = V[:, :, 0]
        good = w[:, 1] > 1e-6  # points spread in two directions: a plane is defined
        s = np.arccos(np.clip(np.abs(normal[:, 2]), 0.0, 1.0))
        slope[np.flatnonzero(ok)[good]] = s[good]
    slope = slope.reshape(ny, nx)
    t2 = time.perf_counter()

    # step: the largest height gap to the 8 neighbours' surface heights
    step = _neighbour_gap(z_surface)
    cost = theta + p.alpha_s * slope / p.s_crit + p.alpha_step * step / p.step_crit
    cost = np.where(known, cost, p.unknown_cost)
    t3 = time.perf_counter()
    stats.update(grid=[ny, nx], known_fraction=float(known.mean()),
                 obstacle_fraction=float((cost >= p.obstacle).mean()),
                 risk_s=t3 - t1, slope_s=t2 - t1, total_s=t3 - t0)
    grid = TraverseGrid(
        cost=cost.astype(np.float32), collision=theta.astype(np.float32),
        slope=slope.astype(np.float32), step=step.astype(np.float32), known=known,
        origin=(float(x0), float(y0)), resolution=float(res),
        bounds=(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), n_points=len(xyz_map),
        params=asdict(p))
    return grid, stats
