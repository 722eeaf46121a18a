"""Planning: Algorithms 1-2 on a synthetic farm, trajectory properties, baseline, artefact, CLI, bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError
from phenocli.io.graph import write_graph
from phenocli.io.grid import TraverseGrid, write_grid
from phenocli.io.instances import Instance, InstanceSet
from phenocli.io.plan import read_plan
from phenocli.perception.graph import build_graph
from phenocli.planning import PlanParams, plan_baseline, plan_route
from phenocli.planning.local import chomp, curvature, speed_profile
from phenocli.planning.occupancy import PlanningGrid, RobotParams
from tests.conftest import ROOT, run_pheno


def farm(rows: int = 3, per_row: int = 5, spacing: float = 2.0, row_gap: float = 3.0, size: float = 0.8,
         missing: tuple[int, ...] = ()) -> tuple[InstanceSet, TraverseGrid]:
    """Plants on a grid (rows along x) and a grid whose only obstacles are the plants' boxes."""
    inst = []
    k = 0
    for r in range(rows):
        for s in range(per_row):
            if k not in missing:
                inst.append(Instance(k, (s * spacing, r * row_gap, 0.0), (size, size, 1.5), 0.0, 1.5))
            k += 1
    res = 0.1
    x0, y0 = -6.0, -5.0
    nx = int((per_row * spacing + 10) / res)
    ny = int((rows * row_gap + 8) / res)
    iy, ix = np.mgrid[0:ny, 0:nx]
    cx, cy = x0 + (ix + 0.5) * res, y0 + (iy + 0.5) * res
    theta = np.zeros((ny, nx), np.float32)
    for i in inst:
        theta[(np.abs(cx - i.center[0]) <= size / 2) & (np.abs(cy - i.center[1]) <= size / 2)] = 1.0
    z = np.zeros((ny, nx), np.float32)
    grid = TraverseGrid(cost=theta.copy(), collision=theta, slope=z, step=z.copy(), known=np.ones((ny, nx), bool),
                        origin=(x0, y0), resolution=res, params={"obstacle": 1.0})
    return InstanceSet(inst), grid


@pytest.fixture(scope="module")
def small() -> tuple:
    inst, grid = farm()
    gm = build_graph(inst, clearance=0.45)
    return inst, grid, gm


def test_plan_covers_every_target_safely(small: tuple) -> None:
    inst, grid, gm = small
    robot = RobotParams()
    r = plan_route(gm, grid, None, params=PlanParams(robot=robot))
    st = r.stats
    assert st["covered"] == len(inst.instances) and not r.skipped
    assert st["fully_covered_by_trajectory"] == len(inst.instances)
    assert st["min_clearance_m"] >= robot.radius - 0.02
    assert st["turn_rounds_in_aisles"] == 0
    assert st["max_speed_sample"] <= robot.v_sample + 1e-9 and st["max_speed_transit"] <= robot.v_transit + 1e-9
    assert st["max_abs_accel"] <= robot.a_max + 1e-6
    assert (r.mode == "sample").any() and (np.diff(r.t_s) >= 0).all()
    # the global path never turns round between two corner nodes
    G = gm.graph
    for a, b in zip(r.global_path[:-1], r.global_path[1:], strict=True):
        na, nb = G.nodes[a], G.nodes[b]
        if na["kind"] == nb["kind"] == "corner":
            d = abs(math.remainder(na["heading"] - nb["heading"], 2 * math.pi))
            assert d <= math.pi / 3 + 1e-9


def test_baseline_turns_round_where_the_graph_does_not(small: tuple) -> None:
    _, grid, gm = small
    r = plan_route(gm, grid, None)
    b = plan_baseline(gm, grid, r.targets)
    assert r.stats["turn_rounds_in_aisles"] == 0
    assert b.stats["turn_rounds_in_aisles"] > 0


