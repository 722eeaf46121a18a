"""One pass along a side of a row: the sampling line through an aisle, forward only.

The graph's corner nodes of one side, visited in a row, are the preset view positions of a
pass. Between and around them the robot must keep driving forward: a post or a weed standing in
the aisle close to a corner leaves that corner in a pocket that the robot can reach only by
backing out (an RRT or A* detour from it runs backwards, then the spline makes a loop). So the
pass is planned in the row's frame (t along the travel direction, l across it) as a lateral
profile l(t), t strictly increasing, in two steps:

1. a dynamic programme over t-slices every ``step`` metres and lateral positions every ``dl``,
   each position with the exact clearance of at least half width + margin (+ ``extra``), the
   change of l per slice limited to ``max_slope``, costing the squared distance to the view
   positions' line, the squared lateral slope and a little for running close to obstacles. It
   picks the way through: a corner in a pocket is passed on the far side of what blocks it.
2. a linear programme in the free interval (the tube) around that way at each slice, its edges
   found to a millimetre by bisection on the exact clearance: the curvature |l''| at most
   ``max_curv`` (the robot's turning radius, with room for the spline that follows; the path's
   curvature is l'' / (1 + l'^2)^1.5, never more), costing the distance to the view positions'
   line and, more, the distance into the band within ``near`` of the clearance limit. In a wide
   aisle the pass stays on the view positions' line; in a narrow one it keeps to the middle,
   where the clearance is largest. The DP's own line steps by ``dl`` and turns by up to
   ``max_slope`` between slices, far sharper than a car-like robot can follow.

The view position of each node moves to where the pass crosses it (reported by ``moved``).
When no line within the tube keeps the curvature (the aisle bends or narrows faster than the
robot can turn), the pass keeps the DP's line and says so in ``warnings``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from phenocli.planning.occupancy import PlanningGrid

__all__ = ["AislePass", "plan_pass"]

F64 = npt.NDArray[np.float64]
RAMP = 0.3
"""The shortest stretch (m) over which a pass's curvature may build up from zero to the limit."""


@dataclass
class AislePass:
    line: F64
    """(m, 2) the pass as points every ``step`` along the travel direction (half a step when
    ``smooth``), first and last at the first and last node's t."""
    t: F64
    """(m,) their coordinate along the travel direction."""
    nodes: F64
    """(k, 2) the view position of each node: the pass at the node's t."""
    moved: F64
    """(k,) how far each view position moved from the node (m)."""
    smooth: bool = False
    """Whether the line keeps the curvature limit (the linear programme found one)."""
    heading: tuple[float, float] = (0.0, 0.0)
    """The travel direction at the first and the last point (radians)."""
    warnings: list[str] = field(default_factory=list)


