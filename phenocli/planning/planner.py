"""The motion planner (paper III-B): global path on the graph map, then the local trajectory.

``plan_route`` checks the inputs, runs Algorithms 1-2 (``global_path``), builds the initial path
(A* between nodes of different instances, RRT through preset viewpoints between nodes of one
instance), optimises it (CHOMP), interpolates it (B-spline), gives it a speed profile and
measures it. ``plan_baseline`` visits the same targets greedily with plain A* on the grid.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError, RunError
from phenocli.io.graph import GraphMap
from phenocli.io.grid import TraverseGrid
from phenocli.io.plan import PlanRecord
from phenocli.log import get_logger
from phenocli.planning import local, reachability
from phenocli.planning.global_path import FeasibleGraph, GlobalPlan, build_feasible_graph, plan_global
from phenocli.planning.metrics import coverage, trajectory_stats, turn_rounds
from phenocli.planning.occupancy import PlanningGrid, RobotParams
from phenocli.planning.reachability import Unreachable

__all__ = ["PlanParams", "Route", "check_inputs", "plan_baseline", "plan_route"]

F64 = npt.NDArray[np.float64]
log = get_logger("plan")
START_CANDIDATES = 4
"""A start pose is joined by A* to the nearest of this many free access nodes that it reaches."""
CLEARANCE_REACH = 1.0
"""Clearance (m) is measured exactly from the grid cells up to this far, beyond from the polygons."""
RUN_MIN = 0.2
"""A pass reaches on to its access node only when that lies this far (m) beyond its last corner."""
RRT_FALLBACK_PAD = 1.0
"""Margin (m) of the A* box where RRT's sampling budget runs out between two viewpoints."""


@dataclass
class PlanParams:
    """Settings of ``pheno plan`` (the ``[plan]`` table of ``--config``; the robot in ``[plan.robot]``
    or, for its size, the command's options)."""

    robot: RobotParams = field(default_factory=RobotParams)
    ds: float = 0.05
    """Spacing of the output trajectory (m)."""
    viewpoint_spacing: float = 0.25
    """Spacing of the preset viewpoints around a plant (m)."""
    snap: float = 0.5
    """How far a node may be moved sideways into free space (m)."""
    chomp_iters: int = 100
    """CHOMP iterations."""
    alpha_s: float = 1.0
    """CHOMP weight of smoothness."""
    alpha_c: float = 2.0
    """CHOMP weight of the obstacle cost."""
    alpha_o: float = 0.5
    """CHOMP weight of the pull towards the view positions (Φ_d)."""
    risk_weight: float = 2.0
    """A* edge cost: length x (1 + risk_weight x Υ)."""
    seed: int = 0
    """Seed of the RRT's sampling."""
    pass_curvature: float = 0.8
    """Curvature limit of the aisle passes, as a fraction of 1 / turning radius: the rest is room
    for the spline that joins them to the turns."""
    turn_factor: float = 1.1
    """Radius of the headland turns' arcs, as a multiple of the turning radius."""

    def __post_init__(self) -> None:
        for name in ("ds", "viewpoint_spacing"):
            if not getattr(self, name) > 0:
                raise InputError(f"plan {name} must be > 0 (m), got {getattr(self, name)}")
        for name in ("snap", "alpha_s", "alpha_c", "alpha_o", "risk_weight"):
            if not getattr(self, name) >= 0:
                raise InputError(f"plan {name} must be >= 0, got {getattr(self, name)}")
        if self.chomp_iters < 0:
            raise InputError(f"plan chomp_iters must be >= 0, got {self.chomp_iters}")
        if not 0 < self.pass_curvature <= 1:
            raise InputError(f"plan pass_curvature must be in (0, 1], got {self.pass_curvature}")
        if not self.turn_factor >= 1:
            raise InputError(f"plan turn_factor must be >= 1, got {self.turn_factor}")


@dataclass
class Route:
    """A planned route: the global node path and the timed trajectory."""

    targets: list[int]
    global_path: list[str]
    t_s: F64
    xy: F64
    yaw: F64
    v: F64
    mode: npt.NDArray[np.str_]
    instance: npt.NDArray[np.int64]
    viewpoints: F64
    stats: dict[str, Any]
    skipped: dict[int, str] = field(default_factory=dict)
    """Target id -> why it was skipped (what blocks it)."""
    unreachable: list[Unreachable] = field(default_factory=list)
    """The corners of the skipped targets that the route cannot reach, and what blocks each."""

    def record(self, frame: str, robot: RobotParams) -> PlanRecord:
        """The route as the ``plan.json`` record (times in integer nanoseconds)."""
        from dataclasses import asdict

        return PlanRecord(
            targets=self.targets, global_path=self.global_path,
            t_ns=np.asarray(np.round(self.t_s * 1e9), dtype=np.int64), x=self.xy[:, 0], y=self.xy[:, 1],
            yaw=self.yaw, v=self.v, mode=[str(m) for m in self.mode], instance=self.instance, stats=self.stats,
            skipped=self.skipped, viewpoints=self.viewpoints.tolist(), robot=asdict(robot), frame=frame)


