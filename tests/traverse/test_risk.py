"""Traversability: θ, slope, step, unknown, Υ, polygons, the npz artefact, the CLI, the sample orchard."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError, SchemaError
from phenocli.io.grid import read_grid, write_grid
from phenocli.io.npz import write_npz
from phenocli.io.pointcloud import Cloud, write_cloud
from phenocli.traverse import ObstacleIndex, TraverseParams, compute_traverse, obstacle_polygons
from tests.conftest import run_pheno
from tests.traverse.conftest import Field, regions


def _field(slope_deg: float = 8.0, seed: int = 0) -> np.ndarray:
    """A 10 x 8 m plane tilted along x, a 0.5 m box at (3, 4), and a 1 m wide strip x in [7, 8]
    without any point (a trench the sensor did not see)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([0, 0], [10, 8], size=(40_000, 2))
    xy = xy[(xy[:, 0] < 7) | (xy[:, 0] > 8)]
    z = math.tan(math.radians(slope_deg)) * xy[:, 0] + rng.normal(0, 0.005, len(xy))
    ground = np.column_stack([xy, z])
    bx = rng.uniform([2.8, 3.8, 0.0], [3.2, 4.2, 0.5], size=(2000, 3))
    bx[:, 2] += math.tan(math.radians(slope_deg)) * bx[:, 0]
    return np.vstack([ground, bx])


@pytest.fixture(scope="module")
def field_grid() -> tuple:
    return compute_traverse(_field(), TraverseParams(fill_holes=0))


def _at(grid, x: float, y: float) -> tuple[int, int]:
    iy, ix = grid.cell_of([[x, y]])
    return int(iy[0]), int(ix[0])


def test_layers_measure_the_field(field_grid: tuple) -> None:
    grid, stats = field_grid
    assert grid.cost.dtype == np.float32 and grid.known.dtype == bool
    # θ: the box is a full obstacle, open ground none
    assert grid.collision[_at(grid, 3.0, 4.0)] == 1.0
    assert grid.collision[_at(grid, 5.0, 2.0)] == 0.0
    # slope: 8 degrees on the open plane, within half a degree
    iy, ix = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    c = grid.centers(iy.ravel(), ix.ravel()).reshape(*grid.shape, 2)
    open_ = ((c[..., 0] > 0.8) & (c[..., 0] < 6) & (c[..., 1] > 0.8) & (c[..., 1] < 7.2)
             & (np.hypot(c[..., 0] - 3, c[..., 1] - 4) > 1.2))
    assert abs(np.degrees(np.median(grid.slope[open_])) - 8.0) < 0.5
    assert np.degrees(np.percentile(grid.slope[open_], 95)) < 9.5
    # step: beyond the plane's own rise (tan(8°) * 0.1 m between neighbours) only noise; the
    # box's returns reach down to the ground, so it is collision, not a step
    assert np.median(grid.step[open_]) < 0.01
    assert grid.obstacles()[_at(grid, 2.85, 4.0)]
    # the unseen strip is unknown and an obstacle; Υ follows its formula on open ground
    assert not grid.known[_at(grid, 7.5, 4.0)]
    assert grid.obstacles()[_at(grid, 7.5, 4.0)]
    p = TraverseParams()
    want = grid.collision + p.alpha_s * grid.slope / p.s_crit + p.alpha_step * grid.step / p.step_crit
    ok = grid.known & (grid.cost < p.unknown_cost)  # not a walled-in patch
    # the slope term is the steeper of s and the wheel-scale slope (beyond its noise): never
    # below the formula, and on the open plane the two agree almost everywhere
    assert (grid.cost[ok] >= want[ok] - 1e-5).all()
    same = np.isclose(grid.cost, want, rtol=1e-5, atol=1e-6)
    assert same[ok & open_].mean() > 0.95
    assert 0.0 < stats["known_fraction"] < 1.0


