"""Per-cell traversability risk of a point-cloud map (paper III-B-3, "Feasibility checking").

The surface the wheels would touch comes from the points themselves (``traverse.surface``): per
cell the lowest consistent surface, robust to speckle below the ground, so a platform, a
terrace top or a ramp that CSF's cloth does not touch gets its own slope and step. CSF's
terrain only tells overhang (a canopy higher than the robot) from a surface.

- θ, collision risk: the highest return above the surface and below the robot's top, relative
  to the robot's clearance, clipped to [0, 1]. Ground cover does not count: returns up to
  ``max_vegetation_height`` in a cell where the sensor sees the ground below them, or that
  stand alone where it does not (grass, weeds). A solid top with nothing seen below it (a
  stone, a crate) counts, and so do the low returns of a cell beside a solid obstacle (the
  cell a crate's side crosses). A cell needs ``obstacle_min_points`` such returns around it, so a
  single stray return is no obstacle.
- s, slope: an SVD plane fit to the surface's returns in a window of side l_s around each
  cell, leaving out the window's cells across a step (another surface); the angle between the
  plane normal and e_z. Computed for every cell at once from per-cell moments. A window too
  sparse for a plane (an airborne map) grows, up to four times as wide, rather than read 0.
- the slope term takes the steeper of s and the wheel-scale slope: the plane of the 3 x 3
  cells (without cells across a step), less two of its standard errors. A face too short to
  tilt the robot (a raised bed's side, a ditch's wall) is still one a wheel must climb.
- λ, step: the largest gap between a cell's fitted plane and its neighbours' (those within
  ``step_reach``, a wheel's radius) beyond what the plane predicts (a ramp's own rise is no
  step, and the plane averages one cell's noise away).
- unknown cells (no points, or only overhang: the ground under a canopy seen from above) are
  negative obstacles: their cost is ``unknown_cost``. Gaps the
  point spacing leaves (``fill_holes``) are known, and cost what the seen cells around them do.
- Υ = θ + α_s max(s, s_wheel)/s_crit + α_λ λ/λ_crit. Three rules of where a robot can be come on
  top: the seen cells on the rim of an unseen void (``void_min_area``: a hole, a ditch's hidden
  floor; only where the density of returns around it says it cannot be empty by chance, and not
  where returns above the robot cover it: a crown's shadow) are
  obstacles; a drivable patch smaller than ``min_patch_area``, walled in by obstacles and
  unknown cells (a crate's or a boulder's top), costs as much as an unknown cell; and drivable
  ground narrower than ``min_patch_width`` between obstacles (a ditch's floor) is an obstacle.

Everything runs in a local frame (the map's lower-left corner and median height subtracted),
vectorised over points and cells.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.grid import TraverseGrid
from phenocli.log import get_logger
from phenocli.traverse.surface import CellPoints, Surface, sort_points, wheel_surface

__all__ = ["TraverseParams", "compute_traverse"]

F64 = npt.NDArray[np.float64]
log = get_logger("traverse")

MAX_CELLS = 50_000_000
"""Largest grid (cells): ten float layers of it are a few GB."""
FIT_MAX_SLOPE_DEG = 60.0
"""A window cell whose surface rises faster than this from the centre's (plus the surface
band) is across a step, another surface: left out of the centre's first plane fit. Far steeper
than any slope a field robot drives, so ramps, ditch walls and boulder flanks are fitted whole;
a step of 0.25 m or more between neighbours is not."""
FIT_BEND_DEG = 10.0
"""The l_s window keeps the cells within the surface band plus this much rise per metre of
the centre's first (3 x 3) plane: bumps, furrows and a ramp's kink stay in, the other side of
a step leaves."""
PLANE_MIN_NZ = 0.02
"""A plane whose normal is this close to horizontal (a wall, 89°) has no gradient to give."""
PLANE_MIN_SPREAD = 1e-6
"""Second-smallest eigenvalue (m²) of the window's scatter below which its points lie on a
line, not a plane (a 1 mm spread): no slope is measured there."""
FILL_WINDOW = 1.0
"""Side (m) of the squares in which the share of seen cells gives the map's point spacing."""
FILL_POINTS = 4.0
"""Returns the closing's square holds on average on open ground: empty one time in 50."""
FILL_MAX = 0.5
"""The largest gap half-width (m) the point spacing may close: wider is a ditch or a hole
whatever the density."""
ROUND_OFF = 1e-9
"""Slack (cells) for float round-off when counting the cells within a distance."""
SUPPORT_CELLS = 3
"""Side (cells) of the square in which a cell's obstacle returns need company."""
SLOPE_GROW_MAX = 4
"""A window short of returns for a plane grows to at most this many times l_s (3.4 m at the
defaults): beyond that the plane is no longer the robot's."""
VOID_RING_CELLS = 3
"""The known cells within this many cells of a void tell the density of returns it should hold."""
VOID_EXPECTED = 30.0
"""An unseen region is a void (a hole, a hidden floor) only where the returns around it promise this
many in it: a uniform scatter would leave it empty one time in e^30; the margin is for scan lines,
which leave elongated gaps far from the sensor that no hole makes."""
VOID_MAX_OVERHANG = 0.02
"""An unseen region with returns above the robot over more than this share of its cells lies
under or behind a crown that hid it from the sensor: no void (its cells stay unknown)."""
WHEEL_SLOPE_SE = 2.0
"""The wheel-scale (3 x 3 cells) slope counts only what its fit knows beyond this many standard
errors: on a sparse or noisy scan nine cells' plane tilts by chance."""


