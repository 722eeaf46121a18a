"""The learned BEV detector: rasters and targets, tiling, a short training run, checkpoints,
fine-tuning on a labelled part of a map, the shipped model on farms it never saw."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from phenocli.errors import InputError, SchemaError
from phenocli.evaluation.detect import evaluate_detection
from phenocli.io.detector import DEFAULT_MODEL, read_detector, write_detector
from phenocli.io.instances import Instance, InstanceSet, write_geojson, write_instances
from phenocli.io.pointcloud import Cloud, read_cloud, write_cloud
from phenocli.io.truth import read_truth
from phenocli.perception.bev import Grid
from phenocli.perception.learned.data import (
    Augment,
    Blocks,
    RasterParams,
    cut_tile,
    farm_sample,
    make_targets,
    rasterize,
)
from phenocli.perception.learned.infer import LearnedParams, decode, detect_learned, load_model, predict_rasters
from phenocli.perception.learned.model import BevNet, ModelConfig, centernet_loss
from phenocli.perception.learned.train import Trainer, TrainParams, label_sample, read_labels
from tests.conftest import run_pheno

torch.set_num_threads(1)


def _plants_cloud(centres: np.ndarray, seed: int = 0, radius: float = 0.4, height: float = 1.2,
                  extent: float = 12.0) -> np.ndarray:
    """Flat ground (0.1 m grid, noise) with a trunk and a round crown at each centre."""
    rng = np.random.default_rng(seed)
    g = np.arange(0, extent, 0.1)
    gx, gy = np.meshgrid(g, g)
    ground = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.01, gx.size)])
    parts = [ground]
    for c in centres:
        z = rng.uniform(0, height * 0.5, 150)
        a = rng.uniform(0, 2 * np.pi, 150)
        parts.append(np.column_stack([c[0] + 0.04 * np.cos(a), c[1] + 0.04 * np.sin(a), z]))
        v = rng.normal(size=(800, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        crown = np.column_stack([c[0] + radius * v[:, 0], c[1] + radius * v[:, 1],
                                 height - radius + radius * v[:, 2]])
        parts.append(crown)
    return np.vstack(parts)


def _truth(centres: np.ndarray, radius: float = 0.4, height: float = 1.2) -> InstanceSet:
    return InstanceSet([Instance(k, (float(c[0]), float(c[1]), 0.0), (2 * radius, 2 * radius, height), 0.0, height)
                        for k, c in enumerate(centres)])


UTM = np.array([500000.0, 4000000.0])
CENTRES = np.array([[2.0 + 1.6 * i, 3.0 + 3.0 * j] for j in range(3) for i in range(6)])


def test_rasters_and_targets_agree() -> None:
    """A point at a known place lands in its cell; the heatmap peaks (1.0) at the plant's cell and
    the regression gives back its centre, size, yaw, height and stem."""
    p = RasterParams()
    grid = Grid(0.0, 0.0, 0.1, 40, 30)
    xy = np.array([[1.05, 2.05], [1.05, 2.05], [3.33, 0.21]])
    h = np.array([0.5, 1.0, 2.0])
    r = rasterize(xy, h, np.ones(3, np.float32), grid, p)
    assert r.shape == (p.channels, 30, 40)
    assert r[3, 20, 10] == pytest.approx(math.log1p(2))
    assert r[0, 20, 10] == pytest.approx(math.log1p(1.0))
    assert r[1, 20, 10] == pytest.approx(math.log1p(0.75))
    assert r[0, 2, 33] == pytest.approx(math.log1p(2.0)) and r[3].sum() == pytest.approx(math.log1p(1) + math.log1p(2))
    t = make_targets(grid, np.array([[1.23, 2.17]]), np.array([[1.30, 2.10]]), np.array([[0.8, 0.5]]),
                     np.array([0.3]), np.array([1.4]))
    iy, ix = np.unravel_index(np.argmax(t.heat), t.heat.shape)
    assert (iy, ix) == (21, 12) and t.heat[iy, ix] == pytest.approx(1.0)
    reg = t.reg[:, iy, ix]
    c = grid.centers(iy, ix)[0] + reg[:2] * 0.1
    np.testing.assert_allclose(c, [1.23, 2.17], atol=1e-6)
    np.testing.assert_allclose(np.exp(reg[2:4]), [0.8, 0.5], rtol=1e-5)
    assert 0.5 * math.atan2(reg[4], reg[5]) == pytest.approx(0.3, abs=1e-6)
    assert math.exp(reg[6]) == pytest.approx(1.4, rel=1e-5)
    np.testing.assert_allclose(c + reg[7:9], [1.30, 2.10], atol=1e-6)


def test_augmented_tile_keeps_targets_on_the_plants() -> None:
    """Turned and mirrored tiles: each target centre still sits on the crown's tallest cells."""
    xyz = _plants_cloud(CENTRES)
    s = farm_sample(xyz + np.array([*UTM, 30.0]), None, _truth(CENTRES + UTM), RasterParams())
    rng = np.random.default_rng(3)
    for _ in range(4):
        ras, t, valid = cut_tile(s, 64, RasterParams(), rng, Augment(dropout=(1.0, 1.0), noise=(0.0, 0.0)),
                                 blocks=Blocks(s.xy))
        iy, ix = np.nonzero(t.heat >= 0.999)
        assert len(iy) >= 1 and valid.all()
        assert np.all(ras[0, iy, ix] > math.log1p(0.6))  # crowns (1.2 m) over the centres