def check_inputs(gm: GraphMap, grid: TraverseGrid) -> list[str]:
    """Refuse a graph and a grid of different maps; return warnings for a partial overlap."""
    warnings: list[str] = []
    if gm.frame != grid.frame:
        raise InputError(f"the graph is in frame {gm.frame!r} and the grid in {grid.frame!r}: "
                         "they are not of the same map")
    xy = np.array([d["xy"] for _, d in gm.graph.nodes(data=True)], dtype=np.float64).reshape(-1, 2)
    if len(xy) == 0:
        raise InputError("the graph has no nodes")
    ins = grid.inside(xy)
    iy, ix = grid.cell_of(xy[ins])
    known = np.zeros(len(xy), bool)
    known[np.flatnonzero(ins)] = grid.known[iy, ix]
    if known.mean() < 0.5:
        raise InputError(f"only {known.sum()} of {len(xy)} graph nodes lie on observed cells of the grid "
                         f"(grid x {grid.origin[0]:.1f}..{grid.origin[0] + grid.shape[1] * grid.resolution:.1f}, "
                         f"y {grid.origin[1]:.1f}..{grid.origin[1] + grid.shape[0] * grid.resolution:.1f}; "
                         f"graph x {xy[:, 0].min():.1f}..{xy[:, 0].max():.1f}, "
                         f"y {xy[:, 1].min():.1f}..{xy[:, 1].max():.1f}): are they from the same map?")
    if not known.all():
        warnings.append(f"{(~known).sum()} of {len(xy)} graph nodes lie outside the grid's observed cells")
    return warnings


def _instances_of(gm: GraphMap) -> list[int]:
    return sorted({int(d["instance"]) for _, d in gm.graph.nodes(data=True) if d["kind"] == "corner"})


def _start_node(gm: GraphMap, fg: FeasibleGraph, pg: PlanningGrid,
                start: tuple[float, float, float] | None, targets: list[int] | None = None
                ) -> tuple[int, F64 | None] | None:
    """The node Γ starts at, and the A* lead-in from the start pose when one was given; None
    when no start pose is given and no access node is in free space.

    Without a start pose: the first row's first access node, unless another free access node
    lies in another part of the graph (reachable there and back) from which more targets can
    be covered, e.g. the farm is split by a terrace step or a wall the robot cannot cross."""
    if start is None:
        first = fg.index[gm.rows[0]["ends"][0] if gm.rows else fg.ids[0]]
        ok = [j for j, kind in enumerate(fg.kind) if kind == "access" and fg.feasible_node[j]]
        if not ok:
            return None
        ok.sort(key=lambda j: j != first)  # stable: the first row's start wins ties
        from scipy.sparse.csgraph import connected_components

        _, label = connected_components(fg.matrix, directed=True, connection="strong")
        first_of: dict[int, int] = {}
        for j in ok:  # one access node for each part, the first row's start first
            first_of.setdefault(int(label[j]), j)
        parts = list(first_of.values())
        if len(parts) == 1 or targets is None:
            return parts[0], None
        return max(parts, key=lambda j: len(plan_global(gm, fg, targets, j).covered)), None
    p = np.array(start[:2], dtype=np.float64)
    if not pg.inside(p[None])[0]:
        raise InputError(f"--start {p[0]:.2f},{p[1]:.2f} lies outside the grid")
    if not pg.is_free(p[None])[0]:
        d = float(pg.distance(p[None])[0])
        raise InputError(f"--start {p[0]:.2f},{p[1]:.2f} is inside an obstacle or closer than "
                         f"{pg.robot.radius:.2f} m to one (clearance {max(d, 0):.2f} m)")
    cand = [j for j, kind in enumerate(fg.kind) if kind == "access" and fg.feasible_node[j]]
    cand.sort(key=lambda j: float(np.linalg.norm(fg.xy[j] - p)))
    for j in cand[:START_CANDIDATES]:
        lead = pg.astar(p, fg.xy[j])
        if lead is not None:
            return j, lead
    raise InputError(f"--start {p[0]:.2f},{p[1]:.2f}: no free path to an access node of the graph")


def _lateral(gm: GraphMap) -> F64:
    th = float(gm.meta.get("direction", 0.0))
    return np.array([-math.sin(th), math.cos(th)])


def _clearance(pg: PlanningGrid, grid: TraverseGrid, P: F64, reach: float = CLEARANCE_REACH) -> F64:
    """(n,) clearance of the points to the obstacle polygons: exact from the grid cells (the
    polygons are their union) up to ``reach``; the polygons only when every point is farther."""
    c = pg.clearance(P, reach=reach)
    if len(c) and c.min() >= reach:
        from phenocli.traverse.polygons import ObstacleIndex, obstacle_polygons

        c = ObstacleIndex(obstacle_polygons(grid)).distance(P)
    return c


