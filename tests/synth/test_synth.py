"""The synthetic farm: deterministic for a seed, all formats readable."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from phenocli.io.pointcloud import read_cloud
from phenocli.io.truth import read_truth
from tests.conftest import run_pheno

TINY = ["--rows", "2", "--plants-per-row", "4", "--missing", "1", "--lidar-columns", "64",
        "--lidar-rate", "2", "--speed", "2", "--no-phenotyping", "-q"]


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()
            and p.name != "settings.json"}


def test_synth_is_byte_identical_for_a_seed(tmp_path: Path) -> None:
    for name in ("a", "b"):
        run_pheno("synth", tmp_path / name, "--seed", "5", *TINY, check=True)
    run_pheno("synth", tmp_path / "c", "--seed", "6", *TINY, check=True)
    a, b, c = (_files(tmp_path / n) for n in "abc")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert a["survey.bag"] != c["survey.bag"]


@pytest.mark.parametrize("fmt", ["mcap", "sqlite3"])
def test_ros2_formats_make_the_same_map(tmp_path: Path, fmt: str) -> None:
    run_pheno("synth", tmp_path / "r1", "--scene", "greenhouse", *TINY, check=True)
    run_pheno("synth", tmp_path / "r2", "--scene", "greenhouse", "--format", fmt, *TINY, check=True)
    assert (tmp_path / "r2" / "survey" / "metadata.yaml").is_file()
    run_pheno("map", tmp_path / "r1" / "survey.bag", "-o", tmp_path / "m1.ply", "-q", check=True)
    run_pheno("map", tmp_path / "r2" / "survey", "-o", tmp_path / "m2.ply", "-q", check=True)
    m1, m2 = read_cloud(tmp_path / "m1.ply"), read_cloud(tmp_path / "m2.ply")
    assert len(m1) == len(m2) and abs(m1.xyz - m2.xyz).max() < 1e-9


def test_scenes_have_what_the_issue_asks(orchard: Path, greenhouse: Path) -> None:
    o, g = read_truth(orchard), read_truth(greenhouse)
    n_slots = {(int(p.extra["row"]), int(p.extra["slot"])) for p in o.plants.instances}
    rows = {r for r, _ in n_slots}
    slots = {s for _, s in n_slots}
    assert len(n_slots) < len(rows) * len(slots)  # a missing tree
    assert "ditch" in o.meta and o.meta["slope_deg"] > 0 and len(o.meta["posts"]) == 2 * len(rows)
    heights = [p.height for p in o.plants.instances]
    assert max(heights) - min(heights) > 0.4  # trees of varying size
    # greenhouse: canopies nearly touch along the row (median gap of neighbours under 6 cm)
    gaps = []
    for r in g.rows:
        plants = sorted((p for p in g.plants.instances if p.id in r["plants"]), key=lambda p: p.extra["slot"])
        for a, b in itertools.pairwise(plants):
            if b.extra["slot"] - a.extra["slot"] == 1:
                import math
                d = math.dist(a.center[:2], b.center[:2])
                gaps.append(d - (a.size[0] + b.size[0]) / 2)
    assert float(np.median(gaps)) < 0.06 and max(gaps) < 0.15
