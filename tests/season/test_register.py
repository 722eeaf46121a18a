"""Layout alignment: rotated, UTM-offset visits with growth, removals and plantings; another
farm and a visit with nothing in common refused; ICP on maps refines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from phenocli.errors import InputError
from phenocli.season.register import AlignParams, align_layouts, refine_with_maps
from tests.season.layouts import UTM, grid, place


def _points3(xy: np.ndarray, z: float) -> np.ndarray:
    return np.column_stack([xy, np.full(len(xy), z)])


@pytest.mark.parametrize(("shape", "seed"), [((4, 7, 2.0, 3.0), 1), ((4, 10, 0.5, 1.3), 2), ((3, 6, 2.0, 3.0), 3)])
def test_visits_up_to_2m_and_15deg_off_align_within_centimetres_of_truth(shape: tuple[int, int, float, float],
                                                                    seed: int) -> None:
    xy, h, c = grid(*shape, seed=seed)
    ref_yaw, rng = 0.6, np.random.default_rng(seed)
    Q = _points3(place(xy, ref_yaw, UTM), 101.0)
    for _ in range(4):
        keep = np.sort(rng.choice(len(xy), len(xy) - 2, replace=False))  # two removed
        dyaw = math.radians(rng.uniform(-15, 15))
        dt = rng.uniform(-1.4, 1.4, 2)
        vis_xy = place(xy[keep] + rng.normal(0, 0.02, (len(keep), 2)), ref_yaw + dyaw, (UTM[0] + dt[0], UTM[1] + dt[1]))
        grow = rng.uniform(1.05, 1.3, len(keep))
        P = _points3(np.vstack([vis_xy, vis_xy[:1] + np.array([40.0, 40.0])]), 99.5)  # and one far stray detection
        al, _, _, _ = align_layouts(P, Q, AlignParams(), np.append(h[keep] * grow, 1.0), h,
                                    np.append(c[keep] * grow, 1.0), c)
        X = P[:-1] @ al.T[:3, :3].T + al.T[:3, 3]
        err = np.linalg.norm(X[:, :2] - Q[keep, :2], axis=1)
        assert err.max() < 0.1, err.max()
        assert al.T[2, 3] == pytest.approx(1.5, abs=1e-9)
        assert al.inliers == len(keep)


def test_a_periodic_shift_loses_to_the_true_alignment() -> None:
    """A visit that sees only part of a row pattern is still put where its plants' heights say,
    not one plant spacing along (the spacing-shifted layout matches as many positions)."""
    xy, h, c = grid(2, 12, 1.0, 3.0, seed=5, gaps=0)
    Q = _points3(xy, 0.0)
    part = np.flatnonzero(xy[:, 0] < 5.5)  # the first six plants of each row
    P = _points3(place(xy[part], 0.0, (3.0, 0.0)), 0.0)  # seen 3 m off: 3 plant spacings
    al, _, _, _ = align_layouts(P, Q, AlignParams(), h[part] * 1.1, h, c[part] * 1.1, c)
    assert al.T[0, 3] == pytest.approx(-3.0, abs=0.1)


@pytest.mark.parametrize(("yaw", "shift"),
                         [(0.0, (0.0, 0.0)), (-0.1, (0.0, 0.0)), (-0.1, (UTM[0] - 0.3, UTM[1] + 0.2))])
def test_a_visit_whose_translation_falls_on_a_vote_cells_corner_aligns(yaw: float, shift: tuple[float, float]) -> None:
    """A visit that did not move (or moved by whole cells): each plant's vote lands on a corner of
    the translation cells and splits four ways, and the plant grid's aliases (shifted by a spacing)
    used to outvote the true alignment: 19 of 26 plants aligned, refused as another farm."""
    xy, h, c = grid(3, 9, 0.5, 1.3, seed=7, gaps=1, noise=0.01)
    Q = _points3(place(xy, 0.35, (0.0, 0.0)), 100.0)
    P = _points3(place(place(xy, 0.35, (0.0, 0.0)), yaw, shift), 100.0)
    al, _, _, _ = align_layouts(P, Q, AlignParams(), 0.45 * h, 0.45 * h, 0.4 * c, 0.4 * c)
    X = P @ al.T[:3, :3].T + al.T[:3, 3]
    assert al.inliers == len(xy)
    assert np.linalg.norm(X[:, :2] - Q[:, :2], axis=1).max() < 0.01


def test_another_farm_with_the_same_planting_grid_is_refused() -> None:
    xy, h, c = grid(4, 10, 0.5, 1.3, seed=1)
    xy2, h2, c2 = grid(4, 10, 0.5, 1.3, seed=8)
    Q = _points3(place(xy, 0.2, UTM), 0.0)
    P = _points3(place(xy2, 0.25, UTM), 0.0)
    with pytest.raises(InputError, match=r"no plausible alignment.*another farm"):
        align_layouts(P, Q, AlignParams(), h2 * 1.1, h, c2 * 1.1, c)


def test_a_visit_with_no_plants_in_common_is_refused() -> None:
    xy, h, c = grid(4, 7, 2.0, 3.0, seed=1)
    Q = _points3(xy, 0.0)
    r = np.random.default_rng(0)
    P = _points3(r.uniform(-30, 30, (25, 2)) + np.array([200.0, 0.0]), 0.0)
    with pytest.raises(InputError, match="no plausible alignment"):
        align_layouts(P, Q, AlignParams(), r.uniform(1, 3, 25), h, r.uniform(1, 2, 25), c)
    with pytest.raises(InputError, match="at least 3"):
        align_layouts(P[:2], Q, AlignParams())


def test_icp_on_the_maps_refines_a_rough_layout() -> None:
    """Plant centres measured 8 cm off each; the maps (ground, posts, trunks) fix the transform."""
    r = np.random.default_rng(3)
    xy, h, c = grid(3, 6, 2.0, 3.0, seed=3, gaps=1)
    g = r.uniform([-4, -4], [14, 10], (6000, 2))
    ground = np.column_stack([g, 0.05 * g[:, 0] + 0.02 * np.sin(g[:, 1])])
    posts = np.vstack([np.column_stack([np.full(40, x), np.full(40, y), np.linspace(0, 1.8, 40)])
                       for x, y in ((-1, 0), (11, 0), (-1, 6), (11.5, 6.5), (4, -2))])
    trunks = np.vstack([np.column_stack([np.full(30, p[0]), np.full(30, p[1]), np.linspace(0, hh, 30)])
                        for p, hh in zip(xy, h, strict=True)])
    world = np.vstack([ground, posts, trunks])
    T_true = np.eye(4)
    a = math.radians(9.0)
    T_true[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    T_true[:3, 3] = [UTM[0] + 1.2, UTM[1] - 0.7, 30.0]  # visit -> reference
    ref_map = world + np.array([UTM[0], UTM[1], 30.0])
    T_inv = np.linalg.inv(T_true)
    vis_map = (ref_map @ T_inv[:3, :3].T + T_inv[:3, 3]) + r.normal(0, 0.005, ref_map.shape)
    Q = np.column_stack([xy + UTM, np.full(len(xy), 30.0)])
    P = Q @ T_inv[:3, :3].T + T_inv[:3, 3]
    P[:, :2] += r.normal(0, 0.08, (len(P), 2))
    params = AlignParams(icp_voxel=0.1)
    al, hyps, shift, origin = align_layouts(P, Q, params, h, h, c, c)
    fine = refine_with_maps(al, hyps, shift, origin, vis_map, ref_map, P, params)
    probe = np.column_stack([xy + UTM, np.full(len(xy), 30.0)]) @ T_inv[:3, :3].T + T_inv[:3, 3]

    def err(T: np.ndarray) -> float:
        return float(np.linalg.norm(probe @ T[:3, :3].T + T[:3, 3] - (probe @ T_true[:3, :3].T + T_true[:3, 3]),
                                    axis=1).max())

    assert fine.method == "layout+icp"
    assert err(fine.T) < 0.03 < err(al.T)
