"""``pheno pose``: camera poses of a plant's frames as a nerfstudio / instant-ngp transforms.json."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, start, write_settings


def pose_command(
    ctx: typer.Context,
    frames: Annotated[Path, typer.Argument(help="A plant folder from extract-frames (frames.json + images/), "
                                           "or a plain folder of images.")],
    output: Annotated[Optional[Path], typer.Option(
        "-o", "--output", help="transforms.json to write (default: FRAMES/transforms.json).")] = None,
    bag: Annotated[Optional[Path], typer.Option(help="The bag (default: the one named in frames.json).")] = None,
    method: Annotated[Optional[str], typer.Option(help="odometry (odometry/tf), colmap (pycolmap SfM), or auto "
                                                  "(the default: odometry when there is some, else SfM).")] = None,
    refine: Annotated[Optional[bool], typer.Option(help="Triangulate from the odometry poses and bundle-adjust "
                                                   "them (default: off).")] = None,
    align: Annotated[Optional[bool], typer.Option(help="colmap: align SfM to the bag's odometry (metric, map "
                                                  "frame; default: on).")] = None,
    intrinsics: Annotated[Optional[str], typer.Option(
        help="fx,fy,cx,cy[,k1,k2,p1,p2] (ROS/OpenCV pixel convention) when the bag has no CameraInfo.")] = None,
    fisheye: Annotated[bool, typer.Option(help="--intrinsics are equidistant fisheye (k1..k4).")] = False,
    odom_topic: Annotated[Optional[str], typer.Option(help="Odometry topic (found when only one).")] = None,
    info_topic: Annotated[Optional[str], typer.Option(help="CameraInfo topic (found when only one).")] = None,
    camera_frame: Annotated[Optional[str], typer.Option(
        help="Camera frame (default: the images' header.frame_id).")] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Pose the frames (odometry/tf at each image stamp through tf_static, or pycolmap SfM) and write
    transforms.json (OpenGL cameras, world z up), plus sparse_pc.ply when SfM ran.

    The other settings of phenocli.pose.PoseSettings (matching = sequential | exhaustive | auto,
    map_frame, pose_tolerance, sparse_ply, threads) are set in the \\[pose] table of --config.

    Example: pheno pose plants/plant_0005 --bag phenotyping.bag -o plants/plant_0005/transforms.json
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.errors import InputError
    from phenocli.pose import PoseSettings, estimate_poses, parse_intrinsics

    out = output if output is not None else (frames if frames.is_dir() else frames.parent) / "transforms.json"
    if out.suffix != ".json":
        raise InputError("output must be a .json file (transforms.json)", out)
    k = None
    if intrinsics is not None:
        k = parse_intrinsics(intrinsics)
        if fisheye:  # the four numbers after cx, cy are k1..k4 of the equidistant model
            k.k3, k.k4, k.p1, k.p2 = k.p1, k.p2, 0.0, 0.0
    s = build_params(PoseSettings, ctx, config, bag=bag, method=method, refine=refine, align=align, intrinsics=k,
                     fisheye=fisheye or None, odom_topic=odom_topic, info_topic=info_topic,
                     camera_frame=camera_frame, seed=seed)
    rep = estimate_poses(frames, out, s)
    write_settings(out, ctx, {"params": {k: str(v) if isinstance(v, Path) else v for k, v in vars(s).items()},
                              "report": vars(rep)})
    if not quiet:
        typer.echo(f"wrote {out} ({rep.frames_posed} of {rep.frames_in} frames, {rep.pose_source})", err=True)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("pose", no_args_is_help=True)(pose_command)