def _same_pass(gm: GraphMap, fg: FeasibleGraph, a: int, b: int) -> bool:
    ka, kb = fg.corner_key[a], fg.corner_key[b]
    if ka is None or kb is None or ka[1] != kb[1]:
        return False
    G = gm.graph
    if G.nodes[fg.ids[a]].get("row") != G.nodes[fg.ids[b]].get("row"):
        return False
    return abs(math.remainder(float(fg.heading[a] - fg.heading[b]), 2 * math.pi)) < 1e-6


@dataclass
class _Span:
    """One pass of Γ's positions first..last (corner nodes), with its run-in from the access node
    before it and its run-out to the access node after it (straight on, out of the aisle)."""

    first: int
    last: int
    start: F64
    """Where the pass begins (the run-in's start, or the first view position)."""
    end: F64
    heading: tuple[float, float]
    run_in: bool
    run_out: bool
    smooth: bool


class _Passes(NamedTuple):
    """The aisle passes along Γ (see :func:`_passes`)."""

    eff: dict[int, F64]
    """The view position at each position q of Γ (the node, or where its pass crosses it)."""
    seg_poly: dict[int, F64]
    """The pass's polyline from position q to q + 1."""
    locked: set[int]
    """Positions q whose polyline keeps the curvature limit (later steps keep it as it is)."""
    moved: list[float]
    """How far each view position moved (m)."""
    spans: list[_Span]


def _passes(gm: GraphMap, fg: FeasibleGraph, pg: PlanningGrid, path: list[int], max_curv: float | None,
            warnings: list[str], run: float = 0.5) -> _Passes:
    """For each run of Γ along one side of a row, the forward-only pass (``aisle.plan_pass``).

    A pass reaches on from its first and last corner, on its own line, by ``run`` metres towards
    the access node before and after it (where Γ has one; at most to its along-row position): the
    turns begin and end in the headland, with the pass's heading, rather than at a kink beside
    a plant. Returns the view position at each
    position of Γ (the node, or where its pass crosses it); the polyline of the pass from position
    q to q + 1 (for a run-in or run-out, from its start or to its end: the access node itself is
    not on it); the positions q whose polyline keeps the curvature limit ``max_curv`` (the later
    steps keep those as they are); how far each view position moved; and the passes. What the
    passes could not do goes to ``warnings``.
    """
    from phenocli.planning.aisle import plan_pass

    eff = {q: fg.xy[k] for q, k in enumerate(path)}
    seg_poly: dict[int, F64] = {}
    locked: set[int] = set()
    moved: list[float] = []
    spans: list[_Span] = []
    i = 0
    while i < len(path):
        j = i
        while j + 1 < len(path) and _same_pass(gm, fg, path[j], path[j + 1]):
            j += 1
        if j > i:
            ks = path[i:j + 1]
            h = float(fg.heading[ks[0]])
            d = np.array([math.cos(h), math.sin(h)])
            n = np.array([-d[1], d[0]])
            xy = fg.xy[ks]
            tk = xy @ d
            # the run-in and run-out: to the access nodes' position along the row, on the pass's line
            ext_in = i > 0 and fg.kind[path[i - 1]] == "access" and float(fg.xy[path[i - 1]] @ d) < tk[0] - RUN_MIN
            ext_out = (j + 1 < len(path) and fg.kind[path[j + 1]] == "access"
                       and float(fg.xy[path[j + 1]] @ d) > tk[-1] + RUN_MIN)
            pts = [xy]
            if ext_in:
                t_in = max(float(fg.xy[path[i - 1]] @ d), float(tk[0]) - run)
                pts.insert(0, (t_in * d + float(xy[0] @ n) * n)[None])
            if ext_out:
                t_out = min(float(fg.xy[path[j + 1]] @ d), float(tk[-1]) + run)
                pts.append((t_out * d + float(xy[-1] @ n) * n)[None])
            ap = plan_pass(pg, np.vstack(pts), d, max_curv=max_curv)
            if ap is None and (ext_in or ext_out):  # the headland is blocked: the corners alone
                ext_in = ext_out = False
                ap = plan_pass(pg, xy, d, max_curv=max_curv)
            if ap is not None:
                o = 1 if ext_in else 0
                nodes = ap.nodes
                tn = nodes @ d
                for q in range(i, j + 1):
                    eff[q] = nodes[q - i + o]
                gap = float(ap.t[1] - ap.t[0]) / 4 if len(ap.t) > 1 else 0.0
                for q in range(i - o, j + (1 if ext_out else 0)):
                    ta, tb = tn[q - i + o], tn[q + 1 - i + o]
                    # the pass's points between the nodes, none within a quarter step of one
                    inner = ap.line[(ap.t > ta + gap) & (ap.t < tb - gap)]
                    seg_poly[q] = np.vstack([nodes[q - i + o][None], inner, nodes[q + 1 - i + o][None]])
                    if ap.smooth:
                        locked.add(q)
                moved.extend(ap.moved[o:o + j - i + 1].tolist())
                spans.append(_Span(i, j, nodes[0], nodes[-1], ap.heading, ext_in, ext_out, ap.smooth))
                for w in ap.warnings:
                    log.warning(w)
                    warnings.append(w)
            else:
                a, b = fg.xy[ks[0]], fg.xy[ks[-1]]
                w = (f"no forward-only pass keeps the clearance along {fg.ids[ks[0]]} ({a[0]:.2f}, {a[1]:.2f}) .. "
                     f"{fg.ids[ks[-1]]} ({b[0]:.2f}, {b[1]:.2f}): the nodes are joined directly")
                log.warning(w)
                warnings.append(w)
        i = j + 1
    return _Passes(eff, seg_poly, locked, moved, spans)


