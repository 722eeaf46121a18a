"""Traversability rules of issue 12's farm matrix, each on a small synthetic plane: a ditch's
floor between its walls, a small hole against a sparse scan's gaps, a raised bed's short steep
face, and the slope of a map too sparse for the robot-length window. Rotated and UTM-offset
copies give the same answer."""

from __future__ import annotations

import math

import numpy as np

from phenocli.traverse import TraverseParams, compute_traverse

UTM = np.array([500_000.0, 4_000_000.0, 300.0])


def _plane(rng: np.random.Generator, n: int, w: float = 6.0, h: float = 6.0) -> np.ndarray:
    xy = rng.uniform([0, 0], [w, h], size=(n, 2))
    return np.column_stack([xy, rng.normal(0, 0.005, n)])


def _rotate(p: np.ndarray, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1], p[:, 2]])


def _cells(grid, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return grid.cell_of(xy)


def _ditch(rng: np.random.Generator) -> np.ndarray:
    """A plane with a 0.3 m deep trench along y at x = 3: 45° walls 0.3 m wide, a 0.3 m floor."""
    p = _plane(rng, 150_000)
    d = np.abs(p[:, 0] - 3.0)
    p[:, 2] -= np.clip(0.45 - d, 0.0, 0.3)
    return p


def test_ditch_floor_is_an_obstacle() -> None:
    rng = np.random.default_rng(0)
    p = _ditch(rng)
    for pts, deg in ((p, 0.0), (_rotate(p, 33.0) + UTM, 33.0)):
        grid, stats = compute_traverse(pts, TraverseParams())
        floor = _rotate(np.array([[3.0, y, 0.0] for y in np.linspace(1.5, 4.5, 7)]), deg)[:, :2]
        open_ = _rotate(np.array([[x, y, 0.0] for x in (1.2, 4.8) for y in np.linspace(1.5, 4.5, 7)]), deg)[:, :2]
        if deg:
            floor, open_ = floor + UTM[:2], open_ + UTM[:2]
        assert grid.obstacles()[_cells(grid, floor)].all(), deg
        assert not grid.obstacles()[_cells(grid, open_)].any(), deg
        assert stats["narrow_cells"] > 0
    # without the rule the floor is drivable: the rule does the work
    grid, _ = compute_traverse(p, TraverseParams(min_patch_width=0))
    assert not grid.obstacles()[_cells(grid, np.array([[3.0, y] for y in np.linspace(1.5, 4.5, 7)]))].all()


def test_small_hole_has_a_rim_sparse_gaps_do_not() -> None:
    rng = np.random.default_rng(1)
    dense = _plane(rng, 150_000)
    hole = np.hypot(dense[:, 0] - 3.0, dense[:, 1] - 4.0) < 0.3  # 0.6 m across, the farms' smallest
    grid, stats = compute_traverse(dense[~hole], TraverseParams())
    iy, ix = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    r = np.hypot(*(grid.centers(iy.ravel(), ix.ravel()) - [3.0, 4.0]).T).reshape(grid.shape)
    over = r < 0.3  # the cells whose centre is over the hole, seen at their edge or not at all
    assert grid.obstacles()[over].all()
    assert not grid.obstacles()[(r > 0.55) & (r < 1.5)].any()
    assert stats["void_rim_cells"] > 0
    # the rule did it: with the void area of before (0.5 m²) the hole's seen edge is drivable
    grid, _ = compute_traverse(dense[~hole], TraverseParams(void_min_area=0.5))
    assert not grid.obstacles()[over].all()
    # a sparse scan (0.3 returns per cell) leaves empty gaps of the same size by chance: no rims
    sparse = _plane(rng, 2_000)
    grid, stats = compute_traverse(sparse, TraverseParams())
    assert stats["void_rim_cells"] == 0
    assert (grid.cost[grid.known] >= 1.0).mean() < 0.02


def test_raised_bed_faces_are_obstacles() -> None:
    """Beds 0.14 m high with 0.12 m wide faces on a 10° hill: both faces are steeper than 40°,
    and too short to tilt the robot-length plane past s_crit on the downhill side."""
    rng = np.random.default_rng(2)
    p = _plane(rng, 150_000)
    u = p[:, 0] % 2.0  # beds 1.25 m wide every 2 m, faces 0.12 m wide
    p[:, 2] += np.clip(np.minimum(u - 0.25, 1.5 - u) / 0.12, 0.0, 1.0) * 0.14 + math.tan(math.radians(10.0)) * p[:, 0]
    grid, _ = compute_traverse(p, TraverseParams())
    iy, ix = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    c = grid.centers(iy.ravel(), ix.ravel()).reshape(*grid.shape, 2)
    uc = c[..., 0] % 2.0
    inner = (c[..., 1] > 1) & (c[..., 1] < 5) & (c[..., 0] > 1) & (c[..., 0] < 5)
    up, down = inner & (np.abs(uc - 0.31) < 0.05), inner & (np.abs(uc - 1.44) < 0.05)
    flat = inner & (np.abs(uc - 0.875) < 0.15)
    assert np.median(grid.cost[up]) >= 1.0 and np.median(grid.cost[down]) >= 1.0
    assert not grid.obstacles()[flat].any()
    # the slope layer stays the robot's: the bed tops read the hill
    assert abs(np.degrees(np.median(grid.slope[flat])) - 10.0) < 1.5


def test_sparse_map_has_a_slope() -> None:
    """0.1 returns per cell on a 12° plane: the l_s window is short of points, the wider window
    gives the plane's slope (not 0)."""
    rng = np.random.default_rng(3)
    p = _plane(rng, 2_500, 16.0, 16.0)
    p[:, 2] += math.tan(math.radians(12.0)) * p[:, 1]
    for pts in (p, _rotate(p, 71.0) + UTM):
        grid, _ = compute_traverse(pts, TraverseParams())
        s = np.degrees(grid.slope[grid.known])
        assert abs(np.median(s) - 12.0) < 1.5
        assert (s < 1.0).mean() < 0.02


def test_ground_hidden_under_a_crown_has_no_rim() -> None:
    """The same unseen disc as a hole, but with a crown's returns 2.5 m above it (seen from above:
    the canopy hid the ground) is no void: its cells stay unknown, the ground around is free."""
    rng = np.random.default_rng(2)
    dense = _plane(rng, 150_000)
    gap = np.hypot(dense[:, 0] - 3.0, dense[:, 1] - 4.0) < 0.6
    crown = rng.uniform([2.4, 3.4, 2.3], [3.6, 4.6, 2.7], size=(3_000, 3))
    crown = crown[np.hypot(crown[:, 0] - 3.0, crown[:, 1] - 4.0) < 0.6]
    pts = np.vstack([dense[~gap], crown])
    at = np.array([[3.0, 4.0, 0.0]])
    for cloud, centre in ((pts, at[:, :2]), (_rotate(pts, 33.0) + UTM, _rotate(at, 33.0)[:, :2] + UTM[:2])):
        grid, stats = compute_traverse(cloud, TraverseParams())
        assert stats["void_rim_cells"] == 0
        assert not grid.known[_cells(grid, centre)].any()  # the ground under the crown stays unknown
    # without the crown the same disc is a hole, with its rim
    _, stats = compute_traverse(dense[~gap], TraverseParams())
    assert stats["void_rim_cells"] > 0


def test_cells_a_crates_side_crosses_are_obstacles() -> None:
    """A 0.5 x 0.4 m crate 0.33 m tall at 30°: the cells its sides cross hold ground returns and
    the side's returns below the ground-cover height (its top's returns lie in the cells further
    in, as a scan from the side sees them). They are the crate's (collision), while grass of the
    same height away from it stays ground cover."""
    rng = np.random.default_rng(3)
    ground = _plane(rng, 150_000)
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    u = (ground[:, 0] - 3.0) * c + (ground[:, 1] - 3.0) * s
    v = -(ground[:, 0] - 3.0) * s + (ground[:, 1] - 3.0) * c
    ground = ground[~((np.abs(u) < 0.25) & (np.abs(v) < 0.2))]
    # the crate's four sides and its top, as a scan sees them
    side_u = rng.uniform(-0.25, 0.25, 4_000)
    side_v = rng.uniform(-0.2, 0.2, 4_000)
    hz = rng.uniform(0.0, 0.28, 4_000)
    faces = np.concatenate([
        np.column_stack([side_u[:1000], np.full(1000, -0.2), hz[:1000]]),
        np.column_stack([side_u[1000:2000], np.full(1000, 0.2), hz[1000:2000]]),
        np.column_stack([np.full(1000, -0.25), side_v[2000:3000], hz[2000:3000]]),
        np.column_stack([np.full(1000, 0.25), side_v[3000:], hz[3000:]]),
        np.column_stack([rng.uniform(-0.12, 0.12, 2000), rng.uniform(-0.08, 0.08, 2000), np.full(2000, 0.33)])])
    crate = np.column_stack([3.0 + faces[:, 0] * c - faces[:, 1] * s, 3.0 + faces[:, 0] * s + faces[:, 1] * c,
                             faces[:, 2]])
    # a patch of 0.25 m grass 1.5 m away
    grass = np.column_stack([rng.uniform(4.2, 4.8, 3000), rng.uniform(4.2, 4.8, 3000), rng.uniform(0.05, 0.25, 3000)])
    grid, _ = compute_traverse(np.vstack([ground, crate, grass]), TraverseParams())
    iy, ix = np.mgrid[0:grid.shape[0], 0:grid.shape[1]]
    xy = grid.centers(iy.ravel(), ix.ravel())
    cu = (xy[:, 0] - 3.0) * c + (xy[:, 1] - 3.0) * s
    cv = -(xy[:, 0] - 3.0) * s + (xy[:, 1] - 3.0) * c
    on = ((np.abs(cu) < 0.25) & (np.abs(cv) < 0.2)).reshape(grid.shape)  # centre on the crate
    assert (grid.collision[on] >= 1.0).all()
    patch = np.zeros(grid.shape, bool)
    a, b = grid.cell_of(np.array([[x, y] for x in np.linspace(4.3, 4.7, 5) for y in np.linspace(4.3, 4.7, 5)]))
    patch[a, b] = True
    assert (grid.collision[patch] == 0).all()
    assert (grid.vegetation[patch] > 0.1).all()