def test_unreachable_plant_is_skipped_and_the_rest_planned() -> None:
    inst, grid = farm()
    gm = build_graph(inst, clearance=0.45)
    # a wall on the outer side of plant 14 (row 2, last): that side cannot be driven
    c = grid.centers(*np.mgrid[0:grid.shape[0], 0:grid.shape[1]].reshape(2, -1)).reshape(*grid.shape, 2)
    wall = (c[..., 0] > 6.5) & (c[..., 0] < 9.6) & (c[..., 1] > 6.5) & (c[..., 1] < 7.5)
    grid.cost[wall] = 1.0
    r = plan_route(gm, grid, [0, 7, 14])
    assert 14 in r.skipped and 0 not in r.skipped and 7 not in r.skipped
    assert r.stats["covered"] == 2 and r.stats["fully_covered_by_trajectory"] == 2


def test_bad_targets_and_start(small: tuple) -> None:
    _, grid, gm = small
    with pytest.raises(InputError, match="not instances of the graph"):
        plan_route(gm, grid, [0, 99])
    with pytest.raises(InputError, match="inside an obstacle"):
        plan_route(gm, grid, [0], start=(0.0, 0.0, 0.0))  # plant 0 stands there


def test_grid_of_another_map_is_refused(small: tuple) -> None:
    _, grid, gm = small
    far = TraverseGrid(grid.cost, grid.collision, grid.slope, grid.step, grid.known,
                       origin=(500.0, 500.0), resolution=grid.resolution, params=grid.params)
    with pytest.raises(InputError, match="same map"):
        plan_route(gm, far, None)


def test_chomp_smooths_and_keeps_ends() -> None:
    _, grid = farm(rows=1, per_row=1)
    pg = PlanningGrid(grid, RobotParams())
    rng = np.random.default_rng(0)
    Q = np.column_stack([np.linspace(-4, 4, 81), 2.0 + rng.normal(0, 0.05, 81)])
    fixed = np.zeros(81, bool)
    out = chomp(pg, Q, fixed, iters=300)
    assert np.allclose(out[[0, -1]], Q[[0, -1]])
    assert np.abs(np.diff(out[:, 1], 2)).mean() < 0.3 * np.abs(np.diff(Q[:, 1], 2)).mean()
    # a line grazing the plant's margin is pushed away from it (never closer)
    Q2 = np.column_stack([np.linspace(-3, 3, 61), np.full(61, 0.7)])
    out2 = chomp(pg, Q2, fixed[:61], iters=300)
    assert pg.distance(out2).min() > pg.distance(Q2).min() + 0.05


def test_speed_profile_limits() -> None:
    P = np.column_stack([np.linspace(0, 20, 401), np.zeros(401)])
    vmax = np.where((P[:, 0] > 8) & (P[:, 0] < 12), 0.2, 1.0)
    robot = RobotParams()
    v, t = speed_profile(P, vmax, robot)
    assert v[0] == v[-1] == 0.0 and (v <= vmax + 1e-9).all()
    acc = np.diff(v) / np.diff(t)
    assert np.abs(acc).max() <= robot.a_max + 1e-6
    circle = np.column_stack([np.cos(np.linspace(0, 3, 300)), np.sin(np.linspace(0, 3, 300))])
    assert np.allclose(curvature(circle)[1:-1], 1.0, atol=1e-3)


def test_cli_plan_writes_artefacts(small: tuple, tmp_path: Path) -> None:
    _, grid, gm = small
    write_graph(tmp_path / "graph.json", gm)
    write_grid(tmp_path / "t.npz", grid)
    out = tmp_path / "plan.json"
    r = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--random", "4",
                  "-o", out, "--baseline", "--bag", tmp_path / "plan.bag", "-q")
    assert r.returncode == 0, r.stderr
    p = read_plan(out)
    assert len(p.targets) == 4 and len(p.x) == len(p.t_ns) == len(p.mode)
    assert set(p.mode) <= {"transit", "sample"}
    assert (tmp_path / "plan.csv").read_text().startswith("t_ns,x,y,yaw,v,mode,instance")
    assert (tmp_path / "plan.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "plan.baseline.json").read_text())["stats"]["planner"] == "astar-greedy"
    assert (tmp_path / "plan.bag").stat().st_size > 1000
    r = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--targets", "1,99", "-o", out)
    assert r.returncode == 2 and "99" in r.stderr and r.stderr.startswith("error:")
    r = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "graph.json", "--all", "-o", out)
    assert r.returncode == 2 and "error:" in r.stderr


