"""The canopy path: a synthetic airborne scan of a forest (crowns seen from above, few returns
under them), against the trees it was made from."""

from __future__ import annotations

import numpy as np
import pytest

from phenocli.evaluation.detect import tops_f1
from phenocli.perception.canopy import Scale, canopy_height_model, stem_visibility, tree_tops
from phenocli.perception.detect import DetectParams, Scene, detect
from phenocli.perception.ground import flat_terrain


def airborne_forest(rng: np.random.Generator, density: float = 8.0, side: float = 60.0,
                    slope: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """An airborne-like scan: trees 8-28 m on a jittered 5.5 m grid (conical crowns, radius
    0.1 h + 1 m, touching and overlapping), ``density`` returns per m² over a sloped field,
    each return on the highest surface under it (crown or ground), 10 % of the crown returns
    passing through to the ground. Returns the cloud (n, 3) and the trees (k, 3): x, y, height."""
    g = np.arange(3.0, side - 2.0, 5.5)
    gx, gy = np.meshgrid(g, g)
    xy = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-1.2, 1.2, (gx.size, 2))
    xy = xy[rng.random(len(xy)) > 0.15]  # gaps
    height = rng.uniform(8.0, 28.0, len(xy))
    n = int(density * side * side)
    p = rng.uniform(0, side, (n, 2))
    surf = np.zeros(n)
    for (tx, ty), h in zip(xy, height, strict=True):  # loop over trees
        r = 0.1 * h + 1.0
        d = np.hypot(p[:, 0] - tx, p[:, 1] - ty)
        surf = np.maximum(surf, np.where(d < r, h * (1 - 0.6 * d / r), 0.0))
    through = rng.random(n) < 0.1
    z = np.where(through, 0.0, surf) + rng.normal(0, 0.05, n)
    ground_z = slope * p[:, 0]
    return np.column_stack([p, z + ground_z]), np.column_stack([xy, height])


@pytest.fixture(scope="module")
def forest() -> tuple[np.ndarray, np.ndarray]:
    return airborne_forest(np.random.default_rng(7))


def test_canopy_finds_the_trees(forest: tuple[np.ndarray, np.ndarray]) -> None:
    xyz, trees = forest
    det = detect(xyz, DetectParams(mode="canopy"))
    assert det.instances.detector == "canopy"
    found = np.array([[*i.center[:2], i.height] for i in det.instances.instances])
    m = tops_f1(found, trees, 1.0)
    assert m["f1"] >= 0.9, m
    # heights from the CHM: the highest return near the apex, below it by the crown's fall over
    # the distance to the nearest return (a 20 m cone falls 4 m per metre), never above it
    from phenocli.evaluation.detect import match

    pairs = match(found[:, :2], trees[:, :2], 1.0)
    dh = np.array([found[i, 2] - trees[j, 2] for i, j, _ in pairs])
    assert np.median(np.abs(dh)) < 1.5 and dh.max() < 0.25, dh
    # the ground under each tree is the sloped field's, boxes hold the crown
    inst = det.instances.instances[pairs[0][0]]
    assert abs(inst.center[2] - 0.1 * inst.center[0]) < 0.3
    assert 1.0 < inst.size[0] < 10 and 1.0 < inst.size[1] < 10
    assert det.raster is not None and det.labels.max() == len(det.instances.instances)


def test_auto_chooses_canopy_far_from_the_origin(forest: tuple[np.ndarray, np.ndarray]) -> None:
    """UTM-sized coordinates, turned by 30 degrees: auto sees no stems and finds the same trees."""
    xyz, trees = forest
    a = np.radians(30)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    off = np.array([500_000.0, 4_000_000.0, 350.0])
    moved = xyz.copy()
    moved[:, :2] = xyz[:, :2] @ rot.T
    det = detect(moved + off)
    assert det.stats["mode"] == "canopy", det.stats.get("auto")
    assert det.stats["auto"]["stem_share"] < 0.2
    found = np.array([i.center[:2] for i in det.instances.instances]) - off[:2]
    truth = trees[:, :2] @ rot.T
    assert tops_f1(found, truth, 1.0)["f1"] >= 0.9