@dataclass
class TraverseParams:
    """Settings of ``pheno traverse`` (set in the ``[traverse]`` table of ``--config``).

    Each field's docstring is its help text; defaults suit a field robot about 0.2 m off the
    ground and 1.5 m tall on grid cells of 0.1 m.
    """

    resolution: float = 0.1
    """Grid cell side (m)."""
    clearance: float = 0.2
    """Ground clearance of the robot (m): a return this high above the surface makes θ = 1."""
    robot_height: float = 1.5
    """Returns higher than this above the surface cannot hit the robot (overhang, m)."""
    max_vegetation_height: float = 0.3
    """Ground cover (grass, weeds) the robot drives through: returns up to this high above the
    surface (m) where the sensor sees the ground below them in the same cell, or that stand
    alone where it does not, are not obstacles. A solid top (a stone) is."""
    surface_band: float = 0.05
    """Returns this close above a cell's lowest one are its surface (m): the ground's noise and
    the rise across a cell of a 25° slope."""
    surface_min_width: float = 0.3
    """The surface the wheels touch is at least this wide (m): a platform, a terrace or a ramp
    is; a narrower rise (a stone, a tuft, a post's cap) is an object on the surface."""
    solid_min_points: int = 3
    """A raised cell with this many returns on its top (or a raised neighbour at its height)
    is a solid object; a raised cell with fewer, alone, is a blade of ground cover."""
    speckle_gap: float = 0.1
    """A cell's lowest return more than this (m) below every other return of its 3 x 3 cells is
    speckle (a single noisy return), not a pit, and is dropped."""
    obstacle_min_points: int = 2
    """Returns above the ground cover needed in a cell's 3 x 3 cells for it to have a collision
    risk: a single stray return is no obstacle, a post or a stone has many."""
    slope_cube: float = 0.8
    """l_s: side of the window the slope plane is fitted in (m); about the robot's length."""
    slope_min_points: int = 8
    """Surface returns a window needs for a plane fit (fewer: slope 0)."""
    s_crit_deg: float = 20.0
    """s_crit: largest slope the robot drives (degrees)."""
    step_crit: float = 0.15
    """λ_crit: largest height gap the robot drives over (m)."""
    step_reach: float = 0.2
    """λ is the largest gap between a cell's surface and any within this distance (m; at least
    the 8 neighbours), beyond the fitted plane's rise: about a wheel's radius, so a drop spread
    over two cells (a ditch's wall, a boulder's flank) is still a step."""
    alpha_s: float = 1.0
    """α_s: weight of the slope term."""
    alpha_step: float = 1.0
    """α_λ: weight of the step term."""
    obstacle: float = 1.0
    """Υ at or above this is an obstacle (polygons, planning)."""
    unknown_cost: float = 2.0
    """Υ of cells without points (negative obstacles); at least ``obstacle``."""
    void_min_area: float = 0.1
    """An unseen region at least this large (m²) inside the map (a hole, a ditch's shadowed
    floor; not the unscanned land around the map), where the returns around it promise many in
    it, is a negative obstacle whose rim the wheels keep off: the observed cells touching it
    are obstacles. About the smallest hole a wheel drops into (a 0.35 m disc). 0: off."""
    min_patch_area: float = 0.5
    """Drivable patches smaller than this (m²), walled in by obstacles and unknown cells (a
    crate's top, a boulder's crown), cost ``unknown_cost``: no robot stands there (about a small
    robot's footprint). 0: off."""
    min_patch_width: float = 0.3
    """Drivable ground narrower than this (m) between seen obstacles (a ditch's floor between
    its walls, a slot between a boulder and a wall) is an obstacle: no wheel track fits there
    (every free cell must lie in a square this wide of free or unseen cells). 0: off."""
    fill_holes: int | None = None
    """Unknown gaps up to 2 x this many cells wide between observed cells count as known
    (a morphological closing): sparse scans leave empty cells on open ground that are no
    ditch. None: from the map's own point spacing (at least 1 cell; a sparse airborne map
    leaves gaps of several). 0 keeps every empty cell a negative obstacle."""
    csf_resolution: float = 0.5
    """CSF cloth grid spacing (m) of the terrain that tells overhang."""
    csf_threshold: float = 0.15
    """CSF: distance to the cloth that is ground (m)."""
    csf_rigidness: int = 3
    """CSF rigidness: 1 steep slopes, 2 terraces and relief, 3 flat ground."""
    csf_slope_smooth: bool = False
    """CSF's slope post-processing (with rigidness 1 for sloped terrain)."""
    terrain_resolution: float = 0.25
    """Cell side (m) of the CSF terrain model."""

    def __post_init__(self) -> None:
        for name in ("resolution", "clearance", "robot_height", "max_vegetation_height", "surface_band",
                     "surface_min_width", "speckle_gap", "slope_cube", "s_crit_deg", "step_crit", "step_reach",
                     "csf_resolution", "csf_threshold", "terrain_resolution"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"traverse: {name} must be a positive number, got {v!r}")
        for name in ("alpha_s", "alpha_step", "obstacle", "unknown_cost", "min_patch_area", "void_min_area",
                     "min_patch_width"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"traverse: {name} must be a number >= 0, got {v!r}")
        for name in ("solid_min_points", "obstacle_min_points", "slope_min_points"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"traverse: {name} must be at least 1, got {getattr(self, name)!r}")
        if self.s_crit_deg >= 90:
            raise InputError(f"traverse: s_crit_deg must be below 90 degrees, got {self.s_crit_deg}")
        if self.unknown_cost < self.obstacle:
            raise InputError(f"traverse: unknown_cost ({self.unknown_cost}) must be at least obstacle "
                             f"({self.obstacle})")
        if self.robot_height <= self.clearance:
            raise InputError(f"traverse: robot_height ({self.robot_height}) must exceed clearance "
                             f"({self.clearance})")
        if self.csf_rigidness not in (1, 2, 3):
            raise InputError(f"traverse: csf_rigidness must be 1, 2 or 3, got {self.csf_rigidness}")
        if self.fill_holes is not None and self.fill_holes < 0:
            raise InputError(f"traverse: fill_holes must be >= 0, got {self.fill_holes}")

    @property
    def s_crit(self) -> float:
        """s_crit in radians."""
        return math.radians(self.s_crit_deg)


