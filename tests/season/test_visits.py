"""Visits of a synthetic farm: growth, removals, plantings, the start pose and the truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError
from phenocli.io.truth import read_truth
from phenocli.synth.lidar import LidarModel
from phenocli.synth.scene import SceneParams
from phenocli.synth.survey import DriveParams
from phenocli.synth.visits import VisitParams, make_visit, synthesize_visit


def _world(scene, pid: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    pt = next(p for p in scene.plants if p.id == pid)
    return scene.to_map(np.array([[*pt.stem_uv, pt.ground_z]]))[0]


@pytest.mark.parametrize("kind", ["orchard", "greenhouse"])
def test_visit_k_grows_removes_plants_and_moves_the_frame(kind: str) -> None:
    params = SceneParams.defaults(kind)  # type: ignore[arg-type]
    params.origin = (500000.0, 4000000.0, 50.0)
    s0, _ = make_visit(params, 3, VisitParams(visit=0))
    s2, changes = make_visit(params, 3, VisitParams(visit=2))
    ids0, ids2 = {p.id for p in s0.plants}, {p.id for p in s2.plants}
    removed = {i for c in changes for i in c.removed}
    planted = {i for c in changes for i in c.planted}
    assert 2 <= len(removed) <= 4 and len(planted) == 2
    assert ids2 == (ids0 - removed) | planted and min(planted) == max(ids0) + 1
    T = changes[-1].T_reference_visit
    yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
    assert abs(yaw) <= 15 and not np.allclose(T, np.eye(4))
    for pid in sorted(ids0 & ids2):
        # the same plant: visit 2's position carried by T lands on visit 0's
        p2 = _world(s2, pid)
        assert np.allclose(T[:3, :3] @ p2 + T[:3, 3], _world(s0, pid), atol=1e-6)
        h0 = next(p.top_z - p.ground_z for p in s0.plants if p.id == pid)
        h2 = next(p.top_z - p.ground_z for p in s2.plants if p.id == pid)
        fh = changes[0].growth[pid][0] * changes[1].growth[pid][0]
        assert h2 == pytest.approx(h0 * fh, rel=1e-9)
        assert 1.05**2 - 1e-9 <= fh <= 1.3**2 + 1e-9
    # the robot starts within 2 m of visit 0's frame: the offset of the farm's local origin
    shift = np.linalg.norm(np.asarray(s2.params.origin[:2]) - np.asarray(params.origin[:2]))
    assert shift <= 2.0
    with pytest.raises(InputError, match="growth"):
        VisitParams(growth=(0.3, 0.1))


def test_a_visit_writes_its_truth_with_farm_ids_and_traits(tmp_path: Path) -> None:
    params = SceneParams.defaults("greenhouse")
    params.rows, params.plants_per_row = 2, 5
    res = synthesize_visit(tmp_path / "v1", params, 1, VisitParams(visit=1),
                           LidarModel(columns=64, rate_hz=2.0, max_range=10.0), DriveParams(speed=3.0))
    truth = read_truth(tmp_path / "v1")
    rec = truth.meta["visit"]
    assert rec["index"] == 1 and rec["date"] == "2026-05-11"
    assert {i.id for i in truth.plants.instances} == {p.id for p in res.scene.plants}
    for inst in truth.plants.instances:
        assert inst.extra["farm_id"] == inst.id
        t = inst.extra["traits"]
        assert t["height_m"] == pytest.approx(inst.height, abs=0.03)
        assert t["volume_m3"] > 0 and t["crown_area_m2"] > 0
    assert res.survey_bag.exists() and res.n_scans > 0
    data = json.loads((tmp_path / "v1" / "truth" / "truth.json").read_text())
    assert len(data["visit"]["T_reference_visit"]) == 4