def test_polygons_and_distance(field_grid: tuple) -> None:
    grid, _ = field_grid
    polys = obstacle_polygons(grid)
    area = sum(g.area for g in polys)
    cells = grid.obstacles().sum() * grid.resolution**2
    assert area == pytest.approx(cells, rel=1e-6)
    index = ObstacleIndex(polys)
    q = np.random.default_rng(1).uniform([0, 0], [10, 8], size=(200, 2))
    d = index.distance(np.vstack([[[3.0, 4.0]], q]))
    assert d[0] < 0  # inside the box
    # brute force: distance to the nearest obstacle cell (a square of side res)
    iy, ix = np.nonzero(grid.obstacles())
    c = grid.centers(iy, ix)
    gap = np.maximum(np.abs(q[:, None, :] - c[None]) - grid.resolution / 2, 0)
    brute = np.hypot(gap[..., 0], gap[..., 1]).min(axis=1)
    free = brute > 0
    np.testing.assert_allclose(d[1:][free], brute[free], atol=1e-6)
    assert (d[1:][~free] <= 0).all()
    assert np.isinf(ObstacleIndex([]).distance([[0, 0]])).all()


def test_fill_holes_closes_single_gaps_not_trenches() -> None:
    xyz = _field(slope_deg=0.0)
    grid, _ = compute_traverse(xyz, TraverseParams(fill_holes=1, resolution=0.05))
    assert not grid.known[_at(grid, 7.5, 4.0)]  # 1 m gap stays unknown
    raw, _ = compute_traverse(xyz, TraverseParams(fill_holes=0, resolution=0.05))
    assert grid.known.sum() > raw.known.sum()


def test_grid_roundtrip_and_schema(field_grid: tuple, tmp_path: Path) -> None:
    grid, _ = field_grid
    p = tmp_path / "t.npz"
    write_grid(p, grid)
    back = read_grid(p)
    np.testing.assert_array_equal(back.cost, grid.cost)
    np.testing.assert_array_equal(back.known, grid.known)
    assert back.origin == grid.origin and back.resolution == grid.resolution
    assert back.params["obstacle"] == 1.0
    first = p.read_bytes()
    write_grid(p, grid)
    assert p.read_bytes() == first  # deterministic
    bad = tmp_path / "bad.npz"
    write_npz(bad, {"schema": np.array("phenocli.traverse/99"), "cost": np.zeros((2, 2))})
    with pytest.raises(SchemaError, match="unknown schema version"):
        read_grid(bad)
    write_npz(bad, {"cost": np.zeros((2, 2))})
    with pytest.raises(SchemaError, match="no 'schema'"):
        read_grid(bad)


def test_bad_input() -> None:
    with pytest.raises(InputError, match="at least 3"):
        compute_traverse(np.zeros((2, 3)))
    with pytest.raises(InputError, match=r"unknown_cost .* must be at least obstacle"):
        TraverseParams(unknown_cost=0.5)
    with pytest.raises(InputError, match="resolution must be a positive number"):
        TraverseParams(resolution=0.0)
    with pytest.raises(InputError, match="csf_rigidness must be 1, 2 or 3"):
        TraverseParams(csf_rigidness=4)


def test_cli_writes_grid_polygons_preview(tmp_path: Path) -> None:
    m = tmp_path / "map.ply"
    write_cloud(m, Cloud(_field()[::4]))
    out = tmp_path / "out" / "traverse.npz"
    cfg = tmp_path / "site.toml"
    cfg.write_text("[traverse]\ns_crit_deg = 25\nmax_vegetation_height = 0.2\n")
    r = run_pheno("traverse", m, "-o", out, "--obstacles", tmp_path / "obst.geojson",
                  "--preview", tmp_path / "t.png", "--config", cfg, "--clearance", "0.25", "-q")
    assert r.returncode == 0, r.stderr
    g = read_grid(out)
    assert g.params["s_crit_deg"] == 25.0 and g.s_crit_deg == 25.0
    assert g.params["max_vegetation_height"] == 0.2 and g.params["clearance"] == 0.25
    settings = json.loads((tmp_path / "out" / "traverse.settings.json").read_text())
    assert settings["params"]["s_crit_deg"] == 25.0
    gj = json.loads((tmp_path / "obst.geojson").read_text())
    assert gj["type"] == "FeatureCollection" and gj["features"]
    assert (tmp_path / "t.png").stat().st_size > 10_000
    assert (tmp_path / "out" / "traverse.settings.json").is_file()
    r = run_pheno("traverse", tmp_path / "nope.ply", "-o", out)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "nope.ply" in r.stderr
    r = run_pheno("traverse", m, "-o", tmp_path / "x.json")
    assert r.returncode == 2 and ".npz" in r.stderr
    cfg.write_text("[traverse]\ns_crit = 0.4\n")  # the old radians field
    r = run_pheno("traverse", m, "-o", out, "--config", cfg)
    assert r.returncode == 2 and "unknown setting(s) s_crit" in r.stderr
    cfg.write_text("[traverse]\nstep_crit = -1.0\n")
    r = run_pheno("traverse", m, "-o", out, "--config", cfg)
    assert r.returncode == 2 and "step_crit must be a positive number" in r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["traverse.npz", "traverse.settings.json"]


