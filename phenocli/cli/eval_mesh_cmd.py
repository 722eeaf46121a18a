"""``pheno eval mesh``: Chamfer distance, F-score and trait errors against the ground truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, start
from phenocli.evaluation.mesh import FSCORE_THRESHOLD, SURFACE_SAMPLES


def eval_mesh_command(
    ctx: typer.Context,
    mesh: Annotated[Path, typer.Argument(help="mesh.obj (or its mesh folder) to measure.")],
    truth: Annotated[Path, typer.Option(help="Synth output, its truth/ folder, truth.json, or a mesh file.")],
    plant: Annotated[Optional[int], typer.Option(help="Truth plant id (default: the nearest plant).")] = None,
    threshold: Annotated[float, typer.Option(help="F-score distance threshold (m).")] = FSCORE_THRESHOLD,
    points: Annotated[int, typer.Option(help="Surface samples per mesh.")] = SURFACE_SAMPLES,
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="metrics JSON to write.")] = None,
    views: Annotated[Optional[Path], typer.Option(help="transforms.json of the plant: render the textured mesh "
                                                  "from some of its cameras above the real images, and measure the "
                                                  "texture's PSNR against them.")] = None,
    render: Annotated[Optional[Path], typer.Option(help="PNG for --views (default: beside the mesh).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Compare a mesh with the ground-truth mesh: Chamfer distance, F-score, trait errors.

    Example: pheno eval mesh mesh/plant_3/ --truth sample_data/orchard --plant 3 -o mesh_metrics.json
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.evaluation.mesh import evaluate_mesh_files

    result = evaluate_mesh_files(mesh, truth, plant, threshold, points, seed)
    if views is not None:
        from phenocli.evaluation.mesh import compare_views

        mdir = mesh if mesh.is_dir() else mesh.parent
        png = render or mdir / "views_vs_truth.png"
        result.update(compare_views(mdir, views, png))
        result["views_png"] = str(png)
    text = json.dumps(result, indent=2)
    if output is not None:
        from phenocli.io.atomic import write_json

        write_json(output, result)
    if not quiet:
        typer.echo(text)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    eval_app.command("mesh", no_args_is_help=True)(eval_mesh_command)
