"""Preview of a plan: the risk grid, the graph, the trajectory by mode and the viewpoints; the
corners it cannot reach, each joined to the obstacle cell that blocks it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from phenocli.io.graph import GraphMap
from phenocli.io.grid import TraverseGrid

__all__ = ["render_plan"]


def render_plan(grid: TraverseGrid, gm: GraphMap, route: Any, path: str | Path, title: str = "",
                baseline: Any = None) -> None:
    from phenocli.viz import figure, save

    fig, ax = figure(11, 9)
    ny, nx = grid.shape
    x0, y0 = grid.origin
    ext = (x0, x0 + nx * grid.resolution, y0, y0 + ny * grid.resolution)
    img = np.where(grid.obstacles(), 1.0, np.clip(grid.cost / max(grid.obstacle_threshold, 1e-6), 0, 1) * 0.5)
    ax.imshow(img, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=1.2, interpolation="nearest")
    G = gm.graph
    for a, b in G.edges():
        (xa, ya), (xb, yb) = G.nodes[a]["xy"], G.nodes[b]["xy"]
        ax.plot([xa, xb], [ya, yb], color="tab:orange", lw=0.4, alpha=0.5)
    cxy = np.array([d["xy"] for _, d in G.nodes(data=True)]).reshape(-1, 2)
    ax.plot(cxy[:, 0], cxy[:, 1], ".", color="tab:orange", ms=2)
    if baseline is not None:
        ax.plot(baseline.xy[:, 0], baseline.xy[:, 1], "-", color="tab:purple", lw=0.8, alpha=0.7,
                label=f"A* baseline ({baseline.stats['turn_rounds_in_aisles']} turn-rounds in aisles)")
    xy, mode = route.xy, route.mode
    samp = np.where(mode == "sample", xy[:, 1], np.nan)
    ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=1.0, label="transit (≤ 1 m/s)")
    ax.plot(xy[:, 0], samp, "-", color="tab:green", lw=2.0, label="sampling (≤ 0.2 m/s)")
    if len(route.viewpoints):
        ax.plot(route.viewpoints[:, 0], route.viewpoints[:, 1], "x", color="tab:red", ms=3, label="viewpoints")
    ax.plot(xy[0, 0], xy[0, 1], "o", color="tab:blue", ms=7, label="start")
    step = max(1, len(xy) // 40)
    ax.quiver(xy[::step, 0], xy[::step, 1], np.cos(route.yaw[::step]), np.sin(route.yaw[::step]),
              color="tab:blue", scale=40, width=0.002)
    cx = [i for i in route.targets if i not in route.skipped]
    _mark_unreachable(ax, route)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.legend(loc="upper left", fontsize=8)
    st = route.stats
    ax.set_title(title or f"{len(cx)} targets covered, {st['length_m']:.0f} m, {st['duration_s']:.0f} s, "
                 f"min clearance {st['min_clearance_m']:.2f} m")
    save(fig, path)


def _mark_unreachable(ax: Any, route: Any) -> None:
    """Red squares on the corners the route cannot reach, a cross on what blocks each, a line
    between, and the skipped targets' ids."""
    un = list(getattr(route, "unreachable", []))
    if not un:
        return
    xy = np.array([u.xy for u in un])
    ax.plot(xy[:, 0], xy[:, 1], "s", color="red", ms=6, mfc="none", mew=1.5,
            label=f"unreachable corners ({len(un)}, {len({u.instance for u in un})} targets skipped)")
    blocked = [u for u in un if u.blocked_at is not None]
    if blocked:
        b = np.array([u.blocked_at for u in blocked])
        c = np.array([u.xy for u in blocked])
        for (x0, y0), (x1, y1) in zip(c, b, strict=True):
            ax.plot([x0, x1], [y0, y1], "--", color="red", lw=0.8)
        ax.plot(b[:, 0], b[:, 1], "x", color="darkred", ms=7, mew=2, label="what blocks them")
    seen: set[int] = set()
    for u in un:
        if u.instance not in seen:
            seen.add(u.instance)
            ax.annotate(str(u.instance), u.xy, xytext=(4, 4), textcoords="offset points", color="red", fontsize=8)