# -- the sample scenes: drivable by the car-like robot (issue 4's "Show") ------------------------

ROBOTS = {"orchard": RobotParams(),
          "greenhouse": RobotParams(width=0.3, length=0.5, margin=0.06, min_turn_radius=0.4)}


def _scene(files: Path) -> tuple:
    from phenocli.io.graph import read_graph
    from phenocli.io.grid import read_grid

    return read_graph(files / "graph.json"), read_grid(files / "traverse.npz")


@pytest.fixture(scope="module")
def orchard_scene(orchard_files: Path) -> tuple:
    return _scene(orchard_files)


@pytest.fixture(scope="module")
def greenhouse_scene(greenhouse_files: Path) -> tuple:
    return _scene(greenhouse_files)


def _check_drivable(gm: object, grid: TraverseGrid, robot: RobotParams, targets: list[int] | None) -> None:
    r = plan_route(gm, grid, targets, params=PlanParams(robot=robot))  # type: ignore[arg-type]
    st = r.stats
    # curvature within the turning radius, measured as the benchmark does (circle through triples)
    assert st["curvature_violations"] == 0 and curvature(r.xy).max() <= 1 / robot.min_turn_radius + 1e-6
    assert st["turn_rounds_in_aisles"] == 0  # no heading reversal inside an aisle
    assert st["min_clearance_m"] >= robot.radius  # exact: half width + margin
    assert st["fully_covered_by_trajectory"] == st["covered"] == len(r.targets)
    assert st["max_speed_sample"] <= robot.v_sample + 1e-9 and st["max_abs_accel"] <= robot.a_max + 1e-6
    # forward only: the heading never flips between neighbouring points
    dyaw = np.abs(np.angle(np.exp(1j * np.diff(r.yaw))))
    assert dyaw.max() < math.pi / 2


def test_sample_orchard_plan_is_drivable(orchard_scene: tuple) -> None:
    gm, grid = orchard_scene
    for targets in (None, [2, 7, 9, 11, 14]):  # 7 and 9 have a post in the aisle beside them
        _check_drivable(gm, grid, ROBOTS["orchard"], targets)


def test_sample_greenhouse_plan_is_drivable(greenhouse_scene: tuple) -> None:
    gm, grid = greenhouse_scene
    # [31, 36] and the second long set: the bench's random sets that once broke the turning radius
    # (the DP's staircase line in the narrow diagonal aisle near (4, -0.8)) and the clearance
    for targets in (None, [6, 9, 12, 18, 26, 32], [31, 36], [2, 3, 10, 12, 17, 19, 20, 22, 28, 31, 34, 35, 38]):
        _check_drivable(gm, grid, ROBOTS["greenhouse"], targets)


def test_greenhouse_recipe_sets_the_small_robot(greenhouse_scene: tuple, tmp_path: Path) -> None:
    gm, grid = greenhouse_scene
    write_graph(tmp_path / "graph.json", gm)
    write_grid(tmp_path / "t.npz", grid)
    recipe = ROOT / "recipes" / "greenhouse.toml"
    r = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--targets", "6,9",
                  "-o", tmp_path / "plan.json", "--config", recipe, "-q")
    assert r.returncode == 0, r.stderr
    robot = read_plan(tmp_path / "plan.json").robot
    assert (robot["width"], robot["margin"], robot["min_turn_radius"]) == (0.3, 0.06, 0.4)


