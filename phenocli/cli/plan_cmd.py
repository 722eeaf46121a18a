"""``pheno plan``: the route that visits and circles the chosen plants."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, check_suffix, start, write_settings


def _targets(text: str | None) -> list[int] | None:
    if text is None:
        return None
    from phenocli.errors import InputError

    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise InputError(f"--targets needs instance ids like 3,7,12, got {text!r}") from exc


def _start(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    from phenocli.errors import InputError

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError as exc:
        raise InputError(f"--start needs x,y,yaw (metres, radians), got {text!r}") from exc
    if len(v) == 2:
        v.append(0.0)
    if len(v) != 3:
        raise InputError(f"--start needs x,y,yaw (metres, radians), got {text!r}")
    return (v[0], v[1], v[2])


def plan_command(
    ctx: typer.Context,
    graph: Annotated[Path, typer.Argument(help="graph.json from pheno graph.")],
    traverse: Annotated[Path, typer.Option(help="traverse.npz from pheno traverse (the same map).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="plan.json to write (plan.csv and "
                                         "plan.png beside it).")],
    targets: Annotated[Optional[str], typer.Option(help="Instance ids to visit, e.g. 3,7,12.")] = None,
    all_: Annotated[bool, typer.Option("--all", help="Visit every instance.")] = False,
    random: Annotated[Optional[int], typer.Option(help="Visit N instances drawn with --seed.")] = None,
    start_pose: Annotated[Optional[str], typer.Option("--start", help="Start pose x,y,yaw (default: the "
                                                      "first access node).")] = None,
    width: Annotated[Optional[float], typer.Option(help="Robot width (m) [RobotParams.width].")] = None,
    length: Annotated[Optional[float], typer.Option(help="Robot length (m) [RobotParams.length].")] = None,
    turn_radius: Annotated[Optional[float], typer.Option(
        help="Minimum turning radius (m) [RobotParams.min_turn_radius].")] = None,
    margin: Annotated[Optional[float], typer.Option(
        help="Clearance kept beyond half the width (m) [RobotParams.margin].")] = None,
    baseline: Annotated[bool, typer.Option(help="Also plan the greedy A* baseline (no graph) and "
                                           "write it as <stem>.baseline.json.")] = False,
    bag: Annotated[Optional[Path], typer.Option(help="Also write a ROS1 bag with a nav_msgs/Path on /plan.")] = None,
    preview: Annotated[Optional[Path], typer.Option(help="PNG to draw (default: plan.png beside the output).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Plan the route (paper III-B): Algorithms 1-2 on the graph map, A* between instances, RRT
    through viewpoints around each plant, CHOMP, B-spline and a speed profile. Targets that
    cannot be reached are skipped and named with what blocks them.

    The robot's size is set here or in \\[plan] of --config; the rest of PlanParams (viewpoint
    spacing, CHOMP, ...) in \\[plan] and the robot's limits (v_sample, v_transit, a_max, a_lat)
    in \\[plan.robot].

    Example: pheno plan graph.json --traverse traverse.npz --targets 3,7,12 -o plan.json
    """
    start(ctx, verbose, quiet, seed)
    import dataclasses

    import numpy as np

    from phenocli.errors import InputError
    from phenocli.io.graph import read_graph
    from phenocli.io.grid import read_grid
    from phenocli.planning import PlanningGrid, PlanParams, plan_baseline, plan_route
    from phenocli.planning.write import write_route

    check_suffix(output, "output", ".json")
    if sum([targets is not None, all_, random is not None]) > 1:
        raise InputError("give one of --targets, --all, --random")
    params = build_params(PlanParams, ctx, config, seed=seed)
    size = {"width": width, "length": length, "min_turn_radius": turn_radius, "margin": margin}
    params = dataclasses.replace(params, robot=dataclasses.replace(
        params.robot, **{k: v for k, v in size.items() if v is not None}))
    gm = read_graph(graph)
    grid = read_grid(traverse)
    want = _targets(targets)
    if random is not None:
        ids = sorted({int(d["instance"]) for _, d in gm.graph.nodes(data=True) if d["kind"] == "corner"})
        if not 0 < random <= len(ids):
            raise InputError(f"--random must be 1..{len(ids)} (the graph's instances), got {random}")
        want = sorted(np.random.default_rng(seed).choice(ids, random, replace=False).tolist())
    pg = PlanningGrid(grid, params.robot, params.risk_weight)
    s_pose = _start(start_pose)
    route = plan_route(gm, grid, want, s_pose, params, pg)
    base = plan_baseline(gm, grid, route.targets, s_pose, params, pg) if baseline else None
    write_route(output, route, gm, grid, params.robot, base, preview, bag)
    write_settings(output, ctx, {"params": dataclasses.asdict(params),
                                 "report": {k: v for k, v in route.stats.items() if k != "warnings"}})
    st = route.stats
    if not quiet:
        typer.echo(f"wrote {output}: {st['covered']}/{st['targets']} targets covered, {st['length_m']:.1f} m, "
                   f"{st['duration_s']:.0f} s, min clearance {st['min_clearance_m']:.2f} m"
                   + (f", {st['skipped']} skipped" if st["skipped"] else ""), err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("plan", no_args_is_help=True)(plan_command)
