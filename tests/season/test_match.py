"""Identity: farm ids across visits, new and missing plants named, a replanted slot, the registry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from phenocli.errors import InputError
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
    with pytest.raises(InputError, match="max_trait_change and max_height_rise must be > 0"):
        MatchParams(max_trait_change=0)
