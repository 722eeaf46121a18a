"""Fine-tuning that does not forget: replay farms mixed into each batch, the score threshold
calibrated on the user's labels, stored in the checkpoint and used by ``pheno detect`` unless the
user sets one."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch

from phenocli.errors import InputError
from phenocli.io.detector import DEFAULT_MODEL, read_detector, write_detector
from phenocli.io.instances import Instance, InstanceSet, write_instances
from phenocli.io.pointcloud import Cloud, write_cloud
from phenocli.perception.learned import train as train_mod
from phenocli.perception.learned.data import RasterParams, farm_sample
from phenocli.perception.learned.infer import LearnedParams, load_model
from phenocli.perception.learned.train import (
    Trainer,
    TrainParams,
    calibrate_threshold,
    label_area,
    label_sample,
    leave_out,
    replay_farms,
    spare_unlabelled,
    training_farms,
)
from tests.conftest import run_pheno

torch.set_num_threads(1)

UTM = np.array([500000.0, 4000000.0, 0.0])
CENTRES = np.array([[2.0 + 1.6 * i, 3.0 + 3.0 * j] for j in range(3) for i in range(6)])
"""18 plants in 3 rows; the labels are the left ones (x < 5 m)."""
ANGLE = 0.5
"""The toy farm is turned by this (radians) about its middle: rows along no axis."""


def _turn(xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(ANGLE), np.sin(ANGLE)
    mid = np.array([6.0, 6.0])
    return (xy - mid) @ np.array([[c, s], [-s, c]]) + mid


def _cloud(centres: np.ndarray, seed: int = 0) -> np.ndarray:
    """Flat ground with a trunk and a round crown (0.4 m, 1.2 m high) at each centre."""
    rng = np.random.default_rng(seed)
    g = np.arange(-2.0, 14.0, 0.1)
    gx, gy = np.meshgrid(g, g)
    parts = [np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.01, gx.size)])]
    for c in centres:
        z = rng.uniform(0, 0.6, 150)
        a = rng.uniform(0, 2 * np.pi, 150)
        parts.append(np.column_stack([c[0] + 0.04 * np.cos(a), c[1] + 0.04 * np.sin(a), z]))
        v = rng.normal(size=(800, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        parts.append(np.column_stack([c[0] + 0.4 * v[:, 0], c[1] + 0.4 * v[:, 1], 0.8 + 0.4 * v[:, 2]]))
    return np.vstack(parts)


def _truth(centres: np.ndarray) -> InstanceSet:
    return InstanceSet([Instance(k, (float(c[0]), float(c[1]), 0.0), (0.8, 0.8, 1.2), 0.0, 1.2)
                        for k, c in enumerate(centres)])


@pytest.fixture()
def toy(tmp_path: Path) -> SimpleNamespace:
    """A turned, UTM-offset map of 18 plants with labels of the left six."""
    centres = _turn(CENTRES)
    m = tmp_path / "map.ply"
    write_cloud(m, Cloud(_cloud(centres) + UTM))
    left = centres[CENTRES[:, 0] < 5.0] + UTM[:2]
    lab = tmp_path / "labels.json"
    write_instances(lab, _truth(left))
    return SimpleNamespace(map=m, labels=lab, centres=centres + UTM[:2], left=left)


def _toy_farm(seed: int = 3) -> Any:
    """A generator-farm stand-in: another small farm of the same plants (no synthesis)."""
    c = np.array([[1.5 + 2.0 * i, 2.0 + 2.5 * j] for j in range(2) for i in range(4)])
    return farm_sample(_cloud(c, seed), None, _truth(c), RasterParams())


TRAINED_ON = [{"seed": 1, "kind": "orchard", "points": 900}, {"seed": 2, "kind": "orchard", "points": 100},
              {"seed": 3, "kind": "field", "points": 500}, {"seed": 4, "kind": "field", "points": 50},
              {"seed": 5, "kind": "forest", "points": 10, "view": "airborne", "view_forced": "airborne"},
              {"labels": "old.json", "map": "old.ply", "plants": 9}]
"""A model's ``training.farms``: generator farms of three kinds (and the label record of an
earlier fine-tuning)."""


def test_replay_farms_are_the_smallest_of_each_kind() -> None:
    # (seed, kind, the view it was drawn with when forced: the same farm again)
    assert replay_farms(TRAINED_ON, 3, 1) == [(2, "orchard", None), (5, "forest", "airborne"), (4, "field", None)]
    assert replay_farms(TRAINED_ON, 5, 1) == [(2, "orchard", None), (5, "forest", "airborne"), (4, "field", None),
                                              (1, "orchard", None), (3, "field", None)]
    assert replay_farms(TRAINED_ON, 9, 1) == replay_farms(TRAINED_ON, 5, 1)  # no more than it learned
    kinds = [k for _, k, _ in replay_farms([], 6, 7)]  # a model that records no farms: generator seeds
    assert len(set(kinds)) == 6 and [s for s, _, _ in replay_farms([], 3, 7)] == [7, 8, 9]


def test_training_farms_take_whole_rounds_of_kinds_airborne() -> None:
    """A quarter airborne over 48 farms: the fourth and eighth rounds (one farm of each kind), so
    every kind is seen from above; the rest keep the generator's own view (None)."""
    from phenocli.synth.variety import FARM_KINDS

    farms = training_farms(48, 1, 0.25)
    assert [s for s, _, _ in farms] == list(range(1, 49))
    assert [k for _, k, _ in farms] == [FARM_KINDS[i % len(FARM_KINDS)] for i in range(48)]
    air = [i for i, (_, _, v) in enumerate(farms) if v == "airborne"]
    assert air == [*range(18, 24), *range(42, 48)]
    assert all(v is None for i, (_, _, v) in enumerate(farms) if i not in air)
    assert all(v is None for _, _, v in training_farms(24, 1, 0.0))
    with pytest.raises(InputError, match="airborne_share must be in"):
        TrainParams(airborne_share=1.5)


