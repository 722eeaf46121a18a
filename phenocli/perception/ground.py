"""Ground from the Cloth Simulation Filter (CSF), a terrain model and height above ground.

CSF (Zhang et al. 2016) drops a cloth onto the inverted cloud; points within ``class_threshold``
of the settled cloth are ground. The terrain model is a regular grid of the ground points' low
quantile per cell, holes filled by interpolation, so the height above ground of any point (plant,
post, stray return) is one bilinear look-up.

Everything here works in a *local* frame (the caller subtracts a local origin), so float32 inside
CSF keeps millimetres even for UTM-sized map coordinates.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.errors import DependencyError, InputError, RunError

__all__ = [
    "CSFParams",
    "GroundResult",
    "Terrain",
    "csf_cloth",
    "csf_ground",
    "detection_ground",
    "flat_terrain",
    "ground_and_terrain",
    "ground_problem",
    "low_outliers",
    "raised_floors",
    "terrain_from_ground",
    "to_local",
]

F64 = npt.NDArray[np.float64]


@dataclass
class CSFParams:
    """Cloth Simulation Filter settings (the package's names, with physical units).

    The defaults suit flat farms (rigidness 3, no slope smoothing); ``slope=True`` is the
    recommended setting for sloped terrain: rigidness 1 plus slope post-processing.
    """

    cloth_resolution: float = 0.5
    """Cloth grid spacing (m): about the width of the largest gap in the ground to bridge."""
    rigidness: int = 3
    """1 steep slopes, 2 terraces and gentle relief, 3 flat ground."""
    class_threshold: float = 0.3
    """Distance to the cloth under which a point is ground (m)."""
    time_step: float = 0.65
    iterations: int = 500
    slope_smooth: bool = False
    """CSF's slope post-processing ('bSloopSmooth'): keeps steep ground points."""
    low_outlier: float | None = 2.0
    """Points more than this (m) below all but two of their 16 nearest neighbours in plan
    are low outliers (multipath, returns under the ground): kept out of the simulation,
    where the inverted cloth would hang on them like a tent on a pole and lift itself off the
    ground around them, then classified against the cloth like the rest. None: off."""
    threads: int | None = 1
    """OpenMP threads of the cloth simulation. CSF's parallel constraint step lets threads
    move shared neighbours at once (a data race): with more than one thread the settled
    cloth, and the ground, change from run to run (the ISPRS sample 23 between 8 % and 20 %
    total error). One thread is reproducible, and on a small or shared machine faster too;
    None: the OpenMP default."""
    max_points: int = 2_000_000
    """Above this the cloth is dropped on the lowest points of a fine grid only (same
    cloth, much less work); every point is then classified against the terrain model."""

    @classmethod
    def for_slopes(cls, **kw: Any) -> CSFParams:
        """Steep terrain: rigidness 1, slope smoothing and a time step of 1.0.

        The cloth's springs hold a free particle next to a settled one once their pull
        (a share 0.3 / 0.51 / 0.66 of the height difference for rigidness 1 / 2 / 3) equals
        the fall of one step (0.2 x time_step^2): roughly, the cloth stops following terrain
        that rises by more than 0.17 m per cloth cell at time step 0.65 and rigidness 2
        (0.67 m at rigidness 1 and time step 1.0), and CSF's own early stop ends the
        simulation with it hanging. On the ISPRS hills this
        is most of the ground called non-ground; a longer step lets the cloth drape further.
        """
        return replace(cls().sloped(), **kw)

    def sloped(self) -> CSFParams:
        """These settings with the slope preset's rigidness 1, slope smoothing and time step 1.0
        (see ``for_slopes``)."""
        return replace(self, rigidness=1, slope_smooth=True, time_step=1.0)


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """CSF prints its progress on the C-level stdout; keep it out of our output."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # pytest capture, notebooks
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    try:
        with Path(os.devnull).open("wb") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


@contextlib.contextmanager
def _omp_threads(n: int | None) -> Iterator[None]:
    """Run CSF on ``n`` OpenMP threads: set through the OpenMP runtime that the CSF wheel
    bundles (its own libgomp), restored afterwards; a no-op where none is found."""
    lib = None
    if n is not None:
        import ctypes

        import CSF

        libdir = Path(CSF.__file__).resolve().parent / "cloth_simulation_filter.libs"
        found = sorted(libdir.glob("libgomp*"))
        if found:
            with contextlib.suppress(OSError, AttributeError):
                lib = ctypes.CDLL(str(found[0]))
                before = int(lib.omp_get_max_threads())
                lib.omp_set_num_threads(int(n))
    try:
        yield
    finally:
        if lib is not None:
            lib.omp_set_num_threads(before)


def _lowest_per_cell(xyz: F64, cell: float) -> npt.NDArray[np.intp]:
    """Indices of the lowest point of each ``cell`` x ``cell`` column."""
    ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    # one argsort of key + a height rank in [0, 1) (twice as fast as a lexsort of both)
    z = xyz[:, 2] - xyz[:, 2].min()
    order = np.argsort(key + z / (2.0 * (float(z.max()) + 1.0)))
    ks = key[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = ks[1:] != ks[:-1]
    return order[first]


def low_outliers(xyz: F64, depth: float, k: int = 16) -> npt.NDArray[np.bool_]:
    """(n,) True for points more than ``depth`` below all but ``k // 8`` of their ``k``
    nearest neighbours in plan: isolated low returns and clusters of up to ``k // 8`` of them.

    Not the lower quartile of the neighbours: a ground point under a canopy (first and last
    returns in one cloud), beside a wall or at the foot of a steep slope can have fewer than
    a quarter of its neighbours on the ground, but it has a few.
    """
    from scipy.spatial import cKDTree

    k = min(k, len(xyz) - 1)
    if k < 4:
        return np.zeros(len(xyz), dtype=bool)
    _, nb = cKDTree(xyz[:, :2]).query(xyz[:, :2], k + 1, workers=-1)
    zn = np.sort(xyz[nb[:, 1:], 2], axis=1)
    return np.asarray(xyz[:, 2] < zn[:, k // 8] - depth)


def _cloth_height(cloth: F64, res: float, xy: F64) -> F64:
    """(n,) height of the settled cloth under (n, 2) points, bilinear in the cloth's cells (as
    CSF's own classification, c2cdist, interpolates it).

    cloth : (m, 3) particle positions as ``do_cloth_export`` gives them (x, y, z), row by row
    along x from the grid's corner.
    """
    x0, y0 = float(cloth[0, 0]), float(cloth[0, 1])
    nx = round((float(cloth[:, 0].max()) - x0) / res) + 1
    z = cloth[:, 2].reshape(-1, nx)
    fx = (xy[:, 0] - x0) / res
    fy = (xy[:, 1] - y0) / res
    i = np.clip(np.floor(fx).astype(np.int64), 0, nx - 2)
    j = np.clip(np.floor(fy).astype(np.int64), 0, z.shape[0] - 2)
    u, w = fx - i, fy - j
    return np.asarray(z[j, i] * (1 - u) * (1 - w) + z[j, i + 1] * u * (1 - w)
                      + z[j + 1, i] * (1 - u) * w + z[j + 1, i + 1] * u * w)


def csf_cloth(xyz: F64, params: CSFParams | None = None) -> F64:
    """The settled cloth of CSF on ``xyz`` (local frame): (m, 3) particle positions."""
    p = params or CSFParams()
    try:
        import CSF
    except ImportError as exc:  # pragma: no cover - a dependency
        raise DependencyError("ground filtering needs CSF: pip install cloth-simulation-filter") from exc
    csf = CSF.CSF()
    csf.params.cloth_resolution = float(p.cloth_resolution)
    csf.params.rigidness = int(p.rigidness)
    csf.params.class_threshold = float(p.class_threshold)
    csf.params.time_step = float(p.time_step)
    csf.params.interations = int(p.iterations)
    csf.params.bSloopSmooth = bool(p.slope_smooth)
    csf.setPointCloud(np.ascontiguousarray(xyz, dtype=np.float64))
    with _quiet_stdout(), _omp_threads(p.threads):
        return np.asarray(csf.do_cloth_export(), dtype=np.float64).reshape(-1, 3)


def csf_ground(xyz: F64, params: CSFParams | None = None) -> npt.NDArray[np.bool_]:
    """Classify ground with CSF.

    xyz : (n, 3) float64, local frame (metres, z up, near the origin)
    Returns (n,) bool, True for ground: points within ``class_threshold`` of the settled
    cloth. Low outliers (``CSFParams.low_outlier``) are kept out of the simulation, where the
    inverted cloth would hang on them, but are classified against the cloth like every other
    point: the test flags some true ground too (under a canopy whose returns outnumber the
    ground's, at the foot of a steep slope), and a return tens of metres under the ground is
    far from the cloth anyway. When the cloud has more than ``params.max_points`` points,
    CSF runs on the lowest point of each cell of side cloth_resolution / 2 and the returned
    mask covers those points only through ``Terrain.classify`` (see ``detect``).
    """
    p = params or CSFParams()
    if len(xyz) < 3:
        raise InputError("too few points for ground filtering")
    sim = xyz
    if p.low_outlier is not None:
        keep = ~low_outliers(xyz, p.low_outlier)
        if keep.sum() < 3:
            raise InputError("too few points for ground filtering")
        sim = xyz[keep]
    cloth = csf_cloth(sim, p)
    return np.asarray(np.abs(xyz[:, 2] - _cloth_height(cloth, p.cloth_resolution, xyz[:, :2]))
                      < p.class_threshold)


@dataclass
class Terrain:
    """A digital terrain model on a regular grid, local frame.

    z : (ny, nx) float64, ground height of the cell centres; indexed [iy, ix]
    x0, y0 : corner of cell [0, 0]; res : cell side (m)
    """

    z: F64
    x0: float
    y0: float
    res: float
    known: npt.NDArray[np.bool_] | None = None
    """(ny, nx) cells that held ground points (the rest are filled); None: all."""

    def height(self, xy: F64) -> F64:
        """(n,) ground height under (n, 2) points, bilinear, clamped at the border."""
        from scipy.ndimage import map_coordinates

        fx = (xy[:, 0] - self.x0) / self.res - 0.5
        fy = (xy[:, 1] - self.y0) / self.res - 0.5
        return np.asarray(map_coordinates(self.z, [fy, fx], order=1, mode="nearest"))

    def above(self, xyz: F64) -> F64:
        """(n,) height above ground of (n, 3) points."""
        return xyz[:, 2] - self.height(xyz[:, :2])


def _fill_holes(z: F64, known: npt.NDArray[np.bool_]) -> F64:
    """Fill the unknown cells of a grid from the known ones around them: normalised Gaussian
    convolution at a growing scale (1, 2, 4, ... cells), each hole cell taking the first
    scale that reaches known cells. Linear across a small hole under a crown, smooth across
    a large one, and a few Gaussian passes over the grid instead of a triangulation of every
    known cell (10 s on a 200 x 170 m farm at 0.25 m)."""
    from scipy import ndimage as ndi

    out = z.copy()
    todo = ~known
    val = np.where(known, z, 0.0)
    w = known.astype(np.float64)
    sigma = 1.0
    while todo.any() and sigma <= 4 * max(z.shape):
        num = ndi.gaussian_filter(val, sigma, mode="nearest", truncate=3.0)
        den = ndi.gaussian_filter(w, sigma, mode="nearest", truncate=3.0)
        ok = todo & (den > 1e-3)
        out[ok] = num[ok] / den[ok]
        todo &= ~ok
        sigma *= 2.0
    if todo.any():  # pragma: no cover - the largest scale covers the grid
        out[todo] = float(np.median(z[known]))
    return out


def terrain_from_ground(xyz: F64, ground: npt.NDArray[np.bool_], res: float,
                        quantile: float = 0.3) -> Terrain:
    """Grid the ground points: per cell their ``quantile`` height, holes interpolated.

    A low quantile rather than the mean keeps grass tufts and the bases of stems that CSF
    counted as ground from lifting the terrain.
    """


    g = xyz[ground]
    if len(g) < 3:
        raise InputError("no ground found in the cloud (CSF classified fewer than 3 ground "
                         "points); is it a cloud of a farm seen from above the ground?")
    lo = xyz[:, :2].min(axis=0) - res
    hi = xyz[:, :2].max(axis=0) + res
    nx, ny = (np.ceil((hi - lo) / res).astype(int) + 1).tolist()
    if nx * ny > 80_000_000:
        raise InputError(f"terrain grid of {nx} x {ny} cells at {res} m is too large; "
                         "raise --terrain-resolution")
    ix = np.clip(((g[:, 0] - lo[0]) / res).astype(np.int64), 0, nx - 1)
    iy = np.clip(((g[:, 1] - lo[1]) / res).astype(np.int64), 0, ny - 1)
    key = iy * nx + ix
    order = np.lexsort((g[:, 2], key))
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, len(ks)])
    pick = starts + np.floor(quantile * (counts - 1)).astype(np.int64)
    cells = ks[starts]
    zc = g[order[pick], 2]
    z = np.full(ny * nx, np.nan)
    z[cells] = zc
    z = z.reshape(ny, nx)
    known = np.isfinite(z)
    if (~known).any():
        z = _fill_holes(z, known)
    if not np.isfinite(z).all():  # pragma: no cover - nearest always fills
        raise RunError("the terrain model has holes that could not be filled")
    return Terrain(z, float(lo[0]), float(lo[1]), float(res), known)


def ground_and_terrain(xyz: F64, params: CSFParams | None = None,
                       res: float = 0.25) -> tuple[npt.NDArray[np.bool_], Terrain]:
    """CSF ground mask (n,) and the terrain model from it, local frame.

    Clouds larger than ``params.max_points`` give CSF the lowest point of each fine column
    (side cloth_resolution / 2: the cloth only ever touches those), then every point within
    ``class_threshold`` of the terrain model is ground.
    """
    p = params or CSFParams()
    if len(xyz) > p.max_points:
        sub = _lowest_per_cell(xyz, p.cloth_resolution / 2)
        g_sub = csf_ground(xyz[sub], p)
        terrain = terrain_from_ground(xyz[sub], g_sub, res, quantile=0.5)
        ground = np.abs(terrain.above(xyz)) <= p.class_threshold
        return ground, terrain
    ground = csf_ground(xyz, p)
    return ground, terrain_from_ground(xyz, ground, res)


GroundKind = Literal["csf", "normalised", "lowest"]

# What CSF calls ground in a cloud cropped above the ground (canopies only) is the lowest layer
# of the vegetation: its points scatter about a terrain model that is jagged at the model's own
# cell and smooth only at coarser cells. Real ground, however steep or sparsely seen, has about
# the same slope at both scales. Measured (median slope at 0.25 m minus at 1 m, degrees): the
# real clouds of ../shared/data 0 to 2.6; a plantation on a slope with its ground points removed
# (CSF's ground is then the trunks' feet, a fair terrain) 6; the sample orchard cropped above
# 1 m 13 (7 with CSF's flat defaults, without the slope post-processing detect uses).
ROUGH_GROUND = 0.04
"""Median distance (m) of CSF's ground points from the terrain above which the ground may be
no surface (sample farms: under 0.02 m; real forest floors 0.01-0.06 m; cropped clouds 0.08 m+)."""
JAGGED_DEG = 10.0
"""Degrees by which the median slope at the terrain cell may exceed the median slope at
``COARSE_CELLS`` times that cell before the ground counts as jagged (no surface)."""
COARSE_CELLS = 4
"""The coarse terrain's cell, in terrain cells, of the jaggedness test."""
GROUND_COVER_CELL = 2.0
"""Cell (m) of the ground-coverage test: an airborne scan under a closed canopy still has a
ground return every metre or two, a terrain model needs no more."""
MIN_GROUND_COVER = 0.1
"""Share of the cloud's ``GROUND_COVER_CELL`` cells that hold ground points, under which there
is no ground to speak of."""
NORMALISED_Z = 0.5
"""A cloud without a ground surface whose lowest points (0.5th percentile) lie within this of
z = 0 (m) is height-normalised or ground-removed: its z is the height above ground."""


class GroundResult(NamedTuple):
    ground: npt.NDArray[np.bool_]
    """(n,) ground points (none when the terrain is flat: ``normalised`` or ``lowest``)."""
    terrain: Terrain
    kind: GroundKind
    """``csf``: CSF found the ground; ``normalised``: no ground surface, the cloud's z is the
    height; ``lowest``: no ground surface, heights from the cloud's lowest points."""
    why: str
    """One line on what was found (for the warning when ``kind`` is not ``csf``)."""
    stats: dict[str, Any]


def flat_terrain(xy: F64, z: float, res: float) -> Terrain:
    """A terrain at height ``z`` under (n, 2) points (no cell seen)."""
    lo = xy.min(axis=0) - res
    nx, ny = (np.ceil((xy.max(axis=0) + res - lo) / res).astype(int) + 1).tolist()
    return Terrain(np.full((ny, nx), float(z)), float(lo[0]), float(lo[1]), float(res),
                   np.zeros((ny, nx), dtype=bool))


def _median_slope(terrain: Terrain) -> float:
    if min(terrain.z.shape) < 2:  # a patch under two cells across has no slope to measure
        return 0.0
    gy, gx = np.gradient(terrain.z, terrain.res)
    s = np.degrees(np.arctan(np.hypot(gx, gy)))
    if terrain.known is not None and terrain.known.sum() >= 10:
        s = s[terrain.known]  # where the ground was seen, not filled
    return float(np.median(s))


def _coarsened(terrain: Terrain, k: int) -> Terrain:
    """The terrain on cells ``k`` times larger: block means, known where any cell was seen."""
    ny, nx = (terrain.z.shape[0] // k) * k, (terrain.z.shape[1] // k) * k
    if ny == 0 or nx == 0:
        return terrain
    z = terrain.z[:ny, :nx].reshape(ny // k, k, nx // k, k).mean(axis=(1, 3))
    known: npt.NDArray[np.bool_] | None = None
    if terrain.known is not None:
        known = np.asarray(terrain.known[:ny, :nx].reshape(ny // k, k, nx // k, k).any(axis=(1, 3)))
    return Terrain(z, terrain.x0, terrain.y0, terrain.res * k, known)


def ground_problem(xyz: F64, ground: npt.NDArray[np.bool_], terrain: Terrain,
                   stats: dict[str, Any]) -> str | None:
    """Why CSF's ground is not a ground surface (None when it is); fills ``stats``."""
    n_ground = int(ground.sum())
    stats["ground_points"] = n_ground
    cells = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / GROUND_COVER_CELL).astype(np.int64)
    key = cells[:, 0] * (int(cells[:, 1].max()) + 1) + cells[:, 1]
    n_cells = int(key.max()) + 1
    seen = int(np.count_nonzero(np.bincount(key, minlength=n_cells)))
    cover = int(np.count_nonzero(np.bincount(key[ground], minlength=n_cells))) / max(seen, 1)
    stats["ground_cover"] = round(cover, 4)
    if n_ground < 3 or cover < MIN_GROUND_COVER:
        return (f"CSF put {n_ground} points on the ground, in {100 * cover:.0f} % of the "
                f"cloud's {GROUND_COVER_CELL:g} m cells")
    rough = float(np.median(np.abs(terrain.above(xyz[ground]))))
    fine = _median_slope(terrain)
    coarse = _median_slope(_coarsened(terrain, COARSE_CELLS))
    stats["ground_roughness"] = round(rough, 4)
    stats["terrain_slope_deg"] = [round(fine, 2), round(coarse, 2)]
    if rough > ROUGH_GROUND and fine - coarse > JAGGED_DEG:
        return (f"what CSF calls ground is rough ({rough:.3f} m median from the terrain) and "
                f"jagged (median slope {fine:.0f} degrees at {terrain.res:g} m cells, "
                f"{coarse:.0f} at {COARSE_CELLS * terrain.res:g} m)")
    return None


def to_local(xyz_map: F64) -> tuple[F64, F64]:
    """(points relative to the map's floored lower corner, that corner (3,)): detection works in
    this local frame so UTM-sized coordinates keep their precision. Refuses an empty or non-finite
    cloud."""
    if len(xyz_map) == 0:
        raise InputError("the point cloud is empty")
    if not np.isfinite(xyz_map).all():
        raise InputError("the point cloud has NaN or infinite coordinates")
    origin = np.floor(xyz_map.min(axis=0))
    return xyz_map - origin, origin


def detection_ground(xyz: F64, z_origin: float, params: CSFParams | None = None,
                     res: float = 0.25) -> GroundResult:
    """The ground under a cloud (local frame; ``z_origin`` is the map z of local z = 0).

    CSF and its terrain model where they find a ground surface (``ground_problem``). Where
    they do not, a flat terrain: at map z = 0 when the cloud's lowest points lie there (a
    height-normalised or ground-removed cloud, z from 0), else at the cloud's lowest points.
    """
    stats: dict[str, Any] = {}
    problem: str | None
    try:
        ground, terrain = ground_and_terrain(xyz, params, res)
        problem = ground_problem(xyz, ground, terrain, stats)
    except InputError as exc:  # CSF put (almost) nothing on the ground
        if len(xyz) < 3 or "too large" in str(exc):
            raise
        ground, terrain, problem = np.zeros(len(xyz), dtype=bool), None, str(exc)
    if problem is None and terrain is not None:
        return GroundResult(ground, terrain, "csf", "ground found by CSF", stats)
    z_low = float(np.percentile(xyz[:, 2], 0.5))
    none = np.zeros(len(xyz), dtype=bool)
    if abs(z_low + z_origin) <= NORMALISED_Z:
        why = (f"no ground surface in the cloud ({problem}); its z starts at "
               f"{z_low + z_origin:.2f} m, so it is taken as height-normalised (z is the height "
               "above ground)")
        return GroundResult(none, flat_terrain(xyz[:, :2], -z_origin, res), "normalised", why, stats)
    why = (f"no ground found ({problem}); heights are measured from the cloud's lowest points "
           f"(z = {z_low + z_origin:.2f} m), not from the ground: give a cloud with its ground, "
           "or a height-normalised one (z from 0)")
    return GroundResult(none, flat_terrain(xyz[:, :2], z_low, res), "lowest", why, stats)


SHELF_TOL = 0.02
"""Height tolerance (m) of a flat raised surface (a bench top, a platform, a table): its
returns lie within range noise (a centimetre) of one level; foliage is never that flat
over a cell."""
SHELF_MIN_POINTS = 5
"""Returns a terrain cell needs in its lowest layer above the ground to count as a surface."""
SHELF_RIM_CELLS = 1
"""A raised floor reaches this many terrain cells beyond its flat cells: its rim, whose cells
hold its edge and the wall below it (not flat), is still the floor."""
SHELF_UNDER_CELLS = 1
"""... and this many more where a cell holds something, none of it higher than the floor: the
end of a bench's top and the legs under it (the matrix's greenhouses: two of three bench-leg
'plants' were that far out); a plant beside the floor rises above it and keeps its ground."""


def raised_floors(xyz: F64, terrain: Terrain, min_height: float, min_area: float,
                  stats: dict[str, Any] | None = None) -> Terrain:
    """The terrain raised onto flat surfaces above the ground that things stand on (bench
    tops, platforms): the ground of a potted plant on a bench is the bench top, and the
    platform's edge is no plant.

    Per terrain cell, the lowest layer of returns more than ``min_height`` above the terrain
    (within ``SHELF_TOL`` of the cell's lowest such return, at least ``SHELF_MIN_POINTS``);
    cells whose layer lies within ``SHELF_TOL`` of that of at least two of their four
    neighbours are flat, and connected flat cells covering at least ``min_area`` m² are a
    raised floor (a crown's underside is curved, a crate too small). Its cells, closed over
    what stands on it (pots) and grown by its rim (``SHELF_RIM_CELLS``), take the floor's
    level; the rest of the terrain is kept.
    ``min_area`` 0: the terrain as it is.
    """
    from scipy import ndimage as ndi

    if min_area <= 0 or len(xyz) == 0:
        return terrain
    res = terrain.res
    ny, nx = terrain.z.shape
    h = terrain.above(xyz)
    up = h > min_height
    if up.sum() < SHELF_MIN_POINTS:
        return terrain
    ix = np.clip(((xyz[:, 0] - terrain.x0) / res).astype(np.int64), 0, nx - 1)
    iy = np.clip(((xyz[:, 1] - terrain.y0) / res).astype(np.int64), 0, ny - 1)
    cell = iy * nx + ix
    z = xyz[up, 2]
    key = cell[up]
    low = np.full(ny * nx, np.inf)
    np.minimum.at(low, key, z)
    layer = z <= low[key] + SHELF_TOL
    n_layer = np.bincount(key[layer], minlength=ny * nx)
    level = np.full(ny * nx, np.nan)
    s = np.bincount(key[layer], weights=z[layer], minlength=ny * nx)
    ok = n_layer >= SHELF_MIN_POINTS
    level[ok] = s[ok] / n_layer[ok]
    lv = level.reshape(ny, nx)
    pad = np.pad(lv, 1, constant_values=np.nan)
    agree = np.zeros((ny, nx), dtype=np.int64)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):  # the four neighbours
        nb = pad[dy:dy + ny, dx:dx + nx]
        agree += (np.abs(nb - lv) < SHELF_TOL).astype(np.int64)
    flat = np.isfinite(lv) & (agree >= 2)
    comp, n = ndi.label(flat)
    if n == 0:
        return terrain
    area = np.bincount(comp.ravel(), minlength=n + 1) * res * res
    big = area >= min_area
    big[0] = False
    if not big.any():
        return terrain
    floor = big[comp]
    region = ndi.binary_fill_holes(ndi.binary_closing(floor, structure=np.ones((3, 3)), iterations=2) | floor)
    region = ndi.binary_dilation(region, structure=np.ones((3, 3)), iterations=SHELF_RIM_CELLS)
    # each cell of the region takes the level of the nearest floor cell
    _, (jy, jx) = ndi.distance_transform_edt(~floor, return_indices=True)
    nearest = lv[jy, jx]
    if SHELF_UNDER_CELLS > 0:
        # beyond the rim, cells that hold nothing higher than the floor's level: its edge and
        # what holds it up (a bench's end legs, a platform's wall), not what stands beside it
        top = np.full(ny * nx, -np.inf)
        np.maximum.at(top, cell, xyz[:, 2])
        top = top.reshape(ny, nx)
        for _ in range(SHELF_UNDER_CELLS):
            ring = ndi.binary_dilation(region, structure=np.ones((3, 3))) & ~region
            under = ring & np.isfinite(top) & (top <= nearest + 2 * SHELF_TOL) & (top > terrain.z + min_height)
            if not under.any():
                break
            region |= under
    zz = terrain.z.copy()
    zz[region] = nearest[region]
    if stats is not None:
        stats["raised_floor_m2"] = round(float(region.sum() * res * res), 2)
    return Terrain(zz, terrain.x0, terrain.y0, res, terrain.known)
