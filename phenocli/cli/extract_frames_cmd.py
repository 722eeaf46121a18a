"""``pheno extract-frames``: a phenotyping bag to per-plant folders of sharp, well-spread frames."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, start, write_settings


def extract_frames_command(
    ctx: typer.Context,
    bag: Annotated[Path, typer.Argument(help="Phenotyping bag (ROS1 .bag, ROS2 folder or .mcap).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder to write plant_<id>/ folders into.")],
    plan: Annotated[Optional[Path], typer.Option(
        help="plan.json: one cut per instance of its sampling windows.")] = None,
    instances: Annotated[Optional[Path], typer.Option(
        help="instances.json (or truth.json): one cut per instance the camera comes near and looks at.")] = None,
    start_s: Annotated[Optional[float], typer.Option("--start", help="Cut start, seconds from the bag start.")] = None,
    stop_s: Annotated[Optional[float], typer.Option("--stop", help="Cut end, seconds from the bag start.")] = None,
    max_frames: Annotated[Optional[int], typer.Option(help="At most this many frames per cut.")] = None,
    topic: Annotated[Optional[str], typer.Option(help="Image topic (found when only one).")] = None,
    odom_topic: Annotated[Optional[str], typer.Option(help="Odometry topic (found when only one).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Extract per plant the sharp (variance of the Laplacian) and well-spread frames.

    The other settings of ExtractSettings (radius, view_angle_deg, min_relative_sharpness,
    neighbours, angle_weight, jpeg_quality) come from \\[extract-frames] of --config.

    Example: pheno extract-frames phenotyping.bag -o plants/ --plan plan.json --max-frames 80
    """
    start(ctx, verbose, quiet, seed)
    import dataclasses

    from phenocli.frames import ExtractSettings, extract_frames

    s = build_params(ExtractSettings, ctx, config, topic=topic, plan=plan, instances=instances, start=start_s,
                     stop=stop_s, max_frames=max_frames, odom_topic=odom_topic)
    rep = extract_frames(bag, output, s)
    write_settings(output, ctx, {"params": dataclasses.asdict(s), "report": dict(vars(rep).items())})
    if not quiet:
        for name, c in rep.cuts.items():
            typer.echo(f"wrote {output / name} ({c['kept']} of {c['candidates']} frames, "
                       f"{c['rejected_blurred']} rejected as blurred)", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("extract-frames", no_args_is_help=True)(extract_frames_command)
