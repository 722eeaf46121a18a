"""``pheno eval detect``: detected instances against the synthetic ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, check_suffix, start


def eval_detect_command(
    ctx: typer.Context,
    instances: Annotated[list[Path], typer.Argument(
        help="instances.json from pheno detect; several (for example classical, learned and fused) are "
             "scored on the same truth, side by side.")],
    truth: Annotated[Path, typer.Option(help="Ground truth: a synth folder, its truth/ or truth.json.")],
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="metrics.json to write.")] = None,
    radius: Annotated[Optional[float], typer.Option(help="Matching radius (m); default half the "
                                                    "median plant spacing, at most 0.5 m.")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Match detections to true plants one-to-one (Hungarian) within a radius; print and write
    recall, precision, F1 and the mean position, box-size and height errors. With several
    instance files, one column per file (named by its detector) and one metrics file holding
    them all ("runs").

    Example: pheno eval detect instances.json --truth farm/truth -o metrics.json

    Example: pheno eval detect classical.json learned.json fused.json --truth farm -o compare.json
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.errors import InputError
    from phenocli.evaluation.detect import compare_detections, evaluate_detection
    from phenocli.io.atomic import write_json
    from phenocli.io.instances import read_instances
    from phenocli.io.truth import read_truth

    if radius is not None and not radius > 0:
        raise InputError(f"--radius must be positive, got {radius}")
    check_suffix(output, "output", ".json")
    sets = [read_instances(p) for p in instances]
    tr = read_truth(truth)
    if len(sets) == 1:
        m = evaluate_detection(sets[0], tr.plants, radius)
        m["instances"] = str(instances[0])
        m["truth"] = str(truth)
    else:
        m = compare_detections(sets, [str(p) for p in instances], tr.plants, radius)
        m["truth"] = str(truth)
    runs = m.get("runs", [m])
    names = [r.get("detector") or Path(r["instances"]).stem for r in runs]

    def f(v: float | None, unit: str = "") -> str:
        return "n/a" if v is None else f"{v:.4f}{unit}"

    rows = [("matched", lambda r: f"{r['matched']}/{r['true']}"), ("detections", lambda r: str(r["detected"])),
            ("recall", lambda r: f(r["recall"])), ("precision", lambda r: f(r["precision"])),
            ("F1", lambda r: f(r["f1"])), ("position error", lambda r: f(r["mean_position_error"], " m")),
            ("box-size error", lambda r: f(r["mean_box_size_error"], " m")),
            ("height error", lambda r: f(r["mean_height_error"], " m"))]
    width = max(12, *(len(n) + 2 for n in names))
    lines = [f"{'':<16}" + "".join(f"{n:>{width}}" for n in names)] if len(runs) > 1 else []
    if len(runs) == 1:
        lines.append(f"radius {runs[0]['radius']:.3f} m")
    lines += [f"{label:<16}" + "".join(f"{get(r):>{width}}" for r in runs) for label, get in rows]
    typer.echo("\n".join(lines))
    if output is not None:
        write_json(output, m)
        if not quiet:
            typer.echo(f"wrote {output}", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    eval_app.command("detect", no_args_is_help=True)(eval_detect_command)
