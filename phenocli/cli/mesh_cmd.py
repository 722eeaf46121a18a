"""``pheno mesh``: a trained NeRF folder to a textured mesh and the plant's traits."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, parse_box, start, write_settings


def mesh_command(
    ctx: typer.Context,
    nerf: Annotated[Path, typer.Argument(help="NeRF folder written by pheno train-nerf.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Mesh folder to write.")],
    instances: Annotated[Optional[Path], typer.Option(help="instances.json: the plant's box is the region.")] = None,
    plant: Annotated[Optional[int], typer.Option(help="Instance id of the plant (with --instances).")] = None,
    roi: Annotated[Optional[str], typer.Option(help="Region xmin,ymin,zmin,xmax,ymax,zmax (map frame).")] = None,
    map_path: Annotated[Optional[Path], typer.Option("--map", help="Map: the ground under the region "
                                                   "(--roi; with --instances the plant's own ground is used).")] = None,
    ground_z: Annotated[Optional[float], typer.Option(help="Ground height under the plant (m).")] = None,
    resolution: Annotated[Optional[int], typer.Option(help="Grid nodes along the region's longest side "
                                                      "(default 256); a region smaller than the NeRF's box gets "
                                                      "fewer, to keep the box's cell.")] = None,
    threshold: Annotated[Optional[float], typer.Option(
        help="σ per metre of the surface (default: the density where the cameras see it).")] = None,
    fill_unseen: Annotated[Optional[bool], typer.Option(help="Close space the cameras have in view but never "
                                                        "see through (inside a crown, under one seen from "
                                                        "above) as matter (default: on).")] = None,
    texture_size: Annotated[Optional[int], typer.Option(help="Texture side in pixels (default 2048).")] = None,
    device: Annotated[Optional[str], typer.Option(help="cpu, cuda, cuda:N or auto (the default).")] = None,
    views: Annotated[Optional[Path], typer.Option(help="transforms.json the NeRF was trained on (default: the "
                                                  "one its config.json records).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Extract the plant's surface from its NeRF: marching cubes, clean-up, UVs, baked texture,
    traits (height, crown diameters and area, volumes, surface area).

    The other settings of phenocli.meshing.MeshSettings (margin, min_component, visibility,
    max_faces, uv = lscm | xatlas) are set in the \\[mesh] table of --config.

    Example: pheno mesh nerf/plant_3 -o mesh/plant_3 --instances instances.json --plant 3
    """
    start(ctx, verbose, quiet, seed)
    from dataclasses import asdict

    from phenocli.meshing.pipeline import MeshSettings, mesh_nerf_folder

    settings = build_params(MeshSettings, ctx, config, resolution=resolution, threshold=threshold,
                            fill_unseen=fill_unseen, texture_size=texture_size, device=device)
    res = mesh_nerf_folder(nerf, output, settings, instances=instances, plant=plant, roi=parse_box(roi, "--roi"),
                           map_path=map_path, ground_z=ground_z, views=views)
    write_settings(output, ctx, {"params": asdict(settings), "timings": res.timings})
    if not quiet:
        t = res.artefact.traits
        typer.echo(f"wrote {output}: {len(res.artefact.faces)} faces, height {t['height_m']:.3f} m, "
                   f"crown {t['crown_diameter_m']:.3f} m", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("mesh", no_args_is_help=True)(mesh_command)
