"""``pheno mesh``: a trained NeRF folder to a textured mesh and the plant's traits."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, parse_box, start, write_settings


class Uv(StrEnum):
    lscm = "lscm"
    xatlas = "xatlas"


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
    margin: Annotated[float, typer.Option(help="Grow the plant's box by this fraction.")] = 0.15,
    resolution: Annotated[int, typer.Option(help="Grid nodes along the region's longest side.")] = 256,
    threshold: Annotated[Optional[float], typer.Option(
        help="σ per metre of the surface (default: the density where the cameras see it).")] = None,
    min_component: Annotated[float, typer.Option(help="Floaters: components below this area fraction.")] = 0.02,
    visibility: Annotated[bool, typer.Option(help="Drop faces no training camera sees.")] = True,
    fill_unseen: Annotated[bool, typer.Option(help="Close space the cameras have in view but never see through "
                                              "(inside a crown, under one seen from above) as matter.")] = True,
    max_faces: Annotated[int, typer.Option(help="Decimate to at most this many faces.")] = 150_000,
    uv: Annotated[Uv, typer.Option(help="UV unwrapping: lscm (libigl, as the paper) or xatlas.")] = Uv.lscm,
    texture_size: Annotated[int, typer.Option(help="Texture side in pixels.")] = 2048,
    device: Annotated[str, typer.Option(help="cpu, cuda or auto.")] = "auto",
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Extract the plant's surface from its NeRF: marching cubes, clean-up, UVs, baked texture,
    traits (height, crown diameters and area, volumes, surface area).

    Example: pheno mesh nerf/plant_3 -o mesh/plant_3 --instances instances.json --plant 3
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.meshing.pipeline import mesh_nerf_folder

    res = mesh_nerf_folder(nerf, output, instances=instances, plant=plant, roi=parse_box(roi, "--roi"),
                           map_path=map_path,
                           ground_z=ground_z, margin=margin, resolution=resolution, threshold=threshold,
                           min_component=min_component, visibility=visibility, fill_unseen=fill_unseen,
                           max_faces=max_faces, uv=uv.value, texture_size=texture_size, device=device)
    write_settings(output, ctx, {"timings": res.timings})
    if not quiet:
        t = res.artefact.traits
        typer.echo(f"wrote {output}: {len(res.artefact.faces)} faces, height {t['height_m']:.3f} m, "
                   f"crown {t['crown_diameter_m']:.3f} m", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("mesh", no_args_is_help=True)(mesh_command)
