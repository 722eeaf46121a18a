"""Why a target cannot be planned: the corners the route cannot reach and what blocks each.

A target is covered when the route passes all four of its corner view positions. A corner fails
either because no free spot for the robot lies near it (its nearest obstacle is closer than half
the width plus the margin, and snapping sideways found nothing), or because it is free but no
drivable connection of the graph reaches it (the narrowest point of its connections names the
obstacle). Each is an :class:`Unreachable`; :func:`summary` makes the one short line a log
warning or an error carries, the first few reasons and a count.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.io.graph import GraphMap
from phenocli.planning.global_path import FeasibleGraph
from phenocli.planning.occupancy import PlanningGrid

__all__ = ["Unreachable", "explain", "summary"]

F64 = npt.NDArray[np.float64]
SUMMARY_CHARS = 240
"""A summary line stops adding reasons at about this length (an error line stays readable)."""
SUMMARY_FIRST = 3
"""... and after this many reasons."""
SEGMENT_STEP = 0.05
"""Spacing (m) of the points at which a corner's connections are probed for their narrowest point."""


class Unreachable(NamedTuple):
    """One corner of a target that the route cannot reach."""

    instance: int
    corner: str
    """``left.0`` etc., the graph's side and corner number."""
    xy: tuple[float, float]
    blocked_at: tuple[float, float] | None
    """Centre of the obstacle cell that blocks it (None when the grid has none nearby)."""
    cause: str
    """What that cell is: unobserved ground, a collision cell, or its slope and step."""
    reason: str
    """One short sentence."""

    def to_json(self) -> dict[str, object]:
        return {"instance": self.instance, "corner": self.corner, "xy": [round(v, 3) for v in self.xy],
                "blocked_at": None if self.blocked_at is None else [round(v, 3) for v in self.blocked_at],
                "cause": self.cause, "reason": self.reason}


def _narrowest(pg: PlanningGrid, fg: FeasibleGraph, gm: GraphMap, k: int) -> F64:
    """The point of node k's graph connections (straight, to each neighbour) nearest an obstacle."""
    G = gm.graph
    node = fg.ids[k]
    nbrs = sorted(fg.index[n] for n in set(G.successors(node)) | set(G.predecessors(node)))
    if not nbrs:
        return fg.xy[k]
    a, b = fg.xy[k], fg.xy[nbrs]
    n = max(2, int(np.ceil(float(np.linalg.norm(b - a, axis=1).max()) / SEGMENT_STEP)) + 1)
    s = np.linspace(0.0, 1.0, n)[1:]
    pts = (a[None, None, :] + s[None, :, None] * (b - a)[:, None, :]).reshape(-1, 2)
    return pts[int(np.argmin(pg.distance(pts)))]


def _cut_off(pg: PlanningGrid, fg: FeasibleGraph, path: list[int], nodes: list[int]) -> dict[int, bool]:
    """For each node, whether it stands in a connected part of the robot's free space other than
    the one the route starts in (no route exists at all, whatever the graph)."""
    from scipy.ndimage import label

    out = dict.fromkeys(nodes, False)
    if not path or not nodes:
        return out
    parts, _ = label(pg.free)
    pts = np.vstack([fg.xy[path[0]][None], fg.xy[nodes]])
    ins = pg.inside(pts)
    iy, ix = pg.cell(pts[ins])
    comp = np.zeros(len(pts), np.int64)
    comp[ins] = parts[iy, ix]
    if comp[0] == 0:
        return out
    return {k: bool(c > 0 and c != comp[0]) for k, c in zip(nodes, comp[1:], strict=True)}