def test_tiling_gives_the_whole_map_output() -> None:
    """Small tiles with the model's margin give the same output and detections as one pass."""
    torch.manual_seed(0)
    net = BevNet(ModelConfig(in_channels=10, width=8, levels=3)).eval()
    rng = np.random.default_rng(0)
    ras = rng.random((10, 150, 230)).astype(np.float32)
    whole = predict_rasters(net, ras, 512)
    tiled = predict_rasters(net, ras, 48)
    assert whole.shape == (10, 150, 230)
    np.testing.assert_allclose(tiled, whole, atol=2e-5)
    grid = Grid(0.0, 0.0, 0.1, 230, 150)

    class Flat:
        def height(self, xy: np.ndarray) -> np.ndarray:
            return np.zeros(len(xy))

    thr = float(np.quantile(whole[0], 0.99))
    a = decode(whole, grid, Flat(), np.zeros(3), thr)
    b = decode(tiled, grid, Flat(), np.zeros(3), thr)
    assert len(a) == len(b) > 0
    np.testing.assert_allclose([i.center for i in a], [i.center for i in b], atol=1e-4)


def _toy_trainer(tmp_path: Path, steps: int) -> Trainer:
    xyz = _plants_cloud(CENTRES)
    s = farm_sample(xyz, None, _truth(CENTRES), RasterParams())
    p = TrainParams(farms=1, steps=steps, batch=4, tile=64, width=8, eval_every=steps, checkpoint_every=10,
                    lr=3e-3, augment=Augment(dropout=(0.8, 1.0)))
    t = Trainer(tmp_path / "toy.pt", p, rng_seed=1)
    t.samples = [(s, Blocks(s.xy))]
    t._val = t._val_tiles()
    return t


def test_twenty_steps_reduce_the_loss_and_resume_exactly(tmp_path: Path) -> None:
    t = _toy_trainer(tmp_path, 20)

    def loss() -> float:  # on the fixed validation tiles, batch statistics (20 steps barely move BN's running ones)
        b = t.batch(t._val)
        with torch.no_grad():
            return float(centernet_loss(t.net(b["x"]), b["heat"], b["reg"], b["reg_mask"], b["stem_mask"],
                                        b["valid"])["loss"])

    before = loss()
    t.run()
    assert loss() < 0.7 * before
    assert (tmp_path / "toy.pt.partial.pt").is_file()  # the resume file at step 10 and 20
    # resume from step 10's state: same next steps as the uninterrupted run
    u = _toy_trainer(tmp_path / "b", 12)

    def stop_at_10(info: object) -> None:
        u.stop_requested = u.step >= 10

    u.run(stop_at_10)
    u.save(u.partial, with_state=True)
    v = Trainer(u.out, TrainParams(steps=12), resume=True)
    v.samples, v._val = u.samples, u._val
    w = _toy_trainer(tmp_path / "c", 12)
    w.run()
    v.run()
    assert v.step == 12
    for a, b in zip(v.net.state_dict().values(), w.net.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)


