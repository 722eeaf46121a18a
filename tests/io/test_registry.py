"""registry.json and matched.json: round trips, schema refusal, bad fields."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError, SchemaError
from phenocli.io.instances import Instance
from phenocli.io.registry import (
    Matched,
    MatchedInstance,
    RegisteredPlant,
    Registry,
    VisitRecord,
    read_matched,
    read_registry,
    write_matched,
    write_registry,
)


def _T(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = t
    return T


def _registry() -> Registry:
    plants = [RegisteredPlant(0, (500000.125, 4000000.5, 101.0), "v1", "v2", 2, 1.8, 1.1),
              RegisteredPlant(3, (500002.0, 4000000.5, 101.2), "v1", "v1", 1)]
    visits = [VisitRecord("v1", "2026-05-04", np.eye(4), "v1/matched.json", "v1/map.ply"),
              VisitRecord("v2", None, _T(0.2, (1.0, -2.0, 0.1)))]
    return Registry(plants, visits, "map", "v1/map.ply")


def test_registry_round_trip_keeps_utm_millimetres(tmp_path: Path) -> None:
    p = tmp_path / "registry.json"
    write_registry(p, _registry())
    back = read_registry(p)
    assert json.loads(p.read_text())["schema"] == "phenocli.registry/1"
    assert [pl.farm_id for pl in back.plants] == [0, 3] and back.next_id() == 4
    assert back.plants[0].position == (500000.125, 4000000.5, 101.0)
    assert back.plants[0].height == 1.8 and back.plants[1].height is None
    assert np.isnan(back.heights()[1]) and back.crowns()[0] == 1.1
    np.testing.assert_allclose(back.visits[1].transform, _T(0.2, (1.0, -2.0, 0.1)))
    assert back.visit_names() == ["v1", "v2"] and back.reference_map == "v1/map.ply"


def test_registry_of_a_newer_schema_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "registry.json"
    write_registry(p, _registry())
    data = json.loads(p.read_text())
    data["schema"] = "phenocli.registry/2"
    p.write_text(json.dumps(data))
    with pytest.raises(SchemaError, match=r"unknown schema version 'phenocli.registry/2'"):
        read_registry(p)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["plants"].append(dict(d["plants"][0])), "duplicate farm_id 0"),
    (lambda d: d["visits"][1].update(transform=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     "not a rigid transform"),
    (lambda d: d["plants"][0].update(position=[1.0, "x", 2.0]), "3 finite numbers"),
    (lambda d: d["plants"][0].pop("farm_id"), "missing field 'plants\\[0\\].farm_id'"),
])
def test_bad_registry_fields_are_refused(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "registry.json"
    write_registry(p, _registry())
    data = json.loads(p.read_text())
    edit(data)
    p.write_text(json.dumps(data))
    with pytest.raises(InputError, match=message):
        read_registry(p)


def test_matched_round_trip_and_checks(tmp_path: Path) -> None:
    inst = [Instance(7, (1.0, 2.0, 0.0), (0.5, 0.6, 1.2), 0.1, 1.2, 0.9, {"row": 2}),
            Instance(9, (3.0, 2.0, 0.0), (0.5, 0.6, 1.0), 0.1, 1.0)]
    m = Matched("v2", "2026-05-11", [MatchedInstance(inst[0], 0, "matched", 0.04), MatchedInstance(inst[1], 5, "new")],
                [RegisteredPlant(3, (2.0, 2.0, 0.0), "v1", "v1")], _T(0.1, (0.5, 0.0, 0.0)), registry="r.json",
                alignment={"method": "layout"})
    p = tmp_path / "matched.json"
    write_matched(p, m)
    back = read_matched(p)
    assert json.loads(p.read_text())["schema"] == "phenocli.matched/1"
    assert [(x.farm_id, x.status, x.instance.id) for x in back.instances] == [(0, "matched", 7), (5, "new", 9)]
    assert back.instances[0].instance.extra == {"row": 2} and back.instances[0].distance == 0.04
    assert [p_.farm_id for p_ in back.missing] == [3] and back.date == "2026-05-11"
    np.testing.assert_allclose(back.transform, m.transform)
    data = json.loads(p.read_text())
    data["instances"][1]["status"] = "gone"
    p.write_text(json.dumps(data))
    with pytest.raises(InputError, match="expected one of matched, new"):
        read_matched(p)
    data["instances"][1]["status"] = "new"
    data["instances"][1]["farm_id"] = 0
    p.write_text(json.dumps(data))
    with pytest.raises(InputError, match="same farm_id"):
        read_matched(p)
