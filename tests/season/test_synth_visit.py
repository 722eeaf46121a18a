"""`pheno synth --visit K`: a later visit of the same farm, as a user makes it."""

from __future__ import annotations

import json
from pathlib import Path

from tests.conftest import run_pheno


def test_synth_visit_grows_the_farm_and_records_identity(tmp_path: Path) -> None:
    common = ["--scene", "orchard", "--seed", "4", "--rows", "2", "--plants-per-row", "5", "--no-phenotyping", "-q"]
    run_pheno("synth", tmp_path / "v0", *common, check=True)
    run_pheno("synth", tmp_path / "v1", *common, "--visit", "1", check=True)
    t0 = json.loads((tmp_path / "v0" / "truth" / "truth.json").read_text())
    t1 = json.loads((tmp_path / "v1" / "truth" / "truth.json").read_text())
    rec = t1["visit"]
    assert rec["index"] == 1 and rec["removed_this_visit"] and rec["planted_this_visit"]
    by_id0 = {p["id"]: p for p in t0["plants"]}
    kept = [p for p in t1["plants"] if p["farm_id"] in by_id0 and p["farm_id"] not in rec["planted_this_visit"]]
    assert kept and all(p["height"] > by_id0[p["farm_id"]]["height"] for p in kept)  # every kept plant grew
    assert not {p["farm_id"] for p in t1["plants"]} & set(rec["removed_this_visit"])
    proc = run_pheno("synth", tmp_path / "v2", "--vary", "--seed", "1", "--visit", "1")
    assert proc.returncode == 2 and "--visit" in proc.stderr and not (tmp_path / "v2" / "truth").exists()