def test_checkpoint_round_trip_and_refusals(tmp_path: Path) -> None:
    t = _toy_trainer(tmp_path, 1)
    t.run()
    t.write_outputs()
    lm = load_model(tmp_path / "toy.pt", "cpu")
    x = torch.rand(1, 10, 64, 64)
    with torch.no_grad():
        t.net.eval()
        torch.testing.assert_close(lm.net(x), t.net(x))
    assert (tmp_path / "toy.log.jsonl").read_text().count("\n") >= 1
    ck = read_detector(tmp_path / "toy.pt")
    assert ck["schema"] == "phenocli.detector/1" and ck["training"]["steps"] == 1 and "optimizer" not in ck
    write_detector(tmp_path / "v9.pt", {"model": {}, "raster": {}, "weights": {}})
    data = torch.load(tmp_path / "v9.pt", weights_only=True)
    data["schema"] = "phenocli.detector/9"
    torch.save(data, tmp_path / "v9.pt")
    with pytest.raises(SchemaError, match="unknown schema version"):
        read_detector(tmp_path / "v9.pt")
    torch.save({"schema": "phenocli.nerf-checkpoint/1"}, tmp_path / "nerf.pt")
    with pytest.raises(SchemaError, match=r"expected phenocli\.detector"):
        read_detector(tmp_path / "nerf.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes((tmp_path / "toy.pt").read_bytes()[:5000])
    with pytest.raises(InputError, match="not a readable detector model"):
        read_detector(bad)
    r = run_pheno("train-detector", "-o", tmp_path / "x.pt", "--init", bad, "--steps", "1")
    assert r.returncode == 2 and r.stderr.startswith("error:") and "bad.pt" in r.stderr


def test_fine_tuning_counts_only_the_labelled_part(tmp_path: Path) -> None:
    """Labels of the left plants only: the labelled cells are their hull grown by the margin,
    the unlabelled plants are neither plants nor background (no gradient there)."""
    xyz = _plants_cloud(CENTRES)
    m = tmp_path / "map.ply"
    write_cloud(m, Cloud(xyz))
    left = CENTRES[CENTRES[:, 0] < 5.0]
    lab = tmp_path / "labels.geojson"
    inst = _truth(left)
    write_geojson(lab, inst)
    # the user moved box 1 by 0.1 m in a GIS: its polygon counts, not its old properties
    d = json.loads(lab.read_text())
    ring = np.asarray(d["features"][1]["geometry"]["coordinates"][0]) + np.array([0.1, 0.0])
    d["features"][1]["geometry"]["coordinates"] = [ring.tolist()]
    lab.write_text(json.dumps(d))
    got, regions = read_labels(lab)
    assert not regions and got.instances[1].center[0] == pytest.approx(left[1, 0] + 0.1)
    p = TrainParams(tile=64, label_margin=0.5)
    s = label_sample(m, lab, p)
    assert s.labelled is not None and s.label_grid is not None
    g = s.label_grid
    iy, ix = g.index(np.array([[2.0, 3.0], [9.0, 6.0]]) - s.origin[:2])
    assert s.labelled[iy[0], ix[0]] and not s.labelled[iy[1], ix[1]]
    _, t, valid = cut_tile(s, 64, p.raster, np.random.default_rng(0), Augment(enabled=False),
                             center=np.array([9.0, 6.0]) - s.origin[:2])
    assert valid.sum() < 0.3 * valid.size and t.heat.max() == 0  # right plants: not labelled, no target
    out = torch.zeros(1, 10, 64, 64, requires_grad=True)
    ls = centernet_loss(out, torch.from_numpy(t.heat)[None], torch.from_numpy(t.reg)[None],
                        torch.from_numpy(t.reg_mask)[None], torch.from_numpy(t.stem_mask)[None],
                        torch.from_numpy(valid)[None])
    ls["loss"].backward()
    assert out.grad is not None
    assert float(out.grad[0, 0][torch.from_numpy(valid) == 0].abs().max()) == 0.0


def test_labels_in_another_frame_are_refused(tmp_path: Path) -> None:
    m = tmp_path / "map.ply"
    write_cloud(m, Cloud(_plants_cloud(CENTRES)))
    lab = tmp_path / "labels.json"
    write_instances(lab, _truth(CENTRES + UTM))
    with pytest.raises(InputError, match="another frame"):
        label_sample(m, lab, TrainParams())


def test_labels_on_plants_the_map_does_not_see_are_refused_as_such(tmp_path: Path) -> None:
    """Labels in the map's frame over mapped ground with nothing standing there (a sparse airborne
    scan of thin crops): the error says the map does not see the plants, not another frame."""
    m = tmp_path / "map.ply"
    cloud = _plants_cloud(CENTRES[:2], extent=12.0)
    write_cloud(m, Cloud(cloud))
    lab = tmp_path / "labels.json"
    write_instances(lab, _truth(CENTRES[6:]))  # where the map has ground only
    with pytest.raises(InputError, match="does not see these plants"):
        label_sample(m, lab, TrainParams())


SHIPPED = {"greenhouse": (0.95, 0.95), "orchard": (0.95, 0.9)}
"""(recall, precision) the shipped model reaches at least on the sample scenes (old generator; training
drew --vary farms); bench/bench_learned.py measures them."""


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no shipped model (make model)")
@pytest.mark.parametrize("scene", ["greenhouse", "orchard"])
def test_shipped_model_on_farms_it_never_saw(scene: str, request: pytest.FixtureRequest) -> None:
    """Learned alone at the level it reaches; fused never worse than classical (recall and
    precision 1, position within 2 cm)."""
    from phenocli.perception.detect import DetectParams, detect

    cloud = read_cloud(request.getfixturevalue(f"{scene}_map"))
    truth = read_truth(request.getfixturevalue(scene)).plants
    model = load_model("default", "cpu")
    det = detect_learned(cloud.xyz, LearnedParams(), cloud.intensity, model)
    ev = evaluate_detection(det.instances, truth)
    assert det.instances.detector == "learned" and det.instances.meta["model"] == "default.pt"
    assert ev["recall"] >= SHIPPED[scene][0] and ev["precision"] >= SHIPPED[scene][1], ev
    assert all(0 < i.score <= 1 for i in det.instances.instances)
    fu = detect(cloud.xyz, DetectParams(method="fused"), cloud.intensity)
    ev = evaluate_detection(fu.instances, truth)
    assert fu.instances.detector == "fused"
    assert ev["recall"] == 1.0 and ev["precision"] == 1.0 and ev["mean_position_error"] <= 0.02, ev


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no shipped model (make model)")
def test_detect_command_with_the_model(greenhouse_map: Path, tmp_path: Path) -> None:
    out = tmp_path / "inst.json"
    r = run_pheno("detect", greenhouse_map, "-o", out, "--method", "learned", "--model", "default", "-q")
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    assert d["detector"] == "learned" and len(d["model_sha256"]) == 64 and len(d["instances"]) > 20
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    r = run_pheno("detect", greenhouse_map, "-o", tmp_path / "x.json", "--method", "learned", "--model", bad)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "not a readable detector model" in r.stderr
    assert not (tmp_path / "x.json").exists()
    r = run_pheno("detect", greenhouse_map, "-o", tmp_path / "x.json", "--method", "deep")
    assert r.returncode == 2 and "method must be" in r.stderr


def test_fused_each_confirms_the_other() -> None:
    """Learned centres move onto the classical stems that confirm them; an unconfirmed learned
    plant stays only when sure; a classical plant stays where the heatmap saw something."""
    from phenocli.perception.learned.infer import LearnedDetection, fuse

    origin = np.array([500000.0, 4000000.0, 10.0])
    grid = Grid(0.0, 0.0, 0.1, 100, 100)
    out = np.zeros((10, 100, 100), np.float32)
    out[0, 80, 80] = 0.32  # the network nearly saw a plant at (8.05, 8.05), just under its threshold
    out[0, 80, 55] = 0.2  # and hardly anything at (5.55, 8.05): a crate the stem path took for a plant
    box = (0.8, 0.8, 1.0)

    def at(x: float, y: float, score: float = 1.0) -> Instance:
        return Instance(0, (x + origin[0], y + origin[1], origin[2]), box, 0.0, 1.0, score)

    learned = InstanceSet([at(2.0, 2.0, 0.9), at(5.0, 5.0, 0.4), at(7.0, 2.0, 0.8)], "map", detector="learned")
    classical = InstanceSet([at(2.06, 1.97), at(8.05, 8.05), at(2.0, 8.0), at(5.55, 8.05)], "map", detector="stems")
    le = LearnedDetection(learned, origin, grid, out, None, {})
    f = fuse(le, classical, LearnedParams())
    got = sorted((round(i.center[0] - origin[0], 2), round(i.center[1] - origin[1], 2)) for i in f.instances)
    assert got == [(2.06, 1.97), (7.0, 2.0), (8.05, 8.05)]
    assert f.detector == "fused"


def test_fused_needs_less_of_the_network_for_a_plant_found_by_its_crown() -> None:
    """At the same weak heat (0.25), a classical plant found by a stem (a column: could be a crate's
    edge or a post) is dropped, one found by its crown alone (a bush hiding its stem) is kept."""
    from phenocli.perception.learned.infer import LearnedDetection, fuse

    origin = np.array([500000.0, 4000000.0, 10.0])
    grid = Grid(0.0, 0.0, 0.1, 100, 100)
    out = np.zeros((10, 100, 100), np.float32)
    out[0, 80, 20] = out[0, 80, 60] = 0.25
    out[0, 20, 20] = 0.9

    def at(x: float, y: float, stem: bool) -> Instance:
        return Instance(0, (x + origin[0], y + origin[1], origin[2]), (0.8, 0.8, 1.0), 0.0, 1.0, 1.0,
                        {"stem_visible": stem})

    learned = InstanceSet([Instance(0, (2.05 + origin[0], 2.05 + origin[1], origin[2]), (0.8, 0.8, 1.0), 0.0, 1.0,
                                    0.9)], "map", detector="learned")
    classical = InstanceSet([at(2.05, 2.05, True), at(2.05, 8.05, True), at(6.05, 8.05, False)], "map",
                            detector="stems")
    le = LearnedDetection(learned, origin, grid, out, None, {})
    f = fuse(le, classical, LearnedParams())
    got = sorted((round(i.center[0] - origin[0], 2), round(i.center[1] - origin[1], 2)) for i in f.instances)
    assert got == [(2.05, 2.05), (6.05, 8.05)]
    assert len(fuse(le, classical, LearnedParams(confirm_score_crown=0.3)).instances) == 1
    # confirmed by a plant found by its crown: two estimates of the stem from the crown, their mean
    # (a stem seen keeps its own position, as above)
    crown = InstanceSet([at(2.15, 2.25, False)], "map", detector="stems")
    f = fuse(le, crown, LearnedParams())
    assert [round(v - o, 3) for v, o in zip(f.instances[0].center[:2], origin[:2], strict=True)] == [2.1, 2.15]
    assert f.instances[0].center[2] == origin[2] and f.instances[0].size == (0.8, 0.8, 1.0)


def test_fused_keeps_classical_where_the_network_does_not_know_the_map() -> None:
    """Tall trees seen from above: the network finds none and its heatmap is flat, so fusing would
    drop every classical tree; under min_agreement the classical plants are kept as they are."""
    from phenocli.perception.learned.infer import LearnedDetection, fuse

    origin = np.array([500000.0, 4000000.0, 10.0])
    grid = Grid(0.0, 0.0, 0.1, 100, 100)
    out = np.zeros((10, 100, 100), np.float32)
    out[0, 20, 20] = 0.9  # one of the eight it does see
    trees = [Instance(k, (2.0 + k + origin[0], 2.0 + origin[1], origin[2]), (0.8, 0.8, 9.0), 0.0, 9.0, 1.0)
             for k in range(8)]
    classical = InstanceSet(trees, "map", detector="canopy")
    le = LearnedDetection(InstanceSet([], "map", detector="learned"), origin, grid, out, None, {})
    f = fuse(le, classical, LearnedParams())
    assert len(f.instances) == 8 and f.meta["fused"] == "classical kept" and f.meta["network_agreement"] == 0.125
    assert len(fuse(le, classical, LearnedParams(min_agreement=0.0)).instances) == 1  # always fuse: only the one


def _network_sees(plants: list[tuple[float, float]], size: tuple[float, float, float],
                  shift: float = 0.0) -> tuple[np.ndarray, Any]:
    """(origin, a LearnedDetection) of a 10 x 10 m map at UTM whose heatmap peaks (0.9) at
    ``plants`` (local xy) and whose learned plants stand there, ``shift`` m along x, ``size`` each."""
    from phenocli.perception.learned.infer import LearnedDetection

    origin = np.array([500000.0, 4000000.0, 10.0])
    grid = Grid(0.0, 0.0, 0.1, 100, 100)
    out = np.zeros((10, 100, 100), np.float32)
    for x, y in plants:
        out[0, int(y / 0.1), int(x / 0.1)] = 0.9
    learned = InstanceSet([Instance(k, (x + shift + origin[0], y + origin[1], origin[2]), size, 0.0, size[2], 0.9)
                           for k, (x, y) in enumerate(plants)], "map", detector="learned")
    return origin, LearnedDetection(learned, origin, grid, out, None, {})


def test_fused_trusts_the_network_whose_plants_the_stems_confirm() -> None:
    """The classical path astray (a greenhouse's bench legs and crates taken for plants: 4 plants
    and 8 columns of clutter): the network confirms only a third of the classical plants, but the
    classical stems confirm every one of its own, so it knows the map: fused keeps its 4 plants
    (at the stems) and drops the clutter, where keeping the classical plants would keep all 12."""
    from phenocli.perception.learned.infer import fuse

    plants = [(2.05 + 2 * k, 2.05) for k in range(4)]
    origin, le = _network_sees(plants, (0.8, 0.8, 1.0), shift=0.03)
    clutter = [(1.05 + 1.0 * k, 7.05) for k in range(8)]
    classical = InstanceSet([Instance(k, (x + origin[0], y + origin[1], origin[2]), (0.5, 0.5, 0.6), 0.0, 0.6, 1.0,
                                      {"stem_visible": True}) for k, (x, y) in enumerate(plants + clutter)],
                            "map", detector="stems")
    f = fuse(le, classical, LearnedParams())
    assert f.meta.get("fused") != "classical kept"
    got = sorted((round(i.center[0] - origin[0], 2), round(i.center[1] - origin[1], 2)) for i in f.instances)
    assert got == sorted(plants)


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no shipped model (make model)")
def test_fine_tune_command_records_its_labels(tmp_path: Path) -> None:
    m = tmp_path / "map.ply"
    write_cloud(m, Cloud(_plants_cloud(CENTRES) + np.array([*UTM, 0.0])))
    lab = tmp_path / "fixed.geojson"
    write_geojson(lab, _truth(CENTRES[:8] + UTM))
    out = tmp_path / "mine.pt"
    cfg = tmp_path / "c.toml"
    cfg.write_text("[train-detector]\nbatch = 2\ntile = 64\neval_every = 2\n")
    r = run_pheno("train-detector", "-o", out, "--init", "default", "--labels", lab, "--map", m, "--steps", "2",
                  "--config", cfg, "-q")
    assert r.returncode == 0, r.stderr
    ck = read_detector(out)
    assert ck["training"]["init"] == "default" and ck["training"]["labels"] == str(lab)
    assert ck["training"]["farms"][0]["plants"] == 8 and ck["training"]["steps"] == 2
    assert (tmp_path / "mine.log.jsonl").is_file() and (tmp_path / "mine.settings.json").is_file()
    r = run_pheno("train-detector", "-o", out, "--labels", lab)
    assert r.returncode == 2 and "--labels and --map go together" in r.stderr


def test_fused_keeps_a_classical_trunk_the_network_does_not_see(monkeypatch: pytest.MonkeyPatch) -> None:
    """Tall pines with their trunks scanned (TreeLS): the network sees some of the crowns, not
    all, so it knows the map, and a classical tree it gives no heat would be dropped; one whose
    stem is a fitted trunk ring (a stem diameter) is a tree by its own word and stays. A stem
    without a ring (a crate's corner, a boulder's side) under no heat still goes."""
    from phenocli.perception.learned import infer
    from phenocli.perception.learned.infer import fuse

    seen = [(2.05 + 2 * k, 2.05) for k in range(3)]
    origin, le = _network_sees(seen, (2.0, 2.0, 20.0))

    def tree(k: int, x: float, y: float, diam: float | None) -> Instance:
        return Instance(k, (x + origin[0], y + origin[1], origin[2]), (2.0, 2.0, 20.0), 0.0, 20.0, 1.0,
                        {"stem_visible": True, "stem_diameter": diam})

    classical = InstanceSet([*(tree(k, x, y, 0.25) for k, (x, y) in enumerate(seen)),
                             tree(3, 4.05, 7.05, 0.3), tree(4, 8.05, 7.05, None)], "map", detector="stems")
    got = sorted((round(i.center[0] - origin[0], 2), round(i.center[1] - origin[1], 2))
                 for i in fuse(le, classical, LearnedParams()).instances)
    assert got == sorted([*seen, (4.05, 7.05)])
    monkeypatch.setattr(infer, "KEEP_TRUNKS", False)
    assert len(fuse(le, classical, LearnedParams()).instances) == 3
