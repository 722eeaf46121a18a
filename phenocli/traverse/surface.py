"""The surface the wheels would touch, found from the points themselves (issue 12, item 4).

CSF's cloth says where the ground is on open farmland, but a raised platform, a terrace top or
a ramp that the cloth does not touch is ground to a robot too. Here the surface comes from the
returns of each grid cell:

1. **Speckle below the ground.** A cell's lowest return that lies more than ``speckle_gap``
   below every other return of the 3 x 3 cells around it is a single noisy return (multipath,
   a stray echo), not a pit: it is dropped. A ditch or a hole's floor has company.
2. **The cell's surface**: the mean of its returns within ``surface_band`` above its lowest
   kept return (grass above it and a post's side do not lift it). A lowest return higher than
   the robot above the CSF terrain is overhang (a canopy with the ground unseen): no surface.
3. **The consistent surface** E: a grey opening (erosion then dilation) of those heights with
   a square of side ``surface_min_width``. It is exact on planes and ramps, keeps every surface
   at least that wide (a platform, a terrace, a ditch's floor) and takes away narrower peaks:
   a cell whose lowest return is a grass blade (the ground unseen there), a stone, a post's cap.
   Cells the opening does not lower by more than the band keep their own surface.
4. **Raised cells**: the surface stands more than ``surface_band`` above E. A raised cell is
   *solid* (a stone, a crate's edge: a surface with nothing seen below it) when it holds
   ``solid_min_points`` returns on its top or a raised neighbour at its height; otherwise it is
   a lone return of ground cover.

Every step is a pass over the points or a filter over the grid; nothing loops over cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["NEIGHBOURS_8", "CellPoints", "Surface", "consistent_surface", "low_speckle", "shifted", "sort_points",
           "wheel_surface"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

NEIGHBOURS_8 = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0))
"""The 8 neighbours of a cell as (dy, dx)."""


@dataclass
class CellPoints:
    """The points sorted by (cell, z): the layout every per-cell statistic here reads.

    order : (n,) indices into the caller's points, sorted by cell then height
    cell : (n,) the cell of each sorted point (iy * nx + ix); z : (n,) its height
    start, count : (n_cells,) where each cell's run begins in the sorted arrays, and its length
    """

    order: npt.NDArray[np.intp]
    cell: I64
    z: F64
    start: I64
    count: I64
    shape: tuple[int, int]

    @property
    def n_cells(self) -> int:
        return self.shape[0] * self.shape[1]


def sort_points(cell: I64, z: F64, shape: tuple[int, int]) -> CellPoints:
    """Sort points by cell and, within a cell, by height (one argsort of the cell index plus a
    height rank in [0, 1): twice as fast as a lexsort of both)."""
    n_cells = shape[0] * shape[1]
    zr = z - float(z.min())
    order = np.argsort(cell + zr / (2.0 * (float(zr.max()) + 1.0)))
    cs = cell[order]
    count = np.bincount(cs, minlength=n_cells).astype(np.int64)
    start = np.zeros(n_cells, dtype=np.int64)
    np.cumsum(count[:-1], out=start[1:])
    return CellPoints(order, cs, z[order], start, count, shape)


def _kth_lowest(cp: CellPoints, k: int, keep: B | None = None) -> F64:
    """(n_cells,) the k-th lowest height (k = 0: the lowest) of each cell, +inf where the cell
    has fewer points. ``keep`` (n,) in sorted order drops points first."""
    if keep is None:
        out = np.full(cp.n_cells, np.inf)
        has = cp.count > k
        out[has] = cp.z[cp.start[has] + k]
        return out
    cs, zs = cp.cell[keep], cp.z[keep]
    count = np.bincount(cs, minlength=cp.n_cells)
    start = np.zeros(cp.n_cells, dtype=np.int64)
    np.cumsum(count[:-1], out=start[1:])
    out = np.full(cp.n_cells, np.inf)
    has = count > k
    out[has] = zs[start[has] + k]
    return out


def shifted(a: F64, dy: int, dx: int, fill: float) -> F64:
    """``a`` moved so that out[iy, ix] = a[iy + dy, ix + dx] (``fill`` outside)."""
    ny, nx = a.shape
    p = np.pad(a, 1, constant_values=fill)
    return np.asarray(p[1 + dy:1 + dy + ny, 1 + dx:1 + dx + nx])


def _two_lowest_3x3(z1: F64, z2: F64) -> tuple[F64, F64]:
    """Lowest and second-lowest of the 18 values {z1, z2} over each cell's 3 x 3 cells
    (inputs (ny, nx), +inf where absent): running merges of sorted pairs."""
    m1, m2 = z1.copy(), z2.copy()
    for dy, dx in NEIGHBOURS_8:
        a1, a2 = shifted(z1, dy, dx, np.inf), shifted(z2, dy, dx, np.inf)
        lo = np.minimum(m1, a1)
        m2 = np.minimum(np.maximum(m1, a1), np.minimum(m2, a2))
        m1 = lo
    return m1, m2


def low_speckle(cp: CellPoints, gap: float) -> B:
    """(n,) in sorted order: True for the lowest return of a cell that lies more than ``gap``
    below every other return of its 3 x 3 cells (a single noisy return under the ground)."""
    ny, nx = cp.shape
    z1 = _kth_lowest(cp, 0).reshape(ny, nx)
    z2 = _kth_lowest(cp, 1).reshape(ny, nx)
    _, n2 = _two_lowest_3x3(z1, z2)
    # a return with no other within the 3 x 3 cells (a sparse map) is no evidence of a ground above it
    lone = (np.isfinite(z1) & np.isfinite(n2) & (z1 < n2 - gap)).ravel()
    out = np.zeros(len(cp.z), dtype=bool)
    out[cp.start[lone]] = True
    return out


def consistent_surface(z: F64, k: int) -> F64:
    """Grey opening of a height grid (NaN: no surface) with a k x k square, NaN-aware: the
    lowest surface at least k cells wide under each cell. NaN stays NaN."""
    from scipy import ndimage as ndi

    have = np.isfinite(z)
    ero = ndi.minimum_filter(np.where(have, z, np.inf), size=k, mode="constant", cval=np.inf)
    dil = ndi.maximum_filter(np.where(np.isfinite(ero), ero, -np.inf), size=k, mode="constant",
                             cval=-np.inf)
    return np.where(have, dil, np.nan)


@dataclass
class Surface:
    """The wheel surface of every cell, (ny, nx) grids in the caller's (local) frame.

    z_cell : the cell's own surface height (NaN: no returns, or overhang only)
    z : E, the consistent surface (NaN where z_cell is)
    n_top : returns within the surface band of the cell's lowest kept return
    raised : the cell's own surface stands above E (a lone blade, a stone, a post's cap)
    solid : raised and seen as a solid top (enough returns on it, or a raised neighbour at
        its height): an object, where a lone raised return is ground cover
    speckle : (n,) per point in the caller's order, dropped as speckle below the ground
    overhang : the cell's lowest kept return is higher than the robot above the CSF terrain
    """

    z_cell: F64
    z: F64
    n_top: npt.NDArray[np.int64]
    raised: B
    solid: B
    speckle: B
    overhang: B


def wheel_surface(cp: CellPoints, terrain_z: F64, *, band: float, speckle_gap: float,
                  robot_height: float, open_cells: int, solid_min_points: int) -> Surface:
    """The surface the wheels would touch (module docstring, steps 1-4).

    cp : the points sorted by cell (``sort_points``), heights in the local frame
    terrain_z : (ny, nx) CSF terrain height at the cell centres (only to tell overhang)
    """
    ny, nx = cp.shape
    spk = low_speckle(cp, speckle_gap)
    keep = ~spk
    z_low = _kth_lowest(cp, 0, keep)
    top = keep & (cp.z - z_low[cp.cell] <= band)
    n_top = np.bincount(cp.cell[top], minlength=cp.n_cells)
    z_sum = np.bincount(cp.cell[top], weights=cp.z[top], minlength=cp.n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        z_cell = np.where(n_top > 0, z_sum / np.maximum(n_top, 1), np.nan).reshape(ny, nx)
    overhang = z_low.reshape(ny, nx) - terrain_z > robot_height  # the ground unseen
    z_cell[overhang] = np.nan
    opened = consistent_surface(z_cell, open_cells)
    raised = np.isfinite(z_cell) & (z_cell - opened > band)
    # a cell that is not raised keeps its own surface (at the grid's and at unknown cells'
    # borders the opening lowers a slope by up to a cell's rise)
    e = np.where(raised, opened, z_cell)
    company = np.zeros((ny, nx), dtype=bool)
    zr = np.where(raised, z_cell, np.nan)
    for dy, dx in NEIGHBOURS_8:
        with np.errstate(invalid="ignore"):
            company |= np.abs(shifted(zr, dy, dx, np.nan) - zr) <= band
    n_top_g = n_top.reshape(ny, nx).astype(np.int64)
    solid = raised & ((n_top_g >= solid_min_points) | company)
    speckle = np.zeros(len(cp.z), dtype=bool)
    speckle[cp.order[spk]] = True
    return Surface(z_cell, e, n_top_g, raised, solid, speckle, overhang)
