"""Global path generation on the graph map: the paper's Algorithms 1 and 2 (III-B-1).

Algorithm 1 groups the targets by row (``find_parent``) and, while targets remain, takes the
subgroup nearest to the robot (``find_nearest_subgroup``) and plans its connection.
Algorithm 2 (``plan_connection``) repeatedly takes the nearest feasible node of an instance of
the subgroup (``find_nearest_and_feasible``) until the instance is fully covered
(``if_fully_cover``: all four of its corners are on the path).

Feasibility (III-B-3): the graph's edges are kept only when (i) the orientation of two corner
nodes differs by at most π/3 (no turn-round in a narrow aisle; access nodes in the headland
are where turns happen) and (ii) the connection is traversable on the risk grid (the straight
segment, or an A* path not much longer, in free space for the robot).

The route only enters nodes it can drive on from: the nodes reachable from the start but with
no way back (a one-way aisle cut by an obstacle, a corner whose only exit is blocked) are dead
ends, and a greedy step into one would strand the route there and skip every target left.
Γ is planned on the start's strongly connected part of the feasible graph, then, last, goes
on into the dead ends for the targets left (the route may end there); the targets it still
misses there are skipped and named as lying in a dead end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.graph import GraphMap
from phenocli.log import get_logger
from phenocli.planning.occupancy import PlanningGrid

__all__ = ["FeasibleGraph", "GlobalPlan", "plan_global"]

F64 = npt.NDArray[np.float64]
log = get_logger("plan")
MAX_TURN = math.pi / 3
DETOUR_FACTOR, DETOUR_EXTRA = 1.5, 2.0
"""A connection that needs A* is kept when its path is at most factor x straight + extra (m) long."""


def _wrap(a: float | F64) -> Any:
    return np.arctan2(np.sin(a), np.cos(a))


@dataclass
class FeasibleGraph:
    """The graph map reduced to what the robot can drive, as arrays for fast shortest paths."""

    ids: list[str]
    index: dict[str, int]
    xy: F64
    """(n, 2) node positions, moved into free space where needed."""
    heading: F64
    kind: list[str]
    instance: npt.NDArray[np.int64]
    corner_key: list[tuple[int, str, int] | None]
    feasible_node: npt.NDArray[np.bool_]
    edges: dict[tuple[int, int], F64]
    """(a, b) -> (k, 2) polyline of the connection (a's point first, b's last)."""
    matrix: Any
    """scipy.sparse CSR of edge lengths."""
    snapped: F64
    """(n,) how far each node was moved into free space (m); inf when it could not be."""
    rejected: dict[str, int] = field(default_factory=dict)


def _snap(pg: PlanningGrid, xy: F64, lateral: F64, away: F64, reach: float) -> tuple[F64, F64]:
    """Move each point along its lateral direction to the nearest free spot within ``reach``,
    preferring the side ``away`` from its plant. Returns positions and moved distances (inf:
    none free)."""
    steps = np.arange(0.0, reach + 1e-9, pg.res / 2)
    offs = np.concatenate([[0.0], np.ravel(np.column_stack([steps[1:], -steps[1:] / 2]))])
    cand = xy[:, None, :] + (offs[None, :, None] * away[:, None, None]) * lateral[:, None, :]
    ok = pg.is_free(cand.reshape(-1, 2)).reshape(len(xy), len(offs))
    first = np.where(ok.any(axis=1), ok.argmax(axis=1), -1)
    out = xy.copy()
    moved = np.full(len(xy), np.inf)
    good = first >= 0
    out[good] = cand[np.flatnonzero(good), first[good]]
    moved[good] = np.abs(offs[first[good]])
    return out, moved


def build_feasible_graph(gm: GraphMap, pg: PlanningGrid, snap: float = 0.5) -> FeasibleGraph:
    import scipy.sparse as sp

    G = gm.graph
    ids = list(G.nodes)
    index = {n: k for k, n in enumerate(ids)}
    attrs = [G.nodes[n] for n in ids]
    xy = np.array([a["xy"] for a in attrs], dtype=np.float64).reshape(-1, 2)
    heading = np.array([float(a["heading"]) for a in attrs])
    kind = [str(a["kind"]) for a in attrs]
    inst = np.array([int(a.get("instance", -1)) for a in attrs], dtype=np.int64)
    ckey: list[tuple[int, str, int] | None] = [
        (int(a["instance"]), str(a.get("side", "")), int(a.get("corner", 0))) if a["kind"] == "corner" else None
        for a in attrs]
    theta = float(gm.meta.get("direction", 0.0))
    nrm = np.array([-math.sin(theta), math.cos(theta)])
    lateral = np.repeat(nrm[None], len(ids), axis=0)
    away = np.array([1.0 if a.get("side") == "left" else -1.0 for a in attrs])
    is_access = np.array([k == "access" for k in kind])
    new_xy, moved = _snap(pg, xy, lateral, away, snap)
    if is_access.any():  # access nodes in the headland: along the row as well
        u = np.array([math.cos(theta), math.sin(theta)])
        out_dir = np.where(np.cos(heading[is_access] - theta) >= 0, 1.0, -1.0)  # outwards
        ax_xy, ax_moved = _snap(pg, xy[is_access], np.repeat(u[None], is_access.sum(), axis=0),
                                out_dir, 2 * snap)
        better = ax_moved < moved[is_access]
        sel = np.flatnonzero(is_access)[better]
        new_xy[sel] = ax_xy[better]
        moved[sel] = ax_moved[better]
    feasible_node = np.isfinite(moved)
    rejected = {"nodes_in_obstacles": int((~feasible_node).sum()), "orientation": 0, "traversability": 0}
    e_list = [(index[a], index[b]) for a, b in G.edges()]
    e_list += _bypasses(e_list, feasible_node)
    ea = np.array([e[0] for e in e_list], dtype=np.int64)
    eb = np.array([e[1] for e in e_list], dtype=np.int64)
    both_corner = ~is_access[ea] & ~is_access[eb]
    turn = np.abs(_wrap(heading[eb] - heading[ea]))
    orient_ok = ~both_corner | (turn <= MAX_TURN + 1e-9)
    rejected["orientation"] = int((~orient_ok).sum())
    node_ok = feasible_node[ea] & feasible_node[eb]
    straight = pg.segments_free(new_xy[ea], new_xy[eb]) & node_ok & orient_ok
    edges: dict[tuple[int, int], F64] = {}
    lengths: list[float] = []
    rows: list[int] = []
    cols: list[int] = []
    for k, (a, b) in enumerate(e_list):
        if not (node_ok[k] and orient_ok[k]):
            continue
        if straight[k]:
            poly = np.vstack([new_xy[a], new_xy[b]])
        else:
            poly = pg.astar(new_xy[a], new_xy[b])  # type: ignore[assignment]
            d = float(np.linalg.norm(new_xy[b] - new_xy[a]))
            if poly is None or _length(poly) > DETOUR_FACTOR * d + DETOUR_EXTRA:
                rejected["traversability"] += 1
                continue
        edges[(a, b)] = poly
        rows.append(a)
        cols.append(b)
        lengths.append(max(_length(poly), 1e-6))
    n = len(ids)
    M = sp.csr_matrix((lengths, (rows, cols)), shape=(n, n))
    return FeasibleGraph(ids, index, new_xy, heading, kind, inst, ckey, feasible_node, edges, M, moved, rejected)


def _bypasses(e_list: list[tuple[int, int]], feasible: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Connections past the nodes that lie in obstacles: from each free node, through the chain of
    blocked nodes that follows it, to the free nodes beyond (a blocked plant's corners would
    otherwise cut the aisle, and every plant along it, off the route). They are checked like
    the graph's own connections (orientation, a drivable path not much longer)."""
    if feasible.all():
        return []
    succ: dict[int, list[int]] = {}
    for a, b in e_list:
        succ.setdefault(a, []).append(b)
    have = set(e_list)
    out: list[tuple[int, int]] = []
    for a in sorted({a for a, b in e_list if feasible[a] and not feasible[b]}):
        stack = [b for b in succ.get(a, []) if not feasible[b]]
        seen = set(stack)
        ends: set[int] = set()
        while stack:
            for c in succ.get(stack.pop(), []):
                if feasible[c]:
                    ends.add(c)
                elif c not in seen:
                    seen.add(c)
                    stack.append(c)
        out += [(a, c) for c in sorted(ends) if c != a and (a, c) not in have]
    return out


