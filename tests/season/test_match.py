"""Identity: farm ids across visits, new and missing plants named, a replanted slot, the registry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError
from phenocli.io.registry import read_registry, write_registry
from phenocli.season.match import MatchParams, match_visit
from tests.season.layouts import UTM, grid, instances, place


def test_a_season_keeps_every_plants_id_and_names_new_and_missing() -> None:
    xy, h, c = grid(4, 7, 2.0, 3.0, seed=4)
    n = len(xy)
    v1 = instances(place(xy, 0.4, UTM), h, c, ids=list(range(100, 100 + n)))  # detect's own numbering
    m1, reg = match_visit(v1, None, "v1", MatchParams(), date="2026-05-04")
    assert [x.status for x in m1.instances] == ["new"] * n
    assert np.allclose(m1.transform, np.eye(4))
    truth_of = {x.farm_id: x.instance.id - 100 for x in m1.instances}  # farm id -> truth plant
    r = np.random.default_rng(4)
    alive, removed = list(range(n)), []
    for k in (2, 3, 4):
        grow = r.uniform(1.05, 1.3, len(xy))
        h, c = h * grow, c * grow
        removed.append(alive.pop(int(r.integers(len(alive)))))
        xy = np.vstack([xy, [[-2.0, 3.0 * (k - 2)]]])  # one planted before a row's first plant
        h, c = np.append(h, 0.8), np.append(c, 0.6)
        planted = len(xy) - 1
        alive.append(planted)
        idx = r.permutation(alive)  # detect numbers plants its own way each visit
        yaw = 0.4 + math.radians(r.uniform(-15, 15))
        vis = instances(place(xy[idx], yaw, (UTM[0] + r.uniform(-1.5, 1.5), UTM[1] + r.uniform(-1.5, 1.5))),
                        h[idx], c[idx])
        m, reg = match_visit(vis, reg, f"v{k}", MatchParams())
        for mi in m.instances:
            t = int(idx[mi.instance.id])
            if t == planted:
                assert mi.status == "new"
                truth_of[mi.farm_id] = t
            else:
                assert mi.status == "matched" and truth_of[mi.farm_id] == t
        assert sorted(truth_of[p.farm_id] for p in m.missing) == sorted(removed)
    assert [v.name for v in reg.visits] == ["v1", "v2", "v3", "v4"]
    assert reg.next_id() == n + 3


def test_a_replanted_slot_is_a_new_plant_not_the_removed_one() -> None:
    xy, h, c = grid(4, 10, 0.5, 1.3, seed=6)
    _, reg = match_visit(instances(xy, h, c), None, "v1", MatchParams())
    h2, c2 = h * 1.15, c * 1.15
    h2[5], c2[5] = 0.35, 0.25  # the plant of slot 5 removed; a seedling put where it stood
    m, _ = match_visit(instances(place(xy, 0.1, (0.5, 0.3)), h2, c2), reg, "v2", MatchParams())
    by_inst = {mi.instance.id: mi for mi in m.instances}
    assert by_inst[5].status == "new" and by_inst[5].farm_id == len(xy)
    assert [p.farm_id for p in m.missing] == [5]
    assert all(by_inst[i].farm_id == i and by_inst[i].status == "matched" for i in by_inst if i != 5)


def test_the_same_visit_twice_and_an_empty_visit_are_refused() -> None:
    xy, h, c = grid(3, 6, 2.0, 3.0, seed=1)
    _, reg = match_visit(instances(xy, h, c), None, "v1", MatchParams())
    with pytest.raises(InputError, match="visit 'v1' is already in the registry"):
        match_visit(instances(xy, h, c), reg, "v1", MatchParams())
    with pytest.raises(InputError, match="no instances"):
        match_visit(instances(xy[:0], h[:0], c[:0]), reg, "v2", MatchParams())
    with pytest.raises(InputError, match="max_trait_change must be > 0"):
        MatchParams(max_trait_change=0)


def _bench(xy: np.ndarray, heights: np.ndarray, reach: np.ndarray, row_dir: float, seed: int,
           ground: float = 100.0) -> np.ndarray:
    """(k, 3) map points of potted plants on a bench: each crown an ellipsoid surface over its stem,
    ``reach`` (m) along the row (crowns that reach past half the spacing overhang the next slot),
    0.25 m across, from 0.45 of the height to the top; a stem below it."""
    r = np.random.default_rng(seed)
    n_pts = 600
    d = r.normal(size=(len(xy), n_pts, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    a, c = reach[:, None], (0.55 * heights / 2)[:, None]
    u, v, w = d[..., 0] * a, d[..., 1] * 0.25, d[..., 2] * c
    cr, sr = math.cos(row_dir), math.sin(row_dir)
    x = xy[:, None, 0] + u * cr - v * sr
    y = xy[:, None, 1] + u * sr + v * cr
    z = ground + heights[:, None] - c + w
    t = r.uniform(0.03, 0.45, (len(xy), 40)) * heights[:, None]  # the stem
    stem = np.stack([np.repeat(xy[:, None, 0], 40, 1), np.repeat(xy[:, None, 1], 40, 1), ground + t], axis=-1)
    return np.vstack([np.stack([x, y, z], axis=-1).reshape(-1, 3), stem.reshape(-1, 3)])


def _detect(xy: np.ndarray, pts: np.ndarray, spacing: float, row_dir: float, ground: float = 100.0) -> list[float]:
    """What a detector measures: the top of the map points in each plant's box (its slot along the
    row, 0.5 m across), whoever's crown they belong to."""
    cr, sr = math.cos(row_dir), math.sin(row_dir)
    d = pts[None, :, :2] - xy[:, None, :]
    along, across = d[..., 0] * cr + d[..., 1] * sr, -d[..., 0] * sr + d[..., 1] * cr
    inside = (np.abs(along) <= 0.45 * spacing) & (np.abs(across) <= 0.25)
    return [float(pts[inside[k], 2].max() - ground) for k in range(len(xy))]


