"""pheno eval detect: Hungarian matching and the metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from phenocli.evaluation.detect import evaluate_detection, match
from phenocli.io.instances import Instance, InstanceSet, write_instances
from tests.conftest import run_pheno


def test_match_is_one_to_one_and_optimal() -> None:
    truth = np.array([[0.0, 0.0], [1.0, 0.0]])
    det = np.array([[0.55, 0.0], [1.05, 0.0], [5.0, 5.0]])
    pairs = match(det, truth, 0.6)
    # greedy would give det 0 to truth 1; the optimum pairs det 0-truth 0 and det 1-truth 1
    assert sorted((i, j) for i, j, _ in pairs) == [(0, 0), (1, 1)]


def test_metrics_values() -> None:
    t = InstanceSet([Instance(k, (2.0 * k, 0.0, 0.0), (1.0, 0.8, 2.0), 0.0, 2.0) for k in range(4)])
    d = InstanceSet([
        Instance(0, (0.03, 0.04, 0.0), (1.1, 0.8, 2.1), 0.0, 2.1),
        Instance(1, (2.0, 0.0, 0.0), (0.8, 1.0, 2.0), np.pi / 2, 2.0),  # turned box, same box
        Instance(2, (9.0, 9.0, 0.0), (1.0, 1.0, 1.0), 0.0, 1.0),  # false positive
    ])
    m = evaluate_detection(d, t, radius=0.5)
    assert m["matched"] == 2 and m["recall"] == 0.5 and abs(m["precision"] - 2 / 3) < 1e-9
    assert abs(m["mean_position_error"] - 0.025) < 1e-9
    assert abs(m["mean_box_size_error"] - (0.2 / 3) / 2) < 1e-9
    assert abs(m["mean_height_error"] - 0.05) < 1e-9
    assert m["missed"] == [2, 3] and m["false_positives"] == [2]


def test_cli(orchard: Path, tmp_path: Path) -> None:
    from phenocli.io.truth import read_truth

    truth = read_truth(orchard / "truth")
    inst = tmp_path / "instances.json"
    write_instances(inst, InstanceSet(truth.plants.instances[:-1]))
    out = tmp_path / "metrics.json"
    proc = run_pheno("eval", "detect", inst, "--truth", orchard / "truth", "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert "recall" in proc.stdout
    m = json.loads(out.read_text())
    n = len(truth.plants.instances)
    assert m["precision"] == 1.0 and abs(m["recall"] - (n - 1) / n) < 1e-9
    assert m["mean_position_error"] == 0.0
    proc = run_pheno("eval", "detect", tmp_path / "nope.json", "--truth", orchard / "truth", "-o", out)
    assert proc.returncode == 2 and proc.stderr.startswith("error: ")


def test_cli_scores_several_detectors_side_by_side(orchard: Path, tmp_path: Path) -> None:
    """Two instance files (made by two detectors) on the same truth: one column each, the same
    radius, and each run's figures equal to scoring that file alone."""
    from phenocli.io.truth import read_truth

    plants = read_truth(orchard / "truth").plants.instances
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    write_instances(a, InstanceSet(plants, detector="stems"))
    write_instances(b, InstanceSet(plants[: len(plants) // 2], detector="learned"))
    out = tmp_path / "runs.json"
    proc = run_pheno("eval", "detect", a, b, "--truth", orchard, "-o", out)
    assert proc.returncode == 0, proc.stderr
    head = proc.stdout.splitlines()[0].split()
    assert head == ["stems", "learned"]
    m = json.loads(out.read_text())
    assert m["schema"] == "phenocli.metrics.detect-runs/1" and len(m["runs"]) == 2
    assert [r["detector"] for r in m["runs"]] == ["stems", "learned"]
    assert m["runs"][0]["recall"] == 1.0 and abs(m["runs"][1]["recall"] - (len(plants) // 2) / len(plants)) < 1e-9
    alone = tmp_path / "b_alone.json"
    run_pheno("eval", "detect", b, "--truth", orchard, "-o", alone, check=True)
    one = json.loads(alone.read_text())
    assert {k: one[k] for k in ("recall", "precision", "radius", "missed")} == {
        k: m["runs"][1][k] for k in ("recall", "precision", "radius", "missed")}


def test_segment_tops_f1_and_agreement() -> None:
    """Tree tops of a segmented cloud (the highest point per segment id), F1 against them and
    the agreement of two sets of positions."""
    from phenocli.evaluation.detect import agreement, segment_tops, tops_f1

    xyz = np.array([[0.0, 0.0, 5.0], [0.2, 0.0, 9.0], [5.0, 5.0, 3.0], [5.1, 5.0, 12.0], [9.0, 9.0, 1.0]])
    seg = np.array([2, 2, 7, 7, 9])
    tops, ids = segment_tops(xyz, seg)
    assert ids.tolist() == [2, 7, 9] and tops[:, 2].tolist() == [9.0, 12.0, 1.0]
    det = np.array([[0.5, 0.0], [5.0, 6.5], [20.0, 20.0]])
    m = tops_f1(det, tops, 2.0)
    assert m["matched"] == 2 and abs(m["recall"] - 2 / 3) < 1e-9 and abs(m["precision"] - 2 / 3) < 1e-9
    g = agreement(det, tops, 1.0)
    assert g["matched"] == 1 and g["count_difference"] == 0.0 and abs(g["matched_share"] - 1 / 3) < 1e-9
    g = agreement(det[:2], tops, 2.0)
    assert abs(g["count_difference"] - 1 / 3) < 1e-9 and abs(g["matched_share"] - 2 / 3) < 1e-9
