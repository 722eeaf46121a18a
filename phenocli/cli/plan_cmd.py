"""``pheno plan``: the route that visits and circles the chosen plants."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, check_suffix, start, write_settings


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
    width: Annotated[float, typer.Option(help="Robot width (m).")] = 0.6,
    length: Annotated[float, typer.Option(help="Robot length (m).")] = 0.8,
    turn_radius: Annotated[float, typer.Option(help="Minimum turning radius (m).")] = 0.6,
    margin: Annotated[float, typer.Option(help="Clearance kept beyond half the width (m).")] = 0.1,
    v_sample: Annotated[float, typer.Option(help="Top speed while sampling (m/s).")] = 0.2,
    v_transit: Annotated[float, typer.Option(help="Top speed otherwise (m/s).")] = 1.0,
    accel: Annotated[float, typer.Option(help="Acceleration and braking limit (m/s²).")] = 0.5,
    lateral_accel: Annotated[float, typer.Option(help="Lateral acceleration limit (m/s²).")] = 0.5,
    viewpoint_spacing: Annotated[float, typer.Option(help="Spacing of the preset viewpoints (m).")] = 0.25,
    chomp_iters: Annotated[int, typer.Option(help="CHOMP iterations.")] = 100,
    baseline: Annotated[bool, typer.Option(help="Also plan the greedy A* baseline (no graph) and "
                                           "write it as <stem>.baseline.json.")] = False,
    bag: Annotated[Optional[Path], typer.Option(help="Also write a ROS1 bag with a nav_msgs/Path on /plan.")] = None,
    preview: Annotated[Optional[Path], typer.Option(help="PNG to draw (default: plan.png beside the output).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Plan the route (paper III-B): Algorithms 1-2 on the graph map, A* between instances, RRT
    through viewpoints around each plant, CHOMP, B-spline and a speed profile.

    Example: pheno plan graph.json --traverse traverse.npz --targets 3,7,12 -o plan.json
    """
    start(ctx, verbose, quiet, seed)
    from dataclasses import asdict

    import numpy as np

    from phenocli.errors import InputError
    from phenocli.io.graph import read_graph
    from phenocli.io.grid import read_grid
    from phenocli.io.plan import PlanRecord, write_plan, write_plan_csv
    from phenocli.log import get_logger
    from phenocli.planning import PlanningGrid, PlanParams, RobotParams, plan_baseline, plan_route
    from phenocli.planning.preview import render_plan

    log = get_logger("plan")
    check_suffix(output, "output", ".json")
    chosen = sum([targets is not None, all_, random is not None])
    if chosen > 1:
        raise InputError("give one of --targets, --all, --random")
    for name, v in (("width", width), ("length", length), ("turn-radius", turn_radius),
                    ("v-sample", v_sample), ("v-transit", v_transit), ("accel", accel),
                    ("lateral-accel", lateral_accel), ("viewpoint-spacing", viewpoint_spacing)):
        if not v > 0:
            raise InputError(f"--{name} must be positive, got {v}")
    if margin < 0:
        raise InputError(f"--margin must be >= 0, got {margin}")
    gm = read_graph(graph)
    grid = read_grid(traverse)
    ids = sorted({int(d["instance"]) for _, d in gm.graph.nodes(data=True) if d["kind"] == "corner"})
    want = _targets(targets)
    if random is not None:
        if not 0 < random <= len(ids):
            raise InputError(f"--random must be 1..{len(ids)} (the graph's instances), got {random}")
        want = sorted(np.random.default_rng(seed).choice(ids, random, replace=False).tolist())
    robot = RobotParams(width=width, length=length, min_turn_radius=turn_radius, margin=margin,
                        v_sample=v_sample, v_transit=v_transit, a_max=accel, a_lat=lateral_accel)
    params = PlanParams(robot=robot, viewpoint_spacing=viewpoint_spacing, chomp_iters=chomp_iters, seed=seed)
    pg = PlanningGrid(grid, robot, params.risk_weight)
    s_pose = _start(start_pose)
    route = plan_route(gm, grid, want, s_pose, params, pg)

    def record(r: object) -> PlanRecord:
        return PlanRecord(
            targets=r.targets, global_path=r.global_path,  # type: ignore[attr-defined]
            t_ns=np.asarray(np.round(r.t_s * 1e9), dtype=np.int64),  # type: ignore[attr-defined]
            x=r.xy[:, 0], y=r.xy[:, 1],  # type: ignore[attr-defined]
            yaw=r.yaw, v=r.v, mode=[str(m) for m in r.mode], instance=r.instance,  # type: ignore[attr-defined]
            stats=r.stats, skipped=r.skipped, viewpoints=r.viewpoints.tolist(),  # type: ignore[attr-defined]
            robot=asdict(robot), frame=gm.frame)

    rec = record(route)
    base = None
    if baseline:
        base = plan_baseline(gm, grid, route.targets, s_pose, params, pg)
        route.stats["baseline"] = {k: v for k, v in base.stats.items() if k != "timings"}
        write_plan(output.with_name(output.stem + ".baseline.json"), record(base))
    write_plan(output, rec)
    write_plan_csv(output.with_suffix(".csv"), rec)
    render_plan(grid, gm, route, preview or output.with_suffix(".png"), baseline=base)
    if bag is not None:
        from phenocli.ros.writer import BagWriter

        with BagWriter(bag) as w:
            msg = w.path_msg(0, gm.frame, route.xy, route.yaw, rec.t_ns)
            w.write("/plan", "nav_msgs/msg/Path", msg, 0, latching=True)
    write_settings(output, ctx, {"report": {k: v for k, v in route.stats.items() if k != "warnings"}})
    for wmsg in route.stats.get("warnings", []):
        log.warning(wmsg)
    st = route.stats
    if not quiet:
        typer.echo(f"wrote {output}: {st['covered']}/{st['targets']} targets covered, {st['length_m']:.1f} m, "
                   f"{st['duration_s']:.0f} s, min clearance {st['min_clearance_m']:.2f} m"
                   + (f", {st['skipped']} skipped" if st["skipped"] else ""), err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("plan", no_args_is_help=True)(plan_command)