def _tube(ok: npt.NDArray[np.bool_], path: npt.NDArray[np.intp]) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """First and last index of the run of free bins around ``path`` in each row of ``ok``."""
    m, nl = ok.shape
    j = np.arange(nl)
    last_bad = np.maximum.accumulate(np.where(ok, -1, j), axis=1)
    next_bad = np.minimum.accumulate(np.where(ok, nl, j)[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(m)
    return last_bad[rows, path] + 1, next_bad[rows, path] - 1


def _edge(pg: PlanningGrid, t: F64, d: F64, n: F64, l_in: F64, l_out: F64, r_req: float, iters: int = 7) -> F64:
    """Bisection for the lateral position between l_in (clearance >= r_req) and l_out (below)."""
    a, b = l_in.copy(), l_out.copy()
    for _ in range(iters):
        mid = (a + b) / 2
        good = pg.clearance(t[:, None] * d + mid[:, None] * n, reach=r_req + 0.01) >= r_req
        a = np.where(good, mid, a)
        b = np.where(good, b, mid)
    return a


def _smooth_profile(t: F64, lo: F64, hi: F64, slo: F64, shi: F64, l_des: F64, max_curv: float,
                    max_slope: float, w_dev: float, w_near: float, w_rate: float, ramp: float) -> F64 | None:
    """The linear programme of step 2: l (m,) within [lo, hi] with |l'| <= max_slope, |l''| <=
    max_curv and |l'''| <= max_curv / ramp (the curvature builds up over at least ``ramp``
    metres: it never flips from one side to the other between two slices, which a spline through
    the points would turn into a sharper bend), minimising
    sum h (w_dev |l - l_des| + w_near dist(l, [slo, shi]) + w_rate |l'''|). None: infeasible."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    m = len(t)
    h = float(t[1] - t[0])
    k3 = m - 3
    eye = sp.identity(m, format="csr")
    zero = sp.csr_matrix((m, m))
    D1 = sp.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m))
    D2 = sp.diags([np.ones(m - 2), -2 * np.ones(m - 2), np.ones(m - 2)], [0, 1, 2], shape=(m - 2, m))
    D3 = sp.diags([-np.ones(k3), 3 * np.ones(k3), -3 * np.ones(k3), np.ones(k3)], [0, 1, 2, 3], shape=(k3, m))
    Zm3 = sp.csr_matrix((m, k3))
    I3 = sp.identity(k3, format="csr")

    def only_l(Dk: sp.spmatrix) -> sp.spmatrix:
        return sp.hstack([Dk, sp.csr_matrix((Dk.shape[0], 2 * m + k3))])

    # variables: l, e (|l - l_des|), p (the distance into the near band), a (|l'''| h^3)
    A = sp.vstack([
        sp.hstack([eye, -eye, zero, Zm3]),  # l - e <= l_des
        sp.hstack([-eye, -eye, zero, Zm3]),  # -l - e <= -l_des
        sp.hstack([-eye, zero, -eye, Zm3]),  # -l - p <= -slo
        sp.hstack([eye, zero, -eye, Zm3]),  # l - p <= shi
        sp.hstack([D3, sp.csr_matrix((k3, 2 * m)), -I3]),  # D3 l - a <= 0
        sp.hstack([-D3, sp.csr_matrix((k3, 2 * m)), -I3]),  # -D3 l - a <= 0
        only_l(D1), only_l(-D1), only_l(D2), only_l(-D2),
    ], format="csr")
    b = np.concatenate([l_des, -l_des, -slo, shi, np.zeros(2 * k3), np.full(2 * (m - 1), h * max_slope),
                        np.full(2 * (m - 2), h**2 * max_curv)])
    c = np.concatenate([np.zeros(m), np.full(m, h * w_dev), np.full(m, h * w_near), np.full(k3, w_rate / h**2)])
    bounds = np.vstack([np.column_stack([lo, hi]), np.column_stack([np.zeros(2 * m), np.full(2 * m, np.inf)]),
                        np.column_stack([np.zeros(k3), np.full(k3, h**3 * max_curv / ramp)])])
    res = linprog(c, A_ub=A, b_ub=b, bounds=bounds, method="highs")
    if res.status != 0 or res.x is None:
        return None
    return np.clip(np.asarray(res.x[:m], dtype=np.float64), lo, hi)


def plan_pass(pg: PlanningGrid, xy: F64, direction: F64, step: float = 0.1, dl: float = 0.025,
              reach: float = 1.0, max_slope: float = math.tan(math.radians(30)), extra: float = 0.01,
              w_dev: float = 4.0, w_slope: float = 1.0, w_near: float = 2.0, near: float = 0.05,
              max_curv: float | None = None) -> AislePass | None:
    """The pass through the nodes ``xy`` (k, 2), in order, driven along ``direction`` (unit).

    ``max_curv``: the curvature limit of step 2 (1/m); None keeps the DP's line.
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
    path = _dp_lateral(np.where(ok, unary, np.inf), h, dl, max_slope, w_slope)
    if path is None:
        return None
    lat = L[path]
    smooth = False
    warnings: list[str] = []
    if max_curv is not None and m >= 5:
        lat, smooth, warnings = _smooth(pg, t, d, n, L, clear, ok, path, lat, l_des, r_req, near, max_curv,
                                        max_slope, w_dev, w_near)
    line = t[:, None] * d + lat[:, None] * n
    if smooth:
        from scipy.interpolate import CubicSpline

        cs = CubicSpline(t, lat)
        l_at = np.asarray(cs(tk), dtype=np.float64)
        slope = np.asarray(cs(t[[0, -1]], 1), dtype=np.float64)
        # the line at half the step, on the curve: what the trajectory keeps of it as it is
        t = np.linspace(t0, t1, 2 * m - 1)
        line = t[:, None] * d + np.asarray(cs(t), dtype=np.float64)[:, None] * n
    else:
        l_at = np.interp(tk, t, lat)
        slope = np.array([lat[1] - lat[0], lat[-1] - lat[-2]]) / h
    nodes = tk[:, None] * d + l_at[:, None] * n
    base = math.atan2(float(d[1]), float(d[0]))
    return AislePass(line=line, t=t, nodes=nodes, moved=np.linalg.norm(nodes - xy, axis=1), smooth=smooth,
                     heading=(base + math.atan(float(slope[0])), base + math.atan(float(slope[1]))),
                     warnings=warnings)


def _dp_lateral(unary: F64, h: float, dl: float, max_slope: float, w_slope: float) -> npt.NDArray[np.intp] | None:
    """Step 1's dynamic programme: the lateral bin per slice (m,) minimising ``unary`` (m, nl)
    plus ``w_slope`` x slope² between slices ``h`` apart, the slope at most ``max_slope``
    (bins ``dl`` wide); None when no path of finite cost exists."""
    m, nl = unary.shape
    kmax = max(1, math.floor(h * max_slope / dl + 1e-9))
    moves = np.arange(-kmax, kmax + 1)
    move_cost = h * w_slope * (moves * dl / h) ** 2
    cost = unary[0].copy()
    back = np.zeros((m, nl), dtype=np.int8)
    pad = np.full(nl + 2 * kmax, np.inf)
    win = np.empty((len(moves), nl))
    cols = np.arange(nl)
    for i in range(1, m):
        # arrive at bin b from bin b - mv: row r of win holds bin b - moves[r]
        pad[kmax:kmax + nl] = cost
        for r, mv in enumerate(moves.tolist()):
            np.add(pad[kmax - mv:kmax - mv + nl], move_cost[r], out=win[r])
        arg = np.argmin(win, axis=0)
        cost = win[arg, cols] + unary[i]
        back[i] = arg
        if not np.isfinite(cost).any():
            return None
    b = int(np.argmin(cost))
    path = np.empty(m, dtype=np.intp)
    for i in range(m - 1, -1, -1):
        path[i] = b
        b -= int(moves[back[i, b]])
    return path


def _smooth(pg: PlanningGrid, t: F64, d: F64, n: F64, L: F64, clear: F64, ok: npt.NDArray[np.bool_],
            path: npt.NDArray[np.intp], lat: F64, l_des: F64, r_req: float, near: float, max_curv: float,
            max_slope: float, w_dev: float, w_near: float) -> tuple[F64, bool, list[str]]:
    """Step 2: the curvature-limited line in the tube around the DP's way (``lat``)."""
    nl = ok.shape[1]
    h = float(t[1] - t[0])
    lo_i, hi_i = _tube(ok, path)
    # the comfortable band (clearance >= r_req + near) within the tube; its middle where there is none
    j = np.arange(nl)
    in_tube = (j[None, :] >= lo_i[:, None]) & (j[None, :] <= hi_i[:, None])
    comf = in_tube & (clear >= r_req + near - 1e-9)
    has = comf.any(axis=1)
    first = np.where(has, comf.argmax(axis=1), 0)
    last = np.where(has, nl - 1 - comf[:, ::-1].argmax(axis=1), 0)
    best = np.argmax(np.where(in_tube, clear, -np.inf), axis=1)
    slo = np.where(has, L[first], L[best])
    shi = np.where(has, L[last], L[best])
    for cand in (l_des, lat):  # the view positions' line or the DP's, where already smooth and comfortable
        if (cand >= slo - 1e-9).all() and (cand <= shi + 1e-9).all() \
                and (np.abs(np.diff(cand)) <= h * max_slope + 1e-9).all() \
                and (np.abs(np.diff(cand, 2)) <= h**2 * max_curv + 1e-12).all() \
                and (np.abs(np.diff(cand, 3)) <= h**3 * max_curv / RAMP + 1e-12).all():
            return cand.copy(), True, []
    # the tube's edges to a millimetre: between the last free bin and the first blocked one
    lo, hi = L[lo_i].copy(), L[hi_i].copy()
    inner = lo_i > 0
    if inner.any():
        lo[inner] = _edge(pg, t[inner], d, n, L[lo_i[inner]], L[lo_i[inner] - 1], r_req)
    inner = hi_i < nl - 1
    if inner.any():
        hi[inner] = _edge(pg, t[inner], d, n, L[hi_i[inner]], L[hi_i[inner] + 1], r_req)
    prof = _smooth_profile(t, lo, hi, slo, shi, l_des, max_curv, max_slope, w_dev=w_dev / 4, w_near=w_near * 5,
                           w_rate=1e-3, ramp=RAMP)
    if prof is None:
        # the tube bends or narrows faster than the robot turns: where is the trouble?
        narrow = int(np.argmin(hi - lo))
        p = t[narrow] * d + (lo[narrow] + hi[narrow]) / 2 * n
        return lat, False, [f"the aisle pass near ({p[0]:.2f}, {p[1]:.2f}) cannot keep a clearance of "
                            f"{r_req:.3f} m with a curvature of at most {max_curv:.2f}/m (free width there "
                            f"{max(hi[narrow] - lo[narrow], 0.0) * 100:.1f} cm): the robot may not follow it"]
    return prof, True, []