def _odd_cells(width: float, res: float, least: int = 3) -> int:
    """The odd number of cells (at least ``least``) that spans ``width`` metres."""
    return max(least, 2 * round(width / (2 * res)) + 1)


class _Frame(NamedTuple):
    """The grid over a map in its local frame."""

    xyz: F64
    """(n, 3) points, local frame"""
    x0: float
    y0: float
    z_ref: float
    shape: tuple[int, int]
    cell: npt.NDArray[np.int64]
    """(n,) iy * nx + ix of each point"""


def _local_grid(xyz_map: F64, res: float) -> _Frame:
    lo = xyz_map[:, :2].min(axis=0)
    hi = xyz_map[:, :2].max(axis=0)
    x0, y0 = (np.floor(lo / res) * res).tolist()
    nx, ny = (np.floor((hi - [x0, y0]) / res).astype(int) + 1).tolist()
    if nx * ny > MAX_CELLS:
        raise InputError(f"a grid of {nx} x {ny} cells at {res} m is too large; raise resolution")
    z_ref = float(np.median(xyz_map[:, 2]))
    xyz = xyz_map - np.array([x0, y0, z_ref])
    ix = np.minimum((xyz[:, 0] / res).astype(np.int64), nx - 1)
    iy = np.minimum((xyz[:, 1] / res).astype(np.int64), ny - 1)
    return _Frame(xyz, float(x0), float(y0), z_ref, (int(ny), int(nx)), iy * nx + ix)


def _terrain_at_cells(fr: _Frame, p: TraverseParams, ground_mask: npt.NDArray[np.bool_] | None,
                      stats: dict[str, Any]) -> F64:
    """(ny, nx) CSF terrain height at the cell centres (local frame)."""
    from phenocli.perception.ground import CSFParams, ground_and_terrain, terrain_from_ground

    if ground_mask is not None:
        ground = np.asarray(ground_mask, dtype=bool)
        terrain = terrain_from_ground(fr.xyz, ground, p.terrain_resolution)
    else:
        csf = CSFParams(cloth_resolution=p.csf_resolution, class_threshold=p.csf_threshold,
                        rigidness=p.csf_rigidness, slope_smooth=p.csf_slope_smooth)
        ground, terrain = ground_and_terrain(fr.xyz, csf, res=p.terrain_resolution)
    stats["ground_fraction"] = float(ground.mean())
    ny, nx = fr.shape
    iy, ix = np.mgrid[0:ny, 0:nx]
    c = np.column_stack([(ix.ravel() + 0.5) * p.resolution, (iy.ravel() + 0.5) * p.resolution])
    return terrain.height(c).reshape(ny, nx)