def _turns(fg: FeasibleGraph, pg: PlanningGrid, path: list[int], spans: list[_Span],
           radius: float, start_free: bool = False) -> tuple[dict[int, F64], set[int]]:
    """The headland turns: from the end of one smooth pass to the start of the next, where only
    access nodes lie between them, a Dubins path (``local.turn``) instead of the pieces through
    those access nodes; with ``start_free`` (no start pose given) the same from Γ's start node to
    the first pass. Returns the turn to put before position q's piece and the positions whose
    pieces it replaces."""
    turn_at: dict[int, F64] = {}
    skip: set[int] = set()
    if start_free and spans and spans[0].run_in and spans[0].smooth \
            and all(fg.kind[path[q]] == "access" for q in range(spans[0].first)):
        # from the start node (the robot's heading there is not given: towards the first pass)
        a0, b0 = fg.xy[path[0]], spans[0].start
        h0 = math.atan2(float(b0[1] - a0[1]), float(b0[0] - a0[0]))
        poly = local.turn(pg, a0, h0, b0, spans[0].heading[0], radius)
        if poly is not None:
            turn_at[0] = poly
            skip.update(range(0, spans[0].first - 1))
    for a, b in itertools.pairwise(spans):
        if not (a.run_out and b.run_in and a.smooth and b.smooth):
            continue
        if not all(fg.kind[path[q]] == "access" for q in range(a.last + 1, b.first)):
            continue
        poly = local.turn(pg, a.end, a.heading[1], b.start, b.heading[0], radius)
        if poly is not None:
            turn_at[a.last + 1] = poly
            skip.update(range(a.last + 1, b.first - 1))
    return turn_at, skip


def _check_result(P: F64, clearance: F64, kappa: F64, robot: RobotParams, warnings: list[str]) -> None:
    """Say where the trajectory breaks the robot's clearance or turning radius (never silently)."""
    low = np.flatnonzero(clearance < robot.radius)
    if len(low):
        k = int(low[np.argmin(clearance[low])])
        w = (f"the trajectory comes within {clearance[k]:.3f} m of an obstacle near ({P[k, 0]:.2f}, {P[k, 1]:.2f}) "
             f"({len(low)} points), less than half the width plus the margin ({robot.radius:.3f} m)")
        log.warning(w)
        warnings.append(w)
    sharp = np.flatnonzero(kappa > 1.0 / robot.min_turn_radius + 1e-6)
    if len(sharp):
        k = int(sharp[np.argmax(kappa[sharp])])
        w = (f"the trajectory turns with a radius of {1 / kappa[k]:.2f} m near ({P[k, 0]:.2f}, {P[k, 1]:.2f}) "
             f"({len(sharp)} points), less than the robot's turning radius ({robot.min_turn_radius:.2f} m)")
        log.warning(w)
        warnings.append(w)


# -- the stages of plan_route ------------------------------------------------------------------------
PIECE_STEP = 0.1
"""Spacing (m) at which the free pieces are resampled for CHOMP (locked passes keep their points)."""
CHOMP_REACH = 2
"""CHOMP sees each free point with this many points on either side (its differences reach two)."""
JOIN_TOL = 1e-6
"""Pieces whose ends are farther apart than this (m) are joined by an A* connection."""
FULL_COVER = 4
"""View positions a target has (its four corners): covered by the trajectory when all are."""


