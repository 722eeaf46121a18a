"""``pheno eval pose``: camera poses of a transforms.json against the synthetic truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, check_suffix, start


def eval_pose_command(
    ctx: typer.Context,
    transforms: Annotated[Path, typer.Argument(help="transforms.json from pheno pose.")],
    truth: Annotated[Path, typer.Option(help="Ground truth: a synth folder, its truth/ or truth.json.")],
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="metrics.json to write.")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Rotation and translation error per frame (raw, in the map frame) and ATE after a similarity
    alignment, also relative to the extent of the camera path.

    Example: pheno eval pose plants/plant_0005/transforms.json --truth sample_data/orchard -o pose.json
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.evaluation.pose import evaluate_poses, write_metrics
    from phenocli.io.transforms import read_transforms
    from phenocli.io.truth import read_truth

    check_suffix(output, "output", ".json")
    m = evaluate_poses(read_transforms(transforms), read_truth(truth))
    if output is not None:
        write_metrics(output, m)
    if not quiet:
        r, t = m["rotation_error_deg"], m["translation_error_m"]
        typer.echo(f"{m['frames_matched']} frames ({m['pose_source']}): rotation max {r['max']:.4f} deg, "
                   f"translation max {t['max'] * 1000:.2f} mm; ATE (sim3) {m['ate_m'] * 1000:.2f} mm = "
                   f"{m['ate_relative'] * 100:.3f} % of {m['path_extent_m']:.2f} m")


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    eval_app.command("pose", no_args_is_help=True)(eval_pose_command)
