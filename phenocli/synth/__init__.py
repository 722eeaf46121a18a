"""``pheno synth``: the synthetic farm with ground truth (scenes, survey bag, truth files)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phenocli.io.atomic import atomic_path
from phenocli.io.instances import Instance, InstanceSet
from phenocli.io.npz import write_npz
from phenocli.io.truth import Truth, write_truth
from phenocli.ros.writer import BagFormat, bag_path_for
from phenocli.synth.lidar import LidarModel
from phenocli.synth.phenotyping import PhenoParams
from phenocli.synth.scene import COVER_MATERIALS, Part, Scene, SceneParams, build_scene
from phenocli.synth.survey import DriveParams, plan_survey, write_survey_bag

__all__ = ["SynthResult", "synthesize"]


@dataclass
class SynthResult:
    scene: Scene
    survey_bag: Path | None
    """None for the airborne view, which writes ``map_file`` instead."""
    truth_json: Path
    n_scans: int
    files: list[Path] = field(default_factory=list)
    phenotyping_bag: Path | None = None
    n_images: int = 0
    map_file: Path | None = None
    n_points: int = 0


def _write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    import trimesh

    m = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    with atomic_path(path) as tmp:
        tmp.write_bytes(trimesh.exchange.ply.export_ply(m, encoding="binary", include_attributes=False))


def _merge(scene: Scene, parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    verts, faces, off = [], [], 0
    for p in parts:
        verts.append(p.vertices)
        faces.append(p.faces + off)
        off += len(p.vertices)
    return scene.to_map(np.vstack(verts)), np.vstack(faces)


def _cover_and_structures(scene: Scene) -> tuple[list[Part], list[Part]]:
    """(ground cover parts, the other non-plant parts past the terrain: posts, clutter)."""
    rest = [p for p in scene.parts[1:] if p.plant < 0]
    return [p for p in rest if p.material in COVER_MATERIALS], [p for p in rest if p.material not in COVER_MATERIALS]


def _truth(scene: Scene, seed: int, out: Path) -> Truth:
    yaw = scene.yaw
    plants = []
    for pt in scene.plants:
        u, v = pt.stem_uv
        umin, umax, vmin, vmax = pt.extent_uv
        center = scene.to_map(np.array([u, v, pt.ground_z]))
        box_c = scene.to_map(np.array([(umin + umax) / 2, (vmin + vmax) / 2, pt.ground_z]))
        crown = scene.to_map(np.array([*pt.crown_uv, pt.ground_z]))
        plants.append(Instance(
            id=pt.id, center=tuple(center.tolist()),  # type: ignore[arg-type]
            size=(umax - umin, vmax - vmin, pt.top_z - pt.ground_z),
            yaw=math.atan2(math.sin(yaw), math.cos(yaw)), height=pt.top_z - pt.ground_z,
            extra={"row": pt.row, "slot": pt.slot, "box_center": box_c[:2].tolist(),
                   "crown_center": crown[:2].tolist(), "mesh": f"plants/plant_{pt.id:04d}.ply"}))
    rows = []
    for r, v in enumerate(scene.row_v):
        ends = scene.to_map(np.array([[scene.row_u[0], v], [scene.row_u[1], v]]))
        rows.append({"id": r, "plants": [p.id for p in scene.plants if p.row == r],
                     "start": ends[0].tolist(), "end": ends[1].tolist()})
    cover, _ = _cover_and_structures(scene)
    meta: dict[str, object] = {
        "T_map_local": scene.T_map_local().tolist(),
        "row_yaw": yaw, "slope_deg": scene.params.slope_deg,
        "posts": scene.to_map(np.array(scene.posts_uv).reshape(-1, 2)).tolist(),
        "other_meshes": ["structures.ply"] + (["grass.ply"] if cover else []),
    }
    if scene.params.farm is not None:
        from phenocli.synth.farms.truth import features_map
        from phenocli.synth.variety import farm_record

        feats = features_map(scene)
        yard_kinds = {"platform", "ditch", "boulder", "hole", "wall", "crate", "fence"}
        meta["farm"] = farm_record(scene.params.farm, [f["kind"] for f in feats if f["kind"] in yard_kinds])
        meta["features"] = feats
        meta["terrain_grid"] = "terrain.npz"
        if scene.curve is not None:
            for row, v_row in zip(rows, scene.row_v, strict=True):
                u_line = np.linspace(scene.row_u[0], scene.row_u[1], 25)
                line = np.column_stack([u_line, v_row + scene.row_offset(u_line)])
                row["polyline"] = scene.to_map(line).tolist()
    if scene.ditch:
        d = scene.ditch
        u0, u1 = scene.terrain.u0, scene.terrain.u0 + scene.terrain.res * (scene.terrain.z.shape[1] - 1)
        half = d["width"] / 2
        ring = scene.to_map(np.array([[u0, d["v_center"] - half], [u1, d["v_center"] - half],
                                      [u1, d["v_center"] + half], [u0, d["v_center"] + half]]))
        meta["ditch"] = {"polygon": ring.tolist(), "width": d["width"], "depth": d["depth"]}
    return Truth(scene.params.kind, seed, InstanceSet(plants), rows, "terrain.ply", meta, out)


def synthesize(out: Path, params: SceneParams, seed: int, lidar: LidarModel, drive: DriveParams,
               fmt: BagFormat = "rosbag1", pheno: PhenoParams | None = None) -> SynthResult:
    """Write ``out/survey.bag`` (or ``out/survey/`` for ROS2), ``out/truth/`` and, unless
    ``pheno`` is None, ``out/phenotyping.bag`` with the camera poses in the truth."""
    rng = np.random.default_rng(seed)
    scene = build_scene(params, int(rng.integers(2**31)))
    tdir = out / "truth"
    truth = _truth(scene, seed, tdir)
    files: list[Path] = []
    tv, tf = _merge(scene, [scene.parts[0]])
    _write_mesh(tdir / "terrain.ply", tv, tf)
    for pt in scene.plants:
        v, f = _merge(scene, [p for p in scene.parts if p.plant == pt.id])
        _write_mesh(tdir / "plants" / f"plant_{pt.id:04d}.ply", v, f)
    grass, structures = _cover_and_structures(scene)
    v, f = _merge(scene, structures) if structures else (np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    _write_mesh(tdir / "structures.ply", v, f)
    if grass:
        v, f = _merge(scene, grass)
        _write_mesh(tdir / "grass.ply", v, f)
    if params.farm is not None:
        from phenocli.synth.farms.truth import terrain_truth

        write_npz(tdir / "terrain.npz", terrain_truth(scene))
    truth_json = tdir / "truth.json"
    drive_rng = np.random.default_rng(int(rng.integers(2**31)))
    if params.farm is not None and params.farm.sensor.view == "airborne":
        from phenocli.io.pointcloud import Cloud, write_cloud
        from phenocli.synth.farms.truth import airborne_points

        xyz, inten = airborne_points(scene, params.farm.sensor, drive_rng)
        map_file = out / "map.ply"
        write_cloud(map_file, Cloud(xyz, inten.astype(np.float32)))
        truth.meta["map"] = "../map.ply"
        write_truth(truth_json, truth)
        files += [map_file, truth_json]
        res = SynthResult(scene, None, truth_json, 0, files, map_file=map_file, n_points=len(xyz))
    else:
        traj = plan_survey(scene, drive, drive_rng)
        write_npz(tdir / "survey_trajectory.npz", {"stamps_ns": traj.stamps_ns,
                                                    "T_map_base": traj.T_map_base, "T_odom_base": traj.T_odom_base})
        truth.meta["survey_trajectory"] = "survey_trajectory.npz"
        write_truth(truth_json, truth)
        bag = bag_path_for(out / "survey", fmt)
        n = write_survey_bag(bag, fmt, scene, traj, lidar, drive, np.random.default_rng(int(rng.integers(2**31))))
        files += [bag, truth_json]
        res = SynthResult(scene, bag, truth_json, n, files)
    if pheno is not None:
        # drawn after every earlier seed, so the survey bag and its truth stay byte-identical
        pheno_rng = np.random.default_rng(int(rng.integers(2**31)))
        _phenotyping(out, fmt, scene, truth, pheno, pheno_rng, res)
    return res


def _phenotyping(out: Path, fmt: BagFormat, scene: Scene, truth: Truth, pheno: PhenoParams,
                 rng: np.random.Generator, res: SynthResult) -> None:
    from phenocli.synth.phenotyping import CAMERA_FRAME, IMAGE_TOPIC, plan_phenotyping, write_phenotyping_bag

    tdir = out / "truth"
    route = plan_phenotyping(scene, pheno)
    bag = bag_path_for(out / "phenotyping", fmt)
    ph = write_phenotyping_bag(bag, fmt, scene, route, pheno, rng)
    write_npz(tdir / "camera_poses.npz", {"stamps_ns": ph.stamps_ns, "T_map_cam": ph.T_map_cam,
                                          "blurred": ph.blurred, "stamps_odom_ns": route.stamps_ns,
                                          "T_map_base": route.T_map_base})
    k = pheno.camera.intrinsics()
    truth.meta["phenotyping"] = {
        "bag": bag.name, "route": route.source, "plants": route.plants, "windows": route.windows,
        "camera_poses": "camera_poses.npz", "camera_frame": CAMERA_FRAME, "image_topic": IMAGE_TOPIC,
        "camera_convention": "T_map_cam: optical frame, OpenCV (x right, y down, z forward)",
        "intrinsics": k.to_json(), "n_images": ph.n_images, "n_blurred": int(ph.blurred.sum()),
    }
    write_truth(res.truth_json, truth)
    res.phenotyping_bag, res.n_images = bag, ph.n_images
    res.files.append(bag)
