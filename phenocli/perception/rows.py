"""Rows of a planted layout from the instance centres: a Hough transform over directions.

For each direction the centres are projected onto its normal and binned at the row tolerance;
rows are the direction whose bins are sharpest (the sum of squared bin counts, which a few long
rows beat many short columns at). The search is limited to directions near the one the nearest
neighbours point along (plants stand closer along a row than across), so a square grid of
plants is read the way it was planted. The offsets along that normal are then split at gaps
wider than the tolerance; lines of fewer than ``ROW_MIN`` centres join the nearest row where
most plants stand in rows. A missing plant, an outlier, rows of different lengths or any
direction change none of this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from phenocli.perception.detect import dominant_direction

__all__ = ["RowFit", "find_rows"]

F64 = npt.NDArray[np.float64]

ROW_MIN = 3
"""Fewer centres than this in a line are strays beside the rows, not a row, where most plants
stand in rows: a row is planted; a crate split in two, a pair of bench legs or posts is not."""


@dataclass
class RowFit:
    direction: float
    """Row direction (radians, map frame), shared by all rows, in (-π/2, π/2]."""
    rows: list[npt.NDArray[np.intp]]
    """Indices of the centres of each row, ordered along the direction; rows ordered by offset."""
    offsets: F64
    """(r,) median offset of each row along the normal (m)."""
    tolerance: float


def _sharpness(xy: F64, thetas: F64, tol: float) -> F64:
    n = np.column_stack([-np.sin(thetas), np.cos(thetas)])  # (k, 2) normals
    rho = n @ xy.T  # (k, m)
    b = np.floor((rho - rho.min(axis=1, keepdims=True)) / tol).astype(np.int64)
    width = int(b.max()) + 2
    key = b + width * np.arange(len(thetas))[:, None]
    counts = np.bincount(key.ravel(), minlength=width * len(thetas)).reshape(len(thetas), width)
    # half-shifted bins too, so a row on a bin edge is not split
    b2 = np.floor((rho - rho.min(axis=1, keepdims=True)) / tol + 0.5).astype(np.int64)
    key2 = b2 + width * np.arange(len(thetas))[:, None]
    counts2 = np.bincount(key2.ravel(), minlength=width * len(thetas)).reshape(len(thetas), width)
    return np.asarray((counts.astype(float) ** 2).sum(axis=1) + (counts2.astype(float) ** 2).sum(axis=1))


def find_rows(xy: F64, tolerance: float | None = None, search_deg: float = 30.0,
              direction: float | None = None) -> RowFit:
    """Group (n, 2) centres into rows.

    tolerance : largest offset of a plant from its row line (m); default 0.35 times the median
        nearest-neighbour distance (the spacing along a row).
    direction : the row direction (radians) when known; found otherwise.
    """
    from scipy.spatial import cKDTree

    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    if n == 0:
        return RowFit(0.0, [], np.zeros(0), tolerance or 0.0)
    local = xy - xy.mean(axis=0)
    if n >= 2:
        d, _ = cKDTree(local).query(local, k=2)
        spacing = float(np.median(d[:, 1]))
    else:
        spacing = 1.0
    tol = float(tolerance) if tolerance else max(0.35 * spacing, 1e-3)
    if direction is None:
        if n < 3:
            theta = math.atan2(*(local[-1] - local[0])[::-1]) if n == 2 else 0.0
        else:
            prior = dominant_direction(local)
            coarse = prior + np.radians(np.arange(-search_deg, search_deg + 1e-9, 0.5))
            best = coarse[int(np.argmax(_sharpness(local, coarse, tol)))]
            fine = best + np.radians(np.arange(-0.5, 0.5 + 1e-9, 0.05))
            s = _sharpness(local, fine, tol)
            # the middle of the plateau of best directions
            top = fine[s >= s.max() - 1e-9]
            theta = float(np.mean(top))
    else:
        theta = float(direction)
    theta = math.atan2(math.sin(theta), math.cos(theta))
    if theta <= -math.pi / 2:
        theta += math.pi
    elif theta > math.pi / 2:
        theta -= math.pi
    u = np.array([math.cos(theta), math.sin(theta)])
    nrm = np.array([-u[1], u[0]])
    rho = local @ nrm
    order = np.argsort(rho, kind="stable")
    cut = np.flatnonzero(np.diff(rho[order]) > tol) + 1
    groups = [g for g in np.split(order, cut) if len(g)]
    # a plant or two between rows (outliers: posts, crates, bench legs, a split detection)
    # join the nearest row when most plants stand in rows of ROW_MIN or more (the strays may
    # outnumber the rows)
    sizes = np.array([len(g) for g in groups])
    if len(groups) > 1 and sizes[sizes >= ROW_MIN].sum() > 0.5 * n:
        med = np.array([np.median(rho[g]) for g in groups])
        big = [k for k, g in enumerate(groups) if len(g) >= ROW_MIN]
        merged: dict[int, list[npt.NDArray[np.intp]]] = {k: [groups[k]] for k in big}
        for k, g in enumerate(groups):
            if len(g) < ROW_MIN and big:
                j = big[int(np.argmin(np.abs(med[big] - med[k])))]
                merged[j].append(g)
        groups = [np.concatenate(merged[k]) for k in big]
    t = local @ u
    rows = [g[np.argsort(t[g], kind="stable")] for g in groups]
    offs = np.array([float(np.median(rho[g])) for g in rows])
    srt = np.argsort(offs, kind="stable")
    return RowFit(theta, [rows[k] for k in srt], offs[srt], tol)