def test_aisle_pass_is_smooth_and_centred_in_a_narrow_diagonal_aisle() -> None:
    """Rows at 20 degrees, far from the origin, 60 cm between the canopies: the pass keeps the
    turning radius and the exact clearance, near the middle (the staircase of the rasterised
    rows left the old DP line kinked and the spline of it short of clearance)."""
    from phenocli.planning.aisle import plan_pass

    robot = RobotParams(width=0.3, length=0.5, margin=0.06, min_turn_radius=0.4)
    th = math.radians(20)
    u, nrm = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
    x0, y0, res = 512_000.0, 4_100_000.0, 0.1
    ny, nx = 80, 120
    iy, ix = np.mgrid[0:ny, 0:nx]
    c = np.stack([x0 + (ix + 0.5) * res, y0 + (iy + 0.5) * res], axis=-1) - np.array([x0 + 1.0, y0 + 2.0])
    lat = c @ nrm
    theta = ((np.abs(lat - 0.6) <= 0.3) | (np.abs(lat + 0.6) <= 0.3)).astype(np.float32)  # gap 0.6 m
    z = np.zeros_like(theta)
    grid = TraverseGrid(theta.copy(), theta, z, z.copy(), np.ones_like(theta, bool), (x0, y0), res,
                        params={"obstacle": 1.0})
    pg = PlanningGrid(grid, robot)
    nodes = np.array([x0 + 1.0, y0 + 2.0]) + np.arange(1.0, 9.0)[:, None] * u + 0.06 * nrm  # off centre
    k_max = 0.8 / robot.min_turn_radius
    ap = plan_pass(pg, nodes, u, max_curv=k_max)
    assert ap is not None and ap.smooth and not ap.warnings
    dense = np.vstack([ap.line[:1]] + [np.linspace(a, b, 6)[1:] for a, b in zip(ap.line[:-1], ap.line[1:],
                                                                                  strict=True)])
    assert pg.clearance(dense, reach=1.0).min() >= robot.radius + 0.005
    assert curvature(ap.line).max() <= 1 / robot.min_turn_radius
    mid = (ap.line - np.array([x0 + 1.0, y0 + 2.0])) @ nrm
    assert np.abs(mid).max() < 0.05  # pulled to the middle, where the clearance is largest
    assert ((ap.line @ u)[1:] > (ap.line @ u)[:-1]).all()  # forward only


# -- targets that cannot be reached (issue 12 item 5) --------------------------------------------

OFFSET = np.array([500_000.0, 4_000_000.0])  # UTM-sized coordinates
YAW = math.radians(23.0)  # rows along no axis


def rotated_farm(rows: int = 2, per_row: int = 4, spacing: float = 2.0, row_gap: float = 3.0, size: float = 0.8,
                 walled: tuple[int, ...] = ()) -> tuple[InstanceSet, TraverseGrid, np.ndarray]:
    """Plants on rows at 23 degrees far from the origin, their boxes the only obstacles, and a
    ring of wall (1.0-1.2 m from the centre: inside the robot's reach of every corner) round
    each plant in ``walled``. Returns the instances, the grid and the walled plants' centres."""
    u = np.array([math.cos(YAW), math.sin(YAW)])
    n = np.array([-u[1], u[0]])
    local = np.array([(s * spacing, r * row_gap) for r in range(rows) for s in range(per_row)])
    xy = OFFSET + local[:, :1] * u + local[:, 1:] * n
    inst = [Instance(k, (float(p[0]), float(p[1]), 0.0), (size, size, 1.5), YAW, 1.5) for k, p in enumerate(xy)]
    res = 0.1
    lo, hi = xy.min(0) - 6.0, xy.max(0) + 6.0
    nx, ny = int((hi[0] - lo[0]) / res), int((hi[1] - lo[1]) / res)
    iy, ix = np.mgrid[0:ny, 0:nx]
    c = np.stack([lo[0] + (ix + 0.5) * res, lo[1] + (iy + 0.5) * res], axis=-1)
    theta = np.zeros((ny, nx), np.float32)
    for k, p in enumerate(xy):
        d = c - p
        a, b = d @ u, d @ n
        theta[(np.abs(a) <= size / 2) & (np.abs(b) <= size / 2)] = 1.0
        if k in walled:
            theta[(np.hypot(a, b) >= 1.0) & (np.hypot(a, b) <= 1.2)] = 1.0
    z = np.zeros((ny, nx), np.float32)
    grid = TraverseGrid(cost=theta.copy(), collision=theta, slope=z, step=z.copy(), known=np.ones((ny, nx), bool),
                        origin=(float(lo[0]), float(lo[1])), resolution=res, params={"obstacle": 1.0})
    return InstanceSet(inst), grid, xy[list(walled)]


