"""The stem path's stems: free-standing stems against columns of a bush's foliage."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from phenocli.perception.detect import DetectParams, detect
from phenocli.perception.stems import free_stems

OFFSET = np.array([500000.0, 4000000.0, 100.0])


def _ellipsoid(rng: np.random.Generator, c: np.ndarray, axes: tuple[float, float, float],
               n: int) -> np.ndarray:
    """n points on the surface of an ellipsoid (centre c, semi-axes), a bush's foliage."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return c + d * np.asarray(axes) + rng.normal(0, 0.01, (n, 3))


def test_free_stems() -> None:
    """A thin column in free space stands free; a column on a bush's surface does not."""
    rng = np.random.default_rng(0)
    n = 400
    h = rng.uniform(0.2, 0.4, n)
    ang = rng.uniform(0, 2 * math.pi, n)
    stalk = np.column_stack([0.015 * np.cos(ang), 0.015 * np.sin(ang)]) + rng.normal(0, 0.005, (n, 2))
    # foliage: returns spread evenly around the column out to well beyond the ring
    foliage = rng.uniform(-0.5, 0.5, (4 * n, 2)) + np.array([3.0, 0.0])
    xy = np.vstack([stalk, foliage])
    hh = np.r_[h, rng.uniform(0.2, 0.4, 4 * n)]
    stems = np.array([[0.0, 0.0], [3.0, 0.0]])
    free = free_stems(xy, hh, stems, np.full(2, np.nan), (0.2, 0.4), 0.15, 0.3, 5.0)
    assert free.tolist() == [True, False]
    # a wide trunk is free too: its thin section follows the fitted radius
    trunk = np.column_stack([0.2 * np.cos(ang), 0.2 * np.sin(ang)])
    assert free_stems(trunk, h, np.zeros((1, 2)), np.array([0.2]), (0.2, 0.4), 0.15, 0.6, 5.0)[0]


