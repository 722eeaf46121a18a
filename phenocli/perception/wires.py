"""Wires and cables hanging over the plants: found in the map and left out of the vegetation.

A trellis's top wire, a hop yard's or a kiwi pergola's overhead cables, a power line over a
field: a wire above the canopy lies in the plant's column, so the plant's box takes the wire's
height (the NeRF scene ``rows``: plants of 1.40 m measured 1.72 m under a wire at 1.70 m) and
pieces of wire between plants are taken for thin plants. No library finds these in a farm's
point cloud (PDAL and lidR classify power lines from airborne returns by class codes that a
robot's map has not got), so this is written here, in the terms of the module's raster:

1. On a raster of ``CELL`` the points of each cell above the ground's ``min_height`` are sorted
   by height. The cell *hangs* where its top layer (the points within ``LAYER`` of its highest)
   stands at least ``GAP`` over everything below it in the cell, the ground included: a wire
   over the canopy or over the aisle. A leaf at a crown's top has its crown under it.
2. Neighbouring hanging cells (8-connected) whose tops differ by at most ``STEP`` are joined; a
   piece is a wire where it is long (``MIN_LENGTH``), thin across (``MAX_WIDTH``: a line of
   cells, not a patch of a sparse canopy's tops), and its height runs on smoothly along it (a
   sagging wire is a parabola within ``MAX_RESIDUAL``; the tops of a sparse canopy jump by
   decimetres from cell to cell).
3. The top layers of the wire's cells are its points.
4. Only the wires that hang over the plants are left out: at least ``OVER_PLANTS`` of a wire's
   cells lie over vegetation wider than a line of cells. A fence's wires over the ground (its
   lower wires, posts or grass under the top one) stay with its posts, and the stem path leaves
   the fence out whole (far longer than tall); with its wires taken away, each post with the
   stubs of wire beside it passes for a thin plant (the farm matrix, seeds 0-29: four farms with
   fences lost precision, 0.941 -> 0.889, 0.970 -> 0.941, 0.907 -> 0.880, 1.000 -> 0.984).

A wire inside the canopy (a vine's catch wires) does not hang and stays in the vegetation: it
does not raise a plant's top and lies within the row's boxes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["hanging_wires"]

F64 = npt.NDArray[np.float64]

CELL = 0.1
"""Raster cell (m) of the search: a wire of a few mm is one cell wide with its range noise."""
LAYER = 0.05
"""The top layer of a cell: points within this of its highest (m; a wire's range noise)."""
GAP = 0.15
"""A cell hangs where its top layer is at least this far (m) over the next point below."""
STEP = 0.03
"""Neighbouring hanging cells are on one wire where their tops differ by at most this (m): a
wire's height runs on from cell to cell, a loose crown's top leaves jump."""
MIN_LENGTH = 1.0
"""A wire's piece runs at least this far (m) between the posts or plants that break it."""
MAX_WIDTH = 0.06
"""The piece's spread across its line (standard deviation of its cells' centres, m): a line of
cells has under a third of a cell; a patch of canopy tops is as wide as it is long."""
MAX_RESIDUAL = 0.03
"""Height (m, RMS) by which the piece's top layer leaves a parabola along its line."""
OVER_PLANTS = 0.2
"""A wire hangs over the plants where at least this share of its cells lies over vegetation (step
4; the ``rows`` scene's trellis wire: about half its length over three crowns)."""


def hanging_wires(xyz: F64, h: F64, min_height: float, stats: dict[str, Any] | None = None) -> npt.NDArray[np.bool_]:
    """(n,) which points of ``xyz`` (n, 3; ``h`` (n,) their height above the ground) lie on a
    wire hanging over the plants (the module's steps 1-4); ``stats`` gets ``wires`` (pieces)
    and ``wire_points``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    out = np.zeros(len(xyz), dtype=bool)
    veg = np.flatnonzero(h > min_height)
    if len(veg) < 3:
        return out
    xy, z, hv = xyz[veg, :2], xyz[veg, 2], h[veg]
    lo = xy.min(axis=0)
    ij = np.floor((xy - lo) / CELL).astype(np.int64)
    nx = int(ij[:, 0].max()) + 1
    key = ij[:, 1] * nx + ij[:, 0]
    order = np.lexsort((-z, key))
    ks, zs = key[order], z[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, len(ks)])
    group = np.repeat(np.arange(len(starts)), counts)
    top = zs[starts]
    layer = zs >= top[group] - LAYER
    n_layer = np.add.reduceat(layer.astype(np.int64), starts)  # sorted from the top: the layer comes first
    ground = (z - hv)[order]
    below = np.where(n_layer < counts, zs[np.minimum(starts + n_layer, len(zs) - 1)], ground[starts])
    bottom = zs[starts + n_layer - 1]
    hanging = bottom - below >= GAP
    if hanging.sum() * CELL < MIN_LENGTH:
        return out
    ny = int(ij[:, 1].max()) + 1
    cells = np.flatnonzero(hanging)
    cy, cx = np.divmod(ks[starts[cells]], nx)
    index = np.full((ny + 2, nx + 2), -1, dtype=np.int64)  # a border of no cells
    index[cy + 1, cx + 1] = np.arange(len(cells))
    zt_all = top[cells]
    a, b = [], []
    for dy, dx in ((0, 1), (1, -1), (1, 0), (1, 1)):
        j = index[cy + 1 + dy, cx + 1 + dx]
        ok = j >= 0
        ok[ok] = np.abs(zt_all[j[ok]] - zt_all[ok]) <= STEP
        a.append(np.flatnonzero(ok))
        b.append(j[ok])
    ia, ib = np.concatenate(a), np.concatenate(b)
    n, piece = connected_components(coo_matrix((np.ones(len(ia)), (ia, ib)), shape=(len(cells),) * 2),
                                    directed=False)
    wire_cell = np.zeros(len(starts), dtype=bool)
    plants: npt.NDArray[np.bool_] | None = None  # made for the first piece shaped like a wire
    pieces = 0
    for k in np.flatnonzero(np.bincount(piece, minlength=n) * CELL >= MIN_LENGTH):
        sel = piece == k
        c = np.column_stack([cx[sel], cy[sel]]).astype(np.float64) * CELL
        c -= c.mean(axis=0)
        w, vec = np.linalg.eigh(c.T @ c / len(c))
        along = c @ vec[:, 1]
        if np.ptp(along) < MIN_LENGTH or np.sqrt(max(w[0], 0.0)) > MAX_WIDTH:
            continue
        zt = zt_all[sel]
        fit = np.polyval(np.polyfit(along, zt, 2), along)
        if np.sqrt(np.mean((zt - fit) ** 2)) > MAX_RESIDUAL:
            continue
        if plants is None:
            plants = _plant_cells(ks[starts], ~hanging | (n_layer < counts), nx, ny)
        if plants[cy[sel], cx[sel]].mean() < OVER_PLANTS:  # over the ground, a fence's other wires
            continue
        wire_cell[cells[sel]] = True
        pieces += 1
    on = wire_cell[group] & layer
    out[veg[order[on]]] = True
    if stats is not None:
        stats["wires"] = pieces
        stats["wire_points"] = int(out.sum())
    return out


def _plant_cells(keys: npt.NDArray[np.int64], under: npt.NDArray[np.bool_], nx: int, ny: int) -> npt.NDArray[np.bool_]:
    """(ny, nx) the cells over vegetation (step 4) from the cells' ``keys`` (``y * nx + x``) and
    ``under``: whether a cell holds vegetation under its top layer or a top layer that does not
    hang (not a wire over the ground only). Lines of such cells one or two wide are left out (a
    binary opening of 3 x 3 cells): a fence's lower wire, a post or a rail is no plant."""
    from scipy import ndimage

    cy, cx = np.divmod(keys[under], nx)
    veg = np.zeros((ny, nx), dtype=bool)
    veg[cy, cx] = True
    return np.asarray(ndimage.binary_opening(veg, structure=np.ones((3, 3), dtype=bool)), dtype=bool)