def explain(gm: GraphMap, fg: FeasibleGraph, pg: PlanningGrid, skipped: list[int], path: list[int],
            dead_end: npt.NDArray[np.bool_] | None = None) -> dict[int, list[Unreachable]]:
    """For each skipped target, its corners that the global path ``path`` (node indices) misses;
    ``dead_end`` marks the nodes the route could reach but not drive on from."""
    on_path = {fg.corner_key[q] for q in path}
    wanted = set(skipped)
    first: dict[tuple[int, str, int], int] = {}  # a corner has a node per heading: the first of them
    for k, key in enumerate(fg.corner_key):
        if key is not None and key[0] in wanted and key not in on_path:
            first.setdefault(key, k)
    missing = list(first.values())
    out: dict[int, list[Unreachable]] = {t: [] for t in skipped}
    if not missing:
        return out
    blocked = [k for k in missing if not fg.feasible_node[k]]
    probe = {k: fg.xy[k] for k in blocked}
    probe.update({k: _narrowest(pg, fg, gm, k) for k in missing if fg.feasible_node[k]})
    where, cause = pg.blockers(np.array([probe[k] for k in missing]))
    need = pg.robot.radius
    cut_off = _cut_off(pg, fg, path, missing)
    for k, w, c in zip(missing, where, cause, strict=True):
        key = fg.corner_key[k]
        assert key is not None
        xy = (float(fg.xy[k, 0]), float(fg.xy[k, 1]))
        at = None if not np.isfinite(w).all() else (float(w[0]), float(w[1]))
        name = f"{key[1]}.{key[2]}"
        there = f" at ({at[0]:.2f}, {at[1]:.2f})" if at is not None else ""
        if not fg.feasible_node[k]:
            d = max(float(pg.distance(fg.xy[k][None])[0]), 0.0)
            reason = (f"corner {name} ({xy[0]:.2f}, {xy[1]:.2f}) is {d:.2f} m from {c}{there}, "
                      f"the robot needs {need:.2f} m")
        elif dead_end is not None and k < len(dead_end) and dead_end[k]:
            reason = (f"corner {name} ({xy[0]:.2f}, {xy[1]:.2f}) lies in a dead end (the route could not "
                      f"drive on from it): {c}{there}")
        elif cut_off[k]:
            reason = (f"corner {name} ({xy[0]:.2f}, {xy[1]:.2f}) lies on drivable ground that no drivable "
                      f"path joins to the start's (the nearest obstacle: {c}{there})")
        else:
            reason = f"corner {name} ({xy[0]:.2f}, {xy[1]:.2f}) has no drivable connection: {c}{there}"
        out[key[0]].append(Unreachable(key[0], name, xy, at, c, reason))
    return out


def target_reason(corners: list[Unreachable], fallback: str) -> str:
    """One line for a target: its first unreachable corner and how many more."""
    if not corners:
        return fallback
    more = f" (and {len(corners) - 1} more corner{'s' if len(corners) > 2 else ''})" if len(corners) > 1 else ""
    return corners[0].reason + more


def summary(reasons: dict[int, str], total: int) -> str:
    """``N of M targets cannot be reached: id: why; id: why; ... and K more`` in one short line."""
    head = f"{len(reasons)} of {total} target{'s' if total != 1 else ''} cannot be reached"
    parts: list[str] = []
    used = len(head)
    for t, why in reasons.items():
        item = f"{t}: {why}"
        if parts and (len(parts) >= SUMMARY_FIRST or used + len(item) + 2 > SUMMARY_CHARS):
            break
        parts.append(item)
        used += len(item) + 2
    line = head + ": " + "; ".join(parts)
    if len(parts) < len(reasons):
        line += f"; and {len(reasons) - len(parts)} more"
    return line


def aisle_widths(gm: GraphMap) -> F64:
    """(rows - 1,) free width (m) of each aisle between neighbouring rows: the rows' spacing less
    half the median width of the plants on each side (their boxes, without the clearance)."""
    G = gm.graph
    if len(gm.rows) < 2:
        return np.zeros(0)
    theta = float(gm.meta.get("direction", 0.0))
    nrm = np.array([-np.sin(theta), np.cos(theta)])
    clearance = float(gm.meta.get("clearance", 0.0))
    half: dict[int, list[float]] = {}
    sides: dict[tuple[int, str], list[float]] = {}
    for _, d in G.nodes(data=True):
        if d["kind"] == "corner":
            sides.setdefault((int(d["instance"]), str(d["side"])), []).append(float(np.dot(d["xy"], nrm)))
    for (inst, side), v in sides.items():
        other = sides.get((inst, "left" if side == "right" else "right"))
        if side == "left" and other:
            half.setdefault(inst, []).append(abs(float(np.mean(v)) - float(np.mean(other))) / 2 - clearance)
    hw = [float(np.median([h for i in r["instances"] for h in half.get(int(i), [])] or [0.0])) for r in gm.rows]
    off = np.array([float(r["offset"]) for r in gm.rows])
    return np.abs(np.diff(off)) - np.array(hw[:-1]) - np.array(hw[1:])


def narrow_aisles(gm: GraphMap, robot_width: float) -> str | None:
    """A short note when every aisle is narrower between the plants than the robot needs."""
    w = aisle_widths(gm)
    if len(w) == 0 or float(w.max()) >= robot_width:
        return None
    return (f"every aisle is narrower between the plants than the robot needs (at most {float(w.max()):.2f} m, "
            f"it needs {robot_width:.2f} m)")