def _fine_tuner(toy: SimpleNamespace, monkeypatch: pytest.MonkeyPatch, **kw: Any) -> Trainer:
    """A fine-tuning run of a small new network on the toy labels, replay farms stood in for by
    ``_toy_farm`` (``synth_farm`` patched: no synthesis in a unit test)."""
    made: list[tuple[int, str, str | None]] = []

    def fake_synth(seed: int, kind: str, cache: Path, p: RasterParams,
                   view: str | None = None) -> tuple[Any, dict[str, str]]:
        made.append((seed, kind, view))
        return _toy_farm(seed), {"kind": kind, "view": view or "ground"}

    monkeypatch.setattr(train_mod, "synth_farm", fake_synth)
    p = TrainParams(**{"batch": 8, "tile": 64, "width": 8, "steps": 2, "eval_every": 2, **kw})
    t = Trainer(toy.map.with_name("ft.pt"), p, labels=toy.labels, map_path=toy.map, rng_seed=3)
    t.trained_on = TRAINED_ON
    t.load_data()
    assert made == replay_farms(TRAINED_ON, p.replay_farms, p.seed)[:len(made)]
    return t


def test_replay_mixes_farms_into_every_batch(toy: SimpleNamespace, monkeypatch: pytest.MonkeyPatch) -> None:
    t = _fine_tuner(toy, monkeypatch, replay_farms=3, replay_share=0.5)
    assert t.n_user == 1 and len(t.samples) == 4
    assert [f.get("replay", False) for f in t.farms] == [False, True, True, True]
    seen: set[int] = set()
    for _ in range(6):
        b = t.batch()
        src = b["source"]
        assert len(src) == 8 and int(np.sum(src == 0)) == 4  # half the user's tiles, half replay
        seen |= set(src.tolist())
        valid = b["valid"].numpy()
        # the user's tiles count only on the labelled part; a replay farm's every cell counts
        assert all(valid[k].min() == 1.0 for k in np.flatnonzero(src > 0))
        assert any(valid[k].min() == 0.0 for k in np.flatnonzero(src == 0))
    assert seen == {0, 1, 2, 3}  # every replay farm is drawn
    t.params.replay_share = 0.25
    assert int(np.sum(t.batch()["source"] > 0)) == 2
    # the checkpoint lists the labels and the replay farms it trained on
    t.run()
    t.write_outputs()
    ck = read_detector(t.out)
    farms = ck["training"]["farms"]
    assert farms[0]["labels"] == str(toy.labels)
    assert [(f["seed"], f["kind"], f.get("view_forced")) for f in farms[1:]] == replay_farms(TRAINED_ON, 3, 1)
    # resumed, the run replays the same farms (from its own record)
    t.save(t.partial, with_state=True)
    u = Trainer(t.out, TrainParams(steps=3), resume=True)
    assert u.resumed_replay == replay_farms(TRAINED_ON, 3, 1)


def test_no_replay_is_the_labels_alone(toy: SimpleNamespace, monkeypatch: pytest.MonkeyPatch) -> None:
    t = _fine_tuner(toy, monkeypatch, replay_share=0.0)
    assert len(t.samples) == 1 and (t.batch()["source"] == 0).all()