def _collision(cp: CellPoints, surf: Surface, terrain_z: F64, p: TraverseParams,
               stats: dict[str, Any]) -> tuple[F64, F64]:
    """θ (ny, nx) and the height of the ground cover above the surface (ny, nx, m)."""
    from scipy.ndimage import binary_dilation, uniform_filter

    ny, nx = cp.shape
    base = np.where(np.isfinite(surf.z), surf.z, terrain_z).ravel()
    h = cp.z - base[cp.cell]
    keep = ~surf.speckle[cp.order]
    cover = keep & (h > p.surface_band) & (h <= p.max_vegetation_height) & ~surf.solid.ravel()[cp.cell]
    obst = keep & (h > p.surface_band) & (h <= p.robot_height) & ~cover
    n_obst = np.bincount(cp.cell[obst], minlength=cp.n_cells).reshape(ny, nx)
    k = SUPPORT_CELLS
    company = uniform_filter(n_obst.astype(np.float64), size=k, mode="constant") * k * k
    hmax = np.zeros(cp.n_cells)
    co, ho = cp.cell[obst], h[obst]
    if len(co):  # points are sorted by height within a cell: a cell's last one is its highest
        last = np.r_[co[1:] != co[:-1], True]
        hmax[co[last]] = ho[last]
    theta = np.clip(hmax.reshape(ny, nx) / p.clearance, 0.0, 1.0)
    theta[np.rint(company) < p.obstacle_min_points] = 0.0
    top = np.zeros(cp.n_cells)
    cc, hc = cp.cell[cover], h[cover]
    if len(cc):
        last = np.r_[cc[1:] != cc[:-1], True]
        top[cc[last]] = hc[last]
    veg = top.reshape(ny, nx)
    # a cell beside a solid obstacle that holds low returns is the obstacle's edge as much as
    # ground cover: the cell a crate's or a boulder's side crosses holds the ground and the
    # side's returns below the cover height. Its returns count as the obstacle's there.
    beside = binary_dilation(theta >= 1.0, structure=np.ones((3, 3), bool)) & (veg > 0)
    theta = np.where(beside, np.maximum(theta, np.clip(veg / p.clearance, 0.0, 1.0)), theta)
    stats.update(cover_points=int(cover.sum()), obstacle_points=int(obst.sum()),
                 lone_obstacle_cells=int(((hmax.reshape(ny, nx) > 0) & (theta == 0)).sum()))
    return theta, veg


def _box_sum(M: F64, r: int) -> F64:
    """(10, ny, nx) sums of M over the (2r+1)² window around each cell (zero outside)."""
    k = 2 * r + 1
    c = np.pad(M, ((0, 0), (r + 1, r), (r + 1, r))).cumsum(axis=1).cumsum(axis=2)
    return np.asarray(c[:, k:, k:] - c[:, :-k, k:] - c[:, k:, :-k] + c[:, :-k, :-k])


def _window_moments(M: F64, z: F64, r: int, gate: float, bend: float, gx: F64, gy: F64, res: float) -> F64:
    """Per-cell moments (10, ny, nx) summed over the (2r+1)² window around each cell, over the
    window cells on the centre's surface: within ``gate`` + ``bend`` per metre of the plane
    through the centre's surface with gradient (gx, gy). A cell without a surface of its own
    (a filled gap, overhang) takes its whole window.

    The plain window sums (cumulative sums) serve every cell whose window is all on its
    surface; only the cells beside another surface (a step, an object) are summed cell by
    cell over the window."""
    ny, nx = z.shape
    zp = np.pad(z, r, constant_values=np.nan)
    shifts = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]

    def apart(nb: F64, zc: F64, gxc: F64, gyc: F64, dy: int, dx: int) -> npt.NDArray[np.bool_]:
        off = np.abs(nb - zc - (gxc * dx + gyc * dy) * res)
        return np.asarray(np.isfinite(zc) & np.isfinite(nb) & ~(off <= gate + bend * res * math.hypot(dy, dx)))

    mixed = np.zeros((ny, nx), dtype=bool)
    with np.errstate(invalid="ignore"):
        for dy, dx in shifts:
            mixed |= apart(zp[r + dy:r + dy + ny, r + dx:r + dx + nx], z, gx, gy, dy, dx)
    S = _box_sum(M, r)
    iy, ix = np.nonzero(mixed)
    if len(iy):
        Mp = np.pad(M, ((0, 0), (r, r), (r, r)))
        zc, gxc, gyc = z[iy, ix], gx[iy, ix], gy[iy, ix]
        sub = np.zeros((M.shape[0], len(iy)))
        with np.errstate(invalid="ignore"):
            for dy, dx in shifts:
                y, x = iy + r + dy, ix + r + dx
                keep = ~apart(zp[y, x], zc, gxc, gyc, dy, dx)
                sub += Mp[:, y, x] * keep
        S[:, iy, ix] = sub
    return S