def test_old_grids_still_read(field_grid: tuple, tmp_path: Path) -> None:
    """A grid written before the surface layers and s_crit_deg (s_crit in radians) reads, and
    gives its critical slope in degrees."""
    grid, _ = field_grid
    p = tmp_path / "old.npz"
    write_npz(p, {"schema": np.array("phenocli.traverse/1"), "cost": grid.cost, "collision": grid.collision,
                  "slope": grid.slope, "step": grid.step, "known": grid.known,
                  "origin": np.asarray(grid.origin), "resolution": np.float64(grid.resolution),
                  "params": np.array(json.dumps({"s_crit": math.radians(25.0), "obstacle": 1.0}))})
    old = read_grid(p)
    assert old.surface is None and old.vegetation is None
    assert old.s_crit_deg == pytest.approx(25.0)
    write_grid(tmp_path / "new.npz", grid)
    new = read_grid(tmp_path / "new.npz")
    assert new.surface is not None and new.vegetation is not None
    np.testing.assert_array_equal(new.surface, grid.surface)


def test_sample_orchard_ditch_and_slope(orchard_map: Path, orchard: Path, tmp_path: Path) -> None:
    out = tmp_path / "traverse.npz"
    r = run_pheno("traverse", orchard_map, "-o", out, "-q")
    assert r.returncode == 0, r.stderr
    r = run_pheno("eval", "traverse", out, "--truth", orchard, "-o", tmp_path / "m.json")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["ditch"]["recall"] >= 0.95
    assert m["slope"]["within_2deg"] >= 0.95
    assert abs(m["slope"]["est_median_deg"] - m["slope"]["true_median_deg"]) < 1.0


# --- real ground: grass, a platform with its ramp, a terrace step, objects, speckle (issue 12) ---


