"""``pheno synth``: write a synthetic farm with its ground truth."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, Optional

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
    origin: Annotated[Optional[str], typer.Option(help="Map coordinates x,y,z of the farm origin (e.g. UTM; "
                                                   "default 0,0,0).")] = None,
    lidar_columns: Annotated[Optional[int], typer.Option(help="LiDAR azimuth steps per revolution (default "
                                                         "1024).")] = None,
    lidar_rate: Annotated[Optional[float], typer.Option(help="LiDAR revolutions per second (default 10).")] = None,
    lidar_height: Annotated[Optional[float], typer.Option(help="LiDAR height above base_link (m; default "
                                                           "0.9).")] = None,
    lidar_pitch: Annotated[Optional[float], typer.Option(help="LiDAR downward tilt (degrees; default 10).")] = None,
    range_noise: Annotated[Optional[float], typer.Option(help="LiDAR range noise, standard deviation (m; "
                                                          "default 0.01).")] = None,
    max_range: Annotated[Optional[float], typer.Option(help="LiDAR maximum range (m; default 40).")] = None,
    speed: Annotated[Optional[float], typer.Option(help="Survey driving speed (m/s; default 1).")] = None,
    drift: Annotated[Optional[float], typer.Option(
        help="Odometry drift: heading random walk rad/sqrt(m) and scale error (default 0).")] = None,
    phenotyping: Annotated[bool, typer.Option(
        help="Also write the phenotyping bag (camera round a few plants).")] = True,
    pheno_plants: Annotated[Optional[str], typer.Option(
        help="Plant ids the phenotyping drive circles, e.g. 3,7 (default: both ends of the middle row).")] = None,
    plan: Annotated[Optional[Path], typer.Option(
        help="A plan.json whose trajectory the phenotyping drive follows (when the file exists).")] = None,
    camera_size: Annotated[Optional[str], typer.Option(help="Camera image size WxH (default 320x240).")] = None,
    camera_rate: Annotated[Optional[float], typer.Option(help="Camera frames per second (default 10).")] = None,
    camera_fov: Annotated[Optional[float], typer.Option(help="Camera horizontal field of view (degrees; "
                                                         "default 90).")] = None,
    blur_fraction: Annotated[Optional[float], typer.Option(help="Share of motion-blurred frames (default "
                                                            "0.08).")] = None,
    sample_speed: Annotated[Optional[float], typer.Option(help="Speed while circling a plant (m/s; default "
                                                           "0.4).")] = None,
    jpeg_quality: Annotated[Optional[int], typer.Option(help="JPEG quality of the images (1-100; default "
                                                         "88).")] = None,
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
    from phenocli.synth.survey import DriveParams

    camera = _given(camera_size=camera_size, camera_rate=camera_rate, camera_fov=camera_fov,
                    blur_fraction=blur_fraction, jpeg_quality=jpeg_quality)
    if vary and visit is not None:
        raise InputError("--visit makes a visit of a sample-kind farm (--scene); it does not go with --vary yet")
    if vary:
        from phenocli.synth.variety import draw_farm, sensor_models

        spec = draw_farm(seed, kind.value if kind else None, view.value if view else None)  # type: ignore[arg-type]
        v_lidar, v_drive = sensor_models(spec)
        pheno_v = _pheno_params(pheno_plants, plan, camera, sample_speed) if phenotyping else None
        res = synthesize(out, spec.scene_params(), seed, v_lidar, v_drive, format.value, pheno_v)  # type: ignore[arg-type]
        write_settings(out, ctx)
        _report(res, quiet)
        return
    if kind is not None or view is not None:
        raise InputError("--kind and --view go with --vary")
    params = _farm_params(scene.value, origin, rows=rows, plants_per_row=plants_per_row, missing=missing,
                          yaw_deg=row_yaw)
    lidar = LidarModel(**_given(columns=lidar_columns, rate_hz=lidar_rate, range_noise=range_noise,
                                max_range=max_range))
    drive = DriveParams(**_given(speed=speed, drift=drift, lidar_height=lidar_height, lidar_pitch_deg=lidar_pitch))
    pheno = _pheno_params(pheno_plants, plan, camera, sample_speed) if phenotyping else None
    if visit is not None:
        from phenocli.synth.visits import VisitParams, synthesize_visit

        res = synthesize_visit(out, params, seed, VisitParams(visit=visit), lidar, drive,
                               format.value, pheno)  # type: ignore[arg-type]
    else:
        res = synthesize(out, params, seed, lidar, drive, format.value, pheno)  # type: ignore[arg-type]
    from dataclasses import asdict

    resolved = {"lidar": asdict(lidar), "drive": asdict(drive),
                "camera": asdict(getattr(pheno, "camera")) if pheno is not None else None}  # noqa: B009
    write_settings(out, ctx, {"params": resolved})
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


def _farm_params(kind: str, origin: str | None, **given: int | float | None) -> Any:
    """The sample-kind farm's SceneParams with the layout options given (``--origin x,y,z``)."""
    from phenocli.errors import InputError
    from phenocli.synth.scene import SceneParams

    params = SceneParams.defaults(kind)  # type: ignore[arg-type]
    for name, val in _given(**given).items():
        setattr(params, name, val)
    if origin is not None:
        try:
            o = tuple(float(x) for x in origin.split(","))
        except ValueError as exc:
            raise InputError(f"--origin needs x,y,z, got {origin!r}") from exc
        if len(o) != 3:
            raise InputError(f"--origin needs x,y,z, got {origin!r}")
        params.origin = o
    if params.rows < 1 or params.plants_per_row < 3:
        raise InputError("a farm needs at least 1 row of at least 3 plant slots")
    return params


def _given(**options: Any) -> dict[str, Any]:
    """The options given on the command line (or by --config): the dataclasses hold the defaults."""
    return {k: v for k, v in options.items() if v is not None}


def _pheno_params(plants: str | None, plan: Path | None, camera: dict[str, Any],
                  speed: float | None) -> object:
    """The phenotyping drive's settings; the camera's checks are CameraModel's."""
    from phenocli.errors import InputError
    from phenocli.synth.camera import CameraModel
    from phenocli.synth.phenotyping import PhenoParams

    cam = dict(camera)
    size = cam.pop("camera_size", None)
    names = {"camera_rate": "rate_hz", "camera_fov": "hfov_deg", "blur_fraction": "blur_fraction",
             "jpeg_quality": "jpeg_quality"}
    kw = {names[k]: v for k, v in cam.items()}
    try:
        if size is not None:
            kw["width"], kw["height"] = (int(x) for x in str(size).lower().split("x"))
        ids = [int(x) for x in plants.split(",")] if plants else None
    except ValueError as exc:
        raise InputError(f"--camera-size needs WxH and --pheno-plants ids like 3,7 ({exc})") from exc
    if speed is not None and not speed > 0:
        raise InputError(f"--sample-speed must be positive, got {speed}")
    return PhenoParams(plants=ids, plan=plan, camera=CameraModel(**kw),  # type: ignore[arg-type]
                       **_given(speed_sample=speed))  # type: ignore[arg-type]


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("synth", no_args_is_help=True)(synth_command)
