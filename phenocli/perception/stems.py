"""The stem path of ``pheno detect``: the classical BEV detector (paper III-A-1).

1. Points lower than ``min_height`` above the terrain are ground, grass and litter.
2. Stems: the height band where the vegetation's footprint is narrowest (trunks under crowns,
   pots under canopies) is found from the data, and the stem zone around it where the
   footprint stays under twice that; columns continuous from the ground to the zone's top
   (not bushes of the understory, which end inside it), thinned to ``min_spacing``, seed the
   plants, and the narrowest band's points give the stem position: the middle of the
   column's points, then, where the band's points around it form a trunk's ring (thin,
   hollow, upright), the centre of a robust circle fit (trunks wider than the search window,
   pines, are otherwise placed off-centre); the fitted diameter is kept as ``stem_diameter``.
   A stem stands free under its crown (``free_stems``); where few candidates do, the stems
   are hidden (bushes whose foliage reaches the ground), the candidates are columns of the
   foliage and only the crowns seed the plants.
3. The vegetation footprint (a BEV raster) is split by a watershed of its distance transform
   from those seeds, plus one seed per crown where no stem is seen (a footprint peak with a
   neck between it and every stem), so canopies that touch along a row part at their neck.
4. Each region's points give the oriented box (along the row direction estimated from the
   plant layout), the height (top minus ground under the centre) and a score. A region
   thinner than ``min_crown`` across is a plant only where it spreads along its longest
   side (up to ``leaf_span``) above a thin foot: a crop's stalk and leaves, not a post or
   a piece of fence or wall, which spreads from the ground up. Posts (too thin,
   or, standing in foliage, a bare pole: a thin section that goes on above the stem zone to a
   top with no crown above it, ``bare_posts``), grass (too low), stray returns (too few
   points), solid clutter (``box_like``: a crate, a platform's edge, or ``walled``: returns on
   one or two level walls, or one a metre long, a fence's panel), fences (far longer than tall,
   ``FENCE_ASPECT``) and, where most plants show a stem, stemless pieces of a touching
   neighbour's crown (small, ``FRAGMENT_SHARE``, or hanging in the air, ``FLOAT_SHARE``) are
   dropped.

Every step is vectorised over points; loops run over plants only.
"""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.io.instances import Instance
from phenocli.perception.bev import Grid, dominant_direction, footprint_markers, split_footprint
from phenocli.perception.detect import DetectParams, MethodResult, Scene, timed

