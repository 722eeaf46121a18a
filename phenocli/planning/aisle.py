"""One pass along a side of a row: the sampling line through an aisle, forward only.

The graph's corner nodes of one side, visited in a row, are the preset view positions of a
pass. Between and around them the robot must keep driving forward: a post or a weed standing in
the aisle close to a corner leaves that corner in a pocket that the robot can reach only by
backing out (an RRT or A* detour from it runs backwards, then the spline makes a loop). So the
pass is planned in the row's frame (t along the travel direction, l across it) as a lateral
profile l(t), t strictly increasing: a dynamic programme over t-slices every ``step`` metres and
lateral positions every ``dl``, each position with the exact clearance of at least half width +
margin (+ ``extra``), the change of l per slice limited to ``max_slope``, costing the squared
distance to the view positions' line, the squared lateral slope and a little for running close
to obstacles. A corner in a pocket is then passed on the far side of what blocks it, and its
view position moves to where the pass crosses it (reported by ``moved``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from phenocli.planning.occupancy import PlanningGrid

__all__ = ["AislePass", "plan_pass"]

F64 = npt.NDArray[np.float64]


@dataclass
class AislePass:
    line: F64
    """(m, 2) the pass as points every ``step`` along the travel direction, first and last at the
    first and last node's t."""
    t: F64
    """(m,) their coordinate along the travel direction."""
    nodes: F64
    """(k, 2) the view position of each node: the pass at the node's t."""
    moved: F64
    """(k,) how far each view position moved from the node (m)."""


def plan_pass(pg: PlanningGrid, xy: F64, direction: F64, step: float = 0.1, dl: float = 0.025,
              reach: float = 1.0, max_slope: float = math.tan(math.radians(30)), extra: float = 0.01,
              w_dev: float = 4.0, w_slope: float = 1.0, w_near: float = 2.0, near: float = 0.05) -> AislePass | None:
    """The pass through the nodes ``xy`` (k, 2), in order, driven along ``direction`` (unit).

    None when some slice has no free lateral position within ``reach`` of the nodes' line (the
    caller then falls back to connecting the nodes directly).
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(direction, dtype=np.float64) / float(np.linalg.norm(direction))
    n = np.array([-d[1], d[0]])
    tk = xy @ d
    lk = xy @ n
    tk = np.maximum.accumulate(tk)  # nodes of one side are ordered along the row already
    t0, t1 = float(tk[0]), float(tk[-1])
    m = max(2, math.ceil((t1 - t0) / step) + 1)
    t = np.linspace(t0, t1, m)
    h = (t1 - t0) / (m - 1) if m > 1 else step
    # the view positions' line: nodes at one t (overlapping boxes) are averaged
    ut, inv = np.unique(np.round(tk, 6), return_inverse=True)
    ul = np.bincount(inv, weights=lk) / np.bincount(inv)
    l_des = np.interp(t, ut, ul) if len(ut) > 1 else np.full(m, ul[0])
    lo, hi = float(lk.min()) - reach, float(lk.max()) + reach
    L = np.arange(lo, hi + dl / 2, dl)
    pts = t[:, None, None] * d + L[None, :, None] * n
    r_req = pg.robot.radius + extra
    # the cell-centred field is within ~3.5 cm of the exact clearance: exact only in between
    flat = pts.reshape(-1, 2)
    clear = np.minimum(pg.distance(flat), r_req + near)
    band = np.flatnonzero((clear > r_req - 0.04) & (clear < r_req + near + 0.04))
    clear[band] = pg.clearance(flat[band], reach=r_req + near)
    clear = clear.reshape(m, len(L))
    ok = clear >= r_req
    if not ok.any(axis=1).all():
        return None
    unary = h * (w_dev * (L[None, :] - l_des[:, None]) ** 2 + w_near * ((r_req + near - clear) / near) ** 2)
    unary = np.where(ok, unary, np.inf)
    kmax = max(1, math.floor(h * max_slope / dl + 1e-9))
    moves = np.arange(-kmax, kmax + 1)
    move_cost = h * w_slope * (moves * dl / h) ** 2
    cost = unary[0].copy()
    back = np.zeros((m, len(L)), dtype=np.int8)
    pad = np.full(len(L) + 2 * kmax, np.inf)
    for i in range(1, m):
        # arrive at bin b from bin b - mv: window column j holds bin b + kmax - j
        pad[kmax:kmax + len(L)] = cost
        win = np.lib.stride_tricks.sliding_window_view(pad, 2 * kmax + 1)[:, ::-1] + move_cost
        arg = np.argmin(win, axis=1)
        cost = win[np.arange(len(L)), arg] + unary[i]
        back[i] = arg
        if not np.isfinite(cost).any():
            return None
    b = int(np.argmin(cost))
    path = np.empty(m, dtype=np.intp)
    for i in range(m - 1, -1, -1):
        path[i] = b
        b -= int(moves[back[i, b]])
    lat = L[path]
    line = t[:, None] * d + lat[:, None] * n
    l_at = np.interp(tk, t, lat)
    nodes = tk[:, None] * d + l_at[:, None] * n
    return AislePass(line=line, t=t, nodes=nodes, moved=np.linalg.norm(nodes - xy, axis=1))
