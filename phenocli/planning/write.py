"""The files of a plan: ``plan.json`` (+ CSV), the baseline's plan, the preview PNG and the bag."""

from __future__ import annotations

from pathlib import Path

from phenocli.io.graph import GraphMap
from phenocli.io.grid import TraverseGrid
from phenocli.io.plan import write_plan, write_plan_csv
from phenocli.planning.occupancy import RobotParams
from phenocli.planning.planner import Route

__all__ = ["write_route"]


def write_route(output: Path, route: Route, gm: GraphMap, grid: TraverseGrid, robot: RobotParams,
                baseline: Route | None = None, preview: Path | None = None, bag: Path | None = None) -> None:
    """Write ``output`` (plan.json), ``<stem>.csv`` and the preview (default ``<stem>.png``); with a
    ``baseline``, ``<stem>.baseline.json`` and its figures in the route's stats; with ``bag``, a
    ROS1 bag holding the route as a latched nav_msgs/Path on /plan."""
    from phenocli.planning.preview import render_plan

    if baseline is not None:
        route.stats["baseline"] = {k: v for k, v in baseline.stats.items() if k != "timings"}
        write_plan(output.with_name(output.stem + ".baseline.json"), baseline.record(gm.frame, robot))
    rec = route.record(gm.frame, robot)
    write_plan(output, rec)
    write_plan_csv(output.with_suffix(".csv"), rec)
    render_plan(grid, gm, route, preview or output.with_suffix(".png"), baseline=baseline)
    if bag is not None:
        from phenocli.ros.writer import BagWriter

        with BagWriter(bag) as w:
            msg = w.path_msg(0, gm.frame, route.xy, route.yaw, rec.t_ns)
            w.write("/plan", "nav_msgs/msg/Path", msg, 0, latching=True)
