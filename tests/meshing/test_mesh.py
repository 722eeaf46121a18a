"""Mesh extraction, UVs, texture, traits, the mesh folder, eval mesh and the scene folder.

The field is analytic (ellipsoids with a known surface), so every number has a true value.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import RunError
from phenocli.evaluation.mesh import chamfer_fscore, evaluate_mesh_files, sample_surface
from phenocli.io.meshfolder import read_traits, write_mesh_folder
from phenocli.meshing.field import AnalyticField
from phenocli.meshing.pipeline import MeshSettings, extract_mesh
from tests.conftest import run_pheno

TREE = {"centers": [[0, 0, 1.5], [0, 0, 0.5]], "radii": [[0.6, 0.45, 0.5], [0.06, 0.06, 0.5]],
        "colors": [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2]]}


def _ellipsoid_points(c: list[float], r: list[float], n: int = 20000) -> np.ndarray:
    d = np.random.default_rng(0).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(c) + d * np.asarray(r)


@pytest.fixture(scope="module")
def tree_mesh():  # type: ignore[no-untyped-def]
    f = AnalyticField(**TREE)  # type: ignore[arg-type]
    return f, extract_mesh(f, MeshSettings(resolution=128, texture_size=512, ground_z=0.0, uv="lscm"))


def test_traits_of_an_analytic_tree(tree_mesh) -> None:  # type: ignore[no-untyped-def]
    _, res = tree_mesh
    t = res.artefact.traits
    assert t["height_m"] == pytest.approx(2.0, rel=0.03)
    assert t["crown_diameter_m"] == pytest.approx(1.2, rel=0.05)
    assert t["crown_diameter_perpendicular_m"] == pytest.approx(0.9, rel=0.05)
    assert t["crown_area_m2"] == pytest.approx(np.pi * 0.6 * 0.45, rel=0.06)
    # crown and trunk ellipsoids; the density threshold sits a few millimetres outside them
    vol = 4 / 3 * np.pi * (0.6 * 0.45 * 0.5 + 0.06 * 0.06 * 0.5)
    assert t["watertight"] and t["volume_m3"] == pytest.approx(vol, rel=0.1)
    assert t["hull_volume_m3"] >= t["volume_m3"]


def test_surface_lies_on_the_ellipsoid(tree_mesh) -> None:  # type: ignore[no-untyped-def]
    _, res = tree_mesh
    a = res.artefact
    crown = _ellipsoid_points([0, 0, 1.5], [0.6, 0.45, 0.5])
    pred = sample_surface(a.vertices, a.faces, 20000)
    upper = pred[pred[:, 2] > 1.2]
    m = chamfer_fscore(upper, crown[crown[:, 2] > 1.2], threshold=0.02)
    assert m["chamfer_m"] < 0.02 and m["fscore"] > 0.9


def test_texture_carries_the_field_colour(tree_mesh) -> None:  # type: ignore[no-untyped-def]
    _, res = tree_mesh
    a = res.artefact
    assert a.uv.min() >= 0 and a.uv.max() <= 1
    tex = a.texture.reshape(-1, 3).astype(float)
    green = tex[(tex[:, 1] > tex[:, 0] + 30)]
    assert len(green) > 0.2 * len(tex)  # charts cover the atlas and carry the crown colour


@pytest.mark.parametrize("uv", ["xatlas", "lscm"])
def test_uv_methods_cover_every_face(uv: str) -> None:
    f = AnalyticField([[0, 0, 0]], [[0.3, 0.3, 0.3]], [[0.8, 0.2, 0.2]])
    res = extract_mesh(f, MeshSettings(resolution=40, texture_size=256, uv=uv, max_faces=2000))  # type: ignore[arg-type]
    a = res.artefact
    assert len(a.uv) == len(a.vertices) and np.isfinite(a.uv).all()
    red = a.texture.reshape(-1, 3)
    assert np.median(red[red.sum(axis=1) > 0][:, 0]) > 150


def test_floaters_removed_and_bad_thresholds_refused() -> None:
    f = AnalyticField([[0, 0, 1], [2.0, 2.0, 2.0]], [[0.5, 0.5, 0.5], [0.04, 0.04, 0.04]],
                      [[0.2, 0.6, 0.2], [1, 1, 1]])
    res = extract_mesh(f, MeshSettings(resolution=96, texture_size=256, uv="lscm"))
    assert res.artefact.vertices[:, 0].max() < 1.0  # the small blob far away is gone
    with pytest.raises(RunError, match="gives no surface"):
        extract_mesh(f, MeshSettings(resolution=32, threshold=1e6))
    empty = AnalyticField([[0, 0, 0]], [[0.2, 0.2, 0.2]], [[1, 1, 1]])
    with pytest.raises(RunError, match="no surface"):
        extract_mesh(empty, MeshSettings(resolution=32, roi=((5, 5, 5), (6, 6, 6))))


def test_mesh_folder_reopens(tree_mesh, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import trimesh

    _, res = tree_mesh
    out = tmp_path / "plant_0"
    write_mesh_folder(out, res.artefact)
    assert {p.name for p in out.iterdir()} >= {"mesh.obj", "mesh.mtl", "texture.png", "mesh.glb", "traits.json"}
    assert "map_Kd texture.png" in (out / "mesh.mtl").read_text()
    obj = trimesh.load(out / "mesh.obj", force="mesh", process=False)
    assert obj.visual.uv is not None and obj.visual.material.image is not None
    assert np.allclose(obj.bounds, np.array([res.artefact.vertices.min(0), res.artefact.vertices.max(0)]), atol=1e-5)
    glb = trimesh.load(out / "mesh.glb")
    (geom,) = glb.geometry.values()
    assert geom.visual.material.baseColorTexture is not None
    # y-up glTF: the tree's height shows along y
    assert glb.bounds[1, 1] == pytest.approx(res.artefact.vertices[:, 2].max(), abs=1e-3)
    assert read_traits(out)["height_m"] == res.artefact.traits["height_m"]


def test_eval_mesh_against_itself_and_cli(tree_mesh, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _, res = tree_mesh
    out = tmp_path / "plant_0"
    write_mesh_folder(out, res.artefact)
    m = evaluate_mesh_files(out, out / "mesh.obj", None, 0.005, 20000)
    assert m["chamfer_m"] < 0.003 and m["fscore"] > 0.95
    w = m["crown_widths_on_truth_axes"]
    assert abs(w["along_rel_error"]) < 1e-9 and abs(w["across_rel_error"]) < 1e-9
    # the tree's crown is 1.2 x 0.9 m (its mesh a few per cent more): along its long axis, across it
    assert w["along_truth_m"] == pytest.approx(1.2, rel=0.05) and w["across_truth_m"] == pytest.approx(0.9, rel=0.05)
    # a crown 10 % wider across, against the tree: the width across says so, whatever axis its own
    # largest extent takes
    v = res.artefact.vertices.copy()
    v[:, 1] *= 1.1
    from phenocli.evaluation.mesh import crown_widths_on_axes

    w2 = crown_widths_on_axes(v, res.artefact.vertices)
    assert w2["across_rel_error"] == pytest.approx(0.1, abs=0.01) and abs(w2["along_rel_error"]) < 0.01
    proc = run_pheno("eval", "mesh", out, "--truth", tmp_path / "none.ply")
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "no such mesh" in proc.stderr


def test_scene_folder(orchard_map: Path, orchard: Path, tmp_path: Path) -> None:
    from phenocli.io.instances import write_instances
    from phenocli.io.truth import read_truth

    truth = read_truth(orchard)
    inst_path = tmp_path / "instances.json"
    write_instances(inst_path, truth.plants)
    meshes = tmp_path / "mesh"
    for p in truth.plants.instances[:2]:
        c = np.asarray(p.center)
        f = AnalyticField([c + np.array([0, 0, 1.2])], [[0.5, 0.4, 0.5]], [[0.2, 0.6, 0.2]])
        r = extract_mesh(f, MeshSettings(resolution=48, texture_size=256, uv="lscm", ground_z=c[2]))
        write_mesh_folder(meshes / f"plant_{p.id}", r.artefact)
    out = tmp_path / "scene"
    proc = run_pheno("scene", "--map", orchard_map, "--instances", inst_path, "--meshes", meshes, "-o", out)
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((out / "scene.json").read_text())
    assert manifest["schema"] == "phenocli.scene/1" and len(manifest["instances"]) == len(truth.plants.instances)
    rows = (out / "traits.csv").read_text().splitlines()
    assert len(rows) == 1 + len(truth.plants.instances)
    import trimesh

    glb = trimesh.load(out / "farm.glb")
    assert "terrain" in glb.geometry and sum(k.startswith("plant_") for k in glb.geometry) == 2
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(out / "farm.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == "Z"
    plants = [p for p in stage.Traverse() if p.GetPath().pathString.startswith("/World/plants/plant_")
              and p.GetTypeName() == "Xform"]
    assert len(plants) == 2 and all(p.HasAuthoredReferences() for p in plants)
    meshes_in_stage = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes_in_stage) == 3  # terrain + two referenced plants
    # the referenced plant sits where its mesh is, relative to the scene origin
    xf = UsdGeom.Xformable(plants[0]).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    p0 = truth.plants.by_id()[int(plants[0].GetName().split("_")[1])]
    world_xy = np.array(xf.ExtractTranslation())[:2] + np.array(manifest["origin"][:2])
    assert np.allclose(world_xy, p0.center[:2], atol=0.05)
    assert list((out / "plants").glob("*_texture.png"))
    _assert_bad_scene_input(tmp_path, orchard_map, inst_path)


def _assert_bad_scene_input(tmp_path: Path, map_path: Path, inst_path: Path) -> None:
    bad = tmp_path / "mesh_bad" / "plant_999"
    bad.mkdir(parents=True)
    proc = run_pheno("scene", "--map", map_path, "--instances", inst_path, "--meshes", bad.parent,
                     "-o", tmp_path / "s2")
    assert proc.returncode == 2 and "[999]" in proc.stderr and not (tmp_path / "s2").exists()


def test_pheno_mesh_on_a_trained_nerf(tmp_path: Path) -> None:
    """The whole command on a tiny NeRF of a sphere: a closed-ish surface near the true sphere."""
    from phenocli.nerf.testscene import sphere_dataset

    data = sphere_dataset(tmp_path / "sphere", n_views=16, size=32)
    nerf = tmp_path / "nerf"
    # --space box: 16 views of 32 px are too few for a contracted field to place the sphere in the
    # box within 150 steps (it paints the views onto the far shell); photos of plants train well.
    # One thread: the hash grid's scatter-adds on two threads sum in any order, and this crude NeRF's
    # cap of a mesh then covers 18-42 pixels a view, so the views the texture is measured on (>= 20
    # pixels) came out 8 to 11 from run to run; on one thread the run is the same every time
    proc = run_pheno("train-nerf", data, "-o", nerf, "--preset", "quick", "--steps", "150", "--space", "box",
                     "--threads", "1", "-q")
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "mesh"
    # the sphere (radius 0.45 at z 0.25) stands on a block whose top is at z -0.2
    proc = run_pheno("mesh", nerf, "-o", out, "--roi", "-0.7,-0.7,-0.15,0.7,0.7,0.8", "--resolution", "64",
                     "--texture-size", "256", "--ground-z", "-0.2", "-q")
    assert proc.returncode == 0, proc.stderr
    traits = read_traits(out)
    # 150 steps on 16 views of 32 px leave the sphere's sides soft (the orbit looks down on it):
    # the top is placed well, the equator shrinks
    assert traits["height_m"] == pytest.approx(0.9, rel=0.1)
    assert 0.45 < traits["crown_diameter_m"] < 1.05
    assert traits["sigma_threshold"] > 0
    # the texture against the photos, where the mesh covers them
    import trimesh

    trimesh.creation.icosphere(subdivisions=3, radius=0.45).apply_translation([0, 0, 0.25]).export(tmp_path / "t.ply")
    proc = run_pheno("eval", "mesh", out, "--truth", tmp_path / "t.ply", "--views", data, "--render",
                     tmp_path / "r.png", "-o", tmp_path / "e.json", "-q")
    assert proc.returncode == 0, proc.stderr
    ev = json.loads((tmp_path / "e.json").read_text())
    assert ev["texture_views"] >= 10 and (tmp_path / "r.png").is_file()
    print("texture PSNR", ev["texture_psnr_db"], "chamfer", ev["chamfer_m"])
    assert ev["texture_psnr_db"] > 14.0  # 16 dB on this crude 32-pixel NeRF; a wrong texture gives under 10
    # bad input: no checkpoint, a threshold that gives nothing
    proc = run_pheno("mesh", tmp_path / "sphere", "-o", tmp_path / "m2")
    assert proc.returncode == 2 and "checkpoint" in proc.stderr and not (tmp_path / "m2").exists()
    proc = run_pheno("mesh", nerf, "-o", tmp_path / "m3", "--threshold", "1e9", "--resolution", "32")
    assert proc.returncode == 1 and "gives no surface" in proc.stderr and not (tmp_path / "m3").exists()


def test_a_plants_box_in_a_scene_nerf_keeps_the_scenes_cell() -> None:
    """``pheno mesh --instances`` on a NeRF of a whole scene: the plant's box (1.6 m) in a box of
    2.92 m is meshed at the cell that 256 nodes give across the scene (11.5 mm), not at 256 across
    the plant (6.3 mm), so traits agree with and without a map; a region as large as the box, or
    larger, keeps the resolution asked for, and a tiny one keeps a floor of nodes."""
    from phenocli.meshing.pipeline import MIN_REGION_RESOLUTION, region_resolution

    box = np.array([[-1.46, -1.46, -0.69], [1.46, 1.46, 2.23]])
    lo, hi = np.array([-0.55, -0.55, 0.01]), np.array([0.55, 0.55, 1.61])
    res = region_resolution(lo, hi, box, 256)
    assert (hi - lo).max() / (res - 1) == pytest.approx(2.92 / 255, rel=0.02)
    assert region_resolution(box[0], box[1], box, 256) == 256
    assert region_resolution(box[0] - 1, box[1] + 1, box, 192) == 192
    assert region_resolution(lo / 100, hi / 100, box, 256) == MIN_REGION_RESOLUTION
