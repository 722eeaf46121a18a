"""``pheno traverse``: the traversability grid of a map; ``pheno eval traverse`` against truth."""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path
from typing import Annotated, Optional

import typer

import phenocli
from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, check_suffix, start, write_settings


@cache
def _field_help() -> dict[str, str]:
    """TraverseParams' field docstrings, read from its source (the one home of the help text)
    without importing numpy for ``--help``."""
    src = Path(phenocli.__file__).parent / "traverse" / "risk.py"
    cls = next(n for n in ast.parse(src.read_text(encoding="utf-8")).body
               if isinstance(n, ast.ClassDef) and n.name == "TraverseParams")
    out: dict[str, str] = {}
    for a, b in zip(cls.body, cls.body[1:], strict=False):
        if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)):
            default = f" \\[default: {ast.unparse(a.value)}]" if a.value is not None else ""
            out[a.target.id] = " ".join(b.value.value.split()) + default
    return out


def _help(name: str) -> str:
    return _field_help()[name]


def traverse_command(
    ctx: typer.Context,
    map_file: Annotated[Path, typer.Argument(metavar="MAP", help="Point-cloud map (.ply, .pcd, .las, .laz).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="traverse.npz to write.")],
    obstacles: Annotated[Optional[Path], typer.Option(help="Also write the obstacle polygons (GeoJSON).")] = None,
    preview: Annotated[Optional[Path], typer.Option(help="PNG of the layers (Υ, θ, slope, step, surface, "
                                                    "ground cover, known).")] = None,
    resolution: Annotated[Optional[float], typer.Option(help=_help("resolution"))] = None,
    clearance: Annotated[Optional[float], typer.Option(help=_help("clearance"))] = None,
    drop_nan: Annotated[bool, typer.Option(help="Drop NaN points instead of refusing the input.")] = False,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Traversability: per cell the surface the wheels touch (from the points: platforms, ramps
    and terraces included), the collision risk θ above it (ground cover up to
    max_vegetation_height and lone returns do not count), slope (SVD plane in a window of side
    l_s), step height, unknown cells as negative obstacles, and Υ = θ + α_s s/s_crit + α_λ λ/λ_crit.

    Every other setting of phenocli.traverse.TraverseParams (robot_height, max_vegetation_height,
    s_crit_deg, step_crit, slope_cube, obstacle, unknown_cost, fill_holes, csf_*, ...) is set in
    the \\[traverse] table of --config.

    Example: pheno traverse map.ply -o traverse.npz --obstacles obstacles.geojson --preview traverse.png
    """
    start(ctx, verbose, quiet, seed)
    from dataclasses import asdict

    from phenocli.io.grid import write_grid
    from phenocli.io.pointcloud import read_cloud
    from phenocli.log import get_logger
    from phenocli.traverse import TraverseParams, compute_traverse, obstacle_polygons, write_obstacles_geojson

    log = get_logger("traverse")
    check_suffix(output, "output", ".npz")
    check_suffix(preview, "preview", ".png")
    check_suffix(obstacles, "obstacles", ".geojson", ".json")
    params = build_params(TraverseParams, ctx, config, resolution=resolution, clearance=clearance)
    cloud = read_cloud(map_file, allow_nan=drop_nan)
    grid, stats = compute_traverse(cloud.xyz, params)
    grid.frame = cloud.frame
    grid.params["map"] = str(map_file)
    write_grid(output, grid)
    polys = None
    if obstacles is not None or preview is not None:
        polys = obstacle_polygons(grid)
        stats["obstacle_polygons"] = len(polys)
    if obstacles is not None and polys is not None:
        write_obstacles_geojson(obstacles, polys, grid.frame,
                                props={"source": str(map_file), "threshold": grid.obstacle_threshold})
    write_settings(output, ctx, {"params": asdict(params), "report": stats})
    if preview is not None:
        from phenocli.traverse.preview import render_traverse

        render_traverse(grid, preview, polys, title=f"{map_file.name}: {grid.shape[1]} x {grid.shape[0]} cells "
                        f"at {grid.resolution:g} m")
    ny, nx = grid.shape
    log.info(f"{map_file}: {len(cloud)} points -> {nx} x {ny} cells, {100 * stats['known_fraction']:.0f}% "
             f"observed, {100 * stats['obstacle_fraction']:.0f}% obstacle, {stats['total_s']:.1f} s")
    if not quiet:
        typer.echo(f"wrote {output} ({nx} x {ny} cells)", err=True)


def eval_traverse_command(
    grid_file: Annotated[Path, typer.Argument(metavar="TRAVERSE", help="traverse.npz from pheno traverse.")],
    truth: Annotated[Path, typer.Option(help="Synthetic farm (its folder, truth/ or truth.json).")],
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="Metrics JSON to write.")] = None,
    verbose: Verbose = 0, quiet: Quiet = False,
) -> None:
    """Traversability against truth: recall of the ditch cells, slope error on open ground; on a
    farm from `pheno synth --vary` also `hazards` (from truth/terrain.npz): the AUC of the cost
    ranking hazard cells above safe ones, the share of safe cells marked obstacle, per hazard kind
    the share marked obstacle, and each ramp's slope error.

    Example: pheno eval traverse traverse.npz --truth sample_data/orchard -o traverse_eval.json
    """
    import json

    from phenocli.io.atomic import write_json
    from phenocli.io.grid import read_grid
    from phenocli.io.truth import read_truth
    from phenocli.log import configure
    from phenocli.traverse.evaluate import evaluate_traverse

    configure(verbose, quiet)
    metrics = evaluate_traverse(read_grid(grid_file), read_truth(truth))
    metrics = {"schema": "phenocli.eval-traverse/1", **metrics}
    if output is not None:
        write_json(output, metrics)
    typer.echo(json.dumps(metrics, indent=2))


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("traverse", no_args_is_help=True)(traverse_command)
    eval_app.command("traverse", no_args_is_help=True)(eval_traverse_command)