class _Timer:
    """Seconds per named stage, and the total since it was made."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def stage(self, name: str, since_start: bool = False) -> Iterator[None]:
        t = self.t0 if since_start else time.perf_counter()
        yield
        self.seconds[f"{name}_s"] = time.perf_counter() - t

    def rounded(self) -> dict[str, float]:
        return {**{k: round(v, 4) for k, v in self.seconds.items()},
                "total_s": round(time.perf_counter() - self.t0, 4)}


@dataclass
class _Piece:
    """One stretch of the initial path."""

    poly: F64
    mode: str
    """``transit`` or ``sample``."""
    instance: int
    """The target it samples (-1: transit)."""
    locked: bool
    """A smooth pass or turn: its points stay as they are (CHOMP and the spline leave them)."""


@dataclass
class _Pieces:
    """The initial path as it is built: pieces joined end to end, and the viewpoints used."""

    pg: PlanningGrid
    items: list[_Piece] = field(default_factory=list)
    viewpoints: list[F64] = field(default_factory=list)

    def add(self, poly: F64, mode: str, instance: int, locked: bool) -> None:
        """Append a piece; where it does not begin where the last one ended (a pass's run-in
        after a turn that could not be planned), an A* connection first."""
        if self.items and float(np.linalg.norm(poly[0] - self.items[-1].poly[-1])) > JOIN_TOL:
            a = self.items[-1].poly[-1]
            free = self.pg.is_free(poly)
            if not free[0] and free.any():  # a run-in that starts in an obstacle's margin: join where it is free
                poly = poly[int(np.argmax(free)):]
            gap = self.pg.astar(a, poly[0])
            if gap is None:
                raise RunError(f"A* found no path from ({a[0]:.2f}, {a[1]:.2f}) to "
                               f"({poly[0][0]:.2f}, {poly[0][1]:.2f})")
            self.add(gap, "transit", -1, False)
        self.items.append(_Piece(poly, mode, instance, locked))


class _Joined(NamedTuple):
    """The pieces as one array of points, with each point's mode, instance and whether it is fixed."""

    Q: F64
    mode: npt.NDArray[np.str_]
    instance: npt.NDArray[np.int64]
    fixed: npt.NDArray[np.bool_]
    w_desired: F64
    """1 where the point is a view position CHOMP pulls towards (Φ_d), else 0."""


class _Timed(NamedTuple):
    """The interpolated trajectory with its speed profile."""

    P: F64
    t_s: F64
    v: F64
    yaw: F64
    kappa: F64
    mode: npt.NDArray[np.str_]
    instance: npt.NDArray[np.int64]


def _resolve_targets(gm: GraphMap, targets: list[int] | None) -> list[int]:
    known_ids = _instances_of(gm)
    if targets is None:
        targets = known_ids
    bad = sorted(set(targets) - set(known_ids))
    if bad:
        raise InputError(f"targets {', '.join(map(str, bad))} are not instances of the graph "
                         f"(it has {len(known_ids)}: {known_ids[0]}..{known_ids[-1]})" if known_ids
                         else "the graph has no instances")
    out = list(dict.fromkeys(targets))
    if not out:
        raise InputError("no targets")
    return out


def _skip_unreachable(gm: GraphMap, fg: FeasibleGraph, pg: PlanningGrid, gp: GlobalPlan,
                      targets: list[int]) -> list[Unreachable]:
    """Name in ``gp.skipped`` what blocks each skipped target; warn with a count and the first few
    (plan.json lists them all); fail, in one short line, when nothing can be covered."""
    corners = reachability.explain(gm, fg, pg, list(gp.skipped), gp.path, gp.dead_end)
    for t in gp.skipped:
        gp.skipped[t] = reachability.target_reason(corners[t], gp.skipped[t])
    if gp.skipped:
        line = reachability.summary(gp.skipped, len(targets))
        if not gp.covered:
            narrow = reachability.narrow_aisles(gm, 2 * pg.robot.radius)
            raise RunError(f"no target can be planned: {narrow + '; ' if narrow else ''}{line}")
        log.warning(f"{line} (skipped; plan.json lists every reason)")
    return [u for t in gp.skipped for u in corners[t]]


def _no_start(gm: GraphMap, fg: FeasibleGraph, pg: PlanningGrid, targets: list[int]) -> RunError:
    """The error when no access node is free: what blocks the first of them, and the targets."""
    acc = [k for k, kind in enumerate(fg.kind) if kind == "access"]
    where, why = pg.blockers(fg.xy[acc[:1]]) if acc else (np.zeros((0, 2)), [])
    first = (f"; e.g. {fg.ids[acc[0]]} ({fg.xy[acc[0], 0]:.2f}, {fg.xy[acc[0], 1]:.2f}) is blocked by "
             f"{why[0]} at ({where[0, 0]:.2f}, {where[0, 1]:.2f})") if acc and np.isfinite(where).all() else ""
    return RunError(f"no target can be planned: none of the graph's {len(acc)} access nodes is in free space "
                    f"for this robot (it needs {pg.robot.radius:.2f} m of clearance){first}; "
                    f"{len(targets)} targets not planned")


