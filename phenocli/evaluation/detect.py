"""Detection metrics: one-to-one matching of detected to true plants (Hungarian, scipy)
within a radius, then recall, precision, F1 and the mean errors of the matched pairs."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from phenocli.io.instances import Instance, InstanceSet

__all__ = ["agreement", "box_size_error", "compare_detections", "default_radius", "evaluate_detection", "match",
           "segment_tops", "tops_f1"]


def default_radius(truth: InstanceSet) -> float:
    """Half the median spacing of the true plants, at most 0.5 m: a detection farther than
    that from a plant is closer to being its neighbour than to being it."""
    from scipy.spatial import cKDTree

    c = truth.centers()[:, :2]
    if len(c) < 2:
        return 0.5
    d, _ = cKDTree(c).query(c, k=2)
    return float(min(0.5, 0.5 * np.median(d[:, 1])))


def match(det: np.ndarray, truth: np.ndarray, radius: float) -> list[tuple[int, int, float]]:
    """Pairs (i_det, j_truth, distance) minimising the total distance, each within ``radius``.

    det : (n, 2) float64; truth : (m, 2) float64, same frame.
    """
    from scipy.optimize import linear_sum_assignment

    if len(det) == 0 or len(truth) == 0:
        return []
    d = np.linalg.norm(det[:, None, :] - truth[None, :, :], axis=2)
    big = 1e6
    cost = np.where(d <= radius, d, big)
    r, c = linear_sum_assignment(cost)
    return [(int(i), int(j), float(d[i, j])) for i, j in zip(r, c, strict=True) if d[i, j] <= radius]


def box_size_error(a: Instance, b: Instance) -> np.ndarray:
    """(3,) absolute size differences, after expressing ``a``'s box in ``b``'s axes (a box
    turned by 90 degrees with its sides swapped is the same box)."""
    da = math.remainder(a.yaw - b.yaw, math.pi)
    sa = np.array(a.size, dtype=float)
    if abs(abs(da) - math.pi / 2) < math.pi / 4:
        sa = sa[[1, 0, 2]]
    return np.abs(sa - np.array(b.size, dtype=float))


def evaluate_detection(det: InstanceSet, truth: InstanceSet, radius: float | None = None) -> dict[str, Any]:
    r = default_radius(truth) if radius is None else float(radius)
    pairs = match(det.centers()[:, :2], truth.centers()[:, :2], r)
    tp = len(pairs)
    n_det, n_true = len(det.instances), len(truth.instances)
    recall = tp / n_true if n_true else 0.0
    precision = tp / n_det if n_det else 0.0
    f1 = 2 * recall * precision / (recall + precision) if recall + precision else 0.0
    pos, size, height, zerr = [], [], [], []
    per: list[dict[str, Any]] = []
    for i, j, dist in pairs:
        a, b = det.instances[i], truth.instances[j]
        se = box_size_error(a, b)
        pos.append(dist)
        size.append(se)
        height.append(abs(a.height - b.height))
        zerr.append(abs(a.center[2] - b.center[2]))
        per.append({"detection": a.id, "truth": b.id, "position_error": round(dist, 4),
                    "size_error": [round(float(x), 4) for x in se],
                    "height_error": round(abs(a.height - b.height), 4)})
    size_arr = np.array(size).reshape(-1, 3)

    def mean(x: Any) -> float | None:
        return float(np.mean(x)) if len(x) else None

    matched_det = {i for i, _, _ in pairs}
    matched_true = {j for _, j, _ in pairs}
    return {
        "schema": "phenocli.metrics.detect/1",
        "detector": det.detector,
        "radius": r,
        "true": n_true, "detected": n_det, "matched": tp,
        "recall": recall, "precision": precision, "f1": f1,
        "mean_position_error": mean(pos),
        "max_position_error": float(np.max(pos)) if pos else None,
        "mean_box_size_error": mean(size_arr.mean(axis=1)) if len(size_arr) else None,
        "mean_box_size_error_xyz": [float(v) for v in size_arr.mean(axis=0)] if len(size_arr) else None,
        "mean_height_error": mean(height),
        "mean_ground_z_error": mean(zerr),
        "missed": sorted(b.id for k, b in enumerate(truth.instances) if k not in matched_true),
        "false_positives": sorted(a.id for k, a in enumerate(det.instances) if k not in matched_det),
        "pairs": per,
    }


def compare_detections(sets: list[InstanceSet], names: list[str], truth: InstanceSet,
                       radius: float | None = None) -> dict[str, Any]:
    """Several detections of one map (classical, learned, fused, ...) scored on the same truth
    with the same radius: ``runs`` holds each one's metrics, in the order given."""
    r = default_radius(truth) if radius is None else float(radius)
    runs = [evaluate_detection(d, truth, r) | {"instances": n} for d, n in zip(sets, names, strict=True)]
    return {"schema": "phenocli.metrics.detect-runs/1", "radius": r, "runs": runs}


def segment_tops(xyz: np.ndarray, segment: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The highest point of each segment: (k, 3) points and (k,) segment ids, for a cloud
    (n, 3) with a segment id per point (n,) such as a LAS file's ``treeID``."""
    order = np.lexsort((xyz[:, 2], segment))
    s = segment[order]
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, dtype=bool)
    return xyz[order[last]], s[last]


def tops_f1(det: np.ndarray, truth: np.ndarray, radius: float) -> dict[str, float]:
    """Recall, precision and F1 of (n, 2+) detected against (m, 2+) true tree positions,
    matched one-to-one (Hungarian) within ``radius`` in plan."""
    tp = len(match(det[:, :2], truth[:, :2], radius))
    recall = tp / len(truth) if len(truth) else 0.0
    precision = tp / len(det) if len(det) else 0.0
    f1 = 2 * recall * precision / (recall + precision) if recall + precision else 0.0
    return {"detected": len(det), "true": len(truth), "matched": tp, "recall": recall,
            "precision": precision, "f1": f1}


def agreement(a: np.ndarray, b: np.ndarray, radius: float) -> dict[str, float]:
    """How two sets of tree positions (n, 2+) and (m, 2+) of one plot agree: the count
    difference over the larger count, and the share of the larger set matched one-to-one
    within ``radius`` (so every tree of both must find its partner)."""
    n = max(len(a), len(b))
    tp = len(match(a[:, :2], b[:, :2], radius))
    return {"n_a": len(a), "n_b": len(b), "count_difference": abs(len(a) - len(b)) / n if n else 0.0,
            "matched": tp, "matched_share": tp / n if n else 1.0}
