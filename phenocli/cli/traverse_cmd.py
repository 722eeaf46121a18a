"""``pheno traverse``: the traversability grid of a map; ``pheno eval traverse`` against truth."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, check_suffix, start, write_settings


def traverse_command(
    ctx: typer.Context,
    map_file: Annotated[Path, typer.Argument(metavar="MAP", help="Point-cloud map (.ply, .pcd, .las, .laz).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="traverse.npz to write.")],
    obstacles: Annotated[Optional[Path], typer.Option(help="Also write the obstacle polygons (GeoJSON).")] = None,
    preview: Annotated[Optional[Path], typer.Option(help="PNG of the layers (Υ, θ, slope, step, known).")] = None,
    resolution: Annotated[float, typer.Option(help="Grid cell side (m).")] = 0.1,
    clearance: Annotated[float, typer.Option(help="Robot ground clearance (m): θ = 1 at this height.")] = 0.2,
    robot_height: Annotated[float, typer.Option(help="Points higher above ground cannot hit the robot (m).")] = 1.5,
    slope_cube: Annotated[float, typer.Option(help="l_s: cube side of the slope plane fit (m).")] = 0.8,
    s_crit: Annotated[float, typer.Option(help="Critical slope s_crit (degrees).")] = 20.0,
    step_crit: Annotated[float, typer.Option(help="Critical step λ_crit (m).")] = 0.15,
    alpha_s: Annotated[float, typer.Option(help="α_s, weight of the slope term.")] = 1.0,
    alpha_step: Annotated[float, typer.Option(help="α_λ, weight of the step term.")] = 1.0,
    obstacle: Annotated[float, typer.Option(help="Υ at or above this is an obstacle.")] = 1.0,
    unknown_cost: Annotated[float, typer.Option(help="Υ of cells without points (negative obstacles).")] = 2.0,
    fill_holes: Annotated[int, typer.Option(help="Empty gaps up to 2x this many cells between observed "
                                            "cells count as observed; 0: every empty cell is unknown.")] = 1,
    slope: Annotated[bool, typer.Option(help="Sloped terrain: CSF rigidness 1 with slope smoothing.")] = False,
    cloth_resolution: Annotated[float, typer.Option(help="CSF cloth grid spacing (m).")] = 0.5,
    class_threshold: Annotated[float, typer.Option(help="CSF: distance to the cloth that is ground (m).")] = 0.15,
    drop_nan: Annotated[bool, typer.Option(help="Drop NaN points instead of refusing the input.")] = False,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Traversability: per cell collision risk θ (CSF), slope (SVD plane in a cube of side l_s),
    step height, unknown cells as negative obstacles, and Υ = θ + α_s s/s_crit + α_λ λ/λ_crit.

    Example: pheno traverse map.ply -o traverse.npz --obstacles obstacles.geojson --preview traverse.png
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.io.grid import write_grid
    from phenocli.io.pointcloud import read_cloud
    from phenocli.log import get_logger
    from phenocli.traverse import TraverseParams, compute_traverse, obstacle_polygons, write_obstacles_geojson

    log = get_logger("traverse")
    check_suffix(output, "output", ".npz")
    check_suffix(preview, "preview", ".png")
    check_suffix(obstacles, "obstacles", ".geojson", ".json")
    params = TraverseParams(
        resolution=resolution, clearance=clearance, robot_height=robot_height, slope_cube=slope_cube,
        s_crit=math.radians(s_crit), step_crit=step_crit, alpha_s=alpha_s, alpha_step=alpha_step,
        obstacle=obstacle, unknown_cost=unknown_cost, fill_holes=fill_holes,
        csf_resolution=cloth_resolution, csf_threshold=class_threshold,
        csf_rigidness=1 if slope else 3, csf_slope_smooth=slope)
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
    write_settings(output, ctx, {"report": stats})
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
    """Traversability against truth: recall of the ditch cells, slope error on open ground.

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