def _initial_path(gm: GraphMap, fg: FeasibleGraph, pg: PlanningGrid, gp: GlobalPlan, s_node: int,
                  lead: F64 | None, p: PlanParams, warnings: list[str]) -> tuple[_Pieces, _Passes]:
    """A* between instances, RRT through viewpoints within one; the aisle passes and the
    headland turns where they could be planned."""
    rng = np.random.default_rng(p.seed)
    lat = _lateral(gm)
    pieces = _Pieces(pg)
    if lead is not None:
        pieces.add(lead, "transit", -1, False)
    else:
        pieces.items.append(_Piece(fg.xy[s_node][None].copy(), "transit", -1, False))  # where Γ starts
    # the passes along one side of a row: forward-only lateral profiles through the corners, and
    # the turns in the headland between them
    path = gp.path
    ps = _passes(gm, fg, pg, path, p.pass_curvature / p.robot.min_turn_radius, warnings, run=p.robot.min_turn_radius)
    turn_at, skip = _turns(fg, pg, path, ps.spans, p.robot.min_turn_radius * p.turn_factor, start_free=lead is None)
    # a piece samples while the robot passes a target: between its two corners on one side
    is_target = set(gp.covered)
    open_t: list[int] = []
    for qi in range(len(path) - 1):
        a, b = path[qi], path[qi + 1]
        ka = fg.corner_key[a]
        if ka is not None and ka[0] in is_target:
            if ka[0] in open_t:
                open_t.remove(ka[0])
            else:
                open_t.append(ka[0])
        if fg.kind[a] == "access":
            open_t.clear()
        if qi in turn_at:
            pieces.add(turn_at[qi], "transit", -1, True)
        if qi in skip:
            continue
        kb = fg.corner_key[b]
        if open_t and ka is not None and kb is not None:
            poly = _sampling_piece(pg, ps, qi, ka, lat, open_t[0], p, rng, pieces)
            pieces.add(poly, "sample", open_t[0], qi in ps.locked)
        else:
            pieces.add(_transit_piece(fg, pg, ps, qi, a, b), "transit", -1, qi in ps.locked)
    return pieces, ps


def _sampling_piece(pg: PlanningGrid, ps: _Passes, qi: int, ka: tuple[int, str, int], lat: F64, target: int,
                    p: PlanParams, rng: np.random.Generator, pieces: _Pieces) -> F64:
    """From view position qi to qi + 1 past a target: the aisle pass where there is one, else
    RRT-Connect through preset viewpoints (A* where RRT's budget runs out)."""
    if qi in ps.seg_poly:
        poly = ps.seg_poly[qi]
        pieces.viewpoints.append(local.resample(poly, p.viewpoint_spacing)[0])
        return poly
    away = 1.0 if ka[1] == "left" else -1.0
    vp = local.viewpoints(pg, ps.eff[qi], ps.eff[qi + 1], p.viewpoint_spacing, lat, away)
    pieces.viewpoints.append(vp)
    parts = [vp[:1]]
    for q0, q1 in itertools.pairwise(vp):
        seg = local.rrt_connect(pg, q0, q1, rng)
        if seg is None:  # RRT's sampling budget ran out in a tight spot: A* is complete
            seg = pg.astar(q0, q1, pad=RRT_FALLBACK_PAD)
        if seg is None:
            raise RunError(f"RRT found no path between viewpoints of instance {target}")
        parts.append(seg[1:])
    return np.vstack(parts)


def _transit_piece(fg: FeasibleGraph, pg: PlanningGrid, ps: _Passes, qi: int, a: int, b: int) -> F64:
    """From view position qi to qi + 1 in transit: the pass, the graph's own connection, or A*."""
    pa, pb = ps.eff[qi], ps.eff[qi + 1]
    found: F64 | None
    if qi in ps.seg_poly:
        found = ps.seg_poly[qi]
    elif np.array_equal(pa, fg.xy[a]) and np.array_equal(pb, fg.xy[b]):
        found = fg.edges.get((a, b))
    else:
        found = None
    if found is None:
        found = pg.astar(pa, pb)
        if found is None:
            raise RunError(f"A* found no path from {fg.ids[a]} to {fg.ids[b]}")
    return found


def _join(pieces: list[_Piece]) -> _Joined:
    """The pieces as one array: free pieces resampled, locked ones as they are, nodes fixed."""
    Qs: list[F64] = []
    modes: list[npt.NDArray[np.str_]] = []
    insts: list[npt.NDArray[np.int64]] = []
    fixed: list[npt.NDArray[np.bool_]] = []
    wdes: list[F64] = []
    for k, pc in enumerate(pieces):
        poly = pc.poly
        if pc.locked or len(poly) < 2:  # a smooth pass or turn: its own points (a step apart)
            q = poly[np.r_[True, np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-9]]
        else:
            q, _ = local.resample(poly, PIECE_STEP)
        if k > 0:
            q = q[1:]
            if pc.mode == "sample":  # the node that starts a sampling piece samples too
                modes[-1][-1], insts[-1][-1], wdes[-1][-1] = "sample", pc.instance, 1.0
            if pc.locked:
                fixed[-1][-1] = True
        Qs.append(q)
        modes.append(np.full(len(q), pc.mode))
        insts.append(np.full(len(q), pc.instance))
        fixed.append(np.full(len(q), pc.locked))
        wdes.append(np.full(len(q), 1.0 if pc.mode == "sample" else 0.0))
    fix = np.concatenate(fixed)
    fix[0] = fix[-1] = True  # the end states (start and goal) are fixed
    return _Joined(np.vstack(Qs), np.concatenate(modes), np.concatenate(insts), fix, np.concatenate(wdes))


