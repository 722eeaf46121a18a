"""pheno match and pheno season from the command line: files, exit codes, error lines, the plot."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from phenocli.io.instances import write_instances
from phenocli.io.registry import read_matched, read_registry
from tests.conftest import run_pheno
from tests.season.layouts import UTM, grid, instances, place


def _season(tmp_path: Path) -> list[Path]:
    """Three visits' instances (UTM-placed, rotated, grown, one plant gone on the last) and fake meshes."""
    xy, h, c = grid(3, 6, 2.0, 3.0, seed=2)
    dirs = []
    for k, (yaw, dxy, g) in enumerate([(0.3, (0.0, 0.0), 1.0), (0.45, (1.2, -0.8), 1.2), (0.2, (-1.0, 1.5), 1.45)]):
        d = tmp_path / f"v{k + 1}"
        keep = np.arange(len(xy)) if k < 2 else np.arange(1, len(xy))
        write_instances(d / "instances.json", instances(place(xy[keep], yaw, (UTM[0] + dxy[0], UTM[1] + dxy[1])),
                                                        h[keep] * g, c[keep] * g))
        for i in range(3):  # meshes of the first three instances
            (d / "mesh" / f"plant_{i}").mkdir(parents=True)
            (d / "mesh" / f"plant_{i}" / "traits.json").write_text(json.dumps(
                {"schema": "phenocli.traits/1", "height_m": float(h[keep][i] * g),
                 "crown_diameter_m": float(c[keep][i] * g),
                 "crown_area_m2": float(c[keep][i] ** 2 * g), "volume_m3": None}))
        dirs.append(d)
    return dirs


def test_match_three_visits_then_season(tmp_path: Path) -> None:
    dirs = _season(tmp_path)
    reg = tmp_path / "season" / "registry.json"
    for k, d in enumerate(dirs):
        r = run_pheno("match", d / "instances.json", "--registry", reg, "-o", d / "matched.json",
                      "--date", f"2026-05-{4 + 7 * k:02d}")
        assert r.returncode == 0, r.stderr
    assert "15 matched, 0 new, 1 missing" in r.stderr
    m3 = read_matched(dirs[2] / "matched.json")
    assert m3.visit == "v3" and [p.farm_id for p in m3.missing] == [0]
    assert sorted(mi.farm_id for mi in m3.instances) == list(range(1, 16))
    registry = read_registry(reg)
    assert registry.visit_names() == ["v1", "v2", "v3"] and len(registry.plants) == 16
    assert (dirs[2] / "matched.settings.json").exists()
    out = tmp_path / "season"
    r = run_pheno("season", *dirs, "-o", out)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader((out / "season.csv").open()))
    assert len(rows) == 3 * 16  # every plant on every visit, the gone one as missing
    by = {(row["visit"], row["farm_id"]): row for row in rows}
    assert by[("v3", "0")]["status"] == "missing" and by[("v3", "0")]["height_m"] == ""
    assert by[("v2", "1")]["status"] == "matched" and by[("v1", "1")]["date"] == "2026-05-04"
    # the mesh of v3's instance 0 is farm plant 1 (plant 0 is gone): its traits sit under farm id 1
    assert float(by[("v3", "1")]["height_m"]) > float(by[("v2", "1")]["height_m"]) > float(by[("v1", "1")]["height_m"])
    assert by[("v1", "1")]["volume_m3"] == ""
    assert (out / "growth.png").stat().st_size > 10_000


def test_bad_input_gives_one_line_and_exit_2_and_leaves_nothing(tmp_path: Path) -> None:
    dirs = _season(tmp_path)
    reg = tmp_path / "registry.json"
    assert run_pheno("match", dirs[0] / "instances.json", "--registry", reg, "-o", dirs[0] / "matched.json"
                     ).returncode == 0
    # another farm with the same planting grid
    xy, h, c = grid(3, 6, 2.0, 3.0, seed=9)
    other = tmp_path / "other" / "instances.json"
    write_instances(other, instances(place(xy, 0.3, UTM), h * 1.1, c * 1.1))
    before = reg.read_bytes()
    r = run_pheno("match", other, "--registry", reg, "-o", tmp_path / "other" / "matched.json")
    assert r.returncode == 2 and r.stderr.startswith("error: no plausible alignment") and r.stderr.count("\n") == 1
    assert not (tmp_path / "other" / "matched.json").exists() and reg.read_bytes() == before
    # a registry of a newer schema
    data = json.loads(before)
    data["schema"] = "phenocli.registry/9"
    newer = tmp_path / "newer.json"
    newer.write_text(json.dumps(data))
    r = run_pheno("match", dirs[1] / "instances.json", "--registry", newer, "-o", dirs[1] / "matched.json")
    assert r.returncode == 2 and "unknown schema version 'phenocli.registry/9'" in r.stderr
    assert not (dirs[1] / "matched.json").exists()
    # --map without a reference map anywhere
    r = run_pheno("match", dirs[1] / "instances.json", "--registry", reg, "-o", dirs[1] / "matched.json",
                  "--map", tmp_path / "nomap.ply")
    assert r.returncode == 2 and "--map and --registry-map go together" in r.stderr
    r = run_pheno("season", tmp_path / "nothing", "-o", tmp_path / "s")
    assert r.returncode == 2 and "no matched.json here" in r.stderr