def test_window_grows_with_height() -> None:
    """Two 20 m cones 2.2 m apart are one tree at 20 m (a 5 m window: within its radius) but two
    at a fixed 2 m window; a 4 m tree 3 m from a 6 m one stays its own tree (windows of 3.4 and
    3.6 m there)."""
    res = 0.5
    yy, xx = np.mgrid[0:60, 0:60] * res
    def cone(x0: float, y0: float, h: float, r: float) -> np.ndarray:
        return np.clip(h * (1 - np.hypot(xx - x0, yy - y0) / r), 0, None)

    z = np.maximum(cone(10, 10, 20, 3), cone(12.2, 10, 19.5, 3))
    z = np.maximum(z, np.maximum(cone(10, 22, 6, 1.5), cone(13.0, 22, 4, 1.2)))
    xy = np.column_stack([xx.ravel() + 0.25, yy.ravel() + 0.25])
    chm = canopy_height_model(xy, z.ravel(), res)
    tops = tree_tops(chm, Scale(res, 2.0, (3.0, 0.1), 0.0, 20.0, None))
    assert len(tops.height) == 3, tops.height  # the two tall cones merge, the small pair do not
    fixed = tree_tops(chm, Scale(res, 2.0, (2.0, 0.0), 0.0, 20.0, None))
    assert len(fixed.height) == 4


def test_stem_visibility_of_a_ground_scan() -> None:
    """Trunks seen from the ground under the crowns: every top stands over one."""
    from tests.perception.test_detect import _forest

    xyz, _ = _forest(np.random.default_rng(3), bushes=False)
    h = xyz[:, 2] - (0.15 * xyz[:, 0] + 0.05 * xyz[:, 1])
    scene = Scene(xyz, h, flat_terrain(xyz[:, :2], 0.0, 0.25), np.zeros(3), "csf")
    vis = stem_visibility(scene, DetectParams())
    assert vis.tops >= 10 and vis.share >= 0.9, vis