def test_a_young_plant_under_its_neighbours_crowns_is_new_not_the_removed_plant() -> None:
    """A removed plant's slot taken by a young plant (a third as tall) whose grown neighbours' crowns
    overhang it: its box is as tall and wide as the plant removed from there grown a week, so box
    traits alone give it the removed plant's id; with the map its height is measured where the
    neighbours' crowns do not reach, and it is new. Rotated, and the second visit at UTM."""
    spacing, row_dir = 0.5, 0.35
    xy, h, crown = grid(3, 9, spacing, 1.3, seed=7, gaps=1, noise=0.01)
    crown = crown * 0.4  # the boxes' widths, 0.36 to 0.6 m
    c, s = math.cos(row_dir), math.sin(row_dir)
    xy = xy @ np.array([[c, -s], [s, c]]).T
    h = h * 0.45  # 0.7 to 1.2 m
    reach = np.full(len(xy), 0.56 * spacing)
    map1 = _bench(xy, h, reach, row_dir, seed=1)
    v1 = instances(xy, np.array(_detect(xy, map1, spacing, row_dir)), crown)
    m1, reg = match_visit(v1, None, "v1", MatchParams(), visit_map=map1)
    young = int(np.argsort(np.linalg.norm(xy - xy.mean(axis=0), axis=1))[0])  # a slot amid the bench
    h2, reach2 = h * 1.15, reach * 1.15  # a week's growth: the crowns reach 0.64 of the spacing
    h2[young], reach2[young] = 0.35 * np.median(h), 0.12  # the plant removed, a young one put there
    yaw, shift = 0.2, (UTM[0] + 0.4, UTM[1] - 0.3)
    xy2 = place(xy, yaw, shift)
    map2 = _bench(xy2, h2, reach2, row_dir + yaw, seed=2)
    det2 = np.array(_detect(xy2, map2, spacing, row_dir + yaw))
    assert det2[young] > 0.7 * h[young] * 1.15  # its box stands as tall as the plant that was there
    v2 = instances(xy2, det2, crown * 1.1)  # the young plant's box as wide: the neighbours' crowns fill it
    m, reg2 = match_visit(v2, reg, "v2", MatchParams(), visit_map=map2)
    by_inst = {mi.instance.id: mi for mi in m.instances}
    assert by_inst[young].status == "new" and by_inst[young].farm_id == len(xy)
    assert [p.farm_id for p in m.missing] == [m1.instances[young].farm_id]
    assert all(by_inst[i].status == "matched" and by_inst[i].farm_id == m1.instances[i].farm_id
               for i in by_inst if i != young)
    # the registry keeps the young plant's own height, so next week it is matched to itself
    assert reg2.by_id()[len(xy)].height == pytest.approx(h2[young], rel=0.1)
    # without the map the box is all there is, and the slot's old id is taken (the old behaviour)
    m_box, _ = match_visit(v2, reg, "v2", MatchParams(own_reach=0), visit_map=None)
    assert {mi.instance.id: mi for mi in m_box.instances}[young].status == "matched"