__all__ = ["Circles", "Poles", "StemBands", "Stems", "bare_posts", "detect_stems", "fit_circles",
           "stem_band", "stem_bands"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

STEM_CORE_GROWTH = 1.3
"""The stem core grows around the narrowest slice while the footprint stays within 30 % of
it: stem points only (``stem_bands``)."""
STEM_ZONE_GROWTH = 2.0
"""The stem zone grows while the footprint stays under twice the narrowest: crowns, bushes
and grass at least double the footprint of the stems they stand among (``stem_bands``)."""
CROWN_SEED_SEPARATION = 1.5
"""A footprint peak farther from every stem than this many times its own radius is the crown
of another plant whose stem is hidden."""
PEAK_DISC_SLACK = 0.25
"""The stem candidates' peak window is the disc of the window's half-width plus this (cells):
a 3-cell window is a cross, a 5-cell one a disc of radius 2.25."""
STEM_LOW_SHARE = 0.25
"""A stem candidate's column must hold returns in this lowest share of it (from ``base``, or
where the map's returns begin, to the top of the stem band): a trunk, a stalk or a pot stands on
the ground, while the sides of a crown that reaches down into the band (a young tree among grown
ones, whose crown bases set the band) fill only its upper slices, enough for half the column's
cover."""
FREE_STEM_MARGIN = 0.05
"""A fitted trunk's thin section reaches this far (m) beyond its radius: range noise and
bark (``free_stems``)."""
FREE_STEM_MAX_CORE = 0.8
"""The thin section of ``free_stems`` is at most this share of the ring's outer radius, so
a ring is left to compare with."""
STEMS_SEEN_SHARE = 0.2
"""Where fewer than this share of the stem candidates stand free (``free_stems``), the stems
are hidden (bushes whose foliage reaches the ground) and the candidates are columns of the
foliage: the crowns seed the plants. Ground scans of trees, vines, pots and crops show
over a quarter of free stems, nurseries under a tenth."""
FOOTPRINT_SADDLE = 0.6
"""Where stems are seen, a crown with no stem is another plant only past a neck narrower than
this share of the smaller crown's half-width (``bev.footprint_markers``)."""
THIN_STEM_SPACING = 0.12
"""Two stems too thin for a trunk's ring (``_stems``) are two plants from this far apart (m):
row crops (maize, 0.15-0.25 m in the row) stand closer than ``min_spacing``, which is kept for
seeds on one trunk or pot (those have a ring, and meet at its centre)."""
FRAGMENT_SHARE = 0.1
"""Where at least half the plants (and ``FRAGMENT_MIN_STEMS``) show a stem, a region with no
stem and fewer returns than this share of the stemmed plants' median is a piece of a touching
neighbour's crown (the matrix's ground forest: three of 25-32 returns, its trees 600 and
more); a young plant among grown ones holds a quarter or so."""
FRAGMENT_MIN_STEMS = 5
FLOAT_SHARE = 0.3
"""... and there, a region with no stem whose lowest returns (``FLOAT_QUANTILE``) stand at least
this share of its height above ``min_height`` (where vegetation starts) hangs in the air: a
piece of a touching neighbour's crown beyond a neck of its footprint (the matrix's ground
forest: an oval crown cut in two at its stem, the far piece 0.43 of its height up; the same
farm's tree whose trunk was missed 0.10). A plant whose stem is hidden is hidden by its own
foliage, which reaches down to the ground."""
FLOAT_QUANTILE = 0.02
FENCE_ASPECT = 4.0
"""A region longer than this many times its height is a fence or a rail, not a plant (the
matrix's ground forest: pieces of a fence 5.2 and 11.5 m long, 0.95 m high; a plant's crown,
a bush's, a vine's, is at most 2.5 times as long as it is tall on the matrix: nursery bushes)."""
HIDDEN_STEM_SCORE = 0.85
"""Score factor of a plant found by its crown alone (no stem seen): less certain."""
STALK_WINDOW = 0.1
"""Radius (m) about a thin stem's first placement where ``_on_stalks`` looks for its stalk: the
placement leans to the leaves by a few centimetres, and the next stalk of a row crop stands
``THIN_STEM_SPACING`` away."""
STALK_DISC = 0.03
"""A stalk's returns lie within this of its densest point (m): a radius of 1-1.5 cm plus range
noise."""
STALK_TRIM = 15.0
"""Percent of the stalk's neighbourhood left out at each end when it is centred: the leaf bases
within reach (a sixth of its returns on a crop of four leaves) do not pull it."""
STALK_SHARE = 0.3
"""A stalk holds at least this share of its window's column returns within ``STALK_DISC``; a
line of bark across the window holds at most the disc's diameter over the window's, 0.3."""
STALK_AT_PEAK = True
"""A thin stem that ``_on_stalks`` finds no stalk for from the middle of its column's extent is
looked for again from its cover peak (the extent's middle leans toward the leaves of crops a
hand apart, and the stalk falls out of ``STALK_WINDOW``), and is put on it where the peak is on a
needle (``NEEDLE_SHARE`` within ``NEEDLE_DISC``: a pot's wall, found as a stalk from its peak, is
none)."""
NEEDLE_DISC = 0.02
NEEDLE_SHARE = 0.3
"""A seed is on a needle, a crop's stalk, where this share of its window's column returns lie
within ``NEEDLE_DISC`` of one point. A circle fitted through a needle and the leaves about it
(wider than ``STALK_WINDOW``) is no trunk's ring: matrix field 29's false rings hold 0.31-0.58 on
their needle, forest 4's trunks (radius 0.12-0.15 m) 0.10-0.26; the TreeLS pine plot keeps all
15 of its rings."""
RING_SEED_ON_CIRCLE = 0.75
"""... as is a wide ring whose seed (the middle of its column) lies on the circle, at least this
share of the radius from its centre, on a stalk (``STALK_SHARE`` within ``STALK_DISC``), with
``RING_CROWD`` of the ring's inliers in one sixteenth of it: a ring through a crop's stalk and
the leaves of its neighbours, centred in the gap between the plants. A trunk wider than the
seed's window also has its seed on the bark, but its bark spreads along the arc (an eighth of
the inliers a sixteenth on a half circle seen from one side)."""
RING_CROWD = 0.2
"""See ``RING_SEED_ON_CIRCLE``: the share of a ring's inliers in its fullest sixteenth."""
BOX_TOP_SLAB = 0.03
"""Half-height (m) of the slab about a region's top that ``box_like`` counts: a lid or a deck
under range noise of a few centimetres."""
BOX_TOP_SHARE = 0.15
"""A flat top holds at least this share of a solid object's returns; the top slab of a plant
holds a twentieth (a tenth at most, on plants under 0.8 m, on the farm matrix)."""
BOX_TOP_SPAN = 0.6
"""A flat top covers at least this share of the object's width: a crate's lid or a platform's
deck spans it; a crown's top is its apex."""
BOX_TOP_ALONE = 0.5
"""A flat top that holds at least this share of the returns is a solid object's whatever its walls
show: a crate lower than half a metre leaves a few centimetres of wall above ``min_height``, seen
on one side only (the matrix's greenhouses and orchards: crates of 0.3 m with 70-75 % of their
returns in the lid, taken for plants); a plant's top slab holds a tenth at most."""
BOX_WALLS = 0.8
"""A solid object's foot is at least this share of its top's longer side: walls go straight
down, where a plant's stem or pot is narrower than its crown (potted plants on the matrix stand
at 0.6-0.7 of it)."""
BOX_WALL_SLICE = 0.05
"""Height slices (m) in which ``box_like`` measures the walls' width."""
WALL_BAND = 0.06
"""Width (m) of the band about a vertical plane whose returns are that wall's: a wall's returns
lie within range noise of it (1-3 cm a sigma on the matrix's sensors), a crown's scatter
through its depth (``walled``)."""
WALL_SHARE = 0.7
"""A region whose returns under its top slab lie at least this share on one or two walls (a
crate or a platform's edge seen from one side or round a corner) is solid where the first wall
is also filled and level (``WALL_FILL``, ``WALL_TOP_SD``)."""
WALL_FILL = 0.6
"""... filled: in the median 5 cm column along the wall, its returns span at least this share of
the height of the region's body (a board from the foot to the edge, where a stalk's leaves hang
at their own heights)."""
WALL_TOP_SD = 0.05
"""... level: the standard deviation (m) of the wall's top along it, over its columns of
``WALL_COLUMN_POINTS`` returns or more, is at most this (a crate's rim or a deck's
edge; a crop's leaves end at their own heights)."""
WALL_TOP_REL = 0.08
"""... or this share of the wall's height, where more: the highest returns under a tall wall's
top slab lie where the scan's rings happen to cross it (the held-out matrix's walls of 1.7 m:
0.05-0.1 m)."""
WALL_COLUMN_POINTS = 3
"""A column along a wall counts in ``walled``'s fill and top with at least this many returns."""
WALL_CONTINUOUS = 0.8
"""... and at least this share of the 5 cm columns from one end of a wall to the other hold that
many: a board returns all along it (the crates, walls and platform edges of both farm matrices,
seeds 0-59: 0.875-1.0 of their columns), where a crop's returns crowd on its stalk and a few
leaves (0.25-0.5; one field crop at 0.75)."""
WALL_MIN_LENGTH = 0.3
"""A wall runs at least this far (m, five bands): a crop's stalk and its leaves, or a post, fit
within a couple of bands and pass the other tests of ``walled``."""
PANEL_SHARE = 0.8
"""A region whose returns under its top slab lie at least this share on one wall that runs
``PANEL_LENGTH`` or more is a panel, whatever its fill: a fence's rails and boards between
two posts (the held-out matrix's fields: pieces 2.5 m long and 1.1 m high, shorter than
``FENCE_ASPECT`` takes), a wall's or a bench's side. No plant is flat over a metre."""
PANEL_LENGTH = 1.0
"""See ``PANEL_SHARE`` (m)."""
PANEL_BAND = 0.15
"""Width (m) of a panel's band: a rail returns from both its faces, a few centimetres apart,
each under range noise (the held-out fields' rails: 4 cm a sigma across)."""
WALL_MIN_POINTS = 30
"""``walled`` tests regions with at least this many returns under the top slab."""
WALL_SAMPLE = 1024
"""``walled`` fits its walls to at most this many of a region's returns (every k-th)."""
WALL_DIRECTIONS = 60
"""Plan-view directions (over 180 degrees) that ``walled`` tries for a wall."""
STALK_CORE = 0.5
"""A region seeded by a stem (a column from the ground up) that is thinner than ``min_crown`` in
its 5-95 % core is still a plant when its core is at least this share of ``min_crown`` and its
full extent across reaches ``min_crown``: a crop's stalk holds most of the returns and its few
leaves spread beyond it; a post's returns all lie within its own width (0.1 m), and a fence or
a rail is thinner across than ``min_crown`` end to end."""
STALK_FULL = 0.75
"""... or reaches this share of ``min_crown`` (0.15 m, wider than a post with its range noise)
while it spans no more than ``leaf_span`` along: a young crop whose leaves are not yet
``min_crown`` across (matrix fields 11, 23, 29: 5-12 such crops each, 0.17-0.2 m across), not a
fence's piece with its post, which runs on for metres."""


class StemBands(NamedTuple):
    """Heights above ground (m): the *core* places stems, the *zone* tells them from bushes."""

    core: tuple[float, float]
    zone: tuple[float, float]


class Groups(NamedTuple):
    """Order that sorts by label, and the start and end of each label's run."""

    order: I64
    starts: I64
    ends: I64


class Circles(NamedTuple):
    centres: F64
    """(m, 2) circle centres."""
    radii: F64
    """(m,) radii."""
    scales: F64
    """(m,) robust residual scales."""
    ok: npt.NDArray[np.bool_]
    """(m,) the fit converged."""


class Rings(NamedTuple):
    centres: F64
    """(k, 2)"""
    radii: F64
    """(k,) NaN where no ring."""
    ring: npt.NDArray[np.bool_]
    """(k,) a trunk's ring was fitted."""
    crowd: F64
    """(k,) the share of each ring's inliers in its fullest sixteenth of the circle (NaN where no
    ring): bark spreads along the arc, a crop's stalk on a ring through its neighbours' leaves
    holds a quarter or more of it in one spot."""


class Stems(NamedTuple):
    positions: F64
    """(k, 2) stem positions."""
    seeds: F64
    """(k, 2) the points on each stem's column it was found from."""
    radii: F64
    """(k,) stem radii (NaN where no circle was fitted)."""


def _grow(area: F64, k: int, limit: float, cap: int) -> tuple[int, int]:
    """Slices lo..hi grown around slice k, the lower neighbour first, while at most ``limit``
    and at most ``cap`` slices."""
    lo = hi = k
    nb = len(area)
    while hi - lo + 1 < cap:
        left = area[lo - 1] if lo > 0 else np.inf
        right = area[hi + 1] if hi + 1 < nb else np.inf
        if min(left, right) > limit:
            break
        if left <= right:
            lo -= 1
        else:
            hi += 1
    return lo, hi


def stem_bands(h: F64, xy: F64, res: float, min_height: float) -> StemBands:
    """Heights above ground where stems stand: (core, zone).

    Under a crown only stems (or pots) stand, so the occupied BEV area per 0.1 m slice has
    its minimum there. The *core* is the narrowest part, grown around that slice while the
    area stays within 30 % of it: only stem points, so it places the stems. The *zone* grows
    on while the area stays under twice the minimum: crowns, bushes and grass at least double
    the footprint of the stems they stand among, a branch or two does not. A stem must be
    continuous up to the top of the zone, so a bush of the understory, which fills the core
    but ends below the zone's top, is not taken for a trunk. Both are at most a fifth of the
    plants' height (95th percentile) long.
    """
    veg = h > min_height
    if veg.sum() < 10:
        band = (min_height, min_height + 0.2)
        return StemBands(band, band)
    h95 = float(np.percentile(h[veg], 95))
    top = max(min_height + 0.2, 0.5 * h95)
    step = 0.1
    nb = max(2, math.ceil((top - min_height) / step))
    m = veg & (h < min_height + nb * step)
    b = ((h[m] - min_height) / step).astype(np.int64)
    cell = np.floor(xy[m] / res).astype(np.int64)
    cell -= cell.min(axis=0)
    ncx, ncy = int(cell[:, 0].max()) + 1, int(cell[:, 1].max()) + 1
    key = np.unique(b * (ncx * ncy) + cell[:, 0] * ncy + cell[:, 1])
    area = np.bincount(key // (ncx * ncy), minlength=nb).astype(float)[:nb]
    k = int(np.argmin(area))
    cap = max(2, round(0.2 * h95 / step))
    least = max(area[k], 1.0)
    bands = []
    for factor in (STEM_CORE_GROWTH, STEM_ZONE_GROWTH):
        lo, hi = _grow(area, k, factor * least, cap)
        bands.append((min_height + lo * step, min_height + (hi + 1) * step))
    return StemBands(bands[0], bands[1])


def stem_band(h: F64, xy: F64, res: float, min_height: float) -> tuple[float, float]:
    """Height band (above ground) where stems stand: the zone of ``stem_bands``."""
    return stem_bands(h, xy, res, min_height).zone


def _groups(labels: I64) -> Groups:
    """Order that sorts by label, and the start and end of each label's run."""
    order = np.argsort(labels, kind="stable")
    ls = labels[order]
    starts = np.flatnonzero(np.r_[True, ls[1:] != ls[:-1]]) if len(ls) else np.zeros(0, np.int64)
    ends = np.r_[starts[1:], len(ls)]
    return Groups(order, starts, ends)


def _quantile_span(val: F64, lab: I64, starts: I64, counts: I64, q: float = 0.05) -> F64:
    """Per group (runs of ``lab``, already sorted by label): the (1-q) minus q quantile of val."""
    o = np.lexsort((val, lab))
    sv = val[o]
    lo = sv[starts + np.floor(q * (counts - 1)).astype(np.int64)]
    hi = sv[starts + np.ceil((1 - q) * (counts - 1)).astype(np.int64)]
    return np.asarray(hi - lo)


def _slice_cover(flat: I64, sl: I64, n_sl: int, shape: tuple[int, int]) -> F64:
    """(ny, nx) number of height slices occupied in each cell or its 8 neighbours.

    The occupied slices of a cell are bits of uint64 words (one word per 64 slices); the
    3 x 3 neighbourhood is an OR of nine shifted images and the count a popcount, so the
    cost is a few passes over the grid whatever the number of slices.
    """
    ny, nx = shape
    cover = np.zeros(shape, dtype=np.float64)
    for w in range(0, n_sl, 64):  # loop over 64-slice words, not points
        m = (sl >= w) & (sl < w + 64)
        key = np.unique(flat[m] * 64 + (sl[m] - w))
        cell, bit = key // 64, (key % 64).astype(np.uint64)
        words = np.zeros(ny * nx, dtype=np.uint64)
        starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]]) if len(cell) else cell
        if len(cell):
            words[cell[starts]] = np.bitwise_or.reduceat(np.left_shift(np.uint64(1), bit), starts)
        img = words.reshape(shape)
        pad = np.zeros((ny + 2, nx + 2), dtype=np.uint64)
        pad[1:-1, 1:-1] = img
        acc = img.copy()
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                if dy != 1 or dx != 1:
                    acc |= pad[dy:dy + ny, dx:dx + nx]
        cover += np.bitwise_count(acc)
    return cover


