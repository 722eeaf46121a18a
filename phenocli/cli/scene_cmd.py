"""``pheno scene``: the hierarchy map of the farm (scene.json, traits.csv, farm.glb, farm.usda)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, start, write_settings


def scene_command(
    ctx: typer.Context,
    output: Annotated[Path, typer.Option("-o", "--output", help="Scene folder to write.")],
    map_path: Annotated[Path, typer.Option("--map", help="Point-cloud map (structure level).")],
    instances: Annotated[Path, typer.Option(help="instances.json of the map.")],
    meshes: Annotated[Optional[Path], typer.Option(help="Folder of plant_<id>/ mesh folders.")] = None,
    nerfs: Annotated[Optional[Path], typer.Option(help="Folder of plant_<id>/ NeRF folders.")] = None,
    terrain_resolution: Annotated[Optional[float], typer.Option(help="Terrain mesh cell (m; default "
                                                                "0.25).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Write the hierarchy map: structure level (map, terrain mesh, instances) and instance level
    (each plant's NeRF, mesh, traits) as scene.json, traits.csv, farm.glb and a USD stage.

    Example: pheno scene --map map.ply --instances instances.json --meshes mesh/ --nerfs nerf/ -o scene/
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.errors import InputError
    from phenocli.io.instances import read_instances
    from phenocli.io.meshfolder import plant_folders
    from phenocli.io.pointcloud import read_cloud
    from phenocli.scene import SceneInputs, build_scene_folder

    inst = read_instances(instances)
    mesh_dirs, nerf_dirs = plant_folders(meshes), plant_folders(nerfs)
    known = inst.by_id()
    unknown = sorted(set(mesh_dirs) - set(known))
    if unknown:
        raise InputError(f"mesh folders for plants not in {instances}: {unknown}", meshes)
    inputs = SceneInputs(map_path, read_cloud(map_path), inst, instances, mesh_dirs, nerf_dirs)
    if terrain_resolution is not None:
        inputs.terrain_resolution = terrain_resolution
    manifest = build_scene_folder(inputs, output)
    write_settings(output, ctx)
    if not quiet:
        n_mesh = sum(1 for p in manifest["instances"] if "mesh" in p)
        typer.echo(f"wrote {output}: {len(manifest['instances'])} plants, {n_mesh} with meshes", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("scene", no_args_is_help=True)(scene_command)
