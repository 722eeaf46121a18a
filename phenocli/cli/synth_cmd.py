"""``pheno synth``: write a synthetic farm with its ground truth."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, start, write_settings


class SceneKind(StrEnum):
    orchard = "orchard"
    greenhouse = "greenhouse"


class FarmKindOpt(StrEnum):
    orchard = "orchard"
    vineyard = "vineyard"
    nursery = "nursery"
    greenhouse = "greenhouse"
    forest = "forest"
    field = "field"


class ViewOpt(StrEnum):
    ground = "ground"
    airborne = "airborne"


class Format(StrEnum):
    rosbag1 = "rosbag1"
    mcap = "mcap"
    sqlite3 = "sqlite3"


def synth_command(
    ctx: typer.Context,
    out: Annotated[Path, typer.Argument(help="Output folder (survey bag, truth/).")],
    scene: Annotated[SceneKind, typer.Option(help="Which farm.")] = SceneKind.orchard,
    format: Annotated[Format, typer.Option(
        "--format", help="Bag format: ROS1 .bag, or ROS2 mcap / sqlite3.")] = Format.rosbag1,
    rows: Annotated[Optional[int], typer.Option(help="Number of rows (scene default when unset).")] = None,
    plants_per_row: Annotated[Optional[int], typer.Option(help="Plant slots per row.")] = None,
    missing: Annotated[Optional[int], typer.Option(help="Empty plant slots (never at a row end).")] = None,
    row_yaw: Annotated[Optional[float], typer.Option(help="Row direction in the map frame (degrees).")] = None,
    origin: Annotated[str, typer.Option(help="Map coordinates x,y,z of the farm origin (e.g. UTM).")] = "0,0,0",
    lidar_columns: Annotated[int, typer.Option(help="LiDAR azimuth steps per revolution.")] = 1024,
    lidar_rate: Annotated[float, typer.Option(help="LiDAR revolutions per second.")] = 10.0,
    lidar_height: Annotated[float, typer.Option(help="LiDAR height above base_link (m).")] = 0.9,
    lidar_pitch: Annotated[float, typer.Option(help="LiDAR downward tilt (degrees).")] = 10.0,
    range_noise: Annotated[float, typer.Option(help="LiDAR range noise, standard deviation (m).")] = 0.01,
    max_range: Annotated[float, typer.Option(help="LiDAR maximum range (m).")] = 40.0,
    speed: Annotated[float, typer.Option(help="Survey driving speed (m/s).")] = 1.0,
    drift: Annotated[float, typer.Option(
        help="Odometry drift: heading random walk rad/sqrt(m) and scale error.")] = 0.0,
    phenotyping: Annotated[bool, typer.Option(
        help="Also write the phenotyping bag (camera round a few plants).")] = True,
    pheno_plants: Annotated[Optional[str], typer.Option(
        help="Plant ids the phenotyping drive circles, e.g. 3,7 (default: both ends of the middle row).")] = None,
    plan: Annotated[Optional[Path], typer.Option(
        help="A plan.json whose trajectory the phenotyping drive follows (when the file exists).")] = None,
    camera_size: Annotated[str, typer.Option(help="Camera image size WxH.")] = "320x240",
    camera_rate: Annotated[float, typer.Option(help="Camera frames per second.")] = 10.0,
    camera_fov: Annotated[float, typer.Option(help="Camera horizontal field of view (degrees).")] = 90.0,
    blur_fraction: Annotated[float, typer.Option(help="Share of motion-blurred frames.")] = 0.08,
    sample_speed: Annotated[float, typer.Option(help="Speed while circling a plant (m/s).")] = 0.4,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality of the images (1-100).")] = 88,
    vary: Annotated[bool, typer.Option(
        "--vary", help="Draw a farm from the space of farms (synth/variety.py) with --seed: terrain, cover, "
        "clutter, plants, sensor and coordinates all drawn and recorded in truth.json ('farm', 'features') "
        "with truth/terrain.npz (hazard, safe, slope_deg). --scene, --rows, --plants-per-row, --missing, "
        "--row-yaw, --origin and the LiDAR and drive options are then not used.")] = False,
    kind: Annotated[Optional[FarmKindOpt], typer.Option(help="With --vary: force the kind of farm.")] = None,
    view: Annotated[Optional[ViewOpt], typer.Option(
        help="With --vary: 'ground' (a survey bag) or 'airborne' (canopy-only points from above, written "
        "as OUT/map.ply instead of a survey bag).")] = None,
    visit: Annotated[Optional[int], typer.Option(
        help="Visit K of the farm (a season, synth/visits.py): plants grown, one or two removed and one planted, "
        "the robot starting metres and degrees off, other drift and light; 0 is the farm itself. The truth "
        "records each plant's farm_id and its traits on that visit.", min=0)] = None,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Write a synthetic farm: survey bag (32-beam LiDAR, odometry, tf_static), phenotyping bag
    (JPEG camera round a few plants, CameraInfo, odometry, tf_static) and ground truth.

    Example: pheno synth farm/ --scene orchard --seed 1 --pheno-plants 6,11

    Example: pheno synth farm/ --vary --seed 7 --kind vineyard --view ground --no-phenotyping

    Example: pheno synth visit2/ --scene orchard --seed 1 --visit 2
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.errors import InputError
    from phenocli.synth import synthesize
    from phenocli.synth.lidar import LidarModel
    from phenocli.synth.scene import SceneParams
    from phenocli.synth.survey import DriveParams

    try:
        o = tuple(float(x) for x in origin.split(","))
    except ValueError as exc:
        raise InputError(f"--origin needs x,y,z, got {origin!r}") from exc
    if len(o) != 3:
        raise InputError(f"--origin needs x,y,z, got {origin!r}")
    if vary and visit is not None:
        raise InputError("--visit makes a visit of a sample-kind farm (--scene); it does not go with --vary yet")
    if vary:
        from phenocli.synth.variety import draw_farm, sensor_models

        spec = draw_farm(seed, kind.value if kind else None, view.value if view else None)  # type: ignore[arg-type]
        v_lidar, v_drive = sensor_models(spec)
        pheno_v = _pheno_params(pheno_plants, plan, camera_size, camera_rate, camera_fov, blur_fraction,
                                sample_speed, jpeg_quality) if phenotyping else None
        res = synthesize(out, spec.scene_params(), seed, v_lidar, v_drive, format.value, pheno_v)  # type: ignore[arg-type]
        write_settings(out, ctx)
        _report(res, quiet)
        return
    if kind is not None or view is not None:
        raise InputError("--kind and --view go with --vary")
    params = SceneParams.defaults(scene.value)  # type: ignore[arg-type]
    for name, val in (("rows", rows), ("plants_per_row", plants_per_row), ("missing", missing),
                      ("yaw_deg", row_yaw)):
        if val is not None:
            setattr(params, name, val)
    params.origin = o  # type: ignore[assignment]
    if params.rows < 1 or params.plants_per_row < 3:
        raise InputError("a farm needs at least 1 row of at least 3 plant slots")
    if lidar_columns < 8 or lidar_rate <= 0 or speed <= 0 or drift < 0:
        raise InputError("--lidar-columns must be >= 8; --lidar-rate and --speed > 0; --drift >= 0")
    lidar = LidarModel(columns=lidar_columns, rate_hz=lidar_rate, range_noise=range_noise, max_range=max_range)
    drive = DriveParams(speed=speed, drift=drift, lidar_height=lidar_height,
                        lidar_pitch_deg=lidar_pitch)
    pheno = _pheno_params(pheno_plants, plan, camera_size, camera_rate, camera_fov, blur_fraction,
                          sample_speed, jpeg_quality) if phenotyping else None
    if visit is not None:
        from phenocli.synth.visits import VisitParams, synthesize_visit

        res = synthesize_visit(out, params, seed, VisitParams(visit=visit), lidar, drive,
                               format.value, pheno)  # type: ignore[arg-type]
    else:
        res = synthesize(out, params, seed, lidar, drive, format.value, pheno)  # type: ignore[arg-type]
    write_settings(out, ctx)
    _report(res, quiet)


def _report(res: object, quiet: bool) -> None:
    from phenocli.synth import SynthResult

    assert isinstance(res, SynthResult)
    if quiet:
        return
    made = (f"{res.survey_bag} ({res.n_scans} scans)" if res.survey_bag is not None
            else f"{res.map_file} ({res.n_points} points from above)")
    typer.echo(f"wrote {made} and {res.truth_json} ({len(res.scene.plants)} plants)", err=True)
    if res.phenotyping_bag is not None:
        typer.echo(f"wrote {res.phenotyping_bag} ({res.n_images} images)", err=True)


def _pheno_params(plants: str | None, plan: Path | None, size: str, rate: float, fov: float, blur: float,
                  speed: float, quality: int) -> object:
    from phenocli.errors import InputError
    from phenocli.synth.camera import CameraModel
    from phenocli.synth.phenotyping import PhenoParams

    try:
        w, h = (int(x) for x in size.lower().split("x"))
        ids = [int(x) for x in plants.split(",")] if plants else None
    except ValueError as exc:
        raise InputError(f"--camera-size needs WxH and --pheno-plants ids like 3,7 ({exc})") from exc
    if w < 16 or h < 16 or rate <= 0 or not 10 <= fov < 170 or not 0 <= blur <= 1 or speed <= 0 \
            or not 1 <= quality <= 100:
        raise InputError("--camera-size >= 16x16, --camera-rate > 0, --camera-fov 10..170, "
                         "--blur-fraction 0..1, --sample-speed > 0, --jpeg-quality 1..100")
    return PhenoParams(plants=ids, plan=plan, speed_sample=speed,
                       camera=CameraModel(width=w, height=h, hfov_deg=fov, rate_hz=rate, blur_fraction=blur,
                                          jpeg_quality=quality))


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("synth", no_args_is_help=True)(synth_command)
