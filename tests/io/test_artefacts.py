"""Artefact round trips and refusals of bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError, SchemaError
from phenocli.io.atomic import atomic_path, write_json
from phenocli.io.instances import (
    Instance,
    InstanceSet,
    read_instances,
    write_geojson,
    write_instances,
)
from phenocli.io.npz import read_npz, write_npz
from phenocli.io.pointcloud import Cloud, read_cloud, write_cloud
from phenocli.io.truth import read_truth


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".las", ".laz"])
def test_cloud_round_trip_keeps_utm_millimetres_and_intensity(tmp_path: Path, suffix: str) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 50, (1000, 3)) + np.array([512_345.0, 5_401_234.0, 310.0])  # UTM-sized
    inten = rng.uniform(0, 255, 1000).astype(np.float32)
    rgb = rng.integers(0, 255, (1000, 3)).astype(np.uint8)
    p = tmp_path / f"c{suffix}"
    write_cloud(p, Cloud(xyz, inten, rgb))
    back = read_cloud(p)
    tol = 1e-3 if suffix in {".las", ".laz"} else 1e-9  # LAS stores millimetre integers
    assert np.abs(back.xyz - xyz).max() <= tol
    assert back.intensity is not None
    np.testing.assert_allclose(back.intensity, np.round(inten) if suffix in (".las", ".laz") else inten, atol=1)
    assert back.rgb is not None and np.array_equal(back.rgb, rgb)


def test_cloud_refusals(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_cloud(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_text("hello")
    with pytest.raises(InputError, match="not a PLY"):
        read_cloud(bad)
    with pytest.raises(InputError, match="unknown point-cloud format"):
        read_cloud(tmp_path / "x.xyz")
    nan = tmp_path / "nan.ply"
    xyz = np.zeros((10, 3))
    xyz[3] = np.nan
    write_cloud(nan, Cloud(xyz))
    with pytest.raises(InputError, match="NaN"):
        read_cloud(nan)
    assert len(read_cloud(nan, allow_nan=True)) == 9


def _instances() -> InstanceSet:
    return InstanceSet([
        Instance(0, (1.0, 2.0, 0.1), (1.2, 1.0, 2.0), 0.5, 2.0, 0.9),
        Instance(7, (4.0, 2.5, 0.2), (1.1, 0.9, 1.8), 0.5, 1.8, 0.8, {"row": 1}),
    ])


def test_instances_round_trip_and_geojson(tmp_path: Path) -> None:
    p = tmp_path / "instances.json"
    write_instances(p, _instances())
    back = read_instances(p)
    assert [i.to_json() for i in back.instances] == [i.to_json() for i in _instances().instances]
    g = tmp_path / "instances.geojson"
    write_geojson(g, back)
    gj = json.loads(g.read_text())
    ring = gj["features"][0]["geometry"]["coordinates"][0]
    assert len(ring) == 5 and ring[0] == ring[-1]
    # the box polygon is centred on the instance
    assert np.allclose(np.mean(ring[:4], axis=0), [1.0, 2.0])


@pytest.mark.parametrize(("mutate", "match"), [
    (lambda d: d.update(schema="phenocli.instances/99"), "unknown schema version"),
    (lambda d: d.update(schema="phenocli.graph/1"), "expected phenocli.instances"),
    (lambda d: d.pop("schema"), "no 'schema'"),
    (lambda d: d["instances"][0].pop("center"), "missing field 'instances\\[0\\].center'"),
    (lambda d: d["instances"][1].update(id=0), "duplicate instance id"),
    (lambda d: d["instances"][0].update(size=[1, 2]), "must be 3 numbers"),
])
def test_instances_refusals(tmp_path: Path, mutate, match: str) -> None:  # type: ignore[no-untyped-def]
    p = tmp_path / "instances.json"
    write_instances(p, _instances())
    d = json.loads(p.read_text())
    mutate(d)
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=match):
        read_instances(p)


def test_schema_error_is_an_input_error(tmp_path: Path) -> None:
    p = tmp_path / "i.json"
    p.write_text('{"schema": "phenocli.instances/2", "instances": []}')
    with pytest.raises(SchemaError):
        read_instances(p)
    p.write_text("{not json")
    with pytest.raises(InputError, match="malformed JSON at line 1"):
        read_instances(p)


def test_atomic_write_leaves_previous_output_on_failure(tmp_path: Path) -> None:
    p = tmp_path / "out.json"
    write_json(p, {"a": 1})
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_text("half")
        raise RuntimeError("boom")
    assert json.loads(p.read_text()) == {"a": 1}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["out.json"]


def test_npz_is_deterministic(tmp_path: Path) -> None:
    arrays = {"cost": np.arange(12, dtype=np.float32).reshape(3, 4), "resolution": np.float64(0.1)}
    write_npz(tmp_path / "a.npz", arrays)
    write_npz(tmp_path / "b.npz", arrays)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert np.array_equal(read_npz(tmp_path / "a.npz", ("cost",))["cost"], arrays["cost"])
    with pytest.raises(InputError, match="missing arrays known"):
        read_npz(tmp_path / "a.npz", ("known",))


def test_truth_of_the_sample(orchard: Path) -> None:
    t = read_truth(orchard)
    assert t.scene == "orchard"
    assert len(t.plants.instances) >= 10
    assert all(p.is_file() for p in t.part_paths())
    assert {r["id"] for r in t.rows} == set(t.plant_rows().values())
