"""Measures of a trajectory: aisles, turn-rounds inside them, clearance, curvature, coverage."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.io.graph import GraphMap

__all__ = ["aisle_of", "coverage", "trajectory_stats", "turn_rounds"]

F64 = npt.NDArray[np.float64]


def aisle_of(gm: GraphMap, xy: F64) -> npt.NDArray[np.int64]:
    """(n,) index of the aisle each point is in (-1: headland or outside the rows).

    Aisles are the strips between neighbouring row lines and one half spacing beyond the outer
    rows. Along the rows, an aisle runs where the rows on both its sides stand (the span of
    their corner nodes; an outer aisle's, its one row's): beyond the end of a shorter row the
    strip is open on one side, a headland where the robot may turn, even where a longer row or
    a stray plant of another row reaches farther.
    """
    theta = float(gm.meta.get("direction", 0.0))
    u = np.array([math.cos(theta), math.sin(theta)])
    nrm = np.array([-u[1], u[0]])
    rows = sorted(gm.rows, key=lambda r: float(r["offset"]))
    offs = np.array([float(r["offset"]) for r in rows])
    G = gm.graph
    cd = [d for _, d in G.nodes(data=True) if d["kind"] == "corner"]
    if len(offs) == 0 or not cd:
        return np.full(len(xy), -1, dtype=np.int64)
    cr = np.array([int(d["row"]) for d in cd])
    ct = np.array([d["xy"] for d in cd], dtype=np.float64) @ u
    span = []  # per sorted row, the along-row span of its corners (a row without: all rows')
    for r in rows:
        t_r = ct[cr == int(r["id"])]
        span.append((t_r.min(), t_r.max()) if len(t_r) else (ct.min(), ct.max()))
    lo = np.empty(len(rows) + 1)
    hi = np.empty(len(rows) + 1)
    for a in range(len(rows) + 1):  # aisle a lies between sorted rows a - 1 and a
        sides = [span[k] for k in (a - 1, a) if 0 <= k < len(rows)]
        lo[a] = max(sp[0] for sp in sides)
        hi[a] = min(sp[1] for sp in sides)
    half = float(np.median(np.diff(offs))) / 2 if len(offs) > 1 else 1.0
    edges = np.concatenate([[offs[0] - half], offs, [offs[-1] + half]])
    t = xy @ u
    lat = xy @ nrm
    a = np.searchsorted(edges, lat) - 1
    valid = (a >= 0) & (a < len(edges) - 1)
    ac = np.clip(a, 0, len(rows))
    inside = valid & (t >= lo[ac]) & (t <= hi[ac])
    return np.where(inside, a, -1).astype(np.int64)


def turn_rounds(gm: GraphMap, xy: F64, min_run: float = 0.3) -> int:
    """Heading reversals along the rows while staying inside one aisle.

    The motion along the row direction is split into runs of one sign (runs shorter than
    ``min_run`` metres are noise); each change of sign within one continuous stay in an aisle
    is a turn-round.
    """
    if len(xy) < 3:
        return 0
    theta = float(gm.meta.get("direction", 0.0))
    u = np.array([math.cos(theta), math.sin(theta)])
    aisle = aisle_of(gm, xy)
    along = xy @ u
    cut = np.flatnonzero(np.diff(aisle) != 0) + 1
    count = 0
    for run_a, run_p in zip(np.split(aisle, cut), np.split(along, cut), strict=True):
        if run_a[0] < 0 or len(run_p) < 2:
            continue
        sign, hi, lo = 0, run_p[0], run_p[0]
        for x in run_p:  # hysteresis: a reversal must run back at least min_run metres
            hi, lo = max(hi, x), min(lo, x)
            if sign >= 0 and hi - x > min_run:
                count += sign == 1
                sign, hi, lo = -1, x, x
            elif sign <= 0 and x - lo > min_run:
                count += sign == -1
                sign, hi, lo = 1, x, x
    return int(count)


def coverage(corners: dict[int, F64], xy: F64, sampling: npt.NDArray[np.bool_],
             tol: float = 0.35) -> dict[int, int]:
    """For each target (id -> (4, 2) view positions of its corners), how many of them the
    sampling part of the trajectory passes within ``tol`` of."""
    pts = xy[sampling]
    out: dict[int, int] = {}
    for t, c in corners.items():
        if len(pts) == 0 or len(c) == 0:
            out[t] = 0
            continue
        dmin = np.linalg.norm(pts[None, :, :] - c[:, None, :], axis=2).min(axis=1)
        out[t] = int((dmin <= tol).sum())
    return out


def trajectory_stats(xy: F64, v: F64, t_s: F64, mode: npt.NDArray[np.str_], clearance: F64,
                     kappa: F64, robot: Any) -> dict[str, Any]:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    acc = np.diff(v) / np.maximum(np.diff(t_s), 1e-9) if len(v) > 1 else np.zeros(0)
    samp = mode == "sample"
    return {
        "length_m": round(float(seg.sum()), 3),
        "duration_s": round(float(t_s[-1]) if len(t_s) else 0.0, 3),
        "sampling_length_m": round(float(seg[samp[1:] & samp[:-1]].sum()), 3),
        "min_clearance_m": round(float(clearance.min()), 4) if len(clearance) else None,
        "required_clearance_m": round(robot.radius, 4),
        "max_curvature": round(float(kappa.max()), 4) if len(kappa) else 0.0,
        "curvature_limit": round(1.0 / robot.min_turn_radius, 4),
        "curvature_violations": int((kappa > 1.0 / robot.min_turn_radius + 1e-6).sum()),
        "max_speed_sample": round(float(v[samp].max()), 4) if samp.any() else 0.0,
        "max_speed_transit": round(float(v[~samp].max()), 4) if (~samp).any() else 0.0,
        "max_abs_accel": round(float(np.abs(acc).max()), 4) if len(acc) else 0.0,
    }
