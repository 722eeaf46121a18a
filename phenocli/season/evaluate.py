"""Identity across a synthetic season measured against the truth of each visit (synth/visits.py).

A detection stands for the truth plant nearest it (within ``radius``) in its visit's frame. A
registry id stands for the truth plant its first detection stood for. A detection is given the
right id when its truth plant was already in the registry and it got that plant's registry id, or
when its truth plant is new to the registry and it was called new. A truth plant detected more
than once on a visit (the detector split it) can give only one of its detections its id: those
are counted apart (``split_detections``), and ``identity_accuracy_single`` is the share right
among the plants detected once, the matcher's own part of the errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from phenocli.io.registry import Matched
from phenocli.io.truth import Truth

__all__ = ["SeasonScore", "score_season"]


@dataclass
class SeasonScore:
    visits: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        later = self.visits[1:]
        n = sum(v["assessed"] for v in later)
        ok = sum(v["correct"] for v in later)
        n1 = sum(v["assessed_single"] for v in later)
        ok1 = sum(v["correct_single"] for v in later)
        rm_true = sum(v["removed_true"] for v in later)
        rm_found = sum(v["removed_found"] for v in later)
        new_true = sum(v["new_true"] for v in later)
        new_found = sum(v["new_found"] for v in later)
        return {"visits": len(self.visits), "identity_accuracy": ok / n if n else math.nan, "assessed": n,
                "identity_accuracy_single": ok1 / n1 if n1 else math.nan,
                "split_detections": sum(v["split_detections"] for v in later),
                "removed_true": rm_true, "removed_found": rm_found, "new_true": new_true, "new_found": new_found,
                "transform_error_max_m": max((v["transform_error_max_m"] for v in later), default=math.nan),
                "rotation_error_max_deg": max((v["rotation_error_deg"] for v in later), default=math.nan)}


def score_season(matched: list[Matched], truths: list[Truth], radius: float) -> SeasonScore:
    """Score visits in the order they were matched (the first started the registry)."""
    reg_truth: dict[int, int] = {}  # registry farm_id -> truth farm id
    truth_reg: dict[int, int] = {}
    out = SeasonScore()
    for m, tr in zip(matched, truths, strict=True):
        tp = tr.plants.centers()
        tid = np.array([i.id for i in tr.plants.instances])
        det = np.array([mi.instance.center for mi in m.instances]).reshape(-1, 3)
        d, j = cKDTree(tp[:, :2]).query(det[:, :2], distance_upper_bound=radius)
        known_before = set(truth_reg)
        correct = assessed = new_true = new_found = correct1 = assessed1 = 0
        hit = j[np.isfinite(d)]
        times = dict(zip(*np.unique(hit, return_counts=True), strict=True)) if len(hit) else {}
        for mi, dd, jj in zip(m.instances, d, j, strict=True):
            if not np.isfinite(dd):
                continue  # a false detection: no truth plant to be right about
            t = int(tid[jj])
            assessed += 1
            if t in known_before:
                right = int(mi.status == "matched" and mi.farm_id == truth_reg[t])
            else:
                new_true += 1
                right = int(mi.status == "new")
                new_found += int(mi.status == "new")
            correct += right
            if times[jj] == 1:
                assessed1 += 1
                correct1 += right
            if mi.farm_id not in reg_truth:
                reg_truth[mi.farm_id] = t
                truth_reg.setdefault(t, mi.farm_id)
        rec = tr.meta.get("visit", {})
        removed = set(rec.get("removed_this_visit", []))
        removed_in_reg = {t for t in removed if t in known_before}
        missing_truth = {reg_truth.get(p.farm_id) for p in m.missing}
        T_true = np.asarray(rec.get("T_reference_visit", np.eye(4)), dtype=np.float64)
        pe = tp @ m.transform[:3, :3].T + m.transform[:3, 3] - (tp @ T_true[:3, :3].T + T_true[:3, 3])
        dR = m.transform[:3, :3] @ T_true[:3, :3].T
        rot = math.degrees(math.acos(float(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        out.visits.append({
            "visit": m.visit, "detections": len(m.instances), "assessed": assessed, "correct": correct,
            "assessed_single": assessed1, "correct_single": correct1,
            "split_detections": int(sum(c - 1 for c in times.values())),
            "accuracy": correct / assessed if assessed else math.nan,
            "new_true": new_true if known_before else 0, "new_found": new_found if known_before else 0,
            "removed_true": len(removed_in_reg), "removed_found": len(removed_in_reg & missing_truth),
            "missing_named": len(m.missing),
            "transform_error_max_m": float(np.linalg.norm(pe[:, :2], axis=1).max()) if len(pe) else 0.0,
            "transform_error_z_m": float(np.abs(pe[:, 2]).max()) if len(pe) else 0.0,
            "rotation_error_deg": rot, "method": m.alignment.get("method"),
        })
    return out
