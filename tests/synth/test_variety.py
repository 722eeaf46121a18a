"""The space of farms: seeded, inside the issue's ranges, and every recorded choice in the geometry."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from phenocli.io.pointcloud import read_cloud
from phenocli.io.truth import read_truth
from phenocli.synth.farms.truth import SAFE_MARGIN, SLOPE_HAZARD_DEG, STEP_HAZARD, features_map, terrain_truth
from phenocli.synth.scene import build_scene
from phenocli.synth.variety import FARM_KINDS, FarmSpec, StepSpec, YardItem, draw_farm
from tests.conftest import run_pheno

SMALL_UTM_SEED = 31  # an orchard of 3 rows with a platform, a terrace, boulders and a hole, UTM-placed


def _small(spec: FarmSpec, **terrain: object) -> FarmSpec:
    """The drawn farm cut to 2 rows of 4 plants, its terrain changed as given."""
    lay = dataclasses.replace(spec.layout, rows=2, plants_per_row=4)
    t = dataclasses.replace(spec.terrain, **terrain)  # type: ignore[arg-type]
    return dataclasses.replace(spec, layout=lay, terrain=t)


def test_draw_is_seeded_and_overridable() -> None:
    assert draw_farm(3) == draw_farm(3)
    assert draw_farm(3) != draw_farm(4)
    f = draw_farm(3, kind="forest", view="airborne")
    assert f.kind == "forest" and f.sensor.view == "airborne" and f.plants.form == "tree"


def test_draws_stay_in_the_issue_space() -> None:
    farms = [draw_farm(s) for s in range(300)]
    assert {f.kind for f in farms} == set(FARM_KINDS)
    assert {f.sensor.view for f in farms} == {"ground", "airborne"}
    assert all(2 <= f.layout.rows <= 15 for f in farms)
    assert all(0 <= f.terrain.slope_deg <= 12 for f in farms)
    assert all(16 <= f.sensor.beams <= 128 for f in farms)
    assert all(f.cover.height_max <= 0.3 for f in farms)
    ramps = [y.ramp_deg for f in farms for y in f.clutter.yard if y.kind == "platform"]
    assert ramps and all(10 <= r <= 20 for r in ramps)
    assert any(f.utm for f in farms) and not all(f.utm for f in farms)
    assert any(f.terrain.steps for f in farms) and any(f.layout.curve_amplitude > 0 for f in farms)


def test_build_is_deterministic() -> None:
    spec = _small(draw_farm(SMALL_UTM_SEED))
    a, b = (build_scene(spec.scene_params(), 5) for _ in range(2))
    assert len(a.parts) == len(b.parts)
    assert all(np.array_equal(p.vertices, q.vertices) for p, q in zip(a.parts, b.parts, strict=True))


def test_recorded_slope_is_the_terrains() -> None:
    spec = _small(draw_farm(8), slope_deg=8.0, slope_dir_deg=30.0, bump_amplitude=0.0, furrow_amplitude=0.0,
                  bed_height=0.0, steps=())
    spec = dataclasses.replace(spec, clutter=dataclasses.replace(spec.clutter, yard=()))
    t = build_scene(spec.scene_params(), 1).terrain
    nv, nu = t.z.shape
    uu, vv = np.meshgrid(t.u0 + t.res * np.arange(nu), t.v0 + t.res * np.arange(nv))
    A = np.column_stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    gu, gv, _ = np.linalg.lstsq(A, t.z.ravel(), rcond=None)[0]
    assert math.degrees(math.atan(math.hypot(gu, gv))) == pytest.approx(8.0, abs=0.01)
    assert math.degrees(math.atan2(gv, gu)) == pytest.approx(30.0, abs=0.01)


def test_hazard_grid_follows_the_features() -> None:
    spec = _small(draw_farm(8), steps=(StepSpec(0, 0.3),), slope_deg=0.0, bump_amplitude=0.0,
                  furrow_amplitude=0.0, bed_height=0.0)
    yard = (YardItem("platform", 2.5, 2.0, 0.5, 20.0, 15.0), YardItem("boulder", 0.6, 0.5, 0.3, 0.0),
            YardItem("hole", 0.8, 0.8, 0.0, 0.0))
    spec = dataclasses.replace(spec, clutter=dataclasses.replace(spec.clutter, yard=yard, yard_width=7.0))
    scene = build_scene(spec.scene_params(), 2)
    g = terrain_truth(scene)
    import shapely

    feats = features_map(scene)
    assert {f["kind"] for f in feats} >= {"platform", "ramp", "boulder", "hole", "step"}
    ny, nx = g["hazard"].shape
    r = float(g["resolution"])
    iy, ix = np.mgrid[0:ny, 0:nx]
    x = g["origin"][0] + (ix.ravel() + 0.5) * r
    y = g["origin"][1] + (iy.ravel() + 0.5) * r
    hazard, safe, slope = g["hazard"].ravel(), g["safe"].ravel(), g["slope_deg"].ravel()
    assert not (hazard & safe).any()
    for f in feats:
        poly = shapely.Polygon(f["polygon"])
        inside = shapely.contains_xy(poly.buffer(-0.3), x, y)  # a side wall blurs over a diagonal cell
        if f["kind"] == "ramp":  # the ramp's surface slope is the recorded one, and it is drivable
            assert np.median(slope[inside]) == pytest.approx(f["slope_deg"], abs=0.3)
            assert safe[inside].mean() > 0.5 and not hazard[inside].any()
        elif f["kind"] in ("boulder", "hole"):
            assert hazard[shapely.contains_xy(poly, x, y)].all()
        elif f["kind"] == "platform":  # its edges are steps
            edge = shapely.contains_xy(poly.exterior.buffer(0.1), x, y) & ~shapely.contains_xy(
                shapely.Polygon(feats[[q["kind"] for q in feats].index("ramp")]["polygon"]).buffer(0.2), x, y)
            assert hazard[edge].mean() > 0.9 and f["height"] > STEP_HAZARD
    # safe cells keep SAFE_MARGIN from every hazard
    from scipy.ndimage import distance_transform_edt

    d = distance_transform_edt(~g["hazard"]) * r
    assert d[g["safe"]].min() > SAFE_MARGIN
    assert (g["slope_deg"][g["safe"]] <= SLOPE_HAZARD_DEG).all()


def test_cli_writes_a_utm_farm_with_its_truth(tmp_path: Path) -> None:
    out = tmp_path / "farm"
    run_pheno("synth", out, "--vary", "--seed", str(SMALL_UTM_SEED), "--no-phenotyping", "-q", check=True)
    spec = draw_farm(SMALL_UTM_SEED)
    truth = read_truth(out)
    assert spec.utm and (out / "survey.bag").is_file() and (out / "truth" / "terrain.npz").is_file()
    rec = json.loads((out / "truth" / "truth.json").read_text())["farm"]
    assert rec["seed"] == SMALL_UTM_SEED and rec["kind"] == spec.kind and rec["layout"]["rows"] == spec.layout.rows
    assert np.allclose(np.array(truth.meta["T_map_local"])[:3, 3], spec.origin)
    assert truth.meta["slope_deg"] == spec.terrain.slope_deg
    for p in truth.plants.instances:  # every plant has its mesh, standing where the truth says
        import trimesh

        m = trimesh.load(truth.mesh_path(p.id), force="mesh", process=False)
        assert np.hypot(*(np.asarray(m.vertices)[:, :2].mean(axis=0) - p.center[:2])) < 1.0
        assert abs(p.center[0] - spec.origin[0]) < 100 and abs(p.center[1] - spec.origin[1]) < 100


def test_cli_airborne_view_writes_a_map(tmp_path: Path) -> None:
    out = tmp_path / "air"
    run_pheno("synth", out, "--vary", "--seed", str(SMALL_UTM_SEED), "--view", "airborne", "--no-phenotyping", "-q",
              check=True)
    assert not (out / "survey.bag").exists()
    cloud = read_cloud(out / "map.ply")
    spec = draw_farm(SMALL_UTM_SEED, view="airborne")
    truth = read_truth(out)
    tops = np.array([p.center[2] + p.height for p in truth.plants.instances])
    # canopy-only: near the drawn density, in map (UTM) coordinates, and the crowns' tops are hit
    area = np.ptp(cloud.xyz[:, 0]) * np.ptp(cloud.xyz[:, 1])
    assert 0.3 * spec.sensor.airborne_density < len(cloud) / area < 1.5 * spec.sensor.airborne_density
    assert abs(np.median(cloud.xyz[:, 0]) - spec.origin[0]) < 100
    assert cloud.xyz[:, 2].max() == pytest.approx(tops.max(), abs=0.3)


def test_kind_needs_vary(tmp_path: Path) -> None:
    proc = run_pheno("synth", tmp_path / "x", "--kind", "forest")
    assert proc.returncode == 2 and "--vary" in proc.stderr


def test_vary_is_byte_identical_for_a_seed(tmp_path: Path) -> None:
    for name in ("a", "b"):
        run_pheno("synth", tmp_path / name, "--vary", "--seed", "26", "--no-phenotyping", "-q", check=True)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*")
                   if p.is_file() and p.name != "settings.json")
    assert Path("map.ply") in files and Path("truth/terrain.npz") in files
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_curved_rows_carry_their_plants() -> None:
    spec = draw_farm(152)
    assert spec.layout.curve_amplitude > 0
    scene = build_scene(spec.scene_params(), 3)
    u = np.array([p.stem_uv[0] for p in scene.plants])
    v = np.array([p.stem_uv[1] - scene.row_v[p.row] for p in scene.plants])
    # each plant sits on its row's curve, within its position jitter
    assert np.abs(v - scene.row_offset(u)).max() < 4 * spec.layout.position_jitter + 1e-9
    assert np.ptp(scene.row_offset(u)) > spec.layout.curve_amplitude * 0.3


def test_raised_beds_end_before_the_headlands() -> None:
    """A bed stands under its row and ends past the row's ends: the headland beyond is the
    field's own ground, so the robot turns there from one aisle into the next (beds through the
    headlands closed every aisle at both ends: matrix farms 15 and 18 could not be planned)."""
    spec = _small(draw_farm(8), slope_deg=0.0, bump_amplitude=0.0, furrow_amplitude=0.0, steps=(),
                  bed_height=0.2, bed_top_width=0.6, bed_side=0.2)
    spec = dataclasses.replace(spec, clutter=dataclasses.replace(spec.clutter, yard=()),
                               layout=dataclasses.replace(spec.layout, curve_amplitude=0.0))
    scene = build_scene(spec.scene_params(), 3)
    t, (u_first, u_last) = scene.terrain, scene.row_u
    base = float(np.median(t.z))
    for v in scene.row_v:
        along = np.linspace(u_first, u_last, 20)
        assert np.allclose(t.height(along, np.full(20, v)), base + 0.2, atol=0.01)  # the bed under the row
        for u in (u_first - 3.0, u_last + 3.0):  # the headlands
            assert float(t.height(u, v)) == pytest.approx(base, abs=0.01)
