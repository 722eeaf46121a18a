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
    # step: tan(8°) * 0.1 m between neighbours diagonally ~ 2 cm; the box edge ~ 0.5 m
    assert np.median(grid.step[open_]) < 0.03
    assert grid.step[_at(grid, 2.85, 4.0)] > 0.2 or grid.step[_at(grid, 2.75, 4.0)] > 0.2
    # the unseen strip is unknown and an obstacle; Υ follows its formula on open ground
    assert not grid.known[_at(grid, 7.5, 4.0)]
    assert grid.obstacles()[_at(grid, 7.5, 4.0)]
    p = TraverseParams()
    want = grid.collision + p.alpha_s * grid.slope / p.s_crit + p.alpha_step * grid.step / p.step_crit
    np.testing.assert_allclose(grid.cost[grid.known], want[grid.known], rtol=1e-5, atol=1e-6)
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
    with pytest.raises(InputError, match="unknown-cost"):
        compute_traverse(_field(), TraverseParams(unknown_cost=0.5))


def test_cli_writes_grid_polygons_preview(tmp_path: Path) -> None:
    m = tmp_path / "map.ply"
    write_cloud(m, Cloud(_field()[::4]))
    out = tmp_path / "out" / "traverse.npz"
    r = run_pheno("traverse", m, "-o", out, "--obstacles", tmp_path / "obst.geojson",
                  "--preview", tmp_path / "t.png", "--s-crit", "25", "-q")
    assert r.returncode == 0, r.stderr
    g = read_grid(out)
    assert g.params["s_crit"] == pytest.approx(math.radians(25))
    gj = json.loads((tmp_path / "obst.geojson").read_text())
    assert gj["type"] == "FeatureCollection" and gj["features"]
    assert (tmp_path / "t.png").stat().st_size > 10_000
    assert (tmp_path / "out" / "traverse.settings.json").is_file()
    r = run_pheno("traverse", tmp_path / "nope.ply", "-o", out)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "nope.ply" in r.stderr
    r = run_pheno("traverse", m, "-o", tmp_path / "x.json")
    assert r.returncode == 2 and ".npz" in r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["traverse.npz", "traverse.settings.json"]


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
