"""The canopy path of ``pheno detect``: trees from a canopy height model, for clouds in which the
stems are not seen (airborne and drone LiDAR, a ground scan that misses the stems).

Every scale follows the cloud (``canopy_scale``), unless ``DetectParams`` sets it: a farm's
plants from above are 0.3-5 m, a forest's trees 10-30 m.

1. Canopy height model (CHM): the highest return per cell above the ground, cells of the
   cloud's point spacing (``chm_resolution``; not finer than ``CELLS_PER_HEIGHT`` cells per
   canopy height); an empty cell takes the nearest return's height, pits (a return that went
   deep into a crown) are closed by a grey closing whose window holds a few returns. Tops
   are looked for on the CHM smoothed over a point spacing.
2. Tree tops: a local-maximum filter of a circular window; tops lower than
   ``min_tree_height`` (a share of the canopy's height, at most 2 m) are not trees. The
   window's diameter (``window``) is a share of the tops' spacing (``top_spacing``: the median
   distance between neighbouring tops, found in windows of at least ``WINDOW_HEIGHT_SHARE``
   of the height, a tall tree's crown). A flat top is one top at its middle.
3. Crowns: marker-controlled watershed of the inverted CHM (skimage) from the tops, masked to
   the canopy above ``min_height``; a cell lower than ``crown_ratio`` times its crown's top stays
   out (gaps, understory; Dalponte and Coomes 2016). A top without prominence over the saddle
   to a near higher one (``merge_flat``) is a bump of that crown, and small crowns go.
4. Instances: the centre is the crown's apex (``crown_apexes``: the top of a quadratic
   surface fitted to the elevations of its upper part), where the stem of a symmetric crown
   stands, or the crown's centre where no dome fits (``crown_centres``: the height-weighted
   centroid of its returns in its upper part, above where the neighbours cut into it).
   Measured on the ten airborne farms of the matrix, the apex is 0.02-0.09 m nearer the stems
   than the centroid on the farms that slope (a crown's height above a slope peaks downhill
   of its stem), and both are nearer than the tree top's cell (``extra["top"]`` keeps the
   top, where forestry plot lists put a tree). The box is the crown's extent (along the plant
   layout's direction), the height the CHM's top, the ground z the terrain under the centre,
   the score how fully the crown fills its window; ``at_edge`` marks a top at the edge of the
   cloud's footprint (a crown the map's edge may cut, its true apex outside).

``stem_visibility`` is ``auto``'s test: the share of the tree tops that stand over a column
(``TRUNK_CELL``) of returns running up from near the ground under the crown (a trunk): ground
scans see nearly all of them, airborne scans few.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.io.instances import Instance
from phenocli.perception.bev import Grid, dominant_direction
from phenocli.perception.detect import DetectParams, MethodResult, Scene, timed

__all__ = ["CHM", "Tops", "Visibility", "canopy_height_model", "closing_cells", "crowns", "detect_canopy",
           "stem_visibility", "tops_with_stems", "tree_tops"]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]

CLOSING_RETURNS = 5.0
"""The grey closing that fills the CHM's empty cells and pits spans about this many returns
(at least 3 x 3 cells): a sparse scan's missing returns close, a gap between crowns wider
than the window stays. At 0.5 m cells: 3 x 3 down to 5 returns per m², 5 x 5 at 1.6 (lidR's
Megaplot)."""
CELL_RANGE = (0.1, 1.0)
"""The CHM's cell is the cloud's point spacing (about one return per cell), within these (m):
finer adds cells but no detail to a crown seen from above (a drone or mobile scan's 0.05 m),
coarser merges the plants of a farm."""
CELLS_PER_HEIGHT = 50.0
"""... and not finer than the canopy's height over this: a finer cell sees a tall tree's
branches (a drone's or a mobile scan's 0.05 m), not its crown."""
WINDOW_HEIGHT_SHARE = 0.2
"""The spacing search's window is at least this share of the height across (conifers' crowns
are a quarter of their height, farm plants' half or more): a tall tree's branches are no tops
of their own, so the spacing found is the crowns'. (Applied to the final window as well, it
lost MixedConifer trees: F1 0.831 against 0.861.)"""
CANOPY_QUANTILE = 98.0
"""The canopy's height is this percentile of the CHM cells above ``min_height``: the tallest
plants, not one stray return (a bird, a pole), even where plants cover a few % of the map."""
TREE_SHARE = 0.3
"""Automatic ``min_tree_height``: this share of the canopy's height (the smallest plants of a
planted farm are a third of its tallest: bushes of 0.5-1.5 m, above grass and crates of 0.3) ..."""
TREE_HEIGHT_CAP = 2.0
"""... and never more than this (m): the forestry default (lidR's ``hmin``), below which a
forest's understory is no tree."""
SPACING_RADIUS = 0.3
"""Automatic window: its radius is this share of the median distance from each tree top to
the nearest other: it holds the plant's own crown but never a neighbour's top."""
SPACING_ITERATIONS = 8
"""The window and the tops' spacing are found together (tops in a window of the spacing, the
spacing of those tops), from a window of ``SPACING_START_PX`` cells, at most this many rounds."""
SPACING_START_PX = 1.5
MIN_TOPS_SPACING = 3
"""Fewer tops than this have no spacing (the window is the height's alone)."""
CANOPY_WINDOW = 0.1
HEIGHT_WINDOW = 0.1
"""Automatic window: diameter ``CANOPY_WINDOW`` times the canopy's height plus
``HEIGHT_WINDOW`` times the height, lidR's conifer example (3 + 0.1 h) scaled to the canopy
(3 m under a 30 m canopy, 0.2 m under a 2 m vineyard), and never less than the share
``SPACING_RADIUS`` of the tops' spacing allows."""
CAP_SHARE = 0.5
"""A crown's centre is the centroid of its returns in its upper part: above the higher of the
height where a neighbour's crown meets it and this share of the way from its lowest cell to its
top (a symmetric crown's cap is centred on the stem, whichever way neighbours cut its flanks)."""
FILL_DISTANCE = 1.5
"""An empty cell takes the height of the nearest return within this many point spacings (a
sparse scan's missing returns), farther it is open ground (0)."""
SMOOTH_SPACINGS = 0.4
"""Tops are looked for on the CHM smoothed (Gaussian sigma) over this many point spacings:
one high return on a crown's flank is no top of its own. (Measured: MixedConifer F1 0.851 /
0.865 / 0.858 / 0.833 at 0 / 0.4 / 0.5 / 1; the airborne farms' small plants need 0.5 or
less, their orchards 1: at 0.4 their pass counts are alike.)"""
TOP_REACH_PX = 2.0
"""A top's height is the CHM's highest cell within this many cells of the smoothed top."""
PROMINENCE = 0.25
"""A tree top rises at least this many CHM cells above the saddle to a higher neighbouring top
(``merge_flat``): less is within what a cell's highest return varies on a crown's gentle top.
Measured in cells (they follow the cloud's point spacing): one plant's crown bumps rise
0-0.12 of a 0.1 m cell; the real trees of 10 m and more that another sensor also finds 0.48 or
more (MixedConifer at 0.5 m cells: 1.2 % of a tree's height, 0.24 m, and up; spanner's ALS: a
pine rising 1.3 % of its 27.8 m, 0.63 of a 0.57 m cell, which a rule in shares of the
height, 1.5 %, merged away)..."""
PROMINENCE_REACH = 0.3
"""... where that top stands within this share of its height (a tall tree beside a lower one
of its own; farther, a gap lies between them)."""
MIN_CROWN_SHARE = 0.3
"""A top whose crown covers less than this share of the median crown is no plant (module step
3); on the airborne farms, 3 of 450 plants' crowns and half the false tops were smaller."""
APEX_MIN_RETURNS = 12
"""A crown's apex is fitted (``crown_apexes``) from this many returns or more (a quadratic
surface has 6 unknowns); fewer keep the centroid."""
APEX_REACH = 0.5
"""... and kept where it lies within this share of the crown's equivalent radius (the radius
of a disc of its area) from the centroid: farther, the surface is a flank, not a dome."""
APEX_ROUNDNESS = 0.1
"""... and along both axes of the dome where the flatter curves at least this share of the
steeper; else along the steeper alone (a hedge's crowns are flat along the row: there the
centroid of the returns stays)."""
APEX_CAP = 0.3
"""The apex is fitted to the crown's surface above this share of the way from its lowest cell
to its top: its flanks low down are where neighbours and the understory bend it (MixedConifer:
F1 0.860 at 0.3 and 0.5, as with the centroid; fitting the whole crown gave 0.843, and the ALS
and UAS trees of ``spanner/`` agreed less, 0.83 against 0.89; the airborne farms' positions
alike at 0 and 0.3, worse at 0.5)."""
CAP_WEIGHT_FLOOR = 1e-3
"""Weight (m) of a return right at the cut, so a crown of one return still has a centre."""
EDGE_DISTANCE = 1.0
"""A tree top within this (m) of the cloud footprint's edge is flagged ``at_edge``."""
DENSITY_CELL = 2.0
"""Cell (m) over which the return density is counted (the cloud's footprint, not its box)."""
MAX_WINDOW = 12.0
"""Largest local-maximum window diameter (m): the crowns of the tallest conifers."""
WINDOW_STEP_PX = 0.5
"""Window radii are rounded to this many cells, so a few maximum filters cover all heights."""
TRUNK_LOW = 0.3
"""Lowest height (m) of the trunk test: above grass and litter."""
TRUNK_SHARE = 0.3
"""The trunk test looks from ``TRUNK_LOW`` up to this share of each tree's height: under the
crowns of forest trees, the stems of orchard trees (their crowns start at a third or so)."""
TRUNK_SLICES = 10
"""The trunk test's band is cut into this many slices ..."""
TRUNK_SLICE_MIN = 0.1
"""... of at least this height (m): a voxelised map has a point every 5 cm or so of a stem."""
TRUNK_CONTINUITY = 0.7
"""A column is a trunk when this share of its band's slices hold returns."""
TEST_SCALE = (0.5, 2.0, (3.0, 0.1))
"""``auto``'s tests first look at the forest scale: CHM cells (m), lowest tree (m) and window
(a + b * h, m) of lidR's conifer example, where its trunk test was made."""
TEST_MIN_TOPS = 10
"""Fewer tops than this at the forest scale are a low farm's few tallest plants or posts: the
tests look at the cloud's own scale."""
TRUNK_CELL = 0.5
"""Side (m) of the trunk test's columns (or the CHM's cell if coarser): a trunk seen from one
side with the returns about it, not split among the cells of a fine CHM."""
TRUNK_REACH = 1.0
"""A tree top has a stem when a trunk column stands within this (m), or a quarter of its
window if that is more (trees lean)."""


class CHM(NamedTuple):
    grid: Grid
    z: F64
    """(ny, nx) canopy height (m above ground), empty cells filled; 0 on open ground."""
    raw: F64
    """(ny, nx) highest return per cell (NaN where none)."""
    smooth: F64
    """(ny, nx) ``z`` smoothed over about a return's spacing: where the tops are looked for."""


class Scale(NamedTuple):
    """The canopy path's scales, given (``DetectParams``) or found from the cloud."""

    res: float
    """CHM cell (m)."""
    min_tree_height: float
    """Tops lower than this are no plants (m)."""
    window: tuple[float, float]
    """Local-maximum window: diameter a + b * h (m) at canopy height h ..."""
    window_min: float
    """... and at least this (m; from the tops' spacing, 0 where ``DetectParams`` sets the
    window)."""
    canopy_height: float
    """The canopy's height (m; ``CANOPY_QUANTILE``), 0 where nothing stands above ``min_height``."""
    spacing: float | None
    """Median distance between neighbouring tree tops (m), None where not found."""

    def record(self) -> dict[str, Any]:
        return {"chm_resolution": round(self.res, 4), "min_tree_height": round(self.min_tree_height, 3),
                "window": [round(self.window[0], 3), round(self.window[1], 3)],
                "window_min": round(self.window_min, 3),
                "canopy_height": round(self.canopy_height, 3),
                "top_spacing": None if self.spacing is None else round(self.spacing, 3)}


class Tops(NamedTuple):
    pix: F64
    """(k, 2) pixel positions (iy, ix) of the tree tops (sub-cell: a flat top's middle)."""
    height: F64
    """(k,) CHM height of each top (m)."""
    window: F64
    """(k,) window diameter at each top (m)."""


class Visibility(NamedTuple):
    tops: int
    with_stem: int
    share: float
    stats: dict[str, Any]
    top_xy: F64 = np.zeros((0, 2))
    """(k, 2) the tested tops (local frame), for ``tops_with_stems``."""
    reach: F64 = np.zeros(0)
    """(k,) how near a trunk or stem must stand to each top (m)."""


def point_density(xy: F64) -> float:
    """Returns per m² of the cloud's footprint (cells of ``DENSITY_CELL`` holding a return)."""
    if len(xy) == 0:
        return 0.0
    ij = np.floor((xy - xy.min(axis=0)) / DENSITY_CELL).astype(np.int64)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    area = np.count_nonzero(np.bincount(key)) * DENSITY_CELL ** 2
    return len(xy) / max(area, 1e-9)


def cell_size(xy: F64) -> float:
    """The cloud's point spacing (m): one return per cell of this side."""
    density = point_density(xy)
    return 1.0 / math.sqrt(density) if density > 0 else CELL_RANGE[1]


def canopy_height_model(xy: F64, h: F64, res: float) -> CHM:
    """CHM of (n, 2) points with heights (n,) above ground, cells of ``res`` (module step 1)."""
    from scipy import ndimage as ndi

    grid = Grid.around(xy, res, pad=2)
    raw = grid.maximum(xy, h)
    seen = np.isfinite(raw)
    dist, (iy, ix) = ndi.distance_transform_edt(~seen, return_indices=True)
    near = np.maximum(raw[iy, ix], 0.0)
    z = np.where(dist * res <= FILL_DISTANCE * max(res, 1.0 / math.sqrt(max(point_density(xy), 1e-9))), near, 0.0)
    side = closing_cells(xy, res)
    z = np.maximum(z, ndi.grey_closing(z, size=(side, side), mode="nearest"))
    smooth = ndi.gaussian_filter(z, SMOOTH_SPACINGS / math.sqrt(max(point_density(xy), 1e-9)) / res)
    return CHM(grid, z, raw, smooth)


def closing_cells(xy: F64, res: float) -> int:
    """Side (odd, cells) of the CHM's closing: about ``CLOSING_RETURNS`` returns at the cloud's
    density (returns per m² of its footprint)."""
    side = math.ceil(math.sqrt(CLOSING_RETURNS / max(point_density(xy), 1e-9)) / res)
    return max(3, side | 1)


def _disk(radius_px: float) -> npt.NDArray[np.bool_]:
    k = math.ceil(radius_px)
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    return np.asarray(xx * xx + yy * yy <= radius_px * radius_px + 1e-9)


def _maxima(z: F64, radius_px: F64, tall: npt.NDArray[np.bool_]) -> Tops:
    """Cells of ``tall`` that are the highest within their own window radius (cells, (ny, nx)),
    one top per flat group of such cells (its middle, its height)."""
    from scipy import ndimage as ndi

    rq = np.maximum(np.round(radius_px / WINDOW_STEP_PX) * WINDOW_STEP_PX, 1.0)
    is_max = np.zeros(z.shape, dtype=bool)
    for r in np.unique(rq[tall]):  # one maximum filter per window size, not per cell
        sel = tall & (rq == r)
        is_max |= sel & (z >= ndi.maximum_filter(z, footprint=_disk(float(r)), mode="nearest"))
    lab, n = ndi.label(is_max, structure=np.ones((3, 3)))
    if n == 0:
        return Tops(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    idx = np.arange(1, n + 1)
    pix = np.asarray(ndi.center_of_mass(is_max, lab, idx), dtype=np.float64).reshape(-1, 2)
    height = np.asarray(ndi.maximum(z, lab, idx), dtype=np.float64).reshape(-1)
    return Tops(pix, height, np.zeros(n))


def _median_neighbour(pix: F64, res: float) -> float:
    from scipy.spatial import cKDTree

    d, _ = cKDTree(pix).query(pix, k=2)
    return float(np.median(d[:, 1])) * res


def top_spacing(chm: CHM, min_tree_height: float) -> float | None:
    """Median distance (m) from each tree top to the nearest other, with tops in a window of
    radius ``SPACING_RADIUS`` times that distance: from a window of ``SPACING_START_PX`` cells,
    the window and the spacing are updated together until the window stays (the smallest
    scale at which a crown's bumps are one top and neighbouring plants are two)."""
    tall = chm.smooth >= min_tree_height
    res = chm.grid.res
    r_px = SPACING_START_PX
    spacing = None
    floor_px = 0.5 * WINDOW_HEIGHT_SHARE * chm.smooth / res
    for _ in range(SPACING_ITERATIONS):
        tops = _maxima(chm.smooth, np.maximum(r_px, floor_px), tall)
        if len(tops.height) < MIN_TOPS_SPACING:
            return spacing
        spacing = _median_neighbour(tops.pix, res)
        nxt = SPACING_RADIUS * spacing / res
        if abs(nxt - r_px) < WINDOW_STEP_PX:
            break
        r_px = nxt
    return spacing


def canopy_scale(xy: F64, h: F64, p: DetectParams) -> tuple[CHM, Scale]:
    """The CHM and the scales of the canopy path: each one ``p`` gives, else from the cloud
    (the cell from its point spacing, the lowest tree from the canopy's height, the window
    from the spacing of the tree tops)."""
    veg = h[h > p.min_height]
    canopy = float(np.percentile(veg, CANOPY_QUANTILE)) if len(veg) else 0.0
    res = (p.chm_resolution if p.chm_resolution is not None
           else float(np.clip(max(cell_size(xy), canopy / CELLS_PER_HEIGHT), *CELL_RANGE)))
    chm = canopy_height_model(xy, h, res)
    hmin = (p.min_tree_height if p.min_tree_height is not None
            else max(min(TREE_HEIGHT_CAP, TREE_SHARE * canopy), p.min_height))
    if p.window is not None:
        return chm, Scale(res, hmin, p.window, 0.0, canopy, None)
    spacing = top_spacing(chm, hmin)
    window = (CANOPY_WINDOW * canopy, HEIGHT_WINDOW)
    wmin = 0.0 if spacing is None else 2 * SPACING_RADIUS * spacing
    return chm, Scale(res, hmin, window, wmin, canopy, spacing)


def tree_tops(chm: CHM, scale: Scale) -> Tops:
    """Local maxima of the CHM in a window that grows with the height (module step 2)."""
    from scipy import ndimage as ndi

    z, res = chm.smooth, chm.grid.res
    a, b = scale.window
    ws = np.minimum(np.maximum(a + b * z, scale.window_min), MAX_WINDOW)
    tops = _maxima(z, ws / (2 * res), z >= scale.min_tree_height)
    if len(tops.height) == 0:
        return tops
    window = np.minimum(np.maximum(a + b * tops.height, scale.window_min), MAX_WINDOW)
    # the height: the highest return of the CHM within a few cells (the smoothed top is lower)
    iy, ix = np.rint(tops.pix).astype(np.int64).T
    high = ndi.maximum_filter(chm.z, footprint=_disk(TOP_REACH_PX), mode="nearest")
    return Tops(tops.pix, high[iy, ix], window)


def canopy_tops(chm: CHM, scale: Scale, p: DetectParams) -> tuple[Tops, I32]:
    """The tree tops and their crowns (module steps 2 and 3), tops without prominence merged
    into their neighbour's crown, small crowns dropped."""
    tops = tree_tops(chm, scale)
    if len(tops.height) == 0:
        return tops, np.zeros(chm.z.shape, np.int32)
    tops, lab = merge_flat(chm, tops, crowns(chm, tops, p), p)
    return prune_small(chm, tops, lab, p)


def _pair_saddles(z: F64, lab: I32) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64]:
    """Each pair of touching crowns (a < b, labels) and its saddle: the highest cell where they
    meet (the lower of the two cells on either side)."""
    a_all, b_all, z_all = [], [], []
    for a, b, za, zb in ((lab[1:], lab[:-1], z[1:], z[:-1]), (lab[:, 1:], lab[:, :-1], z[:, 1:], z[:, :-1])):
        meet = (a != b) & (a > 0) & (b > 0)
        a_all.append(np.minimum(a[meet], b[meet]))
        b_all.append(np.maximum(a[meet], b[meet]))
        z_all.append(np.minimum(za[meet], zb[meet]))
    a, b, zz = (np.concatenate(x) for x in (a_all, b_all, z_all))
    if len(a) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    key = a.astype(np.int64) * (int(lab.max()) + 1) + b
    pairs, inv = np.unique(key, return_inverse=True)
    saddle = np.full(len(pairs), -np.inf)
    np.maximum.at(saddle, inv, zz)
    return pairs // (int(lab.max()) + 1), pairs % (int(lab.max()) + 1), saddle


def merge_flat(chm: CHM, tops: Tops, lab: I32, p: DetectParams) -> tuple[Tops, I32]:
    """Drop the tops that do not rise ``PROMINENCE`` cells above the saddle to a higher
    neighbouring top within ``PROMINENCE_REACH`` of their height of it: bumps of one flat crown
    (topographic prominence), and share the crowns again. A window from the tops' spacing
    cannot tell them where a plant stands alone: its own bumps are the only spacing there is
    (one plant 1.4 m tall, seen from a drone or from one side: five tops 0.2-0.28 m apart,
    rising 0-1.2 cm over their saddles)."""
    from scipy import ndimage as ndi

    k = len(tops.height)
    if k < 2 or PROMINENCE <= 0:
        return tops, lab
    z = chm.smooth
    peak = np.asarray(ndi.maximum(z, lab, np.arange(1, k + 1)), dtype=np.float64).reshape(-1)
    a, b, saddle = _pair_saddles(z, lab)
    xy = chm.grid.centers(tops.pix[:, 0], tops.pix[:, 1])
    flat = np.zeros(k, dtype=bool)
    for lo, hi in ((a, b), (b, a)):  # lo: the lower top of the pair (labels 1..k)
        lower = peak[lo - 1] <= peak[hi - 1]
        tie = (peak[lo - 1] == peak[hi - 1]) & (lo > hi)  # of two equal tops one stays
        rise = peak[lo - 1] - saddle
        near = np.hypot(*(xy[lo - 1] - xy[hi - 1]).T) <= PROMINENCE_REACH * peak[lo - 1]
        m = lower & ~tie & near & (rise < PROMINENCE * chm.grid.res)
        flat[lo[m] - 1] = True
    if not flat.any():
        return tops, lab
    kept = Tops(tops.pix[~flat], tops.height[~flat], tops.window[~flat])
    return kept, crowns(chm, kept, p)


def at_edge(chm: CHM, tops: Tops) -> npt.NDArray[np.bool_]:
    """(k,) tops within ``EDGE_DISTANCE`` of where the cloud's footprint ends: maybe crowns cut
    by the map's edge, their apex outside (the top found is where the data stops rising)."""
    from scipy import ndimage as ndi

    seen = np.isfinite(chm.raw)
    foot = ndi.binary_fill_holes(ndi.binary_closing(seen, structure=np.ones((5, 5), bool)) | seen)
    dist = ndi.distance_transform_edt(foot) * chm.grid.res
    iy, ix = np.rint(tops.pix).astype(np.int64).T
    return np.asarray(dist[iy, ix] <= EDGE_DISTANCE)


def crowns(chm: CHM, tops: Tops, p: DetectParams) -> I32:
    """(ny, nx) crown of each cell, 1..k in the order of ``tops`` (0: none; module step 3)."""
    from skimage.segmentation import watershed

    z = chm.smooth
    markers = np.zeros(z.shape, dtype=np.int32)
    iy, ix = np.rint(tops.pix).astype(np.int64).T
    markers[iy, ix] = np.arange(1, len(tops.height) + 1, dtype=np.int32)
    lab = np.asarray(watershed(-z, markers, mask=z > p.min_height), dtype=np.int32)
    top_h = np.r_[0.0, tops.height]
    lab[z < p.crown_ratio * top_h[lab]] = 0
    lab[iy, ix] = markers[iy, ix]  # a top is always its own crown's
    return lab


def _saddles(z: F64, lab: I32, k: int) -> F64:
    """(k,) highest cell of each crown where it touches another crown (0: touches none)."""
    out = np.zeros(k + 1)
    a, b, saddle = _pair_saddles(z, lab)
    np.maximum.at(out, a, saddle)
    np.maximum.at(out, b, saddle)
    return out[1:]


def prune_small(chm: CHM, tops: Tops, lab: I32, p: DetectParams) -> tuple[Tops, I32]:
    """Drop the tops whose crown covers less than ``MIN_CROWN_SHARE`` of the median crown (a
    fence's rail, a post or a wall seen by a few returns, a bump on a neighbour's flank: the
    plants of one field are alike), and share the crowns again."""
    k = len(tops.height)
    if k < MIN_TOPS_SPACING or MIN_CROWN_SHARE <= 0:
        return tops, lab
    area = np.bincount(lab.ravel(), minlength=k + 1)[1:]
    keep = area >= MIN_CROWN_SHARE * np.median(area)
    if keep.all():
        return tops, lab
    kept = Tops(tops.pix[keep], tops.height[keep], tops.window[keep])
    return kept, crowns(chm, kept, p)


def crown_centres(chm: CHM, tops: Tops, lab: I32, xy: F64, h: F64) -> F64:
    """(k, 2) local xy of each crown's centre: the centroid of its returns above its cut (the
    higher of its highest cell where another crown meets it and ``CAP_SHARE`` of the way from
    its lowest cell to its top), weighted by their height above the cut; the top where no
    return is above it."""
    from scipy import ndimage as ndi

    grid, z = chm.grid, chm.z
    k = len(tops.height)
    top_xy = grid.centers(tops.pix[:, 0], tops.pix[:, 1])
    floor = np.asarray(ndi.minimum(z, lab, np.arange(1, k + 1)), dtype=np.float64).reshape(-1)
    cut = np.maximum(_saddles(z, lab, k), floor + CAP_SHARE * (tops.height - floor))
    iy, ix = grid.index(xy)
    pl = lab[iy, ix]
    sel = pl > 0
    sel[sel] = h[sel] >= cut[pl[sel] - 1]
    q, pxy = pl[sel], xy[sel]
    w = h[sel] - cut[q - 1] + CAP_WEIGHT_FLOOR
    s = np.bincount(q, w, minlength=k + 1)[1:]
    c = np.column_stack([np.bincount(q, w * pxy[:, 0], minlength=k + 1)[1:],
                         np.bincount(q, w * pxy[:, 1], minlength=k + 1)[1:]]) / np.maximum(s, 1e-12)[:, None]
    return np.where((s > 0)[:, None], c, top_xy)


def crown_apexes(chm: CHM, lab: I32, xyz: F64, h: F64, start: F64, reach: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
    """(k, 2) local xy of each crown's apex, the stationary point of a quadratic surface
    ``z = a + b x + c y + d x² + e xy + f y²`` fitted (least squares) to the elevation ``z`` of
    its surface, the highest return of each CHM cell, above ``APEX_CAP`` of its height range
    (a return through a gap to the ground is no crown), and (k,) whether the fit was kept: at
    least ``APEX_MIN_RETURNS`` cells, a
    dome (the surface curves down both ways, the flatter way at least ``APEX_ROUNDNESS`` as much
    as the other) and its apex within ``reach`` (k,) of ``start`` (k, 2); elsewhere ``start``.

    The elevation, not the height above ground: a tree grows upright, and on a slope its height
    above the ground peaks downhill of its stem (by the slope over twice the crown's curvature,
    0.1 m for a 3 m crown on 10°). A surface fit, not a centroid: it does not depend on where
    the neighbours' crowns cut this one, nor on how evenly the returns fell on it. All crowns
    at once: each crown's normal equations are sums of monomials of its returns
    (``np.bincount``), solved as one stack."""
    from scipy import ndimage as ndi

    k = len(start)
    idx = np.arange(1, k + 1)
    low = np.asarray(ndi.minimum(chm.z, lab, idx), dtype=np.float64).reshape(-1)
    high = np.asarray(ndi.maximum(chm.z, lab, idx), dtype=np.float64).reshape(-1)
    floor = np.r_[np.inf, low + APEX_CAP * (high - low)]
    # the crown's surface: the highest return of each cell (a scan from below or the side also
    # sees into and under the crown)
    cell = chm.grid.flat(xyz[:, :2])
    order = np.lexsort((xyz[:, 2], cell))
    last = np.r_[cell[order][1:] != cell[order][:-1], True]
    top = order[last]
    iy, ix = np.divmod(cell[top], chm.grid.nx)
    q = lab[iy, ix]
    sel = (q > 0) & (h[top] >= floor[q])
    top, q = top[sel], q[sel]
    z = xyz[top, 2]
    x = xyz[top, 0] - start[q - 1, 0]
    y = xyz[top, 1] - start[q - 1, 1]
    # monomials x^i y^j (i + j <= 4) summed per crown: the normal matrix of [1, x, y, x², xy, y²]
    powers = [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    sums: dict[tuple[int, int], F64] = {}
    for a in powers:
        for b in powers:
            key = (a[0] + b[0], a[1] + b[1])
            if key not in sums:
                sums[key] = np.bincount(q, x ** key[0] * y ** key[1], minlength=k + 1)[1:].astype(np.float64)
    m = np.empty((k, 6, 6))
    for i, a in enumerate(powers):
        for j, b in enumerate(powers):
            m[:, i, j] = sums[(a[0] + b[0], a[1] + b[1])]
    rhs = np.column_stack([np.bincount(q, z * x ** a[0] * y ** a[1], minlength=k + 1)[1:] for a in powers])
    coef = np.einsum("kij,kj->ki", np.linalg.pinv(m), rhs)
    d, e, f = coef[:, 3], coef[:, 4], coef[:, 5]
    # the Hessian [[2d, e], [e, 2f]]: eigenvalues (d + f) -+ sqrt((d - f)² + e²), the flatter one's
    # axis at 0.5 atan2(e, d - f)
    spread = np.hypot(d - f, e)
    steep, flat = d + f - spread, d + f + spread
    th = 0.5 * np.arctan2(e, d - f)
    u_flat = np.column_stack([np.cos(th), np.sin(th)])
    u_steep = np.column_stack([-np.sin(th), np.cos(th)])
    g = coef[:, 1:3]
    curved = (steep < 0) & (sums[(0, 0)] >= APEX_MIN_RETURNS)
    round_ = curved & (flat < 0) & (flat <= APEX_ROUNDNESS * steep)
    # the stationary point along each axis; along a flat one (a hedge's row) the centroid stays
    t_steep = np.where(curved, -np.einsum("ki,ki->k", g, u_steep) / np.where(curved, steep, 1.0), 0.0)
    t_flat = np.where(round_, -np.einsum("ki,ki->k", g, u_flat) / np.where(round_, flat, 1.0), 0.0)
    shift = t_steep[:, None] * u_steep + t_flat[:, None] * u_flat
    ok = curved & (np.hypot(shift[:, 0], shift[:, 1]) <= reach)
    return start + np.where(ok[:, None], shift, 0.0), ok


def detect_canopy(scene: Scene, p: DetectParams, stats: dict[str, Any]) -> MethodResult:
    """Trees from the canopy height model (the module's steps 1-4)."""
    from scipy import ndimage as ndi

    t = time.perf_counter()
    xy, h, origin = scene.xyz[:, :2], scene.h, scene.origin
    chm, scale = canopy_scale(xy, h, p)
    stats["canopy"] = scale.record()
    t = timed(stats, "canopy height model", t)
    tops, lab = canopy_tops(chm, scale, p)
    stats["tree_tops"] = len(tops.height)
    grid = chm.grid
    meta = {"chm_resolution": scale.res, "min_tree_height": scale.min_tree_height, "window": list(scale.window)}
    if len(tops.height) == 0:
        return MethodResult([], grid, np.zeros(grid.shape, np.int32), meta, chm.z)
    t = timed(stats, "tops + crowns", t)

    k = len(tops.height)
    idx = np.arange(1, k + 1)
    centre = crown_centres(chm, tops, lab, xy, h)
    area = np.bincount(lab.ravel(), minlength=k + 1)[1:] * grid.res ** 2
    if APEX_REACH > 0:
        centre, fitted = crown_apexes(chm, lab, scene.xyz, h, centre, APEX_REACH * np.sqrt(area / math.pi))
        stats["crown_apexes_fitted"] = int(fitted.sum())
    # the tree top: the crown's highest cell (where the smoothed CHM peaks, a sharp apex can be a
    # cell or two off)
    top_pix = np.asarray(ndi.maximum_position(chm.z, lab, idx), dtype=np.float64).reshape(-1, 2)
    top_xy = grid.centers(top_pix[:, 0], top_pix[:, 1])
    yaw = p.yaw if p.yaw is not None else dominant_direction(centre)
    cu, su = math.cos(yaw), math.sin(yaw)
    cy, cx = np.nonzero(lab)
    cl = lab[cy, cx]
    cxy = grid.centers(cy, cx)
    u = cxy[:, 0] * cu + cxy[:, 1] * su
    v = -cxy[:, 0] * su + cxy[:, 1] * cu
    half = 0.5 * grid.res
    umin = np.asarray(ndi.minimum(u, cl, idx)) - half
    umax = np.asarray(ndi.maximum(u, cl, idx)) + half
    vmin = np.asarray(ndi.minimum(v, cl, idx)) - half
    vmax = np.asarray(ndi.maximum(v, cl, idx)) + half
    iy, ix = grid.index(xy)
    pl = lab[iy, ix]
    points = np.bincount(pl[(pl > 0) & (h > p.min_height)], minlength=k + 1)[1:]
    bu, bv = 0.5 * (umin + umax), 0.5 * (vmin + vmax)
    box_c = np.column_stack([bu * cu - bv * su, bu * su + bv * cu])
    gz = scene.terrain.height(centre)
    edge = at_edge(chm, tops)
    score = np.clip(area / (0.25 * math.pi * tops.window ** 2), 0.0, 1.0)
    yaw_n = math.atan2(math.sin(yaw), math.cos(yaw))
    out: list[Instance] = []
    for i in range(k):  # loop over trees
        c = centre[i] + origin[:2]
        out.append(Instance(
            id=i, center=(float(c[0]), float(c[1]), float(gz[i] + origin[2])),
            size=(float(umax[i] - umin[i]), float(vmax[i] - vmin[i]), float(tops.height[i])),
            yaw=yaw_n, height=float(tops.height[i]), score=round(float(score[i]), 4),
            extra={"box_center": [float(box_c[i, 0] + origin[0]), float(box_c[i, 1] + origin[1])],
                   "top": [float(top_xy[i, 0] + origin[0]), float(top_xy[i, 1] + origin[1])],
                   "stem_visible": False, "points": int(points[i]),
                   "crown_area": round(float(area[i]), 3), "at_edge": bool(edge[i])}))
    stats["tops_at_edge"] = int(edge.sum())
    timed(stats, "crown instances", t)
    return MethodResult(out, grid, lab, meta, chm.z)


def test_tops(scene: Scene, p: DetectParams) -> tuple[CHM, Tops, dict[str, Any]]:
    """The tree tops ``auto``'s tests look at: at the forest scale (``TEST_SCALE``) where that
    finds ``TEST_MIN_TOPS`` or more (a ground scan's CHM is the underside of the crowns, rims and holes, on which the
    farm scale finds many tops per crown), else at the cloud's own scale (low plants)."""
    xy, h = scene.xyz[:, :2], scene.h
    if p.chm_resolution is None and p.min_tree_height is None and p.window is None:
        res, hmin, window = TEST_SCALE
        chm = canopy_height_model(xy, h, res)
        scale = Scale(res, hmin, window, 0.0, 0.0, None)
        tops, _ = canopy_tops(chm, scale, p)
        if len(tops.height) >= TEST_MIN_TOPS:
            return chm, tops, {"test_scale": "forest", **scale.record()}
    chm, scale = canopy_scale(xy, h, p)
    tops, _ = canopy_tops(chm, scale, p)
    return chm, tops, {"test_scale": "cloud", **scale.record()}


def stem_visibility(scene: Scene, p: DetectParams) -> Visibility:
    """How many of the canopy's tree tops stand over a trunk (see the module): a CHM cell
    within reach of the top whose returns fill most slices from ``TRUNK_LOW`` up to
    ``TRUNK_SHARE`` of the top's height (a post counts: it is no canopy-only scan either)."""
    from scipy.spatial import cKDTree

    xy, h = scene.xyz[:, :2], scene.h
    chm, tops, rec = test_tops(scene, p)
    k = len(tops.height)
    stats: dict[str, Any] = {"tree_tops": k, **rec}
    if k == 0:
        return Visibility(0, 0, 0.0, stats)
    top_xy = chm.grid.centers(tops.pix[:, 0], tops.pix[:, 1])
    reach = np.maximum(TRUNK_REACH, 0.25 * tops.window)
    hi = np.maximum(TRUNK_SHARE * tops.height, TRUNK_LOW + 2 * TRUNK_SLICE_MIN)
    step = np.maximum((hi - TRUNK_LOW) / TRUNK_SLICES, TRUNK_SLICE_MIN)
    n_sl = np.ceil((hi - TRUNK_LOW) / step - 1e-9).astype(np.int64)
    band = np.flatnonzero((h >= TRUNK_LOW) & (h < hi.max()))
    d, j = cKDTree(top_xy).query(xy[band], distance_upper_bound=float(reach.max()))
    ok = np.isfinite(d)
    band, d, j = band[ok], d[ok], j[ok]
    ok = (d <= reach[j]) & (h[band] < hi[j])
    band, j = band[ok], j[ok]
    sl = ((h[band] - TRUNK_LOW) / step[j]).astype(np.int64)
    cols = Grid.around(xy, max(TRUNK_CELL, chm.grid.res), pad=0)
    ncell = cols.nx * cols.ny
    tc = j.astype(np.int64) * ncell + cols.flat(xy[band])  # (top, column)
    key = np.unique(tc * int(n_sl.max()) + sl)
    pair, filled = np.unique(key // int(n_sl.max()), return_counts=True)
    owner = pair // ncell
    trunk = filled >= TRUNK_CONTINUITY * n_sl[owner]
    seen = np.bincount(owner[trunk], minlength=k) > 0
    share = float(seen.mean())
    stats["trunk_columns"] = int(trunk.sum())
    stats["stem_share"] = round(share, 3)
    return Visibility(k, int(seen.sum()), share, stats, top_xy, reach)


def tops_with_stems(vis: Visibility, stems: F64 | None) -> float:
    """Share of ``stem_visibility``'s tree tops with one of (k, 2) stems (local frame) within reach."""
    from scipy.spatial import cKDTree

    if len(vis.top_xy) == 0:
        return 1.0
    if stems is None or len(stems) == 0:
        return 0.0
    d, _ = cKDTree(stems).query(vis.top_xy)
    return float(np.mean(d <= vis.reach))