def _group_sum(k: I64, n: int, *vals: F64) -> list[F64]:
    """Per group 0..n-1 (labels ``k``) the sum of each of ``vals``."""
    return [np.bincount(k, weights=v, minlength=n).astype(np.float64) for v in vals]


def _solve3(a: F64, b: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Batched 3 x 3 solves (m, 3, 3) x = (m, 3); ok where the system is well-conditioned."""
    ok = np.abs(np.linalg.det(a)) > 1e-12 * np.maximum(np.abs(a).max(axis=(1, 2)), 1e-30) ** 3
    x = np.zeros_like(b)
    if ok.any():
        x[ok] = np.linalg.solve(a[ok], b[ok][..., None])[..., 0]
    return x, ok


def fit_circles(pts: F64, owner: I64, m: int, iterations: int = 10,
                noise: float = 0.002) -> Circles:
    """Robust circle fits for ``m`` groups of 2-D points at once.

    pts : (n, 2) points (best relative to each group's rough centre); owner : (n,) group 0..m-1
    Returns centres (m, 2), radii (m,), robust residual scales (m,) and ok (m,). From the
    rough centre and the median distance to it, Gauss-Newton steps of the geometric fit
    (distance to the circle: unlike the algebraic Kasa fit, not biased towards small radii on
    a partial arc, nor pulled by far stray points), each step reweighting the points
    with Tukey's biweight of their distance to the circle over 4.685 robust scales (the
    median absolute residual x 1.4826 of the group, at least ``noise``), so branches and
    understory points next to a trunk fall out. All sums are bincounts over the points.
    """
    x, y = pts[:, 0], pts[:, 1]
    cnt = np.bincount(owner, minlength=m)
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    mid = np.clip(start + cnt // 2, 0, max(len(pts) - 1, 0))

    def gmedian(v: F64) -> F64:  # per group, by one lexsort of group and value
        return v[np.lexsort((v, owner))][mid] if len(v) else np.zeros(m)

    # start from the rough centre (the origin of ``pts``) and the median distance to it
    cx, cy = np.zeros(m), np.zeros(m)
    r = gmedian(np.hypot(x, y))
    ok = cnt >= 3
    scale = np.full(m, np.inf)
    for _ in range(iterations):
        dx, dy = x - cx[owner], y - cy[owner]
        rho = np.maximum(np.hypot(dx, dy), 1e-12)
        e = rho - r[owner]
        scale = np.where(cnt > 0, np.maximum(1.4826 * gmedian(np.abs(e)), noise), np.inf)
        u = e / (4.685 * scale[owner])
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        # Jacobian of e in (cx, cy, r): (-dx / rho, -dy / rho, -1); normal equations
        ux, uy = dx / rho, dy / rho
        jxx, jxy, jyy, jx, jy, j11, gx, gy, g1 = _group_sum(
            owner, m, w * ux * ux, w * ux * uy, w * uy * uy, w * ux, w * uy, w,
            w * ux * e, w * uy * e, w * e)
        a = np.stack([np.stack([jxx, jxy, jx], -1), np.stack([jxy, jyy, jy], -1),
                      np.stack([jx, jy, j11], -1)], 1)
        step, good = _solve3(a, np.stack([gx, gy, g1], -1))
        ok &= good
        cx, cy, r = cx + step[:, 0], cy + step[:, 1], r + step[:, 2]
    ok &= np.isfinite(cx) & np.isfinite(cy) & np.isfinite(r) & (r > 0)
    return Circles(np.column_stack([cx, cy]), r, scale, ok)


def _ring_fit(rel: F64, owner: I64, m: int, upper: npt.NDArray[np.bool_],
              noise: float) -> Rings:
    """Circle fits of groups of points (``fit_circles``) and whether each is a trunk's ring.

    A trunk's ring is thin (robust residual scale under a quarter of the radius); hollow, as
    a trunk's surface is (at most a tenth as many points inside the ring, or within half its
    radius, as on it); and upright through the band: its inliers (within 2.5 scales of the
    circle, at least 10) lie in both the lower and the upper half of the band (``upper``:
    the points in the upper half), at least a quarter of them in each, and in each half on
    at least half the circle (4 of 8 sectors: both sides of the trunk, or the whole side
    one scan position sees). The underside of a crown, also a hollow ring when sliced,
    widens with height, so only one half holds its ring. Returns centres, radii, ring (m,).
    """
    c, r, sc, ok = fit_circles(rel, owner, m, noise=noise)
    d = rel - c[owner]
    e = np.hypot(d[:, 0], d[:, 1]) - r[owner]
    inl = np.abs(e) < 2.5 * sc[owner]
    inside = np.bincount(owner[(e <= -2.5 * sc[owner]) | (e < -0.5 * r[owner])], minlength=m)
    n_in = np.bincount(owner[inl], minlength=m)
    sector = np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (np.pi / 4)).astype(np.int64) % 8
    upright = n_in >= 10
    for half in (~upper, upper):
        sel = inl & half
        n_half = np.bincount(owner[sel], minlength=m)
        sectors = np.bincount(np.unique(owner[sel] * 8 + sector[sel]) // 8, minlength=m)
        upright &= (n_half >= 0.25 * n_in) & (sectors >= 4)
    with np.errstate(invalid="ignore"):
        ring = ok & (sc < 0.25 * r) & (inside <= 0.1 * n_in) & upright
    fine = np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (np.pi / 8)).astype(np.int64) % 16
    per = np.bincount(owner[inl] * 16 + fine[inl], minlength=m * 16).reshape(m, 16)
    crowd = per.max(axis=1) / np.maximum(n_in, 1)
    return Rings(c, r, ring, np.where(ring, crowd, np.nan))


def _ring_centres(pts: F64, z: F64, seeds: F64, reach: float, noise: float) -> Rings:
    """Stem centres from circle fits of the stem-band points around each seed.

    pts : (n, 2) stem-band points, z : (n,) their heights; seeds : (k, 2) rough stem
    positions; reach : how far from a seed its points are taken (m). Returns centres (k, 2),
    radii (k,) and fitted (k,). Two passes: the fit around the seed, then again around the
    fitted centre (a thick trunk's far side comes into reach). A fit is kept where it is a
    trunk's ring (``_ring_fit``) with its centre and radius within ``reach`` of the seed;
    elsewhere the seed stays.
    """
    from scipy.spatial import cKDTree

    k = len(seeds)
    centre, radius, crowd = seeds.copy(), np.full(k, np.nan), np.full(k, np.nan)
    fitted = np.zeros(k, dtype=bool)
    if k == 0 or len(pts) < 3:
        return Rings(centre, radius, fitted, crowd)
    tree = cKDTree(pts)
    zmid = 0.5 * (float(z.min()) + float(z.max()))
    for _ in range(2):
        lists = tree.query_ball_point(centre, reach)
        cnt = np.fromiter((len(q) for q in lists), dtype=np.int64, count=k)
        if cnt.sum() == 0:
            break
        owner = np.repeat(np.arange(k), cnt)
        idx = np.concatenate([np.asarray(q, dtype=np.int64) for q in lists])
        rel = pts[idx] - centre[owner]
        c, r, good, cr = _ring_fit(rel, owner, k, z[idx] >= zmid, noise)
        with np.errstate(invalid="ignore"):
            good &= (r < reach) & (np.hypot(c[:, 0], c[:, 1]) < reach)
        centre = np.where(good[:, None], centre + c, seeds)
        radius = np.where(good, r, np.nan)
        crowd = np.where(good, cr, np.nan)
        fitted = good
    return Rings(centre, radius, fitted, crowd)


def _stems(xy: F64, h: F64, band: tuple[float, float], res: float, min_spacing: float,
           locate: float | None = None, base: float = 0.05, slice_h: float = 0.05,
           trim: float = 5.0,
           ring: tuple[float, float] | None = None) -> Stems:
    """(k, 2) stem positions, none closer than ``min_spacing``; (k, 2) the points on each
    stem's column it was found from (inside the vegetation footprint, where a trunk cut by
    the map's edge has its centre outside); (k,) stem radii (NaN where no circle was fitted).

    A stem (trunk, or pot and stem) is a column that is occupied at most heights between
    ``base`` and the top of the stem band; grass fills only the lowest slices, crown bottoms
    only the highest, a bush only those up to its top. Per BEV cell (with its 8 neighbours)
    the occupied 5 cm slices are counted; peaks covering at least half the column are stems,
    placed at the middle of the extent of the column points (up to ``locate``, default the
    band's top) around them (both sides of a stem are seen from the two aisles; the mean
    would lean to the side with more returns). That middle is the centre of a thin stem but
    not of a trunk wider than the window (half ``min_spacing``): with ``ring`` (a height band
    of stem points only), each stem is then re-placed at the centre of a robust circle fit of
    the band's points within ``min_spacing`` (``_ring_centres``) where such a fit holds.
    """
    from scipy import ndimage as ndi
    from scipy.spatial import cKDTree

    none = Stems(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
    col = (h >= base) & (h < band[1])
    if col.sum() < 3:
        return none
    pc = xy[col]
    pcol, hcol = pc, h[col]
    grid = Grid.around(pc, res, pad=3)
    n_sl = max(1, math.ceil((band[1] - base) / slice_h))
    sl = np.clip(((h[col] - base) / slice_h).astype(np.int64), 0, n_sl - 1)
    flat = grid.flat(pc)
    cover = _slice_cover(flat, sl, n_sl, grid.shape)
    dens = ndi.gaussian_filter(grid.count(pc).astype(np.float64), 1.0)
    score = cover + dens / (dens.max() + 1e-9)  # density breaks ties between equal covers
    # a peak is the highest within a disc of the window's radius: a square window's corners reach
    # 1.4 times as far, and on rows at 45° the next crop 0.22 m away falls in a 0.3 m square
    win = max(3, round(min_spacing / res) | 1)
    yy, xx = np.mgrid[-(win // 2):win // 2 + 1, -(win // 2):win // 2 + 1]
    disc = np.hypot(yy, xx) <= win // 2 + PEAK_DISC_SLACK
    peak = (score == ndi.maximum_filter(score, footprint=disc)) & (cover >= 0.5 * n_sl)
    if STEM_LOW_SHARE > 0:
        # from where the map's returns begin: a ground-removed cloud has none under its cut height
        floor = max(base, float(np.percentile(hcol, 1)))
        peak &= ndi.maximum_filter(grid.count(pc[hcol < floor + STEM_LOW_SHARE * (band[1] - floor)]), size=3) > 0
    iy, ix = np.nonzero(peak)
    if len(iy) == 0:
        return none
    c = grid.centers(iy, ix)
    c = c[np.argsort(-score[iy, ix], kind="stable")]
    if locate is not None and locate < band[1]:
        pc = pc[h[col] < locate]
        if len(pc) < 3:
            return none
    tree = cKDTree(pc)

    def centre_of(q: F64, reach: float) -> F64 | None:
        near = np.zeros((0, 2))
        for _ in range(3):  # re-centre the window on the column it finds
            near = pc[tree.query_ball_point(q, reach)]
            if len(near) < 3:
                return None
            lo, hi = np.percentile(near, [trim, 100 - trim], axis=0)
            q = 0.5 * (lo + hi)
        return q

    # with rings to tell trunks and pots by, seeds stand as close as thin stems do; without,
    # as close as min_spacing
    first = min(THIN_STEM_SPACING, min_spacing) if ring is not None else min_spacing
    out: list[F64] = []
    at_peak: list[F64] = []
    for q0 in c:
        q = centre_of(q0, 0.5 * min_spacing)
        if q is not None and (not out or np.min(np.hypot(*(np.asarray(out) - q).T)) >= first):
            out.append(q)
            at_peak.append(q0)
    stems = np.asarray(out, dtype=np.float64).reshape(-1, 2)
    peaks = np.asarray(at_peak, dtype=np.float64).reshape(-1, 2)
    radius = np.full(len(stems), np.nan)
    if ring is None or len(stems) == 0:
        return Stems(_on_stalks(pc, tree, stems)[0], stems.copy(), radius)
    seeds = stems
    in_ring = (hcol >= ring[0]) & (hcol < ring[1])
    stems, radius, _, crowd = _ring_centres(pcol[in_ring], hcol[in_ring], seeds, min_spacing,
                                            noise=0.05 * res)
    # a seed on a needle (a crop's stalk) whose ring is wider than the stalk's window is the stalk
    # with its neighbours' leaves, not bark: it goes on its stalk (and is one plant within
    # min_spacing, as the ring would have been)
    with np.errstate(invalid="ignore"):
        swap = radius > STALK_WINDOW  # the wide rings; those on a needle are swapped
        on_circle = np.hypot(*(seeds - stems).T) >= RING_SEED_ON_CIRCLE * radius
    wide = np.flatnonzero(swap)
    swap[wide] = ((_densest(pc, tree, seeds[wide], NEEDLE_DISC)[1] >= NEEDLE_SHARE)
                  | (on_circle[wide] & (crowd[wide] >= RING_CROWD)
                     & (_densest(pc, tree, seeds[wide], STALK_DISC)[1] >= STALK_SHARE)))
    stems[swap] = _on_stalks(pc, tree, seeds[swap])[0]
    # seeds on one trunk or pot meet at its ring's centre: keep the first (higher score); two
    # stalks (``_on_stalks``) are two plants from THIN_STEM_SPACING apart; a column without a
    # ring that is no stalk (a shoot, the foliage under a crown) is one plant within min_spacing
    thin = ~np.isfinite(radius)
    stalk = np.zeros(len(stems), dtype=bool)
    stems[thin], stalk[thin] = _on_stalks(pc, tree, stems[thin])
    if STALK_AT_PEAK:
        # the middle of a column's extent leans to the leaves of a crop a hand away (its window
        # reaches them): where that finds no stalk, look again from the cover's peak itself
        again = np.flatnonzero(thin & ~stalk)
        moved, found = _on_stalks(pc, tree, peaks[again])
        found &= _densest(pc, tree, peaks[again], NEEDLE_DISC)[1] >= NEEDLE_SHARE  # a needle: no pot's wall
        stems[again[found]], stalk[again[found]] = moved[found], True
    keep: list[int] = []
    # a stalk or a ring before a column that is neither, each in score order
    for i in np.argsort(~(stalk | ~thin), kind="stable"):  # loop over stems
        two_stalks = stalk[keep] & stalk[i]
        if not keep or np.all(np.hypot(*(stems[keep] - stems[i]).T) >= np.where(two_stalks, first, min_spacing)):
            keep.append(i)
    keep = sorted(keep)  # score order
    radius[swap] = np.nan  # a stalk has no trunk's diameter
    return Stems(stems[keep], seeds[keep], radius[keep])


def _densest(pc: F64, tree: Any, at: F64, disc: float) -> tuple[F64, F64]:
    """For each point of ``at`` (k, 2): among the column points ``pc`` (KD-tree ``tree``) within
    ``STALK_WINDOW`` of it, the one with the most others within ``disc`` (k, 2), and the share of
    the window's points that lie within ``disc`` of it (k,; 0 with fewer than 3 points)."""
    best_xy = at.copy()
    share = np.zeros(len(at))
    if len(at) == 0 or len(pc) < 3:
        return best_xy, share
    for k, q in enumerate(tree.query_ball_point(at, STALK_WINDOW)):  # loop over the points
        if len(q) < 3:
            continue
        w = pc[np.asarray(q, dtype=np.int64)]
        near = np.hypot(*(w[:, None, :] - w[None, :, :]).transpose(2, 0, 1)) <= disc
        best = int(np.argmax(near.sum(1)))
        best_xy[k], share[k] = w[best], near[best].mean()
    return best_xy, share


def _on_stalks(pc: F64, tree: Any, stems: F64) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Stems re-placed on their stalk where they have one. The densest of the column points
    ``pc`` (KD-tree ``tree``) within ``STALK_WINDOW`` is on a stalk where at least
    ``STALK_SHARE`` of those points lie within ``STALK_DISC`` of it; the stem goes to the middle
    of the points within twice that (re-centred three times, so a vine trunk a few centimetres
    across is centred, not placed on its bark). A crop's stalk, a centimetre or two thick, holds
    its column's returns in one spot, and the middle of the column's extent leans to its leaves;
    a trunk or a pot shows an arc of bark around a centre it does not occupy, and stays where
    the extent put it. Returns the positions and which stems are stalks."""
    out = stems.copy()
    best, share = _densest(pc, tree, stems, STALK_DISC)
    stalk = share >= STALK_SHARE
    for k in np.flatnonzero(stalk):  # loop over stalks
        x = best[k]
        for _ in range(3):  # the middle of what stands about it: a stalk's, or a vine trunk's
            around = pc[tree.query_ball_point(x, 2 * STALK_DISC)]
            lo, hi = np.percentile(around, [STALK_TRIM, 100.0 - STALK_TRIM], axis=0)
            x = 0.5 * (lo + hi)
        out[k] = x
    return out, stalk


POST_SLICE = 0.1
"""Height slices (m) in which a post's thin section is compared with the ring around it."""
POST_CROWN_SHARE = 0.5
"""A plant's crown, above the top of its stem's thin section, holds at least this share of its
region's returns; the foliage a post stands in (a hedge, a neighbour's edge) reaches little
above the post's top."""
POST_BRIGHT_QUANTILE = 0.75
"""A pole's brightness: this quantile of the intensities in its thin section, where foliage
that grows into the section (a post in a hedge) is at most half of the returns."""
POST_PEERS = 5
"""Stems needed to tell what a farm's stems return (``_brighter_than_the_stems``)."""
POST_TOP_QUANTILE = 98.0
"""The top of what stands around a stem: this percentile of the heights near it (a stray
return above does not raise it)."""


class Poles(NamedTuple):
    pole: npt.NDArray[np.bool_]
    """(k,) the stem's thin section goes on above the stem zone (``bare_posts``)."""
    top: F64
    """(k,) height of the top of that section (m; the stem zone's top where it has none)."""


def bare_posts(xy: F64, h: F64, stems: F64, zone_top: float, core: float, reach: float,
               concentration: float, intensity: F64 | None = None,
               brightness: float = 0.0, stem_core: tuple[float, float] | None = None) -> Poles:
    """Which stems go on above the stem zone as a bare pole, and the pole's top.

    xy, h : (n, 2), (n,) points and heights above ground; stems : (k, 2); zone_top : the stem
    zone's top (m); core : radius of a pole's thin section (m); reach : outer radius of the
    ring around it (m). From ``zone_top`` up to the top of the points within ``reach`` (the
    ``POST_TOP_QUANTILE``), in slices of ``POST_SLICE``, the returns per m² within ``core`` of
    the axis are compared with those of the ring out to ``reach``; where the section holds at
    least ``concentration`` times the ring's density in most slices (the median), the stem
    is a pole. A plant's trunk ends under its crown (its core is empty above), or its crown
    fills the ring around the axis as densely as the axis; a post's section goes on, thin, to
    its top, even inside a hedge of foliage. Stems with nothing above the zone are not poles.
    With ``brightness`` > 0 a pole must also return at least that many times the median
    ``intensity`` (n,) of the points above the zone (a maize stalk is as bright as its leaves,
    a post of metal, concrete or treated wood brighter); without ``intensity`` no stem is a
    pole then. Whether a crown stands above the pole's top is the caller's test
    (``_instances``).
    """
    from scipy.spatial import cKDTree

    k = len(stems)
    pole = np.zeros(k, dtype=bool)
    pole_top = np.full(k, zone_top)
    up = h > zone_top
    if (k == 0 or concentration <= 0 or up.sum() < 3 or not 0 < core < reach
            or (brightness > 0 and intensity is None)):
        return Poles(pole, pole_top)
    pxy, ph = xy[up], h[up]
    lists = cKDTree(pxy).query_ball_point(stems, reach)
    cnt = np.fromiter((len(q) for q in lists), dtype=np.int64, count=k)
    if cnt.sum() == 0:
        return Poles(pole, pole_top)
    owner = np.repeat(np.arange(k), cnt)
    idx = np.concatenate([np.asarray(q, dtype=np.int64) for q in lists])
    hh = ph[idx]
    r = np.hypot(*(pxy[idx] - stems[owner]).T)
    in_core = r < core

    def quantile(val: F64, sel: npt.NDArray[np.bool_], q: float, empty: float) -> F64:
        """Per stem, the q-quantile (0-1) of val over the selected points (one lexsort)."""
        n = np.bincount(owner[sel], minlength=k)
        o = np.lexsort((val[sel], owner[sel]))
        starts = np.r_[0, np.cumsum(n)[:-1]]
        out = np.full(k, empty)
        has = n > 0
        out[has] = val[sel][o][starts[has] + np.floor(q * (n[has] - 1)).astype(np.int64)]
        return out

    everywhere = np.ones(len(hh), dtype=bool)
    top = quantile(hh, everywhere, POST_TOP_QUANTILE / 100, zone_top)
    pole_top = quantile(hh, in_core, POST_TOP_QUANTILE / 100, zone_top)
    n_sl = np.ceil((top - zone_top) / POST_SLICE).astype(np.int64)
    ns = max(int(n_sl.max()), 1)
    sl = np.floor((hh - zone_top) / POST_SLICE).astype(np.int64)
    ok = sl < n_sl[owner]
    key = owner[ok] * ns + sl[ok]
    n_core = np.bincount(key[in_core[ok]], minlength=k * ns).reshape(k, ns).astype(np.float64)
    n_ring = np.bincount(key[~in_core[ok]], minlength=k * ns).reshape(k, ns).astype(np.float64)
    ratio = n_core * (reach ** 2 - core ** 2) / (core ** 2 * (n_ring + 1.0))
    ratio[np.arange(ns)[None, :] >= n_sl[:, None]] = np.nan
    tall = n_sl >= 2  # something stands above the zone
    if tall.any():
        pole[tall] = np.nanmedian(ratio[tall], axis=1) >= concentration
    if brightness > 0 and intensity is not None:
        level = float(np.median(intensity[up]))
        bright = quantile(intensity[up][idx].astype(np.float64), in_core, POST_BRIGHT_QUANTILE, 0.0)
        pole &= bright >= brightness * level
        if stem_core is not None:
            pole |= _brighter_than_the_stems(xy, h, intensity, stems, stem_core, 0.5 * core, brightness)
    return Poles(pole, pole_top)


def _brighter_than_the_stems(xy: F64, h: F64, intensity: F64, stems: F64, band: tuple[float, float],
                             radius: float, brightness: float) -> npt.NDArray[np.bool_]:
    """(k,) stems whose returns in the stem core (heights ``band``, within ``radius`` of the
    axis; their ``POST_BRIGHT_QUANTILE``) are at least ``brightness`` times the median
    stem's, among at least ``POST_PEERS`` stems: a farm's plants share one bark (or one kind of
    pot), and a post among them, metal, concrete or treated wood, is brighter than all of them
    (trellis posts in a vine hedge, where the foliage around hides the pole's thin section)."""
    from scipy.spatial import cKDTree

    k = len(stems)
    out = np.zeros(k, dtype=bool)
    low = (h >= band[0]) & (h < band[1])
    if k < POST_PEERS or low.sum() < 3:
        return out
    lists = cKDTree(xy[low]).query_ball_point(stems, radius)
    vals = intensity[low]
    b = np.array([np.quantile(vals[q], POST_BRIGHT_QUANTILE) if len(q) >= 3 else np.nan for q in lists])
    seen = np.isfinite(b)
    if seen.sum() < POST_PEERS:
        return out
    out[seen] = b[seen] >= brightness * float(np.median(b[seen]))
    return out


def fill_own_holes(occ: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """``occ`` with its holes filled (gaps in a crown's returns), but for a hole that borders
    several footprints and is larger than the largest of them: walls or a fence all round a
    plot enclose the plants in one hole, and filling it gave one plant the whole room (a plant
    in a greenhouse 8 x 6 m: one instance 8.1 x 6.1 m, 2.6 m tall; its hole 45 m², the walls
    2.8 m²). A gap in a crown holds a few specks at most (a forest farm's 1.8 m² hole in a
    crown of 7.2 m²)."""
    from scipy import ndimage as ndi

    holes = ndi.binary_fill_holes(occ) & ~occ
    if not holes.any():
        return occ
    comp, n_comp = ndi.label(occ, structure=np.ones((3, 3)))
    hole, n_holes = ndi.label(holes)
    pairs = []
    for a, b in ((hole[1:], comp[:-1]), (hole[:-1], comp[1:]),
                 (hole[:, 1:], comp[:, :-1]), (hole[:, :-1], comp[:, 1:])):
        m = (a > 0) & (b > 0)
        pairs.append(a[m].astype(np.int64) * (n_comp + 1) + b[m])
    touch = np.unique(np.concatenate(pairs))
    h_of, c_of = touch // (n_comp + 1), touch % (n_comp + 1)
    comp_area = np.bincount(comp.ravel(), minlength=n_comp + 1)
    hole_area = np.bincount(hole.ravel(), minlength=n_holes + 1)
    border = np.bincount(h_of, minlength=n_holes + 1)
    largest = np.zeros(n_holes + 1, np.int64)
    np.maximum.at(largest, h_of, comp_area[c_of])
    fill = (border <= 1) | (hole_area <= largest)
    fill[0] = False
    return occ | fill[hole]


def detect_stems(scene: Scene, p: DetectParams, stats: dict[str, Any]) -> MethodResult:
    """Plants from their stems and the vegetation footprint (the module's steps 1-4)."""
    from scipy import ndimage as ndi

    t = time.perf_counter()
    xyz, h, terrain, origin = scene.xyz, scene.h, scene.terrain, scene.origin
    veg = h > p.min_height
    vxy, vh, vz = xyz[veg, :2], h[veg], xyz[veg, 2]
    grid = Grid.around(xyz[:, :2], p.resolution)
    none = MethodResult([], grid, np.zeros(grid.shape, np.int32), {})
    if len(vxy) < p.min_points:
        return none

    if p.stem_band is None:
        band_core, band = stem_bands(vh, vxy, p.resolution, p.min_height)
    else:
        band_core = band = p.stem_band
    stats["stem_band"] = [round(band[0], 3), round(band[1], 3)]
    stats["stem_core"] = [round(band_core[0], 3), round(band_core[1], 3)]
    col = h > p.stem_floor
    found = _stems(xyz[col, :2], h[col], band, p.resolution, p.min_spacing,
                   locate=band_core[1], ring=band_core if p.stem_fit else None)
    stems, stem_r = found.positions, found.radii
    inten = scene.intensity[col] if scene.intensity is not None else None
    poles = bare_posts(xyz[col, :2], h[col], stems, band[1], 0.5 * p.min_crown, p.min_spacing,
                       p.post_concentration, inten, p.post_brightness, band_core)
    stats["stem_poles"] = int(poles.pole.sum())
    stats["stem_circles"] = int(np.isfinite(stem_r).sum())
    stats["stem_candidates"] = len(stems)
    t = timed(stats, "stems", t)

    count = grid.count(vxy)
    occ = count > 0
    occ = ndi.binary_closing(occ, structure=np.ones((3, 3), bool)) | occ
    occ = fill_own_holes(occ)
    comp, _ = ndi.label(occ, structure=np.ones((3, 3)))
    siy, six = grid.index(found.seeds)  # the watershed seed lies on the stem's points
    stem_pix = np.column_stack([siy, six]).astype(np.float64)
    in_occ = occ[siy, six]
    stem_pix, stems, stem_r = stem_pix[in_occ], stems[in_occ], stem_r[in_occ]
    poles = Poles(poles.pole[in_occ], poles.top[in_occ])
    free = free_stems(xyz[col, :2], h[col], stems, stem_r, band_core, 0.5 * p.min_spacing,
                      p.min_spacing, p.stem_isolation)
    stats["stems_free"] = int(free.sum())
    found_stems = stems
    hidden = p.stem_isolation > 0 and len(stems) > 0 and free.mean() < STEMS_SEEN_SHARE
    stats["stems_hidden"] = bool(hidden)
    if hidden:  # the candidates are columns of foliage: crowns seed the plants
        seen = poles.pole.copy()
        stem_pix, stems, stem_r, free = stem_pix[seen], stems[seen], stem_r[seen], free[seen]
        poles = Poles(poles.pole[seen], poles.top[seen])
    neck = p.bush_neck if hidden else FOOTPRINT_SADDLE
    peaks, radius = footprint_markers(occ, comp, saddle=neck, fixed=stem_pix,
                                      min_depth_px=0.5 * p.min_crown / p.resolution)
    if len(stem_pix) and len(peaks):
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(stem_pix).query(peaks)
        peaks = peaks[dist > CROWN_SEED_SEPARATION * radius]
    markers = np.vstack([stem_pix, peaks])
    stats["crown_seeds"] = len(peaks)
    t = timed(stats, "BEV rasters + seeds", t)
    if len(markers) == 0:
        return none
    lab = split_footprint(occ, markers)
    t = timed(stats, "watershed", t)
    out, labels = _instances(vxy, vz, vh, lab, grid, stems, stem_r, poles, terrain, origin, p,
                             stats, foot=p.min_height + POST_SLICE)
    return MethodResult(out, grid, labels, {"stem_band": stats["stem_band"]}, stems=found_stems)


def _slab_span(sel: npt.NDArray[np.bool_], starts: I64, u: F64, v: F64) -> tuple[F64, F64]:
    """Per region (runs from ``starts``): the mean of the u and v extents of the points in
    ``sel`` (0 where none), and their count."""
    def extent(w: F64) -> F64:
        hi = np.maximum.reduceat(np.where(sel, w, -np.inf), starts)
        lo = np.minimum.reduceat(np.where(sel, w, np.inf), starts)
        return np.asarray(hi - lo)

    n = np.add.reduceat(sel.astype(np.float64), starts)
    with np.errstate(invalid="ignore"):
        span = 0.5 * (extent(u) + extent(v))
    return np.where(n > 0, span, 0.0), n


def _band_peak(q: F64, th: F64, band: float) -> tuple[int, int, I64]:
    """Over the plane normals at angles ``th``: the index of the one whose densest band of width
    ``band`` holds most points of ``q`` (a 1 cm histogram of the projections), that band's first
    bin, and the bins of every point (n, K)."""
    d = np.stack([np.cos(th), np.sin(th)])  # plane normals (2, K)
    proj = q @ d  # (n, K)
    lo = proj.min(axis=0)
    step = 0.01
    w = max(1, round(band / step))
    nb = max(int(np.ceil(float((proj.max(axis=0) - lo).max()) / step)) + 2, w + 1)
    b = np.floor((proj - lo) / step).astype(np.int64)
    k = proj.shape[1]
    hist = np.bincount((b + nb * np.arange(k)).ravel(), minlength=nb * k).reshape(k, nb)
    c = np.concatenate([np.zeros((k, 1), np.int64), np.cumsum(hist, axis=1)], axis=1)
    win = c[:, w:] - c[:, :-w]  # points in each band of w bins
    kk, i0 = np.unravel_index(int(np.argmax(win)), win.shape)
    return int(kk), int(i0), b


def _best_wall(q: F64, band: float, refine: bool = False) -> tuple[npt.NDArray[np.bool_], F64]:
    """The vertical plane (a line in plan view) whose band of width ``band`` holds most of the
    plan-view points ``q`` (n, 2): those points, and the along-wall coordinate of every point (a
    Hough transform over ``WALL_DIRECTIONS`` directions; ``refine``: then to a tenth of their
    step, for long walls: a 3-degree step lets one of 2.5 m drift 3 cm off its band at the
    ends)."""
    step = math.pi / WALL_DIRECTIONS
    fine: F64 = np.arange(WALL_DIRECTIONS, dtype=np.float64) * step
    kk, i0, b = _band_peak(q, fine, band)
    if refine:
        fine = fine[kk] + np.linspace(-step, step, 21)
        kk, i0, b = _band_peak(q, fine, band)
    w = max(1, round(band / 0.01))
    inl = (b[:, kk] >= i0) & (b[:, kk] < i0 + w)
    t = fine[kk]
    along = q @ np.array([-math.sin(t), math.cos(t)])
    return inl, along


def walled(u: F64, v: F64, z: F64, starts: I64, counts: I64, top: F64) -> npt.NDArray[np.bool_]:
    """Which regions (runs from ``starts`` of plan-view ``u``, ``v`` and elevations ``z``, each
    region's ``top`` its 99th elevation percentile) are walls: the returns under the top slab
    lie on one or two vertical planes (``WALL_SHARE`` within ``WALL_BAND``), and the first is
    filled from its foot to a level top (``WALL_FILL``, ``WALL_TOP_SD``); or they lie on one
    that runs a metre or more (``PANEL_SHARE``: a fence's panel). A crate or a
    platform's edge whose lid or deck the scan saw too little of for ``box_like``'s flat top
    (the scan passed beside it, at the height of its rim). A crown scatters its returns
    through its depth; a crop's stalk and leaves lie near a plane but end at their own
    heights."""
    k = len(starts)
    out = np.zeros(k, dtype=bool)
    body = z < np.repeat(top, counts) - BOX_TOP_SLAB
    nb = np.add.reduceat(body.astype(np.int64), starts) if k else np.zeros(0, np.int64)
    for r in np.flatnonzero(nb >= WALL_MIN_POINTS):  # a loop over regions, each vectorised
        sl = slice(starts[r], starts[r] + counts[r])
        m = body[sl]
        step = max(1, -(-int(m.sum()) // WALL_SAMPLE))  # ceil: at most WALL_SAMPLE returns
        q = np.column_stack([u[sl][m], v[sl][m]])[::step]
        zr = z[sl][m][::step]
        q = q - q.mean(axis=0)
        pin, palong = _best_wall(q, PANEL_BAND, refine=True)
        if pin.mean() >= PANEL_SHARE and float(np.ptp(palong[pin])) >= PANEL_LENGTH:
            out[r] = True  # a fence's panel, its rails and boards (columns of a few returns each)
            continue
        inl, along = _best_wall(q, WALL_BAND)
        rest = ~inl
        n_on = int(inl.sum())
        if rest.sum() >= 5:
            inl2, _ = _best_wall(q[rest], WALL_BAND)
            n_on += int(inl2.sum())
        if n_on < WALL_SHARE * len(q):
            continue
        a, za = along[inl], zr[inl]
        col = np.floor((a - a.min()) / BOX_WALL_SLICE).astype(np.int64)
        nc = int(col.max()) + 1
        hi = np.full(nc, -np.inf)
        lo = np.full(nc, np.inf)
        np.maximum.at(hi, col, za)
        np.minimum.at(lo, col, za)
        seen = np.bincount(col, minlength=nc) >= WALL_COLUMN_POINTS
        if float(np.ptp(a)) < WALL_MIN_LENGTH or seen.sum() < max(3, WALL_CONTINUOUS * nc):
            continue
        extent = float(zr.max() - zr.min())
        fill = float(np.median((hi - lo)[seen])) / extent if extent > 0 else 0.0
        tops = hi[seen]
        spread = float(np.std(tops))
        out[r] = bool(fill >= WALL_FILL and spread <= max(WALL_TOP_SD, WALL_TOP_REL * extent))
    return out


def box_like(h: F64, z: F64, lab: I64, starts: I64, counts: I64, u: F64, v: F64, width: F64,
             floor: float) -> npt.NDArray[np.bool_]:
    """Which regions (runs of ``lab``, sorted by label; ``h`` heights above the ground, ``z``
    elevations, ``u``, ``v`` along and across the box, ``width`` the mean of each box's two
    sides) are solid objects, a crate, a box, a platform's or a wall's edge: a flat top (at least
    ``BOX_TOP_SHARE`` of the returns within ``BOX_TOP_SLAB`` of the top, its 99th elevation
    percentile, which a stray return above does not set) that spans ``BOX_TOP_SPAN`` of the
    region's width, over walls that go straight down: its foot (the lowest ``BOX_WALL_SLICE``
    slice from ``floor`` above the ground that holds returns) is as long as the top along its
    longer side (``BOX_WALLS``; a wall seen from one side is a line in plan view), or where the
    top holds most of the returns (``BOX_TOP_ALONE``: a low crate whose walls are barely seen);
    or, whatever its top, where its returns lie on one or two walls, filled and level
    (``walled``: a crate seen beside its lid).
    The top is flat in elevation: a crate's lid or a deck is level on a slope, where its height
    above the sloping ground is not.
    A crown ends in a few leaves at its top; a crown with a flat top (a vase, a trimmed bush)
    stands on a stem or a pot narrower than it."""
    k = len(starts)
    out = np.zeros(k, dtype=bool)
    if k == 0:
        return out
    o = np.lexsort((z, lab))
    top = z[o][starts + np.floor(0.99 * (counts - 1)).astype(np.int64)]
    near = np.abs(z - np.repeat(top, counts)) <= BOX_TOP_SLAB
    top_span, n_top = _slab_span(near, starts, u, v)
    flat = (n_top >= BOX_TOP_SHARE * counts) & (top_span >= BOX_TOP_SPAN * width)
    out = flat & (n_top >= BOX_TOP_ALONE * counts)
    for r in np.flatnonzero(flat & ~out):  # loop over the few flat-topped regions
        sl = slice(starts[r], starts[r] + counts[r])
        hr, ur, vr = h[sl], u[sl], v[sl]
        below = z[sl] < top[r] - BOX_TOP_SLAB
        if not below.any():
            continue
        n_sl = int(np.ceil((float(hr[below].max()) - floor) / BOX_WALL_SLICE))
        if n_sl < 1:
            continue
        idx = np.clip(((hr[below] - floor) / BOX_WALL_SLICE).astype(np.int64), 0, n_sl - 1)
        seen = np.bincount(idx, minlength=n_sl) > 0  # a sparse scan leaves slices between its rings
        span = np.zeros(n_sl)
        for w in (ur[below], vr[below]):
            hi = np.full(n_sl, -np.inf)
            lo = np.full(n_sl, np.inf)
            np.maximum.at(hi, idx, w)
            np.minimum.at(lo, idx, w)
            span = np.maximum(span, np.where(seen, hi - lo, 0.0))
        # a wall seen from one side is a line in plan view: its longer extent is the side's
        tr = ur[near[sl]], vr[near[sl]]
        top_side = max(float(np.ptp(tr[0])), float(np.ptp(tr[1])))
        # its foot: the lowest slice with returns (the slices under the top hold few returns each)
        foot = span[np.flatnonzero(seen)[0]]
        out[r] = bool(foot >= BOX_WALLS * top_side)
    if WALL_SHARE < 1:
        rest = np.flatnonzero(~out)
        if len(rest):
            pick = np.repeat(~out, counts)
            sub_counts = counts[rest]
            sub_starts = np.r_[0, np.cumsum(sub_counts)[:-1]]
            out[rest] = walled(u[pick], v[pick], z[pick], sub_starts, sub_counts, top[rest])
    return out


def free_stems(xy: F64, h: F64, stems: F64, radii: F64, band: tuple[float, float], core: float,
               reach: float, isolation: float) -> npt.NDArray[np.bool_]:
    """Which stems stand free: (k,) True where, in the height ``band`` (the stem core), the
    returns per m² within ``core`` of the stem's axis (or its fitted radius ``radii`` plus
    ``FREE_STEM_MARGIN``, where wider) are at least ``isolation`` times those of the ring out
    to ``reach`` (or to ``FREE_STEM_MARGIN`` short of the nearest other stem, where nearer). A
    trunk, a stalk or a pot stands in free space under its crown; a column of a bush's foliage,
    found where the foliage reaches down to the ground, has more foliage beside it."""
    from scipy.spatial import cKDTree

    k = len(stems)
    sel = (h >= band[0]) & (h < band[1])
    if k == 0 or sel.sum() == 0:
        return np.zeros(k, dtype=bool)
    # the ring stops short of the nearest other stem (row crops a hand apart): its column is
    # that plant's, not foliage beside this one
    out_to = np.full(k, reach)
    if k > 1:
        d, _ = cKDTree(stems).query(stems, k=2)
        out_to = np.clip(d[:, 1] - FREE_STEM_MARGIN, 2 * FREE_STEM_MARGIN, reach)
    rc = np.where(np.isfinite(radii), np.maximum(core, radii + FREE_STEM_MARGIN), core)
    rc = np.minimum(rc, FREE_STEM_MAX_CORE * out_to)
    pxy = xy[sel]
    lists = cKDTree(pxy).query_ball_point(stems, out_to)
    cnt = np.fromiter((len(q) for q in lists), dtype=np.int64, count=k)
    if cnt.sum() == 0:
        return np.zeros(k, dtype=bool)
    owner = np.repeat(np.arange(k), cnt)
    idx = np.concatenate([np.asarray(q, dtype=np.int64) for q in lists])
    r = np.hypot(*(pxy[idx] - stems[owner]).T)
    n_in = np.bincount(owner[r < rc[owner]], minlength=k).astype(np.float64)
    n_ring = cnt - n_in
    dens_in = n_in / (np.pi * rc ** 2)
    dens_ring = (n_ring + 1.0) / (np.pi * (out_to ** 2 - rc ** 2))
    return np.asarray(dens_in >= isolation * dens_ring)


def _instances(vxy: F64, vz: F64, vh: F64, lab: npt.NDArray[np.int32], grid: Grid, stems: F64,
               stem_r: F64, poles: Poles, terrain: Any, origin: F64,
               p: DetectParams, stats: dict[str, Any],
               foot: float = math.inf) -> tuple[list[Instance], npt.NDArray[np.int32]]:
    """Each watershed region's vegetation points: box, height, score; regions that are stray
    returns, grass or posts (too thin, or a bare pole, ``poles``, with less than
    ``POST_CROWN_SHARE`` of its region's points above its top: no crown on it) dropped. A
    post keeps its watershed seed, so the foliage around it is not given to its neighbours.
    Returns the instances and the relabelled raster."""
    iy, ix = grid.index(vxy)
    pl = lab[iy, ix].astype(np.int64)
    sel = pl > 0
    pl, pxy, pz, ph = pl[sel], vxy[sel], vz[sel], vh[sel]
    order, starts, ends = _groups(pl)
    ids = pl[order][starts]
    counts = ends - starts
    sx, sy, sz = pxy[order, 0], pxy[order, 1], pz[order]
    mean = np.column_stack([np.add.reduceat(sx, starts), np.add.reduceat(sy, starts)]) / counts[:, None]
    has_stem = ids <= len(stems)
    center = mean.copy()
    center[has_stem] = stems[ids[has_stem] - 1]
    yaw = p.yaw if p.yaw is not None else dominant_direction(center[counts >= p.min_points])
    cu, su = math.cos(yaw), math.sin(yaw)
    u = sx * cu + sy * su
    v = -sx * su + sy * cu
    umin, umax = np.minimum.reduceat(u, starts), np.maximum.reduceat(u, starts)
    vmin, vmax = np.minimum.reduceat(v, starts), np.maximum.reduceat(v, starts)
    top = np.maximum.reduceat(sz, starts)
    hmax = np.maximum.reduceat(ph[order], starts)
    # crown centre where no stem is seen: the middle of the box
    bu, bv = 0.5 * (umin + umax), 0.5 * (vmin + vmax)
    box_c = np.column_stack([bu * cu - bv * su, bu * su + bv * cu])
    center[~has_stem] = box_c[~has_stem]
    gz = terrain.height(center)
    height = top - gz
    size_u, size_v = umax - umin, vmax - vmin
    # how thin an object is: its 5-95 % extent, which range noise hardly widens (a post's
    # full extent grows by a few noise sigmas, its core does not)
    lab_sorted = pl[order]
    span_u = _quantile_span(u, lab_sorted, starts, counts)
    span_v = _quantile_span(v, lab_sorted, starts, counts)
    core = np.minimum(span_u, span_v)
    # thin across but spreading along one side above a thin foot (below ``foot``, m above
    # ground), like a stalk's leaves; a fence or wall spreads from the ground up
    longest = np.maximum(span_u, span_v)
    low = ph[order] < foot
    lo_starts = np.searchsorted(np.flatnonzero(low), starts)
    lo_counts = np.diff(np.r_[lo_starts, low.sum()])
    foot_span = np.zeros(len(ids))
    has_foot = lo_counts > 0
    if has_foot.any():
        lab_low = lab_sorted[low]
        st_low, ct_low = lo_starts[has_foot], lo_counts[has_foot]
        foot_span[has_foot] = np.maximum(_quantile_span(u[low], lab_low, st_low, ct_low),
                                         _quantile_span(v[low], lab_low, st_low, ct_low))
    leafy = (longest >= p.min_crown) & (longest <= p.leaf_span) & (foot_span < p.min_crown)
    # a bare pole with no crown above its top is a post
    post = np.zeros(len(ids), dtype=bool)
    if len(stems):
        stem_of = np.where(has_stem, ids - 1, 0)
        pole_top = np.repeat(poles.top[stem_of], counts)  # per point, in region order
        above = np.add.reduceat((ph[order] > pole_top + POST_SLICE).astype(np.float64), starts)
        post = has_stem & poles.pole[stem_of] & (above < POST_CROWN_SHARE * counts)
    wide = (core >= p.min_crown) | leafy
    if len(stems):
        # a crop's stalk with a few leaves about it
        full = np.minimum(umax - umin, vmax - vmin)
        stalk = has_stem & (core >= STALK_CORE * p.min_crown)
        wide |= stalk & (full >= p.min_crown)
        # a young crop, its leaves not yet min_crown across, is still compact: no longer than a
        # leaf's span (a fence's piece with its post runs on for metres)
        wide |= stalk & (full >= STALK_FULL * p.min_crown) & (longest <= p.leaf_span)
    solid = np.zeros(len(ids), dtype=bool)
    if p.solid_clutter:
        solid = box_like(ph[order], sz, lab_sorted, starts, counts, u, v, 0.5 * (size_u + size_v), p.min_height)
    keep = (counts >= p.min_points) & (hmax >= p.min_plant_height) & wide & ~post & ~solid
    # where most plants show their stems, a crown without one that holds a small share of a
    # plant's returns is a piece of a neighbour's crown (touching crowns), not a plant
    stemmed = keep & has_stem
    fragment = np.zeros(len(ids), dtype=bool)
    if stemmed.sum() >= FRAGMENT_MIN_STEMS and stemmed.sum() >= 0.5 * keep.sum():
        if FRAGMENT_SHARE > 0:
            fragment |= keep & ~has_stem & (counts < FRAGMENT_SHARE * np.median(counts[stemmed]))
        if FLOAT_SHARE > 0:  # a crown piece hangs in the air
            ph_s = ph[order]
            q = starts + np.floor(FLOAT_QUANTILE * (counts - 1)).astype(np.int64)
            lowest = ph_s[np.lexsort((ph_s, lab_sorted))][q]
            floor = p.min_height  # vegetation starts here: a bush's skirt is at it
            fragment |= keep & ~has_stem & (lowest - floor >= FLOAT_SHARE * (hmax - floor))
        keep &= ~fragment
    # a region far longer than it is tall is a fence or a rail (the stems it has are its
    # posts), not a plant
    fence = keep & (np.maximum(size_u, size_v) > FENCE_ASPECT * hmax) if FENCE_ASPECT > 0 else np.zeros(len(ids), bool)
    keep &= ~fence
    stats["regions"] = len(ids)
    stats["dropped"] = {
        "few_points": int((counts < p.min_points).sum()),
        "low": int(((counts >= p.min_points) & (hmax < p.min_plant_height)).sum()),
        "thin": int(((counts >= p.min_points) & (hmax >= p.min_plant_height)
                     & ~wide).sum()),
        "post": int(((counts >= p.min_points) & (hmax >= p.min_plant_height)
                     & wide & post).sum()),
        "box": int(((counts >= p.min_points) & (hmax >= p.min_plant_height)
                    & wide & ~post & solid).sum()),
        "crown_fragment": int(fragment.sum()),
        "fence": int(fence.sum()),
    }
    yaw_n = math.atan2(math.sin(yaw), math.cos(yaw))
    score = np.clip(counts / (5.0 * p.min_points), 0.0, 1.0) * np.where(has_stem, 1.0, HIDDEN_STEM_SCORE)
    # trunk diameter where a circle was fitted (None elsewhere)
    sdiam: list[float | None] = [None] * len(ids)
    for k in np.flatnonzero(has_stem):
        rk = stem_r[ids[k] - 1]
        sdiam[k] = round(float(2.0 * rk), 4) if np.isfinite(rk) else None
    out: list[Instance] = []
    remap = np.zeros(int(lab.max()) + 1, dtype=np.int32)
    for new_id, k in enumerate(np.flatnonzero(keep)):
        remap[ids[k]] = new_id + 1
        c = center[k] + origin[:2]
        out.append(Instance(
            id=new_id,
            center=(float(c[0]), float(c[1]), float(gz[k] + origin[2])),
            size=(float(size_u[k]), float(size_v[k]), float(height[k])),
            yaw=yaw_n, height=float(height[k]), score=round(float(score[k]), 4),
            extra={"box_center": [float(box_c[k, 0] + origin[0]), float(box_c[k, 1] + origin[1])],
                   "stem_visible": bool(has_stem[k]), "points": int(counts[k]),
                   "stem_diameter": sdiam[k]}))
    return out, remap[lab]
