"""End to end: `pheno plan` -> `pheno synth --plan` (a bag recorded along that plan) -> `pheno
extract-frames --plan`, both consumers reading the producer's plan.json through ``io.plan``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from phenocli.io.frames import read_frames
from phenocli.io.instances import read_instances
from phenocli.io.npz import read_npz
from phenocli.io.plan import read_plan
from phenocli.io.truth import read_truth
from tests.conftest import ROOT, run_pheno

TARGETS = (3, 8)  # one plant at each end of the middle row of the sample orchard's detection


@pytest.mark.slow
def test_plan_drives_the_bag_and_cuts_it(orchard_files: Path, tmp_path: Path) -> None:
    plan = tmp_path / "plan.json"
    run_pheno("plan", orchard_files / "graph.json", "--traverse", orchard_files / "traverse.npz",
              "--targets", ",".join(map(str, TARGETS)), "-o", plan, "-q", check=True)
    rec = read_plan(plan)
    windows = rec.windows()
    assert {w.instance for w in windows} == set(TARGETS)
    assert rec.t_ns.dtype == np.int64 and 30e9 < rec.elapsed_ns[-1] < 600e9  # ns: a drive of minutes
    # the sample orchard again (same recipe and seed), its phenotyping drive along the plan;
    # a slow, small camera keeps the test short
    farm = tmp_path / "farm"
    run_pheno("synth", farm, "--config", ROOT / "recipes" / "sample-orchard.toml", "--plan", plan,
              "--camera-rate", "2", "--camera-size", "80x60", "-q", check=True)
    truth = read_truth(farm)
    ph = truth.meta["phenotyping"]
    assert ph["route"] == "plan" and sorted(ph["plants"]) == sorted(TARGETS)
    assert len(ph["windows"]) == len(windows)
    plants = tmp_path / "plants"
    r = run_pheno("extract-frames", farm / "phenotyping.bag", "-o", plants, "--plan", plan, "--max-frames", "20")
    assert r.returncode == 0, r.stderr
    cams = read_npz(truth.root / "camera_poses.npz")
    inst = read_instances(orchard_files / "instances.json").by_id()
    for t in TARGETS:
        fs = read_frames(plants / f"plant_{t:04d}")
        assert fs.instance == t and len(fs.frames) >= 8, (t, len(fs.frames))
        stamps = np.array([f.stamp_ns for f in fs.frames])
        # every window of the plant (its passes on both sides) gives frames
        for w in (w for w in ph["windows"] if w["instance"] == t):
            assert ((stamps >= w["start_ns"]) & (stamps <= w["stop_ns"])).sum() >= 3, (t, w)
        # and the camera, at those stamps, looks at the plant the plan circled
        k = np.searchsorted(cams["stamps_ns"], stamps)
        assert np.array_equal(cams["stamps_ns"][k], stamps)
        T = cams["T_map_cam"][k]
        c = np.asarray(inst[t].center) + np.array([0.0, 0.0, inst[t].height / 2])
        v = c - T[:, :3, 3]
        dist = np.linalg.norm(v, axis=1)
        off_axis = np.degrees(np.arccos(np.einsum("ij,ij->i", v, T[:, :3, 2]) / dist))
        assert np.median(dist) < 2.0 and (off_axis < 45.0).mean() >= 0.7, (t, dist, off_axis)