class _HeatNet(torch.nn.Module):
    """A stand-in network whose heatmap is given (probabilities on the label grid)."""

    def __init__(self, heat: np.ndarray) -> None:
        super().__init__()
        self.cfg = SimpleNamespace(stride=8, margin=0)
        self.out_channels = 10
        logit = np.log(np.clip(heat, 1e-6, 1 - 1e-6) / (1 - np.clip(heat, 1e-6, 1 - 1e-6)))
        self.out = np.zeros((10, 1024, 1024), np.float32)
        self.out[0] = -20.0
        self.out[0, :heat.shape[0], :heat.shape[1]] = logit
        self.out[3:5] = np.log(0.8)  # box sizes: 0.8 m

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        return torch.from_numpy(self.out[None, :, :h, :w].copy())


def _heat_at(s: Any, xy_map: np.ndarray, scores: list[float]) -> np.ndarray:
    g = s.label_grid
    heat = np.zeros(g.shape, np.float32)
    iy, ix = g.index(xy_map - s.origin[:2])
    heat[iy, ix] = scores
    return heat


def test_calibration_takes_the_best_f1_of_the_labelled_part(toy: SimpleNamespace) -> None:
    """The labelled plants peak at 0.3 (under the default 0.35, where F1 is 0), a false peak of
    0.15 lies in the labelled part, a strong one (0.9) outside it: the best F1 (1.0) runs from
    0.16 to 0.30, so the threshold is its middle, and what lies outside the labelled part does
    not count."""
    p = TrainParams(tile=64)
    s = label_sample(toy.map, toy.labels, p)
    false_in = toy.left[0] + np.array([0.0, 1.2])
    far = toy.centres[-1]
    heat = _heat_at(s, np.vstack([toy.left, false_in, far]), [0.3] * len(toy.left) + [0.15, 0.9])
    cal = calibrate_threshold(_HeatNet(heat), s, s.box, 0.5, p)
    assert cal is not None
    assert cal["f1"] == 1.0 and cal["labels"] == len(toy.left)
    assert cal["best_from"] == pytest.approx(0.16) and cal["best_to"] == pytest.approx(0.30)
    assert cal["score_threshold"] == pytest.approx(0.23)
    assert not cal["kept"] and cal["prior"] == LearnedParams.DEFAULT_SCORE_THRESHOLD and cal["prior_f1"] == 0.0
    # the labelled plants weaker than the false peak: the best F1 keeps them all (recall 1, one false)
    heat = _heat_at(s, np.vstack([toy.left, false_in]), [0.12] * len(toy.left) + [0.5])
    cal = calibrate_threshold(_HeatNet(heat), s, s.box, 0.5, p)
    assert cal is not None and cal["recall"] == 1.0 and cal["score_threshold"] <= 0.12
    # plants at 0.5, a false peak at 0.4: the best F1 (1.0) runs from 0.41 to 0.5, but at the starting
    # threshold it is 12/13, within one plant's worth of the best on 6 labels: the start is kept ...
    heat = _heat_at(s, np.vstack([toy.left, false_in]), [0.5] * len(toy.left) + [0.4])
    cal = calibrate_threshold(_HeatNet(heat), s, s.box, 0.5, p, prior=0.3)
    assert cal is not None and cal["kept"] and cal["score_threshold"] == 0.3 and cal["best_f1"] == 1.0
    assert cal["f1"] == pytest.approx(12 / 13, abs=1e-4) and cal["best_from"] == pytest.approx(0.41)
    # ... unless ties are to be exact: then the middle of the best run
    cal = calibrate_threshold(_HeatNet(heat), s, s.box, 0.5, TrainParams(tile=64, calibration_tie=0.0), prior=0.3)
    assert cal is not None and not cal["kept"] and cal["score_threshold"] == pytest.approx(0.45)


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no shipped model (make model)")
def test_calibrated_threshold_is_stored_and_used_unless_the_user_sets_one(
        toy: SimpleNamespace, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # a real fine-tuning of the shipped model stores its calibrated threshold
    monkeypatch.setattr(train_mod, "synth_farm",
                        lambda seed, kind, cache, p, view=None: (_toy_farm(seed), {"kind": kind, "view": "ground"}))
    t = Trainer(tmp_path / "mine.pt", TrainParams(batch=4, tile=64, steps=1, eval_every=1, replay_farms=1),
                init="default", labels=toy.labels, map_path=toy.map)
    t.load_data()
    t.run()
    t.write_outputs()
    ck = read_detector(t.out)
    cal = ck["training"]["calibration"]
    assert ck["score_threshold"] == cal["score_threshold"] and 0.1 <= cal["score_threshold"] <= 0.9
    assert cal["labels"] == len(toy.left) and ck["training"]["farms"][1]["replay"]
    assert load_model(t.out, "cpu").meta["score_threshold"] == cal["score_threshold"]
    # detect uses the model's threshold (here one set apart from both defaults) ...
    ck["score_threshold"] = 0.27
    model = tmp_path / "cal.pt"
    write_detector(model, {k: v for k, v in ck.items() if k != "schema"})
    lm = load_model(model, "cpu")
    assert LearnedParams().threshold_for(lm) == 0.27
    assert LearnedParams(score_threshold=0.5).threshold_for(lm) == 0.5
    assert LearnedParams().threshold_for(load_model("default", "cpu")) == LearnedParams.DEFAULT_SCORE_THRESHOLD
    out = tmp_path / "inst.json"
    r = run_pheno("detect", toy.map, "-o", out, "--method", "learned", "--model", model, "-q")
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["score_threshold"] == 0.27
    # ... unless the user sets one in [detect.learned] of --config: theirs wins
    cfg = tmp_path / "c.toml"
    cfg.write_text("[detect.learned]\nscore_threshold = 0.6\n")
    r = run_pheno("detect", toy.map, "-o", out, "--method", "learned", "--model", model, "--config", cfg, "-q")
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["score_threshold"] == 0.6
    cfg.write_text("[detect.learned]\nscore_threshold = 1.5\n")
    r = run_pheno("detect", toy.map, "-o", out, "--method", "learned", "--model", model, "--config", cfg)
    assert r.returncode == 2 and "score_threshold must be in (0, 1)" in r.stderr


def test_label_area_ends_halfway_to_the_next_plant() -> None:
    """A patch of a dense row crop (plants 0.5 m apart, 0.4 m boxes) labelled 3 x 3, turned and
    UTM-offset: the default labelled part stops halfway to the unlabelled neighbours; 1 m round
    the boxes (a fixed margin) would take two rings of them for background."""
    grid = np.array([[0.5 * i, 0.5 * j] for j in range(7) for i in range(7)])
    xy = _turn(grid) + UTM[:2]
    lab = (grid[:, 0] <= 1.0) & (grid[:, 1] <= 1.0)
    boxes = _truth(xy[lab])
    corners = np.vstack([i.corners_xy() for i in boxes.instances])
    from shapely import contains_xy

    area, margin = label_area(xy[lab], corners, None)
    assert margin == pytest.approx(0.25)
    assert contains_xy(area, xy[lab, 0], xy[lab, 1]).all() and not contains_xy(area, xy[~lab, 0], xy[~lab, 1]).any()
    fixed, _ = label_area(xy[lab], corners, 1.0)
    assert int(contains_xy(fixed, xy[~lab, 0], xy[~lab, 1]).sum()) >= 16
    one, m1 = label_area(xy[lab][:1], corners[:4], None)  # one label: its box
    assert m1 == 0.0 and one.area == pytest.approx(0.8 * 0.8)


def test_plants_the_model_sees_in_the_margin_are_spared(toy: SimpleNamespace) -> None:
    """Labels of the left plants with a 2.5 m margin: the margin takes in the next column of
    plants (unlabelled); where the network sees a plant there and no label is near, its cells
    leave the labelled part, the labels' own cells stay."""
    p = TrainParams(tile=64, label_margin=2.5)
    s = label_sample(toy.map, toy.labels, p)
    assert s.label_grid is not None and s.labelled is not None
    heat = _heat_at(s, toy.centres, [0.6] * len(toy.centres))
    inst = _truth(toy.left)
    corners = np.vstack([i.corners_xy() for i in inst.instances]) - s.origin[:2]
    core, _ = label_area(s.box, corners, 0.0)
    discs = spare_unlabelled(_HeatNet(heat), s, core, 0.5, 0.35, p)
    nxt = toy.centres[(CENTRES[:, 0] > 5.0) & (CENTRES[:, 0] < 6.0)] - s.origin[:2]  # the column next to the labels
    assert len(nxt) == 3 and len(discs) == 3
    assert np.allclose(np.sort(discs[:, 0]), np.sort(nxt[:, 0]), atol=0.1)
    assert np.all((discs[:, 2] >= s.label_grid.res) & (discs[:, 2] <= 0.4 + 1e-6))
    t = leave_out(s, discs)
    g = s.label_grid
    assert t.labelled is not None
    iy, ix = g.index(nxt)
    assert s.labelled[iy, ix].all() and not t.labelled[iy, ix].any()
    ly, lx = g.index(s.box)
    assert t.labelled[ly, lx].all() and t.labelled.sum() < s.labelled.sum()
    # not seen by the network: nothing spared
    assert len(spare_unlabelled(_HeatNet(heat * 0.5), s, core, 0.5, 0.35, p)) == 0