def _length(poly: F64) -> float:
    return float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())


@dataclass
class GlobalPlan:
    path: list[int]
    """Node indices of Γ, in order."""
    covered: list[int]
    skipped: dict[int, str]
    """Target id -> why it was skipped."""
    order: list[int]
    """Rows (subgroups) in the order they were planned."""
    dead_end: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    """(n,) nodes reachable from the start that the route could not drive on from (left out of Γ)."""


def find_parent(gm: GraphMap, target: int) -> int:
    """The row (group) an instance belongs to."""
    for r in gm.rows:
        if target in r["instances"]:
            return int(r["id"])
    raise InputError(f"instance {target} is in no row of the graph")


@dataclass
class _Coverage:
    """The corners of each target and those Γ has visited so far (Algorithm 2's bookkeeping)."""

    fg: FeasibleGraph
    corners_of: dict[int, set[tuple[int, str, int]]] = field(default_factory=dict)
    nodes_of: dict[int, list[int]] = field(default_factory=dict)
    visited: set[tuple[int, str, int]] = field(default_factory=set)
    skipped: dict[int, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for k, key in enumerate(self.fg.corner_key):
            if key is not None:
                self.corners_of.setdefault(key[0], set()).add(key)
                self.nodes_of.setdefault(key[0], []).append(k)

    def open_nodes(self, t: int) -> list[int]:
        """The feasible nodes of target t whose corner Γ has not visited."""
        return [k for k in self.nodes_of.get(t, []) if self.fg.corner_key[k] not in self.visited
                and self.fg.feasible_node[k]]

    def fully_covered(self, t: int) -> bool:  # IfFullyCover
        return self.corners_of.get(t, set()) <= self.visited

    def visit(self, k: int) -> None:
        key = self.fg.corner_key[k]
        if key is not None:
            self.visited.add(key)

    def skip(self, t: int) -> None:
        corners = self.corners_of.get(t, set())
        missing = sorted(f"{s}.{c}" for (_, s, c) in corners - self.visited)
        self.skipped[t] = ("no feasible connection reaches its corner(s) " + ", ".join(missing)
                           + (" (covered in part)" if corners & self.visited else ""))


def _shortest_from(fg: FeasibleGraph, cur: int) -> tuple[F64, npt.NDArray[np.int32]]:
    from scipy.sparse.csgraph import dijkstra

    d, pred = dijkstra(fg.matrix, indices=cur, return_predecessors=True)
    return np.asarray(d), np.asarray(pred)


def _nearest_and_feasible(fg: FeasibleGraph, cov: _Coverage, cur: int, v: list[int]) -> list[int] | None:
    """FindNearestAndFeasible: the shortest chain of nodes from ``cur`` to the nearest open,
    reachable node of a target in ``v``; targets with none left are skipped (and leave ``v``)."""
    d, pred = _shortest_from(fg, cur)
    best: tuple[float, int] | None = None
    for t in list(v):
        reach = [k for k in cov.open_nodes(t) if np.isfinite(d[k])]
        if not reach:
            cov.skip(t)
            v.remove(t)
            continue
        k = min(reach, key=lambda j: d[j])
        if best is None or d[k] < best[0]:
            best = (float(d[k]), k)
    if best is None:
        return None
    chain = [best[1]]
    while chain[-1] != cur:
        chain.append(int(pred[chain[-1]]))
    return chain[::-1]


def _plan_connection(fg: FeasibleGraph, cov: _Coverage, path: list[int], v: list[int]) -> list[int]:
    """Algorithm 2: nodes that extend Γ (``path``) until every target of subgroup ``v`` is
    fully covered or skipped."""
    new: list[int] = []
    while v:
        chain = _nearest_and_feasible(fg, cov, (path + new)[-1], v)
        if chain is None:
            break
        for k in chain[1:]:
            new.append(k)
            cov.visit(k)
        for t in list(v):  # a chain may pass and complete other targets too
            if cov.fully_covered(t):
                v.remove(t)
    return new


def round_trip(fg: FeasibleGraph, start: int) -> tuple[FeasibleGraph, npt.NDArray[np.bool_]]:
    """``fg`` reduced to the nodes that can be reached from ``start`` and lead back to it (its
    strongly connected component), and the dead ends: reachable from ``start``, no way back."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import breadth_first_order, connected_components

    _, label = connected_components(fg.matrix, directed=True, connection="strong")
    keep = np.asarray(label == label[start])
    reach = np.zeros(len(keep), dtype=bool)
    reach[breadth_first_order(fg.matrix, start, directed=True, return_predecessors=False)] = True
    if keep.all():
        return fg, ~keep
    M = fg.matrix.tocoo()
    on = keep[M.row] & keep[M.col]
    pruned = sp.csr_matrix((M.data[on], (M.row[on], M.col[on])), shape=M.shape)
    return replace(fg, matrix=pruned), reach & ~keep


def plan_global(gm: GraphMap, fg: FeasibleGraph, targets: list[int], start: int) -> GlobalPlan:
    """Algorithm 1: the global path Γ (node indices) from node ``start`` through ``targets``,
    on the part of the graph the route can always drive on from (``round_trip``)."""
    full = fg
    fg, dead_end = round_trip(fg, start)
    cov = _Coverage(fg)
    V: dict[int, list[int]] = {}
    for t in targets:  # FindParent
        V.setdefault(find_parent(gm, t), []).append(t)
    path = [start]
    order: list[int] = []
    while V:
        d, _ = _shortest_from(fg, path[-1])
        best_row, best_d = None, math.inf  # FindNearestSubgroup
        for r, v in V.items():
            dr = min((d[k] for t in v for k in cov.open_nodes(t)), default=math.inf)
            if best_row is None or dr < best_d:
                best_row, best_d = r, dr
        assert best_row is not None
        order.append(best_row)
        path.extend(_plan_connection(fg, cov, path, V[best_row]))
        del V[best_row]
    if cov.skipped and dead_end.any():  # last, one drive into a dead end: the route may end there
        rest = [t for t in targets if t in cov.skipped]
        for t in rest:
            del cov.skipped[t]
        path.extend(_plan_connection(full, cov, path, rest))
    covered = [t for t in targets if cov.fully_covered(t)]
    for t in targets:
        if t not in covered and t not in cov.skipped:
            cov.skipped[t] = "not fully covered"
    return GlobalPlan(path, covered, cov.skipped, order, dead_end)
