"""The canopy path of ``pheno detect``: trees from a canopy height model, for clouds in which the
stems are not seen (airborne and drone LiDAR, a ground scan that misses the stems).

1. Canopy height model (CHM): the highest return per cell above the ground
   (``chm_resolution``); cells without a return and pits (a return that went deep into a crown)
   are closed by a grey closing whose window holds a few returns (3 x 3 cells or more for a
   sparse scan), so a crown seen by a sparse scan is one surface.
2. Tree tops: a local-maximum filter whose circular window grows with the canopy height,
   diameter a + b * h (``window``; lidR's ``lmf(ws = f(h))``); tops lower than
   ``min_tree_height`` are not trees. A flat top (equal cells) is one top at its middle.
3. Crowns: marker-controlled watershed of the inverted CHM (skimage) from the tops, masked to
   the canopy above ``min_height``; a cell lower than ``crown_ratio`` times its crown's top stays
   out (gaps, understory; Dalponte and Coomes 2016).
4. Instances: the centre at the tree top, where a conifer's stem stands and where the peers
   (lidR, forestry plot lists) put a tree; a crown's centroid moves whenever a neighbour cuts
   into the crown or the map's edge crops it. The box is the crown's extent (along the plant
   layout's direction), the height the CHM's top, the ground z the terrain under the top, the
   score how fully the crown fills its window; ``at_edge`` marks a top at the edge of the
   cloud's footprint (a crown the map's edge may cut, its true apex outside).

``stem_visibility`` is ``auto``'s test: the share of the tree tops that stand over a column of
returns running up from near the ground under the crown (a trunk): ground scans see nearly all
of them, airborne scans few.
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
"""A column (a CHM cell) is a trunk when this share of its band's slices hold returns."""
TRUNK_REACH = 1.0
"""A tree top has a stem when a trunk column stands within this (m), or a quarter of its
window if that is more (trees lean)."""


class CHM(NamedTuple):
    grid: Grid
    z: F64
    """(ny, nx) canopy height (m above ground), gaps and pits closed; 0 on open ground."""
    raw: F64
    """(ny, nx) highest return per cell (NaN where none)."""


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


def canopy_height_model(xy: F64, h: F64, res: float) -> CHM:
    """CHM of (n, 2) points with heights (n,) above ground, cells of ``res`` (module step 1)."""
    from scipy import ndimage as ndi

    grid = Grid.around(xy, res, pad=2)
    raw = grid.maximum(xy, h)
    z = np.where(np.isfinite(raw), np.maximum(raw, 0.0), 0.0)
    side = closing_cells(xy, res)
    closed = ndi.grey_closing(z, size=(side, side), mode="nearest")
    return CHM(grid, np.maximum(z, closed), raw)


def closing_cells(xy: F64, res: float) -> int:
    """Side (odd, cells) of the CHM's closing: about ``CLOSING_RETURNS`` returns at the cloud's
    density (returns per m² of its footprint)."""
    ij = np.floor((xy - xy.min(axis=0)) / DENSITY_CELL).astype(np.int64)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    area = np.count_nonzero(np.bincount(key)) * DENSITY_CELL ** 2
    density = len(xy) / max(area, 1e-9)
    side = math.ceil(math.sqrt(CLOSING_RETURNS / density) / res)
    return max(3, side | 1)


def _disk(radius_px: float) -> npt.NDArray[np.bool_]:
    k = math.ceil(radius_px)
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    return np.asarray(xx * xx + yy * yy <= radius_px * radius_px + 1e-9)


def tree_tops(chm: CHM, p: DetectParams) -> Tops:
    """Local maxima of the CHM in a window that grows with the height (module step 2)."""
    from scipy import ndimage as ndi

    z, res = chm.z, chm.grid.res
    a, b = p.window
    tall = z >= p.min_tree_height
    ws = np.minimum(a + b * z, MAX_WINDOW)
    rq = np.maximum(np.round(ws / (2 * res) / WINDOW_STEP_PX) * WINDOW_STEP_PX, 1.0)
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
    return Tops(pix, height, np.minimum(a + b * height, MAX_WINDOW))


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

    z = chm.z
    markers = np.zeros(z.shape, dtype=np.int32)
    iy, ix = np.rint(tops.pix).astype(np.int64).T
    markers[iy, ix] = np.arange(1, len(tops.height) + 1, dtype=np.int32)
    lab = np.asarray(watershed(-z, markers, mask=z > p.min_height), dtype=np.int32)
    top_h = np.r_[0.0, tops.height]
    lab[z < p.crown_ratio * top_h[lab]] = 0
    lab[iy, ix] = markers[iy, ix]  # a top is always its own crown's
    return lab