def _optimise(pg: PlanningGrid, j: _Joined, p: PlanParams) -> F64:
    """CHOMP on the free points; view positions pull through f_o (Φ_d). It sees them with two
    fixed ones on either side (all its differences reach one point), the long fixed passes and
    turns left out."""
    near = np.convolve((~j.fixed).astype(float), np.ones(2 * CHOMP_REACH + 1), mode="same") > 0
    sub = np.flatnonzero(near)
    Qopt = j.Q.copy()
    if len(sub):
        Qopt[sub] = local.chomp(pg, j.Q[sub], j.fixed[sub], desired=j.Q[sub].copy(), w_desired=j.w_desired[sub],
                                alpha_s=p.alpha_s, alpha_c=p.alpha_c, alpha_o=p.alpha_o, iters=p.chomp_iters)
    return Qopt


def _timed(P: F64, mode: npt.NDArray[np.str_], instance: npt.NDArray[np.int64], robot: RobotParams) -> _Timed:
    """The speed profile (sampling and transit limits), heading and curvature of a path."""
    v_max = np.where(mode == "sample", robot.v_sample, robot.v_transit)
    v, t_s = local.speed_profile(P, v_max, robot)
    d = np.gradient(P, axis=0)
    return _Timed(P, t_s, v, np.arctan2(d[:, 1], d[:, 0]), local.curvature(P), mode, instance)


def _interpolate(pg: PlanningGrid, j: _Joined, Qopt: F64, p: PlanParams) -> tuple[_Timed, dict[str, int]]:
    """The B-spline through the optimised points, made drivable (Dubins arcs where it turns too
    sharply or cuts too close), each point with the mode of its nearest optimised point, timed."""
    from scipy.spatial import cKDTree

    P = local.bspline_between(Qopt, j.fixed, p.ds, pg=pg, r_req=p.robot.radius)
    P, fix_info = local.drivable(P, pg, p.ds)
    _, near = cKDTree(Qopt).query(P)
    return _timed(P, j.mode[near], j.instance[near], p.robot), fix_info


def _measure(gm: GraphMap, grid: TraverseGrid, fg: FeasibleGraph, pg: PlanningGrid, gp: GlobalPlan, ps: _Passes,
             tr: _Timed, targets: list[int], fix_info: dict[str, int], p: PlanParams,
             warnings: list[str]) -> dict[str, Any]:
    clearance = _clearance(pg, grid, tr.P)
    is_target = set(gp.covered)
    view: dict[int, dict[tuple[str, int], F64]] = {}
    for qi, k in enumerate(gp.path):  # the view positions the passes went through
        key = fg.corner_key[k]
        if key is not None and key[0] in is_target:
            view.setdefault(key[0], {})[key[1:]] = ps.eff[qi]  # type: ignore[index]
    cov = coverage({t: np.array(list(c.values())) for t, c in view.items()}, tr.P, tr.mode == "sample")
    stats = trajectory_stats(tr.P, tr.v, tr.t_s, tr.mode, clearance, tr.kappa, p.robot)
    _check_result(tr.P, clearance, tr.kappa, p.robot, warnings)
    stats.update({
        "planner": "graph",
        "targets": len(targets), "covered": len(gp.covered), "skipped": len(gp.skipped),
        "fully_covered_by_trajectory": int(sum(1 for t in gp.covered if cov.get(t, 0) >= FULL_COVER)),
        "turn_rounds_in_aisles": turn_rounds(gm, tr.P),
        "rows_order": gp.order,
        "nodes_moved_into_free_space": int((fg.snapped > 1e-9).sum() - (~np.isfinite(fg.snapped)).sum()),
        "nodes_in_obstacles": int((~fg.feasible_node).sum()),
        "view_positions_moved_max_m": round(max(ps.moved, default=0.0), 3),
        "view_positions_moved_over_10cm": int(sum(m > 0.1 for m in ps.moved)),
        "dubins_repairs": fix_info["repaired"], "dubins_unrepaired": fix_info["unrepaired"],
        "edges_rejected": fg.rejected,
        "warnings": warnings,
    })
    return stats


