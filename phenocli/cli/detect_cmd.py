"""``pheno detect``: plant instances from a point-cloud map."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, check_suffix, start, write_settings


def detect_command(
    ctx: typer.Context,
    map_file: Annotated[Path, typer.Argument(metavar="MAP", help="Point-cloud map (.ply, .pcd, .las, .laz).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="instances.json to write.")],
    preview: Annotated[Optional[Path], typer.Option(help="PNG: the top view with boxes and ids (stems), "
                                                    "or the canopy height model with crowns and tree "
                                                    "tops (canopy).")] = None,
    geojson: Annotated[Optional[Path], typer.Option(help="GeoJSON copy of the instances (default: "
                                                    "beside the output, .geojson).")] = None,
    method: Annotated[Optional[str], typer.Option(help="classical | learned | fused (default classical; "
                                                  "see DetectParams.method).")] = None,
    model: Annotated[Optional[str], typer.Option(help="The learned detector's model: a pheno train-detector "
                                                 "file, or default (the shipped one).")] = None,
    mode: Annotated[Optional[str], typer.Option(help="stems | canopy | auto (default auto: "
                                                "chosen from the data, see DetectParams.mode).")] = None,
    slope: Annotated[Optional[bool], typer.Option("--slope/--no-slope", help="Sloped terrain: CSF's "
                                                  "slope preset (rigidness 1, slope smoothing, time "
                                                  "step 1.0).")] = None,
    crs: Annotated[Optional[str], typer.Option(help="CRS recorded in the GeoJSON (e.g. EPSG:32633).")] = None,
    drop_nan: Annotated[bool, typer.Option(help="Drop NaN points instead of refusing the input.")] = False,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    r"""Detect plants: ground (CSF), then stems and crowns (stems) or tree tops and crowns of a
    canopy height model (canopy). Every other setting (DetectParams: min_height, window,
    min_tree_height, chm_resolution, ...) comes from the \[detect] table of --config
    (\[detect.csf] for CSF).

    Example: pheno detect map.ply -o instances.json --preview instances.png --mode auto
    """
    start(ctx, verbose, quiet, seed)
    import dataclasses

    from phenocli.io.instances import write_geojson, write_instances
    from phenocli.io.pointcloud import read_cloud
    from phenocli.log import get_logger
    from phenocli.perception.detect import DetectParams, detect

    log = get_logger("detect")
    check_suffix(output, "output", ".json")
    check_suffix(preview, "preview", ".png")
    check_suffix(geojson, "geojson", ".geojson", ".json")
    params = build_params(DetectParams, ctx, config, method=method, mode=mode, slope=slope)
    if model is not None:
        params.learned = dataclasses.replace(params.learned, model=model)
    cloud = read_cloud(map_file, allow_nan=drop_nan)
    det = detect(cloud.xyz, params, cloud.intensity)
    inst = det.instances
    inst.meta["source"] = str(map_file)
    log.info(f"{map_file}: {len(cloud)} points, mode {det.stats.get('mode')}, "
             f"{len(inst.instances)} instances; seconds {det.stats.get('seconds')}")
    # everything is computed before anything is written
    gj = geojson if geojson is not None else output.with_suffix(".geojson")
    write_instances(output, inst)
    write_geojson(gj, inst, crs)
    write_settings(output, ctx, {"params": dataclasses.asdict(params), "stats": det.stats})
    if preview is not None:
        from phenocli.perception.preview import render_detection

        render_detection(det, preview, cloud,
                         title=f"{output.name}: {len(inst.instances)} instances ({inst.detector})")
    if not quiet:
        typer.echo(f"wrote {output} and {gj} ({len(inst.instances)} instances, {inst.detector})", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("detect", no_args_is_help=True)(detect_command)