def detect_canopy(scene: Scene, p: DetectParams, stats: dict[str, Any]) -> MethodResult:
    """Trees from the canopy height model (the module's steps 1-4)."""
    from scipy import ndimage as ndi

    t = time.perf_counter()
    xy, h, origin = scene.xyz[:, :2], scene.h, scene.origin
    chm = canopy_height_model(xy, h, p.chm_resolution)
    t = timed(stats, "canopy height model", t)
    tops = tree_tops(chm, p)
    stats["tree_tops"] = len(tops.height)
    grid = chm.grid
    if len(tops.height) == 0:
        return MethodResult([], grid, np.zeros(grid.shape, np.int32),
                            {"chm_resolution": p.chm_resolution}, chm.z)
    lab = crowns(chm, tops, p)
    t = timed(stats, "tops + crowns", t)

    k = len(tops.height)
    idx = np.arange(1, k + 1)
    top_xy = grid.centers(tops.pix[:, 0], tops.pix[:, 1])
    yaw = p.yaw if p.yaw is not None else dominant_direction(top_xy)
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
    area = np.bincount(cl, minlength=k + 1)[1:] * grid.res ** 2
    iy, ix = grid.index(xy)
    pl = lab[iy, ix]
    points = np.bincount(pl[(pl > 0) & (h > p.min_height)], minlength=k + 1)[1:]
    bu, bv = 0.5 * (umin + umax), 0.5 * (vmin + vmax)
    box_c = np.column_stack([bu * cu - bv * su, bu * su + bv * cu])
    gz = scene.terrain.height(top_xy)
    edge = at_edge(chm, tops)
    score = np.clip(area / (0.25 * math.pi * tops.window ** 2), 0.0, 1.0)
    yaw_n = math.atan2(math.sin(yaw), math.cos(yaw))
    out: list[Instance] = []
    for i in range(k):  # loop over trees
        c = top_xy[i] + origin[:2]
        out.append(Instance(
            id=i, center=(float(c[0]), float(c[1]), float(gz[i] + origin[2])),
            size=(float(umax[i] - umin[i]), float(vmax[i] - vmin[i]), float(tops.height[i])),
            yaw=yaw_n, height=float(tops.height[i]), score=round(float(score[i]), 4),
            extra={"box_center": [float(box_c[i, 0] + origin[0]), float(box_c[i, 1] + origin[1])],
                   "stem_visible": False, "points": int(points[i]),
                   "crown_area": round(float(area[i]), 3), "at_edge": bool(edge[i])}))
    stats["tops_at_edge"] = int(edge.sum())
    timed(stats, "crown instances", t)
    return MethodResult(out, grid, lab, {"chm_resolution": p.chm_resolution,
                                         "window": list(p.window)}, chm.z)


def stem_visibility(scene: Scene, p: DetectParams) -> Visibility:
    """How many of the canopy's tree tops stand over a trunk (see the module): a CHM cell
    within reach of the top whose returns fill most slices from ``TRUNK_LOW`` up to
    ``TRUNK_SHARE`` of the top's height (a post counts: it is no canopy-only scan either)."""
    from scipy.spatial import cKDTree

    xy, h = scene.xyz[:, :2], scene.h
    chm = canopy_height_model(xy, h, p.chm_resolution)
    tops = tree_tops(chm, p)
    k = len(tops.height)
    stats: dict[str, Any] = {"tree_tops": k}
    if k == 0:
        return Visibility(0, 0, 0.0, stats)
    top_xy = chm.grid.centers(tops.pix[:, 0], tops.pix[:, 1])
    hi = np.maximum(TRUNK_SHARE * tops.height, TRUNK_LOW + 2 * TRUNK_SLICE_MIN)
    step = np.maximum((hi - TRUNK_LOW) / TRUNK_SLICES, TRUNK_SLICE_MIN)
    n_sl = np.ceil((hi - TRUNK_LOW) / step - 1e-9).astype(np.int64)
    reach = np.maximum(TRUNK_REACH, 0.25 * tops.window)
    band = np.flatnonzero((h >= TRUNK_LOW) & (h < hi.max()))
    d, j = cKDTree(top_xy).query(xy[band], distance_upper_bound=float(reach.max()))
    ok = np.isfinite(d)
    band, d, j = band[ok], d[ok], j[ok]
    ok = (d <= reach[j]) & (h[band] < hi[j])
    band, j = band[ok], j[ok]
    sl = ((h[band] - TRUNK_LOW) / step[j]).astype(np.int64)
    ncell = chm.grid.nx * chm.grid.ny
    tc = j.astype(np.int64) * ncell + chm.grid.flat(xy[band])  # (top, cell)
    key = np.unique(tc * int(n_sl.max()) + sl)
    pair, filled = np.unique(key // int(n_sl.max()), return_counts=True)
    owner = pair // ncell
    trunk = filled >= TRUNK_CONTINUITY * n_sl[owner]
    seen = np.bincount(owner[trunk], minlength=k) > 0
    share = float(seen.mean())
    stats["trunk_columns"] = int(trunk.sum())
    stats["stem_share"] = round(share, 3)
    return Visibility(k, int(seen.sum()), share, stats)


def tops_with_stems(scene: Scene, p: DetectParams, stems: F64 | None) -> float:
    """Share of the canopy's tree tops with one of (k, 2) stems (local frame) within reach."""
    from scipy.spatial import cKDTree

    chm = canopy_height_model(scene.xyz[:, :2], scene.h, p.chm_resolution)
    tops = tree_tops(chm, p)
    if len(tops.height) == 0:
        return 1.0
    if stems is None or len(stems) == 0:
        return 0.0
    d, _ = cKDTree(stems).query(chm.grid.centers(tops.pix[:, 0], tops.pix[:, 1]))
    return float(np.mean(d <= np.maximum(TRUNK_REACH, 0.25 * tops.window)))