@pytest.fixture(scope="module")
def field_run(field: Field) -> tuple:
    grid, stats = compute_traverse(field.xyz, TraverseParams())
    ny, nx = grid.shape
    iy, ix = np.mgrid[0:ny, 0:nx]
    uv = Field.to_local(grid.centers(iy.ravel(), ix.ravel()))
    return grid, stats, uv, regions(uv)


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a positive outranks a negative), ties counting half (Mann-Whitney U)."""
    from scipy.stats import rankdata

    r = rankdata(np.r_[pos, neg])
    return float((r[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def test_grass_is_ground_cover_not_obstacle(field_run: tuple) -> None:
    grid, stats, _, reg = field_run
    open_ = reg["open"]
    assert open_.sum() > 10_000
    obst = grid.obstacles().ravel()
    assert obst[open_].mean() < 0.002  # the grass returns (0-0.18 m) are on almost every cell
    assert (grid.collision.ravel()[open_] > 0).mean() < 0.005
    assert np.median(grid.vegetation.ravel()[open_ & (grid.vegetation.ravel() > 0)]) > 0.05
    assert stats["cover_points"] > 10_000
    # the old way (every return above the ground within the clearance counts) would not pass:
    # a grass return of 0.18 m is θ = 0.9 on its own


def test_platform_ramp_and_terrace_get_their_own_surface(field_run: tuple) -> None:
    from tests.traverse.conftest import PLATFORM, RAMP_DEG, ground_z

    grid, _, uv, reg = field_run
    cost, slope = grid.cost.ravel(), np.degrees(grid.slope.ravel())
    # the platform's top is drivable, at its height
    top = reg["platform_top"]
    assert (cost[top] < 1.0).mean() > 0.98
    surf = grid.surface.ravel()[top] - 120.0  # OFFSET z
    want = ground_z(uv[top, 0], uv[top, 1])
    assert np.nanmedian(np.abs(surf - want)) < 0.02 and np.isfinite(surf).mean() > 0.9
    assert np.median(want - ground_z(uv[top, 0], uv[top, 1], raised=False)) == pytest.approx(PLATFORM[4])
    # the ramp has its real slope (numerically from the terrain), within 2°
    ramp = reg["ramp"]
    d = 0.05
    u, v = uv[ramp, 0], uv[ramp, 1]
    gu = (ground_z(u + d, v) - ground_z(u - d, v)) / (2 * d)
    gv = (ground_z(u, v + d) - ground_z(u, v - d)) / (2 * d)
    true = np.degrees(np.arctan(np.hypot(gu, gv)))
    assert np.median(true) == pytest.approx(RAMP_DEG, abs=1.5)  # the bumps add a little
    assert np.abs(slope[ramp] - true).max() < 2.0
    # the ramp climbs, it is not a step; the terrace edge and the platform's walls are
    assert np.percentile(grid.step.ravel()[ramp], 95) < 0.05
    assert (cost[reg["step_edge"]] >= 1.0).all()
    assert (cost[reg["platform_edge"]] >= 1.0).mean() > 0.95


def test_objects_are_obstacles_and_speckle_is_not(field_run: tuple, field: Field) -> None:
    grid, stats, _, reg = field_run
    cost = grid.cost.ravel()
    for name in ("boulder", "post", "crate", "hole"):
        assert reg[name].any()
        assert (cost[reg[name]] >= 1.0).all(), name
    # every speckle return (single, 0.4-1 m above or 0.5 m below the ground) leaves its cell free
    iy, ix = grid.cell_of(field.xyz[-len(field.speckle_uv):, :2])
    assert (grid.cost[iy, ix] < 1.0).all()
    assert (grid.collision[iy, ix] == 0).all()
    assert stats["speckle_points"] >= 4  # the four under the ground


def test_hazards_outrank_safe_ground(field_run: tuple) -> None:
    grid, _, _, reg = field_run
    cost = grid.cost.ravel()
    assert reg["hazard"].sum() > 300 and reg["safe"].sum() > 10_000
    assert _auc(cost[reg["hazard"]], cost[reg["safe"]]) >= 0.99


def test_same_grid_in_local_coordinates(field: Field, field_run: tuple) -> None:
    """The UTM offset changes nothing: the same field near the origin gives the same layers."""
    grid, _, _, _ = field_run
    shift = np.array([500_000.0, 4_000_000.0, 0.0])
    local, _ = compute_traverse(field.xyz - shift, TraverseParams())
    assert local.shape == grid.shape
    same = np.isclose(local.cost, grid.cost, atol=1e-3)
    assert same.mean() > 0.999


def test_gaps_filled_from_the_maps_own_spacing() -> None:
    """A sparse map (8 returns per m², as from the air) has gaps of a few cells on open ground:
    they are closed, a 1.2 m hole is not, and a lone return is not taken for speckle."""
    rng = np.random.default_rng(3)
    xy = rng.uniform([0, 0], [12, 10], size=(12 * 10 * 8, 2))
    xy = xy[np.hypot(xy[:, 0] - 6, xy[:, 1] - 5) > 0.6]
    xyz = np.column_stack([xy, 0.05 * xy[:, 0] + rng.normal(0, 0.01, len(xy))])
    grid, stats = compute_traverse(xyz, TraverseParams())
    assert stats["fill_holes"] >= 2
    assert stats["speckle_points"] < 0.01 * len(xyz)
    iy, ix = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    c = grid.centers(iy.ravel(), ix.ravel()).reshape(*grid.shape, 2)
    r = np.hypot(c[..., 0] - 6, c[..., 1] - 5)
    open_ = (r > 1.5) & (c[..., 0] > 1) & (c[..., 0] < 11) & (c[..., 1] > 1) & (c[..., 1] < 9)
    assert grid.known[open_].mean() > 0.9
    assert (grid.cost[open_] < 1.0).mean() > 0.9
    assert grid.obstacles()[r < 0.3].all()
    sparse_fixed, _ = compute_traverse(xyz, TraverseParams(fill_holes=1))
    assert sparse_fixed.known[open_].mean() < grid.known[open_].mean()