def test_walled_in_plant_is_skipped_with_what_blocks_it(tmp_path: Path) -> None:
    inst, grid, walled_xy = rotated_farm(walled=(3,))
    gm = build_graph(inst, clearance=0.45)
    r = plan_route(gm, grid, None)
    assert set(r.skipped) == {3}
    assert r.stats["covered"] == r.stats["fully_covered_by_trajectory"] == len(inst.instances) - 1
    assert r.skipped[3].startswith("corner ") and "collision cell" in r.skipped[3]
    # every unreachable corner is the walled plant's, and what blocks it is its wall
    assert r.unreachable and {u.instance for u in r.unreachable} == {3}
    for u in r.unreachable:
        assert u.blocked_at is not None
        assert 0.95 <= float(np.linalg.norm(np.array(u.blocked_at) - walled_xy[0])) <= 1.25
    # the command: plan.json keeps the reason, one warning names the count, the preview is drawn
    write_graph(tmp_path / "graph.json", gm)
    write_grid(tmp_path / "t.npz", grid)
    out = tmp_path / "plan.json"
    res = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--all", "-o", out)
    assert res.returncode == 0, res.stderr
    p = read_plan(out)
    assert p.skipped == {3: r.skipped[3]} and 3 not in set(p.instance.tolist())
    assert [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")] == [
        f"warning: 1 of {len(inst.instances)} targets cannot be reached: 3: {r.skipped[3]} "
        "(skipped; plan.json lists every reason)"]
    assert len(p.stats["unreachable"]) == len(r.unreachable)
    assert (tmp_path / "plan.png").stat().st_size > 10_000


def test_nothing_reachable_is_one_short_error(tmp_path: Path) -> None:
    from phenocli.errors import RunError

    inst, grid, _ = rotated_farm(rows=3, per_row=6, walled=tuple(range(18)))
    gm = build_graph(inst, clearance=0.45)
    with pytest.raises(RunError, match=r"no target can be planned: 18 of 18 targets cannot be reached: \d+: ") as e:
        plan_route(gm, grid, None)
    assert len(str(e.value)) < 300 and str(e.value).endswith("more")
    # the floor all blocked (grass taken for obstacles): not even an access node is free
    grid.cost[:] = grid.collision[:] = 1.0
    write_graph(tmp_path / "graph.json", gm)
    write_grid(tmp_path / "t.npz", grid)
    res = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--all",
                    "-o", tmp_path / "plan.json")
    assert res.returncode == 1 and res.stderr.count("\n") == 1 and len(res.stderr) < 300, res.stderr
    assert res.stderr.startswith("error: no target can be planned: none of the graph's")
    assert "collision cell" in res.stderr and not (tmp_path / "plan.json").exists()


def test_summary_stays_short() -> None:
    from phenocli.planning.reachability import summary

    reasons = {t: f"corner left.0 ({512_000 + t:.2f}, {4_100_000 + t:.2f}) is 0.05 m from a collision cell"
               for t in range(200)}
    line = summary(reasons, 250)
    assert line.startswith("200 of 250 targets cannot be reached: 0: corner left.0") and line.endswith("and 198 more")
    assert len(line) < 300


def test_config_sets_plan_and_robot_params(small: tuple, tmp_path: Path) -> None:
    _, grid, gm = small
    write_graph(tmp_path / "graph.json", gm)
    write_grid(tmp_path / "t.npz", grid)
    cfg = tmp_path / "site.toml"
    cfg.write_text("[plan]\nwidth = 0.5\nchomp_iters = 20\n[plan.robot]\nv_sample = 0.1\n")
    out = tmp_path / "plan.json"
    r = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--targets", "1", "-o", out,
                  "--config", cfg, "--margin", "0.05", "-q")
    assert r.returncode == 0, r.stderr
    params = json.loads((tmp_path / "plan.settings.json").read_text())["params"]
    assert params["chomp_iters"] == 20
    assert (params["robot"]["width"], params["robot"]["margin"], params["robot"]["v_sample"]) == (0.5, 0.05, 0.1)
    assert read_plan(out).stats["max_speed_sample"] <= 0.1 + 1e-9
    cfg.write_text("[plan]\nv_sampel = 0.1\n")
    r = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--targets", "1", "-o", out,
                  "--config", cfg)
    assert r.returncode == 2 and "unknown setting(s) v_sampel" in r.stderr
    r = run_pheno("plan", tmp_path / "graph.json", "--traverse", tmp_path / "t.npz", "--targets", "1", "-o", out,
                  "--width", "0")
    assert r.returncode == 2 and "robot width must be > 0" in r.stderr


