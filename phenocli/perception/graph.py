"""The graph map (paper III-A-2): eight nodes per instance, two access nodes per row.

Each instance's box, grown by ``clearance``, gives four corners; each corner is a node in both
travel directions along its row (heading along the row or against it). Along each side of a
row (an aisle) the nodes of one direction are chained in that direction only, so a route can
never turn round inside a row: it turns at the access nodes beyond the row ends, which link to
the access nodes of the neighbouring rows.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from phenocli.errors import InputError
from phenocli.io.graph import GraphMap
from phenocli.io.instances import InstanceSet
from phenocli.perception.preview import box_corners
from phenocli.perception.rows import find_rows

__all__ = ["GraphParams", "build_graph", "corner_id"]

SIDES = ("right", "left")  # relative to the row direction


@dataclass(frozen=True)
class GraphParams:
    """Settings of the graph map (``[graph]`` in a ``--config`` file)."""

    clearance: float = 0.3
    """Margin added around each plant's box (m): the corners the robot passes."""
    access_distance: float = 1.5
    """Access nodes stand this far beyond a row's outermost corner (m)."""
    row_tolerance: float | None = None
    """Largest offset of a plant from its row line (m); None: 0.35 x the plant spacing."""
    row_direction_deg: float | None = None
    """Row direction in degrees; None: found from the instance centres."""

    def __post_init__(self) -> None:
        if self.clearance < 0:
            raise InputError(f"clearance must not be negative, got {self.clearance}")
        if not self.access_distance > 0:
            raise InputError(f"access_distance must be positive, got {self.access_distance}")
        if self.row_tolerance is not None and not self.row_tolerance > 0:
            raise InputError(f"row_tolerance must be positive, got {self.row_tolerance}")