class _Planes(NamedTuple):
    """The fitted plane of every cell, (ny, nx) each; slope and gradient 0, height NaN where
    no plane was fitted."""

    slope: F64
    """radians"""
    gx: F64
    gy: F64
    z: F64
    """the plane's height at the cell's centre: its surface with the noise of one cell averaged
    over the window"""


def _fit_planes(S: F64, min_points: int, res: float) -> _Planes:
    """The SVD plane of each cell's summed moments S (10, ny, nx), in the local frame whose
    cell [iy, ix] is centred at ((ix + 0.5) res, (iy + 0.5) res); none where fewer than
    ``min_points`` or the points lie on a line."""
    shape = S.shape[1:]
    S = S.reshape(10, -1).T
    n_cells = len(S)
    ok = S[:, 0] >= min_points
    slope = np.zeros(n_cells)
    grad = np.zeros((n_cells, 2))
    zc = np.full(n_cells, np.nan)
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
        good = w[:, 1] > PLANE_MIN_SPREAD
        nz = normal[:, 2]
        idx = np.flatnonzero(ok)
        slope[idx[good]] = np.arccos(np.clip(np.abs(nz[good]), 0.0, 1.0))
        tilt = good & (np.abs(nz) > PLANE_MIN_NZ)
        grad[idx[tilt]] = -normal[tilt, :2] / nz[tilt, None]
        iy, ix = np.divmod(idx[tilt], shape[1])
        centre = np.column_stack([(ix + 0.5) * res, (iy + 0.5) * res])
        zc[idx[tilt]] = m[tilt, 2] + ((centre - m[tilt, :2]) * grad[idx[tilt]]).sum(axis=1)
    return _Planes(slope.reshape(shape), grad[:, 0].reshape(shape), grad[:, 1].reshape(shape), zc.reshape(shape))


def _ls_gradient(S: F64, min_points: int) -> tuple[F64, F64, F64]:
    """Gradient dz/dx, dz/dy of the least-squares plane z = a + gx x + gy y of each cell's summed
    moments S (10, ny, nx) (a 2 x 2 solve per cell; enough to gate the window's cells), and the
    standard error of the gradient's magnitude (from the fit's residuals); 0 where fewer than
    ``min_points`` or the points lie on a line (their error: inf)."""
    n = np.maximum(S[0], 1.0)
    mx, my, mz = S[1] / n, S[2] / n, S[3] / n
    cxx, cxy, cyy = S[4] / n - mx * mx, S[5] / n - mx * my, S[7] / n - my * my
    cxz, cyz, czz = S[6] / n - mx * mz, S[8] / n - my * mz, S[9] / n - mz * mz
    det = cxx * cyy - cxy * cxy
    ok = (S[0] >= min_points) & (det > PLANE_MIN_SPREAD**2)
    safe = np.where(ok, det, 1.0)
    gx = np.where(ok, (cyy * cxz - cxy * cyz) / safe, 0.0)
    gy = np.where(ok, (cxx * cyz - cxy * cxz) / safe, 0.0)
    # residual variance per point (n - 3 degrees of freedom), and the gradient's covariance
    # sigma² / n C⁻¹ projected on the gradient's direction
    dof = np.maximum(S[0] - 3.0, 1.0)
    sigma2 = np.maximum(czz - gx * cxz - gy * cyz, 0.0) * n / dof
    g2 = gx * gx + gy * gy
    quad = np.where(g2 > 0, (cyy * gx * gx - 2 * cxy * gx * gy + cxx * gy * gy) / np.maximum(g2, 1e-30), cxx + cyy)
    with np.errstate(invalid="ignore", divide="ignore"):
        se = np.where(ok, np.sqrt(sigma2 / n * quad / safe), np.inf)
    return gx, gy, se


def _two_pass(M: F64, z: F64, r: int, p: TraverseParams, res: float) -> tuple[F64, F64, F64, F64]:
    """The window moments S of the l_s window (radius r cells) around each cell of a grid of
    per-cell moments M and surface z, gated by the first (3 x 3) plane; with that plane's
    gradient and its standard error."""
    flat = np.zeros(z.shape)
    S1 = _window_moments(M, z, 1, p.surface_band, math.tan(math.radians(FIT_MAX_SLOPE_DEG)), flat, flat, res)
    g1x, g1y, g1_se = _ls_gradient(S1, p.slope_min_points)
    S = _window_moments(M, z, r, p.surface_band, math.tan(math.radians(FIT_BEND_DEG)), g1x, g1y, res)
    return S, g1x, g1y, g1_se