def _wall(grid: TraverseGrid, x: tuple[float, float], y: tuple[float, float]) -> None:
    c = grid.centers(*np.mgrid[0:grid.shape[0], 0:grid.shape[1]].reshape(2, -1)).reshape(*grid.shape, 2)
    w = (c[..., 0] > x[0]) & (c[..., 0] < x[1]) & (c[..., 1] > y[0]) & (c[..., 1] < y[1])
    grid.cost[w] = grid.collision[w] = 1.0


def test_a_dead_end_aisle_does_not_strand_the_route() -> None:
    # row 0 is a hedge (no way between its plants) and a wall crosses its outer aisle at plants
    # 2 | 3: that aisle is a dead end from either end (no turning round in it). The route used
    # to drive into it first, stop there and skip every target left; now it covers the rest
    # and ends with one drive into a dead end.
    inst, grid = farm()
    gm = build_graph(inst, clearance=0.45)
    _wall(grid, (-0.5, 8.5), (-0.1, 0.1))
    _wall(grid, (4.9, 5.1), (-5.0, 0.0))
    r = plan_route(gm, grid, None)
    assert set(range(5, 15)).isdisjoint(r.skipped)  # rows 1 and 2: all covered
    assert {2, 3} <= set(r.skipped)  # their outer corners touch the wall
    stranded = {0, 1, 4} & set(r.skipped)
    assert len(stranded) < 3 and r.stats["covered"] == r.stats["fully_covered_by_trajectory"] == 13 - len(stranded)
    assert all("dead end" in r.skipped[t] for t in stranded), r.skipped


def test_start_is_in_the_part_of_the_farm_that_holds_most_targets() -> None:
    # a wall the robot cannot cross between rows 0 and 1, through both headlands: the first
    # row's access node reaches 5 plants, the other side 10; the route starts there
    inst, grid = farm()
    gm = build_graph(inst, clearance=0.45)
    _wall(grid, (-6.0, 20.0), (1.4, 1.6))
    r = plan_route(gm, grid, None)
    assert set(r.skipped) == {0, 1, 2, 3, 4}
    assert r.stats["covered"] == r.stats["fully_covered_by_trajectory"] == 10
    assert not r.global_path[0].startswith("row0.")
    # the reason says the part is cut off, not only what its corners' connections touch
    assert all("no drivable path joins to the start's" in r.skipped[t] for t in range(5)), r.skipped


def test_aisles_narrower_than_the_robot_are_named() -> None:
    from phenocli.errors import RunError
    from phenocli.planning.reachability import aisle_widths

    inst, grid = farm(spacing=1.0, row_gap=1.2)  # rows of 0.8 m plants 1.2 m apart: 0.4 m between them
    gm = build_graph(inst, clearance=0.45)
    assert np.allclose(aisle_widths(gm), 0.4, atol=0.02)
    with pytest.raises(RunError, match=r"every aisle is narrower between the plants than the robot needs "
                                       r"\(at most 0\.4\d m, it needs 0\.80 m\)"):
        plan_route(gm, grid, None)
    assert np.allclose(aisle_widths(build_graph(*farm()[:1], clearance=0.45)), 2.2, atol=0.02)