def corner_id(instance: int, side: str, end: int, forward: bool) -> str:
    """Node id, e.g. ``i3.left.1.fwd``: instance 3, left side, front corner, heading along."""
    return f"i{instance}.{side}.{end}.{'fwd' if forward else 'bwd'}"


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def build_graph(inst: InstanceSet, params: GraphParams | None = None, **overrides: Any) -> GraphMap:
    """Rows and the directed graph map of ``inst``; ``overrides`` replace fields of ``params``
    (``build_graph(inst, clearance=0.45)``)."""
    import networkx as nx

    p = replace(params or GraphParams(), **overrides)
    clearance, access_distance, tolerance = p.clearance, p.access_distance, p.row_tolerance
    direction = None if p.row_direction_deg is None else math.radians(p.row_direction_deg)
    if not inst.instances:
        raise InputError("no instances: nothing to build a graph from")
    items = inst.instances
    xy = np.array([i.center[:2] for i in items], dtype=np.float64)
    fit = find_rows(xy, tolerance, direction=direction)
    theta = fit.direction
    u = np.array([math.cos(theta), math.sin(theta)])
    nrm = np.array([-u[1], u[0]])
    G = nx.DiGraph()
    rows: list[dict[str, Any]] = []
    starts: list[str] = []
    ends: list[str] = []

    def add_edge(a: str, b: str) -> None:
        pa, pb = G.nodes[a]["xy"], G.nodes[b]["xy"]
        G.add_edge(a, b, length=round(float(math.dist(pa, pb)), 4))

    for r, members in enumerate(fit.rows):
        chains: dict[str, list[tuple[float, str, str]]] = {s: [] for s in SIDES}
        t_all: list[float] = []
        for k in members:
            it = items[int(k)]
            corners = box_corners(it, clearance)
            c0 = np.asarray(it.extra.get("box_center", it.center[:2]), dtype=float)
            side_v = (corners - c0) @ nrm
            t = corners @ u
            for s_idx, side in enumerate(SIDES):
                mine = np.flatnonzero(side_v > 0) if s_idx else np.flatnonzero(side_v <= 0)
                if len(mine) != 2:  # a box turned by 45 degrees: take the two on that side
                    mine = np.argsort(side_v)[2:] if s_idx else np.argsort(side_v)[:2]
                for e, q in enumerate(mine[np.argsort(t[mine])]):
                    for fwd in (True, False):
                        nid = corner_id(it.id, side, e, fwd)
                        G.add_node(nid, kind="corner", instance=int(it.id), row=r, side=side,
                                   corner=e, xy=[float(corners[q, 0]), float(corners[q, 1])],
                                   heading=round(_wrap(theta if fwd else theta + math.pi), 6))
                    chains[side].append((float(t[q]), corner_id(it.id, side, e, True),
                                         corner_id(it.id, side, e, False)))
            t_all.extend(t.tolist())
        off = fit.offsets[r] + float(xy.mean(axis=0) @ nrm)
        t_lo, t_hi = min(t_all) - access_distance, max(t_all) + access_distance
        a_start, a_end = f"row{r}.start", f"row{r}.end"
        for nid, t_a, head in ((a_start, t_lo, theta + math.pi), (a_end, t_hi, theta)):
            p = t_a * u + off * nrm
            G.add_node(nid, kind="access", instance=-1, row=r, xy=[float(p[0]), float(p[1])],
                       heading=round(_wrap(head), 6))
        for side in SIDES:
            ch = sorted(chains[side])
            for (_, f0, b0), (_, f1, b1) in itertools.pairwise(ch):
                add_edge(f0, f1)  # forward chain runs along +u
                add_edge(b1, b0)  # backward chain runs along -u
            add_edge(a_start, ch[0][1])   # enter the row heading along
            add_edge(ch[-1][1], a_end)    # leave it at the far end
            add_edge(a_end, ch[-1][2])    # enter from the far end heading back
            add_edge(ch[0][2], a_start)   # leave it at the near end
        starts.append(a_start)
        ends.append(a_end)
        rows.append({"id": r, "instances": [int(items[int(k)].id) for k in members],
                     "ends": [a_start, a_end], "direction": round(theta, 6),
                     "offset": round(float(off), 4)})
    for r in range(len(rows) - 1):  # turn-rounds: between the access nodes of neighbouring rows
        for a, b in ((starts[r], starts[r + 1]), (ends[r], ends[r + 1])):
            add_edge(a, b)
            add_edge(b, a)
    meta = {"direction": round(theta, 6), "clearance": clearance,
            "access_distance": access_distance, "row_tolerance": round(fit.tolerance, 4)}
    return GraphMap(rows, G, inst.frame, meta)


def render_graph(inst: InstanceSet, gm: GraphMap, path: str, title: str = "") -> None:
    from phenocli.perception.preview import draw_instances
    from phenocli.viz import figure, save

    fig, ax = figure()
    draw_instances(ax, inst, color="0.4")
    G = gm.graph
    pos = {n: d["xy"] for n, d in G.nodes(data=True)}
    for a, b in G.edges():
        (x0, y0), (x1, y1) = pos[a], pos[b]
        kind = "access" if G.nodes[a]["kind"] == G.nodes[b]["kind"] == "access" else "row"
        ax.annotate("", (x1, y1), (x0, y0), arrowprops={
            "arrowstyle": "-|>", "lw": 0.6, "shrinkA": 2, "shrinkB": 2, "mutation_scale": 6,
            "color": "tab:orange" if kind == "access" else "tab:blue", "alpha": 0.7})
    cmap = __import__("matplotlib").colormaps["tab10"]
    for r in gm.rows:
        col = cmap(r["id"] % 10)
        pts = np.array([pos[n] for n in r["ends"]])
        ax.plot(pts[:, 0], pts[:, 1], "--", color=col, lw=0.8)
        ax.plot(pts[:, 0], pts[:, 1], "s", color=col, ms=7)
        ax.annotate(f"row {r['id']}", tuple(pts[1]), fontsize=8, color=col)
    cx = np.array([d["xy"] for _, d in G.nodes(data=True) if d["kind"] == "corner"]).reshape(-1, 2)
    ax.plot(cx[:, 0], cx[:, 1], ".", color="k", ms=2)
    if title:
        ax.set_title(title)
    save(fig, path)
