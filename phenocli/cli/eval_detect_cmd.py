"""``pheno eval detect``: detected instances against the synthetic ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, check_suffix, start


def eval_detect_command(
    ctx: typer.Context,
    instances: Annotated[Path, typer.Argument(help="instances.json from pheno detect.")],
    truth: Annotated[Path, typer.Option(help="Ground truth: a synth folder, its truth/ or truth.json.")],
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="metrics.json to write.")] = None,
    radius: Annotated[Optional[float], typer.Option(help="Matching radius (m); default half the "
                                                    "median plant spacing, at most 0.5 m.")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Match detections to true plants one-to-one (Hungarian) within a radius; print and write
    recall, precision, F1 and the mean position, box-size and height errors.

    Example: pheno eval detect instances.json --truth farm/truth -o metrics.json
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.errors import InputError
    from phenocli.evaluation.detect import evaluate_detection
    from phenocli.io.atomic import write_json
    from phenocli.io.instances import read_instances
    from phenocli.io.truth import read_truth

    if radius is not None and not radius > 0:
        raise InputError(f"--radius must be positive, got {radius}")
    check_suffix(output, "output", ".json")
    det = read_instances(instances)
    tr = read_truth(truth)
    m = evaluate_detection(det, tr.plants, radius)
    m["instances"] = str(instances)
    m["truth"] = str(truth)

    def f(v: float | None, unit: str = "") -> str:
        return "n/a" if v is None else f"{v:.4f}{unit}"

    typer.echo(
        f"matched {m['matched']} of {m['true']} plants, {m['detected']} detections "
        f"(radius {m['radius']:.3f} m)\n"
        f"recall     {m['recall']:.4f}\nprecision  {m['precision']:.4f}\nF1         {m['f1']:.4f}\n"
        f"mean position error  {f(m['mean_position_error'], ' m')}\n"
        f"mean box-size error  {f(m['mean_box_size_error'], ' m')}\n"
        f"mean height error    {f(m['mean_height_error'], ' m')}")
    if output is not None:
        write_json(output, m)
        if not quiet:
            typer.echo(f"wrote {output}", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    eval_app.command("detect", no_args_is_help=True)(eval_detect_command)