def test_blockers_name_the_rule_that_made_an_obstacle(tmp_path: Path) -> None:
    """A cell that is an obstacle by a rule of where a robot can be (a hole's rim, a narrow slot)
    and not by its slope or step is named by that rule, through the written grid."""
    from phenocli.io.grid import RULES, read_grid
    from phenocli.planning.occupancy import PlanningGrid, RobotParams

    n = 20
    z = np.zeros((n, n), np.float32)
    cost = z.copy()
    rule = z.copy()
    cost[10, 5], rule[10, 5] = 1.5, 1  # a void's rim
    cost[10, 15], rule[10, 15] = 1.5, 3  # a slot narrower than a wheel track
    cost[2, 2] = 1.5  # a steep cell
    slope = z.copy()
    slope[2, 2] = math.radians(35)
    g = TraverseGrid(cost=cost, collision=z.copy(), slope=slope, step=z.copy(), known=np.ones((n, n), bool),
                     origin=(500_000.0, 4_000_000.0), resolution=0.1, params={"obstacle": 1.0}, rule=rule)
    write_grid(tmp_path / "t.npz", g)
    pg = PlanningGrid(read_grid(tmp_path / "t.npz"), RobotParams())
    c = np.array([[500_000.0 + 0.55, 4_000_000.0 + 1.05], [500_000.0 + 1.55, 4_000_000.0 + 1.05],
                  [500_000.0 + 0.25, 4_000_000.0 + 0.25]])
    _, why = pg.blockers(c)
    assert why == [RULES[1], RULES[3], "a cell of slope 35° and step 0.00 m"]


def test_a_piece_that_starts_in_an_obstacles_margin_is_joined_where_it_is_free() -> None:
    """The initial path joins a piece (a pass's run-in) whose first points lie in an obstacle's
    margin at its first free point, not with an A* search into the margin (which fails: the
    matrix's greenhouse 25 ended with 'A* found no path')."""
    from phenocli.planning.planner import _Pieces

    x0, y0, res = 512_000.0, 4_100_000.0, 0.1
    theta = np.zeros((40, 60), np.float32)
    theta[18:22, 28:32] = 1.0  # a post round (515003.0, 4100002.0)
    z = np.zeros_like(theta)
    grid = TraverseGrid(theta.copy(), theta, z, z.copy(), np.ones_like(theta, bool), (x0, y0), res,
                        params={"obstacle": 1.0})
    pg = PlanningGrid(grid, RobotParams())
    pieces = _Pieces(pg)
    pieces.add(np.array([[x0 + 0.8, y0 + 2.0], [x0 + 1.5, y0 + 2.0]]), "transit", -1, False)
    run_in = np.array([[x0 + 3.0, y0 + 2.5], [x0 + 3.0, y0 + 3.2], [x0 + 3.0, y0 + 3.6]])  # starts at the post
    assert not pg.is_free(run_in[:1])[0] and pg.is_free(run_in[1:]).all()
    pieces.add(run_in, "transit", -1, True)
    joined = np.vstack([p.poly for p in pieces.items])
    assert pg.is_free(joined).all()
    assert np.allclose(pieces.items[-1].poly[0], run_in[1])


def test_aisles_run_where_both_rows_stand() -> None:
    """Three rows, the middle one two plants longer: beyond the short rows' ends the strips beside
    the long row are open on one side, a headland (-1), and a loop there is no turn-round in an
    aisle; inside the aisles a reversal still is one."""
    from phenocli.planning.metrics import aisle_of, turn_rounds

    inst = [i for i in farm(rows=3, per_row=7)[0].instances if i.center[1] == 3.0 or i.center[0] <= 8.0]
    gm = build_graph(InstanceSet(inst), clearance=0.45)
    assert len(gm.rows) == 3
    inner = np.array([[4.0, 1.5], [4.0, 4.5]])  # between the rows, beside plants on both sides
    beyond = np.array([[11.0, 1.5], [11.0, 4.5]])  # beside the long row only
    assert (aisle_of(gm, inner) >= 0).all()
    assert (aisle_of(gm, beyond) == -1).all()
    loop = np.column_stack([11.0 + 0.6 * np.cos(np.linspace(0, 2 * np.pi, 40)),
                            1.5 + 0.6 * np.sin(np.linspace(0, 2 * np.pi, 40))])
    assert turn_rounds(gm, loop) == 0
    back = np.column_stack([np.r_[np.linspace(1.0, 6.0, 30), np.linspace(6.0, 1.0, 30)], np.full(60, 1.5)])
    assert turn_rounds(gm, back) == 1
