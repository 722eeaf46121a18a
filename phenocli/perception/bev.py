"""Bird's-eye-view rasters of a point cloud: a grid, per-cell counts and maxima, and the
watershed split of a footprint into objects.

Grids are indexed ``[iy, ix]`` (rows along y, like an image); cell ``[0, 0]`` spans
x0..x0+res, y0..y0+res, as in ``traverse.npz`` (SPEC.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["Grid", "dominant_direction", "footprint_markers", "split_footprint"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

ROW_NEIGHBOUR_REACH = 1.5
"""``dominant_direction`` takes a plant's neighbours up to this many times the median
nearest-neighbour distance: its neighbours along the row, not the plants across the aisle."""


@dataclass(frozen=True)
class Grid:
    x0: float
    y0: float
    res: float
    nx: int
    ny: int

    @classmethod
    def around(cls, xy: F64, res: float, pad: int = 2) -> Grid:
        """The grid covering (n, 2) points with ``pad`` empty cells on each side."""
        lo = xy.min(axis=0) - pad * res
        n = np.floor((xy.max(axis=0) - lo) / res).astype(np.int64) + pad + 1
        return cls(float(lo[0]), float(lo[1]), float(res), int(n[0]), int(n[1]))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.ny, self.nx)

    def index(self, xy: F64) -> tuple[I64, I64]:
        """(iy, ix) of (n, 2) points, clipped to the grid."""
        ix = np.clip(np.floor((xy[:, 0] - self.x0) / self.res).astype(np.int64), 0, self.nx - 1)
        iy = np.clip(np.floor((xy[:, 1] - self.y0) / self.res).astype(np.int64), 0, self.ny - 1)
        return iy, ix

    def flat(self, xy: F64) -> I64:
        iy, ix = self.index(xy)
        return iy * self.nx + ix

    def centers(self, iy: npt.ArrayLike, ix: npt.ArrayLike) -> F64:
        """(n, 2) xy of cell centres."""
        return np.column_stack([self.x0 + (np.asarray(ix) + 0.5) * self.res,
                                self.y0 + (np.asarray(iy) + 0.5) * self.res])

    def count(self, xy: F64) -> npt.NDArray[np.int32]:
        """(ny, nx) points per cell."""
        c = np.bincount(self.flat(xy), minlength=self.nx * self.ny)
        return c.reshape(self.shape).astype(np.int32)

    def maximum(self, xy: F64, values: F64, empty: float = np.nan) -> F64:
        """(ny, nx) largest value per cell (``empty`` where no point falls)."""
        out = np.full(self.nx * self.ny, -np.inf)
        np.maximum.at(out, self.flat(xy), values)
        out[~np.isfinite(out)] = empty
        return out.reshape(self.shape)


def _segment_min(field: F64, a: F64, b: F64, step: float = 0.5) -> float:
    """Smallest value of ``field`` (pixels) on the straight segment between pixels a and b."""
    n = max(2, int(np.ceil(np.hypot(*(b - a)) / step)) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    p = np.rint(a + t * (b - a)).astype(np.int64)
    return float(field[p[:, 0], p[:, 1]].min())


def footprint_markers(occ: npt.NDArray[np.bool_], labels: npt.NDArray[np.int32],
                      saddle: float = 0.6, min_radius_px: float = 1.5,
                      fixed: F64 | None = None, near: int = 8,
                      min_depth_px: float = 0.0) -> tuple[F64, F64]:
    """Seeds of the objects in a footprint from its distance transform, one per crown.

    Local maxima of the distance to the footprint's edge are candidates; two are one object
    when the distance never drops below ``saddle`` times the smaller peak on the segment
    joining them (a single elongated crown keeps a ridge, two touching crowns have a neck),
    or when the neck is less than ``min_depth_px`` narrower than the smaller one (the
    h-maxima rule: a ragged, sparsely sampled edge has many shallow bumps, a crown stands out).
    ``fixed`` (m, 2) pixel positions (iy, ix) are seeds already known (stems): a candidate
    joined to one of them without a neck is that object's crown, not another object. Each
    candidate is compared with the ``near`` nearest seeds of its component.
    Returns (k, 2) float64 pixel positions (iy, ix) of the new seeds and (k,) their distance
    to the edge (px).
    """
    from scipy import ndimage as ndi

    edt = ndi.distance_transform_edt(occ)
    smooth = ndi.gaussian_filter(edt, 1.0)
    peak = (smooth == ndi.maximum_filter(smooth, size=5)) & (edt >= min_radius_px)
    plab, n = ndi.label(peak, structure=np.ones((3, 3)))
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0)
    idx = np.arange(1, n + 1)
    pos = np.asarray(ndi.center_of_mass(peak, plab, idx)).reshape(-1, 2)
    val = np.asarray(ndi.maximum(smooth, plab, idx)).reshape(-1)
    pix = np.rint(pos).astype(np.int64)
    comp = labels[pix[:, 0], pix[:, 1]]
    kept: dict[int, list[tuple[F64, float]]] = {}
    fx = np.zeros((0, 2)) if fixed is None else np.asarray(fixed, dtype=np.float64).reshape(-1, 2)
    fpix = np.rint(fx).astype(np.int64)
    for q, c, w in zip(fx, labels[fpix[:, 0], fpix[:, 1]], smooth[fpix[:, 0], fpix[:, 1]], strict=True):
        kept.setdefault(int(c), []).append((q, float(w)))
    out: list[int] = []
    for k in np.argsort(-val):
        c = int(comp[k])
        if c == 0:
            continue
        mine = kept.setdefault(c, [])
        p, v = pos[k], float(val[k])
        closest = sorted(mine, key=lambda qw: float(np.hypot(*(qw[0] - p))))[:near]
        same = False
        for q, w in closest:
            neck = _segment_min(smooth, p, q, 0.5)
            if neck >= saddle * min(v, w) or min(v, w) - neck < min_depth_px:
                same = True
                break
        if not same:
            mine.append((p, v))
            out.append(int(k))
    return pos[out].reshape(-1, 2), val[out].reshape(-1)


def split_footprint(occ: npt.NDArray[np.bool_], markers: F64, k: int = 6) -> npt.NDArray[np.int32]:
    """Share the footprint among (m, 2) pixel markers: each occupied cell goes to the nearest
    marker in its own connected component (a Voronoi split that never crosses a gap).

    Returns (ny, nx) int32 labels 1..m (0 outside the footprint or where a component holds
    no marker). Two touching crowns part on the bisector of their stems.
    """
    from scipy import ndimage as ndi
    from scipy.spatial import cKDTree

    comp, _ = ndi.label(occ, structure=np.ones((3, 3)))
    out = np.zeros(occ.shape, dtype=np.int32)
    pix = np.asarray(markers, dtype=np.float64).reshape(-1, 2)
    if len(pix) == 0:
        return out
    mc = comp[np.rint(pix[:, 0]).astype(np.int64), np.rint(pix[:, 1]).astype(np.int64)]
    iy, ix = np.nonzero(occ)
    kk = min(k, len(pix))
    _, j = cKDTree(pix).query(np.column_stack([iy, ix]).astype(np.float64), k=kk)
    j = j.reshape(len(iy), kk)
    same = mc[j] == comp[iy, ix][:, None]
    first = np.argmax(same, axis=1)
    ok = same[np.arange(len(iy)), first]
    out[iy[ok], ix[ok]] = j[np.arange(len(iy)), first][ok].astype(np.int32) + 1
    return out


def dominant_direction(xy: F64) -> float:
    """Direction (radians, modulo π) of the vectors to each point's nearest neighbours:
    the row direction of a planted layout (plants stand closer along a row than across)."""
    from scipy.spatial import cKDTree

    if len(xy) < 3:
        return 0.0
    k = min(3, len(xy))
    d, j = cKDTree(xy).query(xy, k=k)
    d, j = d[:, 1:], j[:, 1:]
    vec = xy[j] - xy[:, None, :]
    ok = (d > 0) & (d <= ROW_NEIGHBOUR_REACH * np.median(d[:, 0]))
    ang = 2.0 * np.arctan2(vec[..., 1], vec[..., 0])[ok]
    if len(ang) == 0:
        return 0.0
    return float(0.5 * math.atan2(np.sin(ang).sum(), np.cos(ang).sum()))
