"""The wheel surface: per-cell sorting, speckle below the ground, the grey opening, raised cells."""

from __future__ import annotations

import numpy as np

from phenocli.traverse.surface import consistent_surface, low_speckle, sort_points, wheel_surface


def _cells(xy: np.ndarray, res: float, shape: tuple[int, int]) -> np.ndarray:
    ix = np.floor(xy[:, 0] / res).astype(np.int64)
    iy = np.floor(xy[:, 1] / res).astype(np.int64)
    return iy * shape[1] + ix


def test_sort_points_orders_cells_then_height() -> None:
    rng = np.random.default_rng(0)
    cell = rng.integers(0, 12, 500)
    z = rng.normal(0, 1, 500)
    cp = sort_points(cell, z, (3, 4))
    assert (np.diff(cp.cell) >= 0).all()
    same = cp.cell[1:] == cp.cell[:-1]
    assert (np.diff(cp.z)[same] >= 0).all()
    np.testing.assert_array_equal(cp.count, np.bincount(cell, minlength=12))
    np.testing.assert_array_equal(cp.z, z[cp.order])
    assert (cp.cell[cp.start[cp.count > 0]] == np.flatnonzero(cp.count > 0)).all()


def test_low_speckle_drops_a_lone_return_not_a_pit() -> None:
    rng = np.random.default_rng(1)
    res, shape = 0.1, (20, 20)
    xy = rng.uniform(0, 2.0, (4000, 2))
    z = 0.2 * xy[:, 0] + rng.normal(0, 0.005, len(xy))  # an 11° slope
    pit = np.hypot(xy[:, 0] - 1.5, xy[:, 1] - 1.5) < 0.25  # a pit of 0.5 m, 0.4 m deep
    z[pit] -= 0.4
    lone = np.array([[0.55, 0.55], [1.05, 0.35]])
    xy = np.vstack([xy, lone])
    z = np.r_[z, 0.2 * lone[:, 0] - [0.5, 2.0]]
    cp = sort_points(_cells(xy, res, shape), z, shape)
    spk = np.zeros(len(z), bool)
    spk[cp.order[low_speckle(cp, 0.1)]] = True
    assert spk[-2:].all()
    assert not spk[:-2][pit].any()
    assert spk.sum() <= 3  # the slope's own lowest returns stay


def test_opening_is_exact_on_a_plane_and_removes_narrow_peaks() -> None:
    iy, ix = np.mgrid[0:30, 0:40]
    plane = 0.03 * ix - 0.02 * iy + 5.0
    inner = (slice(1, -1), slice(1, -1))  # at the border the opening lowers a slope by a cell's rise
    np.testing.assert_allclose(consistent_surface(plane, 3)[inner], plane[inner])
    z = plane.copy()
    z[10, 10] += 0.15  # a blade's return: one cell
    z[20:22, 5:7] += 0.3  # a 2 x 2 stone
    z[5:15, 25:35] += 0.5  # a 10 x 10 platform
    z[0, 0] = np.nan
    e = consistent_surface(z, 3)
    rise = 0.05  # a removed peak leaves the plane within one (diagonal) cell's rise
    np.testing.assert_allclose(e[10, 10], plane[10, 10], atol=rise)
    np.testing.assert_allclose(e[20:22, 5:7], plane[20:22, 5:7], atol=rise)
    np.testing.assert_allclose(e[7:13, 27:33], z[7:13, 27:33])  # wide enough: a surface
    assert (z[5:15, 25:35] - e[5:15, 25:35]).max() <= 2 * rise + 1e-9  # its rim lowered by its slope
    assert np.isnan(e[0, 0])
    assert (e[np.isfinite(z)] <= z[np.isfinite(z)] + 1e-12).all()


def test_raised_cells_solid_or_ground_cover() -> None:
    """A lone raised return is ground cover; a stone with returns on its top is solid."""
    rng = np.random.default_rng(2)
    res, shape = 0.1, (20, 20)
    uu, vv = np.meshgrid(np.arange(0, 2, 0.05), np.arange(0, 2, 0.05))
    xy = np.column_stack([uu.ravel(), vv.ravel()]) + 0.025
    stone = (np.abs(xy[:, 0] - 0.5) < 0.1) & (np.abs(xy[:, 1] - 0.5) < 0.1)  # 2 x 2 cells
    blade_cell = (np.abs(xy[:, 0] - 1.45) < 0.05) & (np.abs(xy[:, 1] - 1.45) < 0.05)
    z = rng.normal(0, 0.003, len(xy)) + np.where(stone, 0.25, 0.0)
    xy, z = xy[~blade_cell], z[~blade_cell]  # the ground unseen in the blade's cell ...
    xy = np.vstack([xy, [[1.45, 1.45]]])
    z = np.r_[z, 0.12]  # ... only the blade's return there
    cells = _cells(xy, res, shape)
    cp = sort_points(cells, z, shape)
    s = wheel_surface(cp, np.zeros(shape), band=0.05, speckle_gap=0.1, robot_height=1.5, open_cells=3,
                      solid_min_points=3)
    assert s.raised[5, 5] and s.solid[5, 5]  # the stone
    assert s.raised[14, 14] and not s.solid[14, 14]  # the blade
    assert abs(s.z[14, 14]) < 0.01 and abs(s.z[5, 5]) < 0.01  # E is the ground under both
    assert not s.raised[2, 2] and not s.raised[15, 3]