def airborne_bushes(rng: np.random.Generator, density: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """A canopy-only scan of a nursery: 6 rows of 12 bushes 0.5-1.4 m tall (ellipsoid crowns of
    radius 0.3-0.5 m, centred within 3 cm of the stem), 1.2 m apart in rows 2.4 m apart, grass
    to 0.15 m and two 0.3 m crates beside the rows, ``density`` returns per m², rows at 35
    degrees and UTM-sized coordinates. Returns the cloud (n, 3) and the stems (k, 2)."""
    u, v = np.meshgrid(np.arange(12) * 1.2, np.arange(6) * 2.4)
    stems = np.column_stack([u.ravel(), v.ravel()])
    k = len(stems)
    crown = stems + rng.normal(0, 0.03, (k, 2))
    hgt, rad = rng.uniform(0.5, 1.4, k), rng.uniform(0.3, 0.5, k)
    lo, hi = stems.min(axis=0) - 4, stems.max(axis=0) + 4
    n = int(density * np.prod(hi - lo))
    p = rng.uniform(lo, hi, (n, 2))
    z = rng.uniform(0, 0.15, n) * (rng.random(n) < 0.5)
    for c, h, r in zip(crown, hgt, rad, strict=True):  # loop over bushes
        d2 = ((p - c) ** 2).sum(axis=1) / (r * r)
        z = np.maximum(z, np.where(d2 < 1, h - 0.5 * r * (1 - np.sqrt(np.clip(1 - d2, 0, 1))) * 2, 0.0))
    for cx in (lo[0] + 1.5, hi[0] - 1.5):  # crates
        inside = (np.abs(p[:, 0] - cx) < 0.25) & (np.abs(p[:, 1] - lo[1] - 1.5) < 0.2)
        z = np.where(inside, 0.3, z)
    a = np.radians(35)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    off = np.array([500_000.0, 4_000_000.0])
    xyz = np.column_stack([p @ rot.T + off, z + rng.normal(0, 0.01, n) + 120.0])
    return xyz, stems @ rot.T + off


def test_canopy_scales_follow_small_plants() -> None:
    """Bushes of 0.5-1.4 m from above: the cell, the lowest plant and the window follow the cloud
    (the forest defaults, 0.5 m cells, 2 m trees and a 3 m window, found none), crates and
    grass are no bushes, and the crown centre is nearer the stem than the top."""
    xyz, stems = airborne_bushes(np.random.default_rng(5))
    det = detect(xyz)  # auto: no trunk under the bushes (the forest scale sees no top: the cloud's)
    assert det.stats["mode"] == "canopy" and det.stats["auto"]["test_scale"] == "cloud", det.stats["auto"]
    sc = det.stats["canopy"]
    assert 0.2 < sc["chm_resolution"] < 0.3 and 0.3 < sc["min_tree_height"] < 0.5, sc
    assert 0.9 < sc["top_spacing"] < 1.5, sc
    inst = det.instances.instances
    found = np.array([i.center[:2] for i in inst])
    m = tops_f1(found, stems, 0.4)
    # no false bush on grass or crates; about half the bushes (the forest defaults found none):
    # a low bush beside a taller one shares its smoothed top (issue 12: farm 27's 0.53)
    assert m["precision"] >= 0.95 and m["recall"] >= 0.5, m
    from phenocli.evaluation.detect import match

    top = np.array([i.extra["top"] for i in inst])
    pairs = match(found, stems, 0.4)
    e_centre = np.mean([np.hypot(*(found[i] - stems[j])) for i, j, _ in pairs])
    e_top = np.mean([np.hypot(*(top[i] - stems[j])) for i, j, _ in pairs])
    assert e_centre < 0.8 * e_top, (e_centre, e_top)


def test_crown_centres_on_a_slope_are_over_the_stems() -> None:
    """Round crowns (ellipsoid domes, upright) on a 10° slope seen from above: the height above
    the ground peaks downhill of each stem, so the centroid of the crown's upper part is pulled
    downhill; the apex of a surface fitted to the elevations is not."""
    import phenocli.perception.canopy as canopy

    rng = np.random.default_rng(3)
    slope = np.tan(np.radians(10.0))
    g = np.arange(4.0, 40.0, 4.0)
    gx, gy = np.meshgrid(g, g)
    stems = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(-0.5, 0.5, (gx.size, 2))
    p = rng.uniform(0, 44.0, (int(20 * 44.0 * 44.0), 2))
    ground = slope * p[:, 0]
    z = ground.copy()
    for sx, sy in stems:  # loop over trees
        d2 = ((p[:, 0] - sx) ** 2 + (p[:, 1] - sy) ** 2) / 1.3 ** 2
        dome = slope * sx + 1.6 + 1.4 * np.sqrt(np.clip(1 - d2, 0, None))
        z = np.where(d2 < 1, np.maximum(z, dome), z)
    xyz = np.column_stack([p, z + rng.normal(0, 0.02, len(z))])

    def error(reach: float) -> float:
        old = canopy.APEX_REACH
        canopy.APEX_REACH = reach
        try:
            det = detect(xyz, DetectParams(mode="canopy"))
        finally:
            canopy.APEX_REACH = old
        found = np.array([i.center[:2] for i in det.instances.instances])
        d = np.linalg.norm(found[:, None] - stems[None], axis=2).min(axis=0)
        assert len(found) == len(stems), len(found)
        return float(d.mean())

    fitted, centroid = error(canopy.APEX_REACH), error(0.0)
    assert fitted < 0.04, fitted  # 0.016 m measured
    assert centroid > 0.1, centroid  # 0.25 m measured: the slope's pull
