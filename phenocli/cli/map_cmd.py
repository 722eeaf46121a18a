"""``pheno map``: a survey bag (or a map file) to a voxelised point-cloud map."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from phenocli.cli.common import (
    Config,
    Quiet,
    Seed,
    Verbose,
    build_params,
    check_suffix,
    parse_box,
    start,
    write_settings,
)


def map_command(
    ctx: typer.Context,
    source: Annotated[Path, typer.Argument(help="Survey bag (ROS1 .bag, ROS2 folder or .mcap) "
                                           "or a PLY/PCD/LAS/LAZ map to clean.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Map to write (.ply, .pcd, .las, .laz).")],
    voxel: Annotated[Optional[float], typer.Option(help="Voxel side in metres (default 0.05); 0 keeps every "
                                                   "point.")] = None,
    cloud_topic: Annotated[Optional[str], typer.Option(help="PointCloud2 topic (found when only one).")] = None,
    odom_topic: Annotated[Optional[str], typer.Option(help="Odometry topic (found when only one).")] = None,
    crop: Annotated[Optional[str], typer.Option(help="xmin,ymin,zmin,xmax,ymax,zmax in the map frame.")] = None,
    drop_nan: Annotated[bool, typer.Option(help="A map file: drop NaN points instead of refusing the input "
                                           "(a bag's NaN returns are always dropped).")] = False,
    clock_offset: Annotated[Optional[float], typer.Option(
        help="Seconds added to pose stamps (default: aligned only when scan and pose clocks differ).")] = None,
    preview: Annotated[Optional[Path], typer.Option(help="Also write a top-view PNG of the map.")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Build the structure map: scans placed with the pose at their stamp, voxel-downsampled.

    The other settings of phenocli.mapping.MapSettings (map_frame, min_range, max_range,
    min_points, pose_tolerance) are set in the \\[map] table of --config (recipes/farm-defaults.toml).

    Example: pheno map survey.bag -o map.ply --voxel 0.05 --preview map.png
    """
    start(ctx, verbose, quiet, seed)
    from dataclasses import asdict

    from phenocli.io.pointcloud import CLOUD_SUFFIXES, read_cloud, write_cloud
    from phenocli.log import get_logger
    from phenocli.mapping import MapSettings, clean_cloud, map_from_bag

    log = get_logger("map")
    check_suffix(output, "output", *CLOUD_SUFFIXES)
    settings = build_params(MapSettings, ctx, config, voxel=voxel, cloud_topic=cloud_topic, odom_topic=odom_topic,
                            crop=parse_box(crop, "--crop"), clock_offset=clock_offset)
    extra: dict[str, Any] = {"params": asdict(settings)}
    if source.suffix.lower() in CLOUD_SUFFIXES and source.is_file():
        cloud = read_cloud(source, allow_nan=drop_nan)
        n_in = len(cloud)
        cloud = clean_cloud(cloud, settings.voxel, settings.crop, settings.min_points)
        log.info(f"{source}: {n_in} points -> {len(cloud)}")
    else:
        # NaN returns inside scans are no-returns of organised clouds: dropped unless refused.
        cloud, rep = map_from_bag(source, settings)
        extra["report"] = {k: v for k, v in vars(rep).items() if k != "extra"}
        log.info(f"{source}: {rep.scans_used}/{rep.scans_read} scans from {rep.cloud_topic} "
                 f"({rep.pose_source}, frame {rep.map_frame}): {rep.points_kept} points -> {len(cloud)}")
    write_cloud(output, cloud)
    write_settings(output, ctx, extra)
    if preview is not None:
        from phenocli.viz import render_cloud_top

        render_cloud_top(cloud, preview, title=f"{output.name}: {len(cloud)} points")
    if not quiet:
        typer.echo(f"wrote {output} ({len(cloud)} points)", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("map", no_args_is_help=True)(map_command)