def plan_route(gm: GraphMap, grid: TraverseGrid, targets: list[int] | None,
               start: tuple[float, float, float] | None = None, params: PlanParams | None = None,
               pg: PlanningGrid | None = None) -> Route:
    """Plan the route through ``targets`` (instance ids; None: every instance). Targets that
    cannot be reached are skipped, each with what blocks it (``Route.skipped``,
    ``Route.unreachable``); only when none can be covered is it an error (RunError)."""
    p = params or PlanParams()
    clock = _Timer()
    with clock.stage("grid", since_start=True):
        warnings = check_inputs(gm, grid)
        for w in warnings:
            log.warning(w)
        targets = _resolve_targets(gm, targets)
        pg = pg or PlanningGrid(grid, p.robot, p.risk_weight)
    with clock.stage("feasibility"):
        fg = build_feasible_graph(gm, pg, p.snap)
    start_at = _start_node(gm, fg, pg, start, targets)
    if start_at is None:
        raise _no_start(gm, fg, pg, targets)
    s_node, lead = start_at
    with clock.stage("global"):
        gp = plan_global(gm, fg, targets, s_node)
        unreachable = _skip_unreachable(gm, fg, pg, gp, targets)
    with clock.stage("initial"):
        pieces, ps = _initial_path(gm, fg, pg, gp, s_node, lead, p, warnings)
    with clock.stage("chomp"):
        joined = _join(pieces.items)
        Qopt = _optimise(pg, joined, p)
    with clock.stage("bspline_speed"):
        tr, fix_info = _interpolate(pg, joined, Qopt, p)
    with clock.stage("measure"):
        stats = _measure(gm, grid, fg, pg, gp, ps, tr, targets, fix_info, p, warnings)
        stats["unreachable"] = [u.to_json() for u in unreachable]
    stats["timings"] = clock.rounded()
    vps = np.vstack(pieces.viewpoints) if pieces.viewpoints else np.zeros((0, 2))
    return Route(targets=targets, global_path=[fg.ids[k] for k in gp.path], t_s=tr.t_s, xy=tr.P, yaw=tr.yaw, v=tr.v,
                 mode=tr.mode, instance=tr.instance, viewpoints=vps, stats=stats, skipped=gp.skipped,
                 unreachable=unreachable)


def plan_baseline(gm: GraphMap, grid: TraverseGrid, targets: list[int],
                  start: tuple[float, float, float] | None = None, params: PlanParams | None = None,
                  pg: PlanningGrid | None = None) -> Route:
    """The comparison planner: plain A* on the grid, no graph. From the start it goes to the
    nearest (straight-line) unvisited corner of any target, A* each time, until all are seen."""
    from scipy.spatial import cKDTree

    p = params or PlanParams()
    clock = _Timer()
    pg = pg or PlanningGrid(grid, p.robot, p.risk_weight)
    fg = build_feasible_graph(gm, pg, p.snap)  # the same free view positions as the planner
    start_at = _start_node(gm, fg, pg, start, targets)  # checks the start pose like the planner does
    if start_at is None:
        raise _no_start(gm, fg, pg, targets)
    pos = fg.xy[start_at[0]] if start is None else np.array(start[:2], dtype=np.float64)
    todo: dict[tuple[int, str, int], F64] = {}
    for k, key in enumerate(fg.corner_key):
        if key is not None and key[0] in targets and fg.feasible_node[k]:
            todo.setdefault(key, fg.xy[k])
    parts = [pos[None]]
    inst_parts = [np.array([-1])]
    mode_parts = [np.array(["transit"])]
    prev: tuple[int, str, int] | None = None
    unreachable = 0
    while todo:
        keys = list(todo)
        c = np.array([todo[k] for k in keys])
        j = int(np.argmin(np.linalg.norm(c - pos, axis=1)))
        key = keys[j]
        del todo[key]
        path = pg.astar(pos, c[j])
        if path is None:
            unreachable += 1
            continue
        q, _ = local.resample(path, PIECE_STEP)
        parts.append(q[1:])
        same_side = prev is not None and prev[:2] == key[:2]
        inst_parts.append(np.full(len(q) - 1, key[0] if same_side else -1))
        mode_parts.append(np.full(len(q) - 1, "sample" if same_side else "transit"))
        prev = key
        pos = c[j]
    P0 = np.vstack(parts)
    P, _ = local.resample(P0, p.ds)
    _, near = cKDTree(P0).query(P)
    tr = _timed(P, np.concatenate(mode_parts)[near], np.concatenate(inst_parts)[near], p.robot)
    clearance = _clearance(pg, grid, P)
    stats = trajectory_stats(P, tr.v, tr.t_s, tr.mode, clearance, tr.kappa, p.robot)
    stats.update({"planner": "astar-greedy", "targets": len(targets), "unreachable_corners": unreachable,
                  "turn_rounds_in_aisles": turn_rounds(gm, P),
                  "timings": {"total_s": clock.rounded()["total_s"]}})
    return Route(targets=targets, global_path=[], t_s=tr.t_s, xy=P, yaw=tr.yaw, v=tr.v, mode=tr.mode,
                 instance=tr.instance, viewpoints=np.zeros((0, 2)), stats=stats)