def test_a_slot_replanted_stays_the_young_plants_when_its_neighbours_crowns_close_over_it() -> None:
    """Slot 5's plant removed on v2 and a young plant put there (a new id); on v3 the neighbours'
    crowns close over the young plant and its measured height jumps to what the removed plant would
    have grown to. The slot holds the young plant (the removed one cannot come back where a newer
    plant stands), and the jump is overhang, not another plant: it keeps the young plant's id."""
    xy, h, c = grid(4, 10, 0.5, 1.3, seed=6)
    _, reg = match_visit(instances(xy, h, c), None, "v1", MatchParams())
    g = 1.15
    h2, c2 = h * g, c * g
    h2[5], c2[5] = 0.45 * h[5], 0.45 * c[5]  # the plant of slot 5 removed; a young one put there
    m2, reg = match_visit(instances(place(xy, 0.1, (0.5, 0.3)), h2, c2), reg, "v2", MatchParams())
    young = {mi.instance.id: mi for mi in m2.instances}[5]
    assert young.status == "new" and young.farm_id == len(xy)
    h3, c3 = h2 * g, c2 * g
    h3[5] = h[5] * g * g  # measured as tall as the removed plant would be now: the crowns over it
    m3, _ = match_visit(instances(place(xy, -0.2, (UTM[0], UTM[1])), h3, c3), reg, "v3", MatchParams())
    by_inst = {mi.instance.id: mi for mi in m3.instances}
    assert by_inst[5].status == "matched" and by_inst[5].farm_id == len(xy)
    assert all(by_inst[i].farm_id == i for i in by_inst if i != 5)
    assert [p.farm_id for p in m3.missing] == [5]


def test_own_heights_are_measured_where_the_neighbours_crowns_do_not_reach() -> None:
    """The young plant's own height is its own, not its neighbours' overhang; a grown plant's is
    its own top (where a taller neighbour's crown sets its box); a neighbour's centre found off its
    stem does not tilt the slab; a plant the detector split in two keeps its height (the piece is
    not a neighbour). Rotated and at UTM."""
    from phenocli.season.match import own_heights

    spacing, row_dir = 0.5, 1.1
    xy = place(np.column_stack([np.arange(7) * spacing, np.zeros(7)]), row_dir, UTM)
    h = np.array([0.9, 1.0, 0.95, 0.35, 1.05, 0.9, 1.0])
    reach = np.array([0.32, 0.32, 0.32, 0.1, 0.34, 0.32, 0.32])  # grown crowns reach 0.64-0.68 of the spacing
    pts = _bench(xy, h, reach, row_dir, seed=3)
    box = np.array(_detect(xy, pts, spacing, row_dir))
    assert box[3] > 2 * h[3]  # the young plant's box is its neighbours' crowns
    own = own_heights(instances(xy, box, np.full(7, 0.5)), pts, MatchParams().own_reach)
    assert own[3] == pytest.approx(h[3], abs=0.03)
    assert own[[0, 1, 5, 6]] == pytest.approx(h[[0, 1, 5, 6]], abs=0.03)  # each its own top
    # a neighbour's centre found 0.15 m off its stem, across the row: the young plant's slab stays
    # on the row's axis, not tilted toward that centre (where the neighbour's crown is)
    across = np.array([-math.sin(row_dir), math.cos(row_dir)])
    off = xy.copy()
    off[4] += 0.15 * across
    own_off = own_heights(instances(off, box, np.full(7, 0.5)), pts, MatchParams().own_reach)
    assert own_off[3] == pytest.approx(h[3], abs=0.03)
    # plant 1 with a shoot standing 0.15 m over its crown, 0.08 m off its stem, and the detector
    # splitting it there: 0.13 m apart, the piece is not a neighbour, and the shoot is plant 1's
    along = np.array([math.cos(row_dir), math.sin(row_dir)])
    shoot = np.column_stack([np.repeat((xy[1] + 0.08 * along)[None], 20, axis=0),
                             100.0 + h[1] + np.linspace(0.0, 0.15, 20)])
    pts2 = np.vstack([pts, shoot])
    box2 = np.array(_detect(xy, pts2, spacing, row_dir))
    split = np.vstack([xy, xy[1] + 0.08 * along])
    split[1] -= 0.05 * along
    own2 = own_heights(instances(split, np.append(box2, box2[1]), np.full(8, 0.5)), pts2, MatchParams().own_reach)
    assert own2[[1, 7]] == pytest.approx([h[1] + 0.15, h[1] + 0.15], abs=0.01)


