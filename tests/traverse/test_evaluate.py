"""eval traverse on a drawn farm: the hazard-vs-safe ranking AUC, safe cells marked obstacle, ramps."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from phenocli.io.grid import TraverseGrid
from phenocli.io.instances import InstanceSet
from phenocli.io.npz import write_npz
from phenocli.io.truth import Truth
from phenocli.traverse.evaluate import evaluate_hazards, ranking_auc

ORIGIN = (500_000.0, 4_000_000.0)


def test_auc_is_the_pairwise_ranking() -> None:
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(1, 1, 40).round(1), rng.normal(0, 1, 50).round(1)  # rounded: ties too
    pairs = [1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(pos, neg)]
    assert ranking_auc(pos, neg) == pytest.approx(np.mean(pairs))
    assert ranking_auc(np.array([2.0, 3.0]), np.array([0.0, 1.0])) == 1.0
    assert ranking_auc(np.array([0.0]), np.array([1.0])) == 0.0
    assert ranking_auc(np.ones(3), np.ones(4)) == 0.5
    assert ranking_auc(np.zeros(0), np.ones(4)) is None


def _truth(tmp_path: Path) -> tuple[Truth, np.ndarray, np.ndarray]:
    """A 6 x 4 m truth grid at 0.1 m in UTM: a hazard block, safe ground round it, a 15° ramp."""
    ny, nx = 40, 60
    hazard = np.zeros((ny, nx), bool)
    hazard[10:20, 10:20] = True
    safe = ~hazard
    safe[8:22, 8:22] = False  # the margin round the hazard is neither
    slope = np.zeros((ny, nx), np.float32)
    slope[10:30, 30:50] = 15.0  # the ramp's surface (2 x 2 m from x0, y0 below)
    write_npz(tmp_path / "terrain.npz", {"hazard": hazard, "safe": safe, "slope_deg": slope,
                                         "origin": np.array(ORIGIN), "resolution": np.float64(0.1)})
    x0, y0 = ORIGIN[0] + 3.0, ORIGIN[1] + 1.0
    ramp = [[x0, y0], [x0 + 2.0, y0], [x0 + 2.0, y0 + 2.0], [x0, y0 + 2.0]]
    meta = {"terrain_grid": "terrain.npz",
            "features": [{"kind": "ramp", "polygon": ramp, "slope_deg": 15.0, "hazard": False},
                         {"kind": "boulder", "polygon": [[ORIGIN[0] + a, ORIGIN[1] + b] for a, b in
                                                         ((1.0, 1.0), (2.0, 1.0), (2.0, 2.0), (1.0, 2.0))],
                          "hazard": True}]}
    return Truth("orchard", 0, InstanceSet([]), [], "terrain.ply", meta, tmp_path), hazard, safe


def _grid(cost: np.ndarray, slope_deg: float = 0.0) -> TraverseGrid:
    z = np.zeros_like(cost, dtype=np.float32)
    return TraverseGrid(cost=cost.astype(np.float32), collision=z, slope=z + math.radians(slope_deg), step=z,
                        known=np.ones(cost.shape, bool), origin=ORIGIN, resolution=0.1, params={"obstacle": 1.0})


def test_hazards_scored_against_the_truth_grid(tmp_path: Path) -> None:
    truth, hazard, safe = _truth(tmp_path)
    perfect = evaluate_hazards(_grid(np.where(hazard, 2.0, 0.1), slope_deg=14.0), truth)
    assert perfect is not None
    assert perfect["auc"] == 1.0 and perfect["safe_obstacle_fraction"] == 0.0
    assert perfect["hazard_obstacle_fraction"] == 1.0 and perfect["hazard_cells"] == 100
    assert perfect["by_kind"]["boulder"]["obstacle_fraction"] == 1.0
    (ramp,) = perfect["ramps"]
    assert ramp["abs_err_median_deg"] == pytest.approx(1.0, abs=1e-4) and ramp["cells"] > 100 and ramp["scored"]
    assert ramp["true_median_deg"] == pytest.approx(15.0)
    # the same ramp seen only along one rim (a fifth of it: hidden behind its platform) is listed
    # but not scored, though more than RAMP_MIN_CELLS of it is seen
    rim = _grid(np.where(hazard, 2.0, 0.1), slope_deg=30.0)
    rim.known[:, :] = True
    rim.known[10:30, 30:50] = False
    rim.known[10:30, 30:36] = True
    (ramp,) = evaluate_hazards(rim, truth)["ramps"]  # type: ignore[index]
    assert ramp["cells"] >= 20 and ramp["seen_share"] < 0.25 and not ramp["scored"]
    # a grid that marks a tenth of the safe ground obstacle, and misses half the hazard
    cost = np.where(hazard, 2.0, 0.1)
    cost[:4] = 1.5
    cost[10:15, 10:20] = 0.1
    worse = evaluate_hazards(_grid(cost), truth)
    assert worse is not None
    assert worse["safe_obstacle_fraction"] == pytest.approx((safe[:4]).sum() / safe.sum())
    assert worse["hazard_obstacle_fraction"] == 0.5 and worse["auc"] < 0.9


def test_coarser_grid_and_no_terrain_grid(tmp_path: Path) -> None:
    truth, hazard, _ = _truth(tmp_path)
    coarse = np.where(hazard[::2, ::2], 2.0, 0.1)  # 0.2 m cells, each taking the truth cell under its centre
    g = _grid(coarse)
    g.resolution = 0.2
    out = evaluate_hazards(g, truth)
    assert out is not None and out["auc"] == 1.0
    truth.meta.pop("terrain_grid")
    assert evaluate_hazards(g, truth) is None