def _bush_rows(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Two rows of touching bushes whose foliage reaches the ground (no stem seen), on a flat
    ground, rows at ``yaw``; returns the map points and the bush centres (map frame)."""
    rng = np.random.default_rng(3)
    spacing, row_gap = 1.2, 2.4
    centres, parts = [], []
    for r in range(2):
        for k in range(6):
            u, v = k * spacing, r * row_gap
            height = rng.uniform(0.7, 1.3)
            rz = 0.5 * (height - 0.03)
            c = np.array([u, v, 0.03 + rz])
            parts.append(_ellipsoid(rng, c, (0.56 * spacing, 0.45, rz), 5000))
            centres.append([u, v])
    g = rng.uniform([-2, -2], [8.5, 4.5], (40000, 2))
    parts.append(np.column_stack([g, rng.normal(0, 0.005, len(g))]))
    pts = np.vstack(parts)
    pts = pts[pts[:, 2] >= -0.05]
    cu, su = math.cos(yaw), math.sin(yaw)
    rot = np.array([[cu, -su], [su, cu]])
    pts[:, :2] = pts[:, :2] @ rot.T
    cen = np.asarray(centres) @ rot.T
    return pts + OFFSET, cen + OFFSET[:2]


def test_bushes_with_hidden_stems_are_one_plant_each() -> None:
    """Bushes whose foliage reaches the ground: the stem candidates are columns of their
    foliage, so the crowns seed the plants, one per bush, at its centre (rotated rows, UTM
    offset), parted at the neck where they touch; without the free-stem test each bush is
    split into several."""
    pts, cen = _bush_rows(math.radians(33))
    det = detect(pts)
    assert det.stats["stems_hidden"]
    got = np.array([i.center[:2] for i in det.instances.instances])
    d = np.hypot(*(got[:, None, :] - cen[None, :, :]).transpose(2, 0, 1))
    assert len(got) == len(cen)
    assert np.all(d.min(axis=0) < 0.1)  # every bush found near its centre
    old = detect(pts, DetectParams(stem_isolation=0.0))
    assert len(old.instances.instances) > len(cen)
    # bushes overlapping by 12 % along the row: with the neck of seen stems (0.6) two of
    # them are one plant
    assert len(detect(pts, DetectParams(bush_neck=0.6)).instances.instances) < len(cen)


def _crops_fence_post(rng: np.random.Generator, spacing: float = 0.5,
                      leaves_across: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A row of crop plants (a stalk with two leaves in one vertical plane: thinner than
    min_crown across) ``spacing`` apart (their leaves across the row, within 25 degrees, with
    ``leaves_across``: maize in a dense row), a fence beside them and a bare post, on flat
    ground; map points and the plants' stalks."""
    parts, stalks = [], []
    for k in range(8):
        c = np.array([spacing * k, 0.0])
        height = rng.uniform(0.8, 1.4)
        z = rng.uniform(0.0, height, 600)
        a = rng.uniform(0, 2 * math.pi, 600)
        parts.append(np.column_stack([c + 0.012 * np.column_stack([np.cos(a), np.sin(a)]), z]))
        leaf_dir = math.pi / 2 + rng.uniform(-0.45, 0.45) if leaves_across else rng.uniform(0, math.pi)
        for lz in (0.5 * height, 0.8 * height):  # two leaves, out to 0.2 m either side
            t = rng.uniform(-0.2, 0.2, 400)
            xy = c + np.outer(t, [math.cos(leaf_dir), math.sin(leaf_dir)])
            parts.append(np.column_stack([xy + rng.normal(0, 0.005, xy.shape),
                                          lz + 0.1 * np.abs(t) + rng.normal(0, 0.005, len(t))]))
        stalks.append(c)
    # a fence 1.5 m off the row: boards 3 m long, 1.2 m high, 4 cm thick
    fx = rng.uniform(-0.2, 3.8, 6000)
    parts.append(np.column_stack([fx, 1.5 + rng.uniform(-0.02, 0.02, 6000), rng.uniform(0, 1.2, 6000)]))
    # a bare post 0.1 m square, 1.5 m high
    parts.append(np.column_stack([rng.uniform(-0.05, 0.05, (800, 2)) + np.array([1.75, -1.5]),
                                  rng.uniform(0, 1.5, 800)]))
    g = rng.uniform([-1.5, -3.0], [5.0, 3.0], (30000, 2))
    parts.append(np.column_stack([g, rng.normal(0, 0.005, len(g))]))
    return np.vstack(parts), np.asarray(stalks)


def test_leafy_crops_found_fence_and_post_not() -> None:
    """Crops thinner than min_crown across, with leaves spreading along one side, are plants;
    a fence (thin and long) and a post (thin every way) are not; with leaf_span 0 the crops
    are dropped as too thin, so the test can fail."""
    rng = np.random.default_rng(5)
    pts, stalks = _crops_fence_post(rng)
    pts = pts + OFFSET

    def found(p: DetectParams) -> np.ndarray:
        return detect(pts, p).instances.centers()[:, :2] - OFFSET[:2]

    c = found(DetectParams(mode="stems"))
    d = np.hypot(*(stalks[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
    assert np.all(d.min(axis=1) < 0.05)  # every crop, at its stalk
    assert len(c) == len(stalks)  # nothing on the fence or the post
    assert len(found(DetectParams(mode="stems", leaf_span=0.0))) < len(stalks) // 2


def test_row_crops_a_hand_apart_are_each_a_plant(monkeypatch: pytest.MonkeyPatch) -> None:
    """Maize stands 0.15-0.25 m apart in the row, closer than min_spacing (0.3 m): stalks too thin
    for a trunk's ring are plants from THIN_STEM_SPACING apart; held to min_spacing, every other
    one is lost, so the test can fail. (Of the 8 here, 2 are still dropped as too thin: the
    watershed gives each a region at most the spacing wide along the row.)"""
    import phenocli.perception.stems as stems

    rng = np.random.default_rng(7)
    pts, stalks = _crops_fence_post(rng, spacing=0.2, leaves_across=True)
    pts = pts + OFFSET

    def recall() -> float:
        c = detect(pts, DetectParams(mode="stems")).instances.centers()[:, :2] - OFFSET[:2]
        d = np.hypot(*(stalks[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
        return float(np.mean(d.min(axis=1) < 0.05))

    assert recall() >= 0.75
    monkeypatch.setattr(stems, "THIN_STEM_SPACING", 0.3)
    assert recall() <= 0.5



def test_stem_candidates_on_a_diagonal_row(monkeypatch: pytest.MonkeyPatch) -> None:
    """Maize stalks 0.2 m apart on a row at 45° to the 0.1 m grid, a leaf across the row each:
    the candidates' peak window is a disc (a cross at 3 cells), so each stalk is its own peak;
    with the square window of before (the disc's slack past the corners) 4 of the 10 are."""
    import phenocli.perception.stems as stems

    rng = np.random.default_rng(11)
    step = 0.2 / math.sqrt(2)
    centres = np.array([[0.0535 + step * k, 0.0535 + step * k] for k in range(10)])
    across = np.array([-1.0, 1.0]) / math.sqrt(2)
    parts = []
    for c in centres:
        a = rng.uniform(0, 2 * math.pi, 400)
        parts.append(np.column_stack([c + 0.012 * np.column_stack([np.cos(a), np.sin(a)]),
                                      rng.uniform(0.0, 1.0, 400)]))
        t = rng.uniform(-0.15, 0.15, 300)
        parts.append(np.column_stack([c + np.outer(t, across), 0.5 + 0.1 * np.abs(t) + rng.normal(0, 0.005, 300)]))
    pts = np.vstack(parts)

    def found() -> int:
        got = stems._stems(pts[:, :2], pts[:, 2], (0.2, 0.6), 0.1, 0.3, locate=0.6, ring=(0.2, 0.6)).positions
        d = np.hypot(*(centres[:, None, :] - got[None, :, :]).transpose(2, 0, 1))
        return int((d.min(axis=1) < 0.03).sum())

    assert found() == len(centres)
    monkeypatch.setattr(stems, "PEAK_DISC_SLACK", 0.5)  # radius 1.5 cells: the 3 x 3 square
    assert found() <= len(centres) // 2


def test_young_crops_narrower_than_min_crown_are_plants(monkeypatch: pytest.MonkeyPatch) -> None:
    """Young crops whose leaves span 0.17 m (under min_crown, 0.2 m) stand on a stalk: they are
    plants. A fence's 2.5 m piece with a post in it, as thin across, is not. With the stalk rule
    held to min_crown the crops are dropped, so the test can fail."""
    import phenocli.perception.stems as stems

    rng = np.random.default_rng(13)
    parts, stalks = [], []
    for k in range(6):
        c = np.array([0.6 * k, 0.0])
        height = rng.uniform(0.5, 0.8)
        a = rng.uniform(0, 2 * math.pi, 500)
        parts.append(np.column_stack([c + 0.012 * np.column_stack([np.cos(a), np.sin(a)]),
                                      rng.uniform(0.0, height, 500)]))
        leaf = rng.uniform(0, math.pi)
        for j, lz in enumerate((0.5 * height, 0.7 * height, 0.9 * height)):  # leaves 60° apart
            t = rng.uniform(-0.09, 0.09, 300)
            xy = c + np.outer(t, [math.cos(leaf + j * math.pi / 3), math.sin(leaf + j * math.pi / 3)])
            parts.append(np.column_stack([xy, lz + 0.1 * np.abs(t) + rng.normal(0, 0.004, len(t))]))
        stalks.append(c)
    # a fence piece 2.5 m long, 0.15 m thick, 1.1 m high, with a 0.1 m post at its middle
    fx = rng.uniform(-1.0, 1.5, 5000)
    parts.append(np.column_stack([fx, 2.0 + rng.uniform(-0.075, 0.075, 5000), rng.uniform(0.3, 1.1, 5000)]))
    post = rng.uniform(-0.05, 0.05, (600, 2)) + np.array([0.25, 2.0])
    parts.append(np.column_stack([post, rng.uniform(0, 1.1, 600)]))
    g = rng.uniform([-1.5, -1.5], [4.5, 3.5], (20000, 2))
    parts.append(np.column_stack([g, rng.normal(0, 0.005, len(g))]))
    pts = np.vstack(parts) + OFFSET
    stalks = np.asarray(stalks)

    def found() -> np.ndarray:
        return detect(pts, DetectParams(mode="stems")).instances.centers()[:, :2] - OFFSET[:2]

    c = found()
    d = np.hypot(*(stalks[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
    assert np.all(d.min(axis=1) < 0.05)  # every young crop
    assert np.all(np.abs(c[:, 1] - 2.0) > 0.5)  # nothing on the fence
    monkeypatch.setattr(stems, "STALK_FULL", 1.0)
    assert len(found()) < len(stalks) // 2


def test_a_stalk_with_its_neighbours_leaves_is_no_trunk_ring(monkeypatch: pytest.MonkeyPatch) -> None:
    """Crop stalks 0.37 m apart, each with five leaves 0.25 m long at random bearings: a circle
    through a stalk and the leaves about it passes the trunk-ring tests and used to pull the stem
    0.2 m off its stalk. A seed on a needle (NEEDLE_SHARE of its window within 2 cm of one point)
    keeps its stalk; a trunk's bark, an arc, is no needle. So does a seed on a stalk on the
    ring's circle where the stalk crowds the ring (RING_CROWD)."""
    from scipy.spatial import cKDTree

    import phenocli.perception.stems as stems

    rng = np.random.default_rng(5)
    centres = np.array([[0.37 * k + 0.05, 0.03] for k in range(8)])
    parts = []
    for c in centres:
        a = rng.uniform(0, 2 * math.pi, 300)
        parts.append(np.column_stack([c + 0.012 * np.column_stack([np.cos(a), np.sin(a)]),
                                      rng.uniform(0.0, 1.2, 300)]))
        for j in range(5):
            bearing, t = rng.uniform(0, 2 * math.pi), rng.uniform(0.02, 0.25, 80)
            xy = c + np.outer(t, [math.cos(bearing), math.sin(bearing)])
            parts.append(np.column_stack([xy, 0.35 + 0.15 * j + 0.2 * t + rng.normal(0, 0.005, 80)]))
    pts = np.vstack(parts)

    def found() -> int:
        got = stems._stems(pts[:, :2], pts[:, 2], (0.4, 0.7), 0.1, 0.3, locate=0.7, ring=(0.4, 0.7))
        d = np.hypot(*(centres[:, None, :] - got.positions[None, :, :]).transpose(2, 0, 1))
        return int((d.min(axis=1) < 0.03).sum())

    assert found() == len(centres)
    # half a trunk's bark, radius 0.13 m, as one scan position sees it: no needle
    arc = rng.uniform(0, math.pi, 2000)
    bark = np.column_stack([0.13 * np.cos(arc), 0.13 * np.sin(arc)]) + rng.normal(0, 0.003, (2000, 2))
    share = stems._densest(bark, cKDTree(bark), np.array([[0.0, 0.07]]), stems.NEEDLE_DISC)[1]
    assert share[0] < stems.NEEDLE_SHARE
    # without needles, the rings whose seed sits on the circle, on a stalk that crowds the ring's
    # inliers into one sixteenth of it, still go back on their stalks; without either, the false
    # rings win
    monkeypatch.setattr(stems, "NEEDLE_SHARE", 1.01)
    assert found() >= len(centres) - 1
    monkeypatch.setattr(stems, "RING_CROWD", 1.01)
    assert found() <= len(centres) // 2


def _orchard_with_a_young_tree(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Two rows of grown trees (trunk to 0.9 m, crown 0.8-2.4 m) and, amid them, a young tree whose
    round crown (0.9 m across) comes down to 0.25 m over a short trunk, on flat ground, rows at ``yaw``."""
    rng = np.random.default_rng(11)
    spacing, row_gap = 2.0, 3.0
    centres, parts = [], []
    for r in range(2):
        for k in range(6):
            u, v = k * spacing, r * row_gap
            young = (r, k) == (0, 3)
            bottom, top, rxy = (0.25, 1.15, 0.45) if young else (0.8, 2.4, 0.7)
            rz = 0.5 * (top - bottom)
            parts.append(_ellipsoid(rng, np.array([u, v, bottom + rz]), (rxy, rxy, rz), 3000 if young else 8000))
            ang = rng.uniform(0, 2 * math.pi, 600)
            z = rng.uniform(0.0, bottom + 0.2 * rz, 600)
            parts.append(np.column_stack([u + 0.06 * np.cos(ang), v + 0.06 * np.sin(ang), z]))
            centres.append([u, v])
    g = rng.uniform([-2, -2], [12, 5], (60000, 2))
    parts.append(np.column_stack([g, rng.normal(0, 0.005, len(g))]))
    pts = np.vstack(parts)
    cu, su = math.cos(yaw), math.sin(yaw)
    rot = np.array([[cu, -su], [su, cu]])
    pts[:, :2] = pts[:, :2] @ rot.T
    return pts + OFFSET, np.asarray(centres) @ rot.T + OFFSET[:2]


def test_a_young_tree_whose_crown_reaches_into_the_stem_band_is_one_plant() -> None:
    """The grown trees' crown bases set the stem band (up to about 0.8 m); the young tree's crown
    fills the upper half of that band all round its trunk, and those columns of crown side used
    to pass as stems: the young tree came out as three plants. A stem stands on the ground (the
    lowest quarter of its column holds returns), so it is one plant, at its trunk."""
    pts, cen = _orchard_with_a_young_tree(0.4)
    inst = detect(pts, DetectParams()).instances.instances
    P = np.array([i.center[:2] for i in inst])
    d = np.hypot(*(cen[:, None, :] - P[None, :, :]).transpose(2, 0, 1))
    assert len(P) == len(cen)
    assert d.min(axis=1).max() < 0.05  # each tree found at its trunk, the young one too


def test_crops_a_hand_apart_keep_their_stalks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The farm matrix's field 23 (crops 0.2-0.4 m apart with their leaves toward each other): the
    middle of a thin stem's column leans toward its neighbour's leaves, so its stalk falls out of
    the stalk window; looked for again from the column's cover peak, it is found, and the plant is
    placed on it."""
    import phenocli.perception.stems as stems
    from phenocli.cli.main import main as pheno
    from phenocli.evaluation.detect import evaluate_detection
    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.truth import read_truth

    assert pheno(["synth", str(tmp_path), "--vary", "--seed", "23", "--kind", "field", "--no-phenotyping", "-q"]) == 0
    assert pheno(["map", str(tmp_path / "survey.bag"), "-o", str(tmp_path / "map.ply"), "-q"]) == 0
    xyz = read_cloud(tmp_path / "map.ply").xyz
    truth = read_truth(tmp_path).plants
    on = evaluate_detection(detect(xyz, DetectParams()).instances, truth)
    monkeypatch.setattr(stems, "STALK_AT_PEAK", False)
    off = evaluate_detection(detect(xyz, DetectParams()).instances, truth)
    assert on["recall"] >= 0.97 and on["precision"] >= 0.97 and on["mean_position_error"] <= 0.012, on
    assert on["recall"] > off["recall"] and on["mean_position_error"] < off["mean_position_error"] - 0.003, off