def _ground(xy: np.ndarray, step: float = 0.05, ground: float = 100.0) -> np.ndarray:
    """(k, 3) returns of flat ground under and 0.5 m round the plants at ``xy``."""
    lo, hi = xy.min(axis=0) - 0.5, xy.max(axis=0) + 0.5
    u, v = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step))
    return np.column_stack([u.ravel(), v.ravel(), np.full(u.size, ground)])


def test_a_plant_whose_spot_the_map_shows_bare_was_taken_out_and_a_missed_one_comes_back(tmp_path: Path) -> None:
    """v2: one plant taken out (its spot bare ground in the map, the grown neighbours' crowns
    reaching over it higher up) and one the detector missed (its stem and crown still in the map).
    The first is marked removed in the registry, the second only missing. v3: a young plant put in
    the bare slot, measured by its box as tall as the plant taken out would be now, is new; the
    missed plant, detected again, keeps its id. Rotated, and v2 and v3 at UTM."""
    spacing, row_dir = 0.5, 0.35
    xy, h, crown = grid(3, 9, spacing, 1.3, seed=7, gaps=1, noise=0.01)
    c, s = math.cos(row_dir), math.sin(row_dir)
    xy = xy @ np.array([[c, -s], [s, c]]).T
    h, crown = h * 0.45, crown * 0.4
    reach = np.full(len(xy), 0.5 * spacing)
    map1 = np.vstack([_bench(xy, h, reach, row_dir, seed=1), _ground(xy)])
    m1, reg = match_visit(instances(xy, h, crown), None, "v1", MatchParams(), visit_map=map1)
    order = np.argsort(np.linalg.norm(xy - xy.mean(axis=0), axis=1))
    gone, missed = int(order[0]), int(order[3])
    g = 1.15
    h2, reach2, crown2 = h * g, reach * 1.3, crown * g  # the crowns now reach 0.65 of the spacing
    here = np.arange(len(xy)) != gone
    yaw2, shift2 = 0.2, (UTM[0] + 0.4, UTM[1] - 0.3)
    xy2 = place(xy, yaw2, shift2)
    map2 = np.vstack([_bench(xy2[here], h2[here], reach2[here], row_dir + yaw2, seed=2), _ground(xy2)])
    seen2 = here & (np.arange(len(xy)) != missed)
    v2 = instances(xy2[seen2], h2[seen2], crown2[seen2], ids=np.flatnonzero(seen2).tolist())
    m2, reg2 = match_visit(v2, reg, "v2", MatchParams(), visit_map=map2)
    fid = {k: m1.instances[k].farm_id for k in range(len(xy))}
    assert {p.farm_id: p.removed for p in m2.missing} == {fid[gone]: "v2", fid[missed]: None}
    assert reg2.by_id()[fid[gone]].removed == "v2" and reg2.by_id()[fid[missed]].removed is None
    # v3: a young plant in the bare slot; its box (and, here, its height: own_reach 0) reads what the
    # plant taken out would have grown to, so only the registry's word that the slot was bare tells
    h3, crown3 = h2 * g, crown2 * g
    yaw3, shift3 = -0.1, (UTM[0] - 0.3, UTM[1] + 0.2)
    xy3 = place(xy, yaw3, shift3)
    map3 = np.vstack([_bench(xy3, h3, reach2 * 1.1, row_dir + yaw3, seed=3), _ground(xy3)])
    v3 = instances(xy3, h3, crown3)
    m3, reg3 = match_visit(v3, reg2, "v3", MatchParams(own_reach=0), visit_map=map3)
    by_inst = {mi.instance.id: mi for mi in m3.instances}
    assert by_inst[gone].status == "new" and by_inst[gone].farm_id == reg2.next_id()
    assert by_inst[missed].status == "matched" and by_inst[missed].farm_id == fid[missed]
    assert all(by_inst[k].farm_id == fid[k] for k in by_inst if k != gone)
    assert [p.farm_id for p in m3.missing] == [fid[gone]]
    # the registry file keeps the mark; without the map nothing is marked (the plant is only missing)
    write_registry(tmp_path / "registry.json", reg3)
    back = read_registry(tmp_path / "registry.json").by_id()
    assert back[fid[gone]].removed == "v2" and all(p.removed is None for k, p in back.items() if k != fid[gone])
    m2b, _ = match_visit(v2, reg, "v2", MatchParams())
    assert all(p.removed is None for p in m2b.missing)