def _slope(cp: CellPoints, xy: F64, surf: Surface, p: TraverseParams) -> tuple[_Planes, F64]:
    """The fitted plane of each cell: slope (radians), gradient dz/dx, dz/dy, height.

    xy : (n, 2) the points' plan coordinates in sorted order (local frame)

    Two passes: a 3 x 3 fit whose window leaves out cells that rise faster than
    FIT_MAX_SLOPE_DEG (across a step) gives each cell a first plane; the l_s window then keeps
    the cells near that plane, so a step 0.4 m away does not tilt it either. Also returns the
    first plane's slope (radians, (ny, nx)), less WHEEL_SLOPE_SE standard errors: the slope
    under a wheel.

    A sparse map (airborne, far from the sensor) leaves windows with too few returns for a
    plane: those cells take the plane of the whole window twice, then four times as wide (up
    to SLOPE_GROW_MAX), not a slope of 0. That window is not gated: where the returns are this
    sparse no step is seen between cells, and a wall or a bank shows only as the slope across
    it. Their height stays unfitted (no step is taken from it).
    """
    ny, nx = cp.shape
    e = surf.z.ravel()
    keep = ~surf.speckle[cp.order]
    with np.errstate(invalid="ignore"):
        on = keep & (np.abs(cp.z - e[cp.cell]) <= p.surface_band)
    c = cp.cell[on]
    gx, gy, gz = xy[on, 0], xy[on, 1], cp.z[on]
    cols = [np.ones_like(gx), gx, gy, gz, gx * gx, gx * gy, gx * gz, gy * gy, gy * gz, gz * gz]
    M = np.stack([np.bincount(c, weights=w, minlength=cp.n_cells).reshape(ny, nx) for w in cols]).astype(np.float64)
    r = _odd_cells(p.slope_cube, p.resolution) // 2
    S, g1x, g1y, g1_se = _two_pass(M, surf.z, r, p, p.resolution)
    wheel = np.arctan(np.maximum(np.hypot(g1x, g1y) - WHEEL_SLOPE_SE * g1_se, 0.0))
    planes = _fit_planes(S, p.slope_min_points, p.resolution)
    need = (cp.count.reshape(ny, nx) > 0) & ~np.isfinite(planes.z)
    grow = 2
    while need.any() and grow <= SLOPE_GROW_MAX:
        Sg = _box_sum(M, r * grow + grow // 2)
        Sg[:, ~need] = 0.0
        more = _fit_planes(Sg, p.slope_min_points, p.resolution)
        got = need & (Sg[0] >= p.slope_min_points)
        planes.slope[got], planes.gx[got], planes.gy[got] = more.slope[got], more.gx[got], more.gy[got]
        need &= ~got
        grow *= 2
    return planes, wheel


def _step(z: F64, gx: F64, gy: F64, res: float, reach: float) -> F64:
    """(ny, nx) largest gap between a cell's surface and that of the cells within ``reach``
    (at least its 8 neighbours) beyond the rise of the cell's fitted plane; NaN-aware (0 where
    no such cell has a surface)."""
    reach_cells = reach / res + ROUND_OFF
    r = max(1, math.floor(reach_cells))
    zp = np.pad(z, r, constant_values=np.nan)
    ny, nx = z.shape
    best = np.zeros_like(z)
    with np.errstate(invalid="ignore"):
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if (dy, dx) == (0, 0) or (max(abs(dy), abs(dx)) > 1 and math.hypot(dy, dx) > reach_cells):
                    continue
                nb = zp[r + dy:r + dy + ny, r + dx:r + dx + nx]
                d = np.abs(nb - z - (gx * dx + gy * dy) * res)
                best = np.fmax(best, np.where(np.isfinite(d), d, 0.0))
    return best


def _fill_cells(seen: npt.NDArray[np.bool_], res: float) -> int:
    """The half-width (cells) of the closing that the map's point spacing needs on open ground:
    from the median share f of seen cells in the FILL_WINDOW squares that hold any, a uniform
    scatter of ρ = -ln(1 - f) / res² points per m², and a square that holds FILL_POINTS of
    them."""
    k = max(1, round(FILL_WINDOW / res))
    ny, nx = seen.shape
    pad = np.pad(seen, ((0, -ny % k), (0, -nx % k)))
    share = pad.reshape(pad.shape[0] // k, k, pad.shape[1] // k, k).mean(axis=(1, 3))
    share = share[share > 0]
    if share.size == 0:
        return 1
    f = float(np.median(share))
    if f >= 1.0:
        return 1
    side = math.sqrt(FILL_POINTS / (-math.log(1.0 - f) / res**2))
    return int(min(max(1, math.ceil((side / res - 1) / 2)), math.ceil(FILL_MAX / res)))


def _seen_median(a: F64, seen: npt.NDArray[np.bool_], at: npt.NDArray[np.bool_], r: int) -> F64:
    """(k,) the median of ``a`` over the seen cells within ``r`` cells of each cell of ``at``
    (k cells, row-major order); NaN where none is seen."""
    iy, ix = np.nonzero(at)
    ny, nx = a.shape
    vals = []
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            y, x = np.clip(iy + dy, 0, ny - 1), np.clip(ix + dx, 0, nx - 1)
            vals.append(np.where(seen[y, x], a[y, x], np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a cell with no seen cell around: NaN
        return np.asarray(np.nanmedian(np.stack(vals), axis=0))


def _void_rims(known: npt.NDArray[np.bool_], min_cells: float, count: npt.NDArray[np.int64],
               seen: npt.NDArray[np.bool_], fill: int) -> npt.NDArray[np.bool_]:
    """(ny, nx) known cells touching (8-connected) an unknown region of at least ``min_cells``
    cells that does not reach the grid's border (the land around the map is no void) and in
    which the returns around it promise at least VOID_EXPECTED returns (a gap of a sparse scan,
    far from the sensor, is no void: the point spacing there leaves it empty by chance).

    count : (ny, nx) returns per cell; seen : (ny, nx) the cells with a surface of their own;
    fill : the half-width (cells) of the closing that made ``known`` from ``seen``
    """
    from scipy.ndimage import binary_dilation, distance_transform_edt, label

    eight = np.ones((3, 3), dtype=bool)
    lab, n = label(~known, structure=eight)
    if n == 0 or min_cells <= 0:
        return np.zeros_like(known)
    size = np.bincount(lab.ravel(), minlength=n + 1)
    big = size >= min_cells
    big[0] = False
    big[np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]])] = False
    if big.any():
        # each known cell within VOID_RING_CELLS of a void gives its returns (none where only
        # the closing made it known: the density of a sparse scan) to the nearest void
        dist, (ny_, nx_) = distance_transform_edt(lab == 0, return_indices=True)
        ring = (lab == 0) & (dist <= VOID_RING_CELLS + ROUND_OFF)
        near = lab[ny_[ring], nx_[ring]]
        pts = np.bincount(near, weights=count[ring].astype(np.float64), minlength=n + 1)
        cells = np.bincount(near, minlength=n + 1)
        density = pts / np.maximum(cells, 1)
        big &= density * size >= VOID_EXPECTED
        # returns above the robot over the region (overhang only: a crown seen from above or from
        # the side): something hid the ground from the sensor there, it is the crown's shadow
        overhang = np.bincount(lab.ravel(), weights=((count > 0) & ~seen).ravel(), minlength=n + 1)
        big &= overhang <= VOID_MAX_OVERHANG * size
    void = big[lab]
    if fill > 0 and void.any():
        # the closing that fills the point spacing's gaps also narrows a void: the unseen cells
        # beside it are the void's too (one cell: on a sparse map, where the closing is wider,
        # a void's edge is not known better than that)
        void |= binary_dilation(void, structure=eight) & ~seen
    return np.asarray(binary_dilation(void, structure=eight) & known)


def _small_patches(free: npt.NDArray[np.bool_], min_cells: float) -> npt.NDArray[np.bool_]:
    """(ny, nx) cells of the 8-connected patches of ``free`` with fewer than ``min_cells`` cells."""
    from scipy.ndimage import label

    lab, n = label(free, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return np.zeros_like(free)
    size = np.bincount(lab.ravel(), minlength=n + 1)
    small = size < min_cells
    small[0] = False
    return np.asarray(small[lab])


def compute_traverse(xyz_map: F64, params: TraverseParams | None = None,
                     ground_mask: npt.NDArray[np.bool_] | None = None) -> tuple[TraverseGrid, dict[str, Any]]:
    """The traversability grid of a map.

    xyz_map : (n, 3) float64, map frame (metres, z up)
    ground_mask : (n,) bool, CSF ground when already known; computed otherwise (it only tells
        overhang from a surface)
    Returns the grid and timings/statistics.
    """
    p = params or TraverseParams()
    xyz_map = np.asarray(xyz_map, dtype=np.float64).reshape(-1, 3)
    if len(xyz_map) < 3:
        raise InputError(f"the map has {len(xyz_map)} points; traversability needs at least 3")
    if not np.isfinite(xyz_map).all():
        raise InputError("the map has non-finite coordinates")
    stats: dict[str, Any] = {"points": len(xyz_map)}
    t0 = time.perf_counter()
    fr = _local_grid(xyz_map, p.resolution)
    terrain_z = _terrain_at_cells(fr, p, ground_mask, stats)
    t1 = time.perf_counter()

    cp = sort_points(fr.cell, fr.xyz[:, 2], fr.shape)
    surf = wheel_surface(cp, terrain_z, band=p.surface_band, speckle_gap=p.speckle_gap,
                         robot_height=p.robot_height, open_cells=_odd_cells(p.surface_min_width, p.resolution),
                         solid_min_points=p.solid_min_points)
    t2 = time.perf_counter()
    theta, veg = _collision(cp, surf, terrain_z, p, stats)
    planes, wheel_slope = _slope(cp, fr.xyz[cp.order, :2], surf, p)
    slope = planes.slope
    t3 = time.perf_counter()
    # the step between the cells' planes where fitted (one cell's noise averaged away), their
    # own surfaces elsewhere
    z_step = np.where(np.isfinite(planes.z) & np.isfinite(surf.z), planes.z, surf.z)
    step = _step(z_step, planes.gx, planes.gy, p.resolution, p.step_reach)

    # seen: the ground (or what stands on it) is in view; a cell with only overhang above the
    # robot (a canopy seen from above) is as unknown as an empty one
    seen = np.isfinite(surf.z_cell) | ((cp.count > 0).reshape(fr.shape) & ~surf.overhang)
    fill = _fill_cells(seen, p.resolution) if p.fill_holes is None else p.fill_holes
    stats["fill_holes"] = fill
    known = seen
    if fill > 0:
        from scipy.ndimage import binary_closing

        k = 2 * fill + 1
        known = seen | binary_closing(seen, structure=np.ones((k, k), bool), border_value=0)
    filled = known & ~seen
    r = max(fill, 1)
    if filled.any():
        # a gap takes the slope of the seen cells around it where its window held no plane,
        # and costs what they do when that is more (a crate's unseen inside is no free cell)
        no_plane = filled & ~np.isfinite(planes.z)
        slope[no_plane] = np.fmax(_seen_median(slope, seen, no_plane, r), 0.0)
    # the slope term: the robot's tilt, or a face too short to tilt it that a wheel must climb
    cost = theta + p.alpha_s * np.fmax(slope, wheel_slope) / p.s_crit + p.alpha_step * step / p.step_crit
    if filled.any():
        cost[filled] = np.fmax(_seen_median(cost, seen, filled, r), cost[filled])
    cost = np.where(known, cost, p.unknown_cost)
    rims = _void_rims(known, p.void_min_area / p.resolution**2, cp.count.reshape(fr.shape), seen, fill)
    cost = np.where(rims, np.maximum(cost, p.obstacle), cost)
    islands = _small_patches(known & (cost < p.obstacle), p.min_patch_area / p.resolution**2)
    cost = np.where(islands, np.maximum(cost, p.unknown_cost), cost)
    narrow = np.zeros_like(known)
    if p.min_patch_width > 0:
        from scipy.ndimage import binary_opening

        # narrow between seen obstacles: an unknown cell does not wall a slot in (the gaps of a
        # sparse scan would), the islands rule takes patches walled in by unknown cells
        free = known & (cost < p.obstacle)
        k = _odd_cells(p.min_patch_width, p.resolution, least=1)
        room = binary_opening(free | ~known, structure=np.ones((k, k), bool), border_value=1)
        narrow = free & ~room
        cost = np.where(narrow, np.maximum(cost, p.obstacle), cost)
    rule = np.zeros(known.shape, np.float32)  # which rule made an obstacle (io.grid.RULES)
    rule[rims] = 1
    rule[islands & (rule == 0)] = 2
    rule[narrow & (rule == 0)] = 3
    t4 = time.perf_counter()
    ny, nx = fr.shape
    stats.update(grid=[ny, nx], known_fraction=float(known.mean()),
                 obstacle_fraction=float((cost >= p.obstacle).mean()),
                 speckle_points=int(surf.speckle.sum()), raised_cells=int(surf.raised.sum()),
                 solid_cells=int(surf.solid.sum()), island_cells=int(islands.sum()),
                 narrow_cells=int(narrow.sum()), void_rim_cells=int(rims.sum()),
                 csf_s=t1 - t0, surface_s=t2 - t1, slope_s=t3 - t2,
                 risk_s=t4 - t1, total_s=t4 - t0)
    grid = TraverseGrid(
        cost=cost.astype(np.float32), collision=theta.astype(np.float32),
        slope=slope.astype(np.float32), step=step.astype(np.float32), known=known,
        origin=(fr.x0, fr.y0), resolution=float(p.resolution),
        bounds=(float(xyz_map[:, 0].min()), float(xyz_map[:, 1].min()),
                float(xyz_map[:, 0].max()), float(xyz_map[:, 1].max())), n_points=len(xyz_map),
        params=asdict(p), surface=(surf.z + fr.z_ref).astype(np.float32),
        vegetation=veg.astype(np.float32), rule=rule)
    return grid, stats
