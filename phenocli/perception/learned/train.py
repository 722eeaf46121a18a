"""Training the learned detector (``pheno train-detector``): on farms drawn from the varied
generator, or fine-tuning on a user's labels of their own map.

Farms: ``farms`` farms, farm ``i`` drawn by ``pheno synth --vary --seed (seed + i) --kind K``
with the kinds taken in turn (``FARM_KINDS``), mapped, reduced to rasters' inputs and cached
(``data.synth_farm``). Each step cuts ``batch`` random tiles from random farms with the BEV
augmentations (``data.Augment``). Labels: the user's corrected instances (``instances.json``
or its GeoJSON edited in a GIS: boxes moved, added, deleted) over their map; only the labelled
part of the map counts: the polygons marked ``"labelled": true`` in the GeoJSON, else the hull
of the labels grown halfway to the next plant (``label_area``). Elsewhere nothing is taken as
background.

Fine-tuning does not forget: each batch mixes tiles of generator farms (replay: the smallest
farm of each kind the starting model trained on, its checkpoint's ``training.farms``, cached
like the training farms) with the user's tiles, ``replay_share`` of them. After the run the
heatmap's ``score_threshold`` is calibrated on the labels (the F1 of the labelled part of the
map) and stored in the checkpoint; ``pheno detect --model`` uses it unless the user sets
``score_threshold`` in ``[detect.learned]``.

Runs are resumable: every ``checkpoint_every`` steps the whole state (weights, optimiser, the
tile sampler's random state, step, log) goes atomically to ``<output>.partial.pt``; ``resume``
continues from it exactly. The log (one JSON object per line: step, losses, seconds; the
validation figures every ``eval_every`` steps) is ``<output stem>.log.jsonl``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError, RunError
from phenocli.io.instances import read_instance_labels
from phenocli.log import get_logger
from phenocli.perception.bev import Grid
from phenocli.perception.learned.data import (
    Augment,
    Blocks,
    FarmSample,
    RasterParams,
    cut_tile,
    farm_sample,
    synth_farm,
)

__all__ = ["StepInfo", "TrainParams", "Trainer", "calibrate_threshold", "label_area", "label_peaks",
           "label_sample", "leave_out", "read_labels", "replay_farms", "spare_unlabelled", "training_farms"]

read_labels = read_instance_labels  # the io module is the one reader of label files

log = get_logger("train-detector")
F64 = npt.NDArray[np.float64]

MIN_LABEL_POINTS = 5
"""A label box with fewer map points than this above the ground has nothing of the map under it."""
LABEL_REACH_SPACINGS = 2.0
"""A label's points are counted out to at least this many point spacings of the map from its
centre: a disc that holds about a dozen returns wherever the map has any."""
MIN_LABELS_ON_MAP = 0.5
"""At least this share of the labels must have map points under them, else the labels are
taken to be in another frame than the map."""
VAL_TILES = 8
"""Validation tiles (no augmentation) cut once from the training data."""
VAL_RADIUS = 0.3
"""A validation peak within this of a true centre is a hit (m)."""
THRESHOLD_STEP = 0.01
"""Spacing of the score thresholds tried by the calibration (the scores are stored to 1e-4)."""


@dataclass
class TrainParams:
    """Settings of ``pheno train-detector`` (the ``[train-detector]`` table of ``--config``)."""

    farms: int = 24
    """Generator farms to train on (kinds in turn)."""
    seed: int = 1
    """Generator seed of the first farm; farm i is seed + i."""
    airborne_share: float = 0.0
    """Share of the farms drawn with the airborne (canopy-only) view, whole rounds of one farm
    per kind at a time, spread over the list; the other farms take the view the generator draws
    (airborne for about half the forests and 15 % of the other kinds), so 0 trains on what the
    generator gives."""
    steps: int | None = None
    """Training steps; with ``minutes`` whichever comes first; neither: 1500 (200 fine-tuning)."""
    minutes: float | None = None
    batch: int = 8
    """Tiles per step."""
    tile: int = 96
    """Cells per side of a training tile."""
    lr: float = 2e-3
    """Adam learning rate (cosine decay to a tenth); fine-tuning starts at a quarter of it."""
    weight_decay: float = 1e-4
    width: int = 12
    """Channels at the finest scale of a new network."""
    levels: int = 3
    """Downsamplings of a new network."""
    raster: RasterParams = field(default_factory=RasterParams)
    augment: Augment = field(default_factory=Augment)
    cache: str = "work/detector-farms"
    """Folder of the cached farms (npz)."""
    label_margin: float | None = 1.0
    """The labelled part of a map, unless the GeoJSON marks polygons ``"labelled": true``: the
    hull of the labels' boxes grown by this (m), the margin holding background next to the
    labels (see ``spare_unlabelled``). None: the hull of the labels' box centres grown by half
    their median spacing, ending halfway to the next plant (with one label: its box); on
    bench_learned's field patch that left no background past the rows' ends, and the fine-tuned
    model put plants there (precision 0.99 -> 0.91)."""
    spare_unlabelled: bool = True
    """Labels without marked polygons: where the starting model sees a plant (a peak at its
    threshold) in the margin outside the labels' boxes' hull and no label lies within the
    matching radius (``evaluation.detect.default_radius``), the cells round it are left out of
    the labelled part: most likely a plant the user did not label, not background. A field
    patch's 1 m margin (plants 0.32 m apart) held 23 unlabelled plants beside 33 labelled, all
    taught as background: recall 0.88 -> 0.79 after fine-tuning with replay, 0.88 with 19 of them
    spared."""
    replay_share: float = 0.5
    """Fine-tuning: the share of each batch's tiles cut from generator farms the starting model
    learned (replay), the rest from the labelled map (0: no replay). A few plants of one map
    alone pull the network away from what it knew: bench_learned's field farm (seed 9101, 150
    steps), recall 0.88 -> 0.80 on its labels alone with the unlabelled plants spared, 0.88 ->
    0.88 with half of each batch replayed (precision 1.00); with the patch marked in a GeoJSON,
    precision 1.00 -> 0.91 alone, 0.99 replayed."""
    replay_farms: int = 6
    """Fine-tuning: how many replay farms, the smallest (fewest points) of each kind in turn among
    the starting model's training farms (``training.farms`` of its checkpoint; if it has none,
    generator farms from ``seed``, kinds in turn). One of each kind keeps every kind in the batch
    and costs seconds to synthesise once into ``cache``."""
    calibrate: bool = True
    """Fine-tuning: after the run, calibrate the heatmap's score threshold on the labels and
    store it in the checkpoint: the starting model's threshold while its F1 on the labelled
    part of the map is within ``calibration_tie`` of the best, else the threshold in
    ``threshold_range`` of the best F1 (the middle of the longest run of thresholds reaching it)."""
    threshold_range: tuple[float, float] = (0.1, 0.9)
    """Fine-tuning: the score thresholds the calibration tries (lowest, highest)."""
    calibration_tie: float = 1.0
    """Fine-tuning: F1s within this many labelled plants' worth of the best (this / the number of
    labels) tie with it. A patch of a few dozen labels measures F1 to about one plant, so the
    starting threshold moves only where the labels say clearly that another one is better."""
    checkpoint_every: int = 100
    eval_every: int = 100
    device: str = "auto"
    threads: int = 1
    """CPU threads for torch (0: torch's default)."""

    def __post_init__(self) -> None:
        for name in ("farms", "batch", "checkpoint_every", "eval_every"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.steps is not None and self.steps < 1:
            raise InputError(f"steps must be at least 1, got {self.steps}")
        if self.minutes is not None and not self.minutes > 0:
            raise InputError(f"minutes must be positive, got {self.minutes}")
        if not 0 <= self.airborne_share <= 1:
            raise InputError(f"airborne_share must be in [0, 1], got {self.airborne_share}")
        if self.tile < 32 or self.tile % 2 ** self.levels:
            raise InputError(f"tile must be >= 32 and a multiple of 2^levels, got {self.tile}")
        if (not self.lr > 0 or self.weight_decay < 0 or (self.label_margin is not None and self.label_margin < 0)
                or self.threads < 0):
            raise InputError("lr must be positive; weight_decay, label_margin and threads >= 0")
        if not 0 <= self.replay_share < 1 or self.replay_farms < 0:
            raise InputError(f"replay_share must be in [0, 1) and replay_farms >= 0, got {self.replay_share}, "
                             f"{self.replay_farms}")
        if len(self.threshold_range) != 2:
            raise InputError(f"threshold_range must be (lowest, highest), got {self.threshold_range!r}")
        self.threshold_range = (float(self.threshold_range[0]), float(self.threshold_range[1]))
        if not 0 < self.threshold_range[0] <= self.threshold_range[1] < 1:
            raise InputError(f"threshold_range must be 0 < lowest <= highest < 1, got {self.threshold_range}")
        if self.calibration_tie < 0:
            raise InputError(f"calibration_tie must be >= 0, got {self.calibration_tie}")
        if isinstance(self.raster, dict):
            self.raster = RasterParams(**self.raster)
        if isinstance(self.augment, dict):
            self.augment = Augment(**self.augment)


# -- labels ---------------------------------------------------------------------------------------
def label_area(box_xy: F64, corners: F64, margin: float | None) -> tuple[Any, float]:
    """The labelled part round labels without marked polygons (shapely, in the frame of the
    inputs) and the margin it was grown by: the hull of the boxes' ``corners`` ((4k, 2)) grown
    by ``margin``, or with ``margin`` None the hull of the box centres ``box_xy`` ((k, 2))
    grown by half their median nearest-neighbour spacing (``TrainParams.label_margin``)."""
    from scipy.spatial import cKDTree
    from shapely.geometry import MultiPoint

    if margin is not None:
        return MultiPoint([tuple(q) for q in corners]).convex_hull.buffer(margin), float(margin)
    if len(box_xy) < 2:
        return MultiPoint([tuple(q) for q in corners]).convex_hull, 0.0
    d, _ = cKDTree(box_xy).query(box_xy, k=2)
    half = 0.5 * float(np.median(d[:, 1]))
    return MultiPoint([tuple(q) for q in box_xy]).convex_hull.buffer(half), half


def label_sample(map_path: Path, labels_path: Path, p: TrainParams) -> FarmSample:
    """The user's map with their labels as a ``FarmSample`` whose ``labelled`` cells are the
    labelled part of the map."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    from phenocli.io.pointcloud import read_cloud

    inst, regions = read_labels(labels_path)
    cloud = read_cloud(map_path)
    lo, hi = cloud.xyz[:, :2].min(axis=0), cloud.xyz[:, :2].max(axis=0)
    c = inst.centers()[:, :2]
    off = np.all((c >= lo - 1.0) & (c <= hi + 1.0), axis=1)
    if off.mean() < MIN_LABELS_ON_MAP:
        raise InputError(f"{int((~off).sum())} of {len(c)} labels lie outside the map's extent "
                         f"(x {lo[0]:.1f}..{hi[0]:.1f}, y {lo[1]:.1f}..{hi[1]:.1f}; labels round "
                         f"{c[:, 0].mean():.1f}, {c[:, 1].mean():.1f}): labels in another frame than the map?",
                         labels_path)
    s = farm_sample(cloud.xyz, cloud.intensity, inst, p.raster)
    from scipy.spatial import cKDTree

    from phenocli.perception.canopy import point_density

    veg = s.h > p.raster.ground_band
    tree = cKDTree(s.xy[veg])
    # a label's disc: its box, and at least LABEL_REACH_SPACINGS of the map's point spacing, so a
    # sparse map (an airborne scan of a field: a return or two per thin plant) is not refused
    spacing = 1.0 / math.sqrt(max(point_density(s.xy), 1e-9))
    r = np.array([max(0.1, 0.5 * min(i.size[0], i.size[1]), LABEL_REACH_SPACINGS * spacing) for i in inst.instances])
    counts = np.array([len(x) for x in tree.query_ball_point(s.stem, r)])
    on = counts >= MIN_LABEL_POINTS
    if on.mean() < MIN_LABELS_ON_MAP:
        seen = np.array([len(x) for x in cKDTree(s.xy).query_ball_point(s.stem, r)]) >= MIN_LABEL_POINTS
        if seen.mean() >= MIN_LABELS_ON_MAP:  # the map's ground is there, the plants are not
            raise InputError(f"{int((~on).sum())} of {len(on)} labels have under {MIN_LABEL_POINTS} map returns above "
                             f"the ground within {float(np.median(r)):.2f} m (median {float(np.median(counts)):.0f}), "
                             f"though the ground round them is mapped ({point_density(s.xy):.1f} returns per m²): the "
                             "map does not see these plants (too sparse, or from above), so there is nothing to learn "
                             "them from", labels_path)
        raise InputError(f"{int((~on).sum())} of {len(on)} labels have no map points above the ground under them: "
                         "labels in another frame than the map, or of another map?", labels_path)
    if regions:
        area = unary_union([Polygon(np.asarray(g.exterior.coords) - s.origin[:2]) if g.geom_type == "Polygon"
                            else unary_union([Polygon(np.asarray(q.exterior.coords) - s.origin[:2]) for q in g.geoms])
                            for g in regions])
    else:
        corners = np.vstack([i.corners_xy() for i in inst.instances]) - s.origin[:2]
        area, _ = label_area(s.box, corners, p.label_margin)
    grid = Grid.around(s.xy, p.raster.res, pad=2)
    from shapely import contains_xy

    iy, ix = np.mgrid[0:grid.ny, 0:grid.nx]
    cc = grid.centers(iy.ravel(), ix.ravel())
    mask = np.asarray(contains_xy(area, cc[:, 0], cc[:, 1])).reshape(grid.shape)
    return s._replace(labelled=mask, label_grid=grid)


def training_farms(n: int, seed: int, airborne_share: float) -> list[tuple[int, str, str | None]]:
    """(seed, kind, view) of the ``n`` training farms: seed ``seed + i``, the kinds in turn; the
    rounds (one farm of each kind) ``r`` where ``floor((r + 1) * airborne_share)`` steps up are
    airborne, the rest take the generator's own view (None)."""
    from phenocli.synth.variety import FARM_KINDS

    out: list[tuple[int, str, str | None]] = []
    for i in range(n):
        r = i // len(FARM_KINDS)
        air = math.floor((r + 1) * airborne_share + 1e-9) > math.floor(r * airborne_share + 1e-9)
        out.append((seed + i, FARM_KINDS[i % len(FARM_KINDS)], "airborne" if air else None))
    return out


def replay_farms(trained_on: list[dict[str, Any]], n: int, seed: int) -> list[tuple[int, str, str | None]]:
    """(seed, kind, forced view) of ``n`` replay farms: the smallest (fewest points) of each kind
    in turn among the generator farms a model trained on (its ``training.farms`` records; label
    records are left out), else generator farms from ``seed`` with the kinds in turn."""
    from phenocli.synth.variety import FARM_KINDS

    gen = [f for f in trained_on if "seed" in f and "kind" in f]
    if not gen:
        return [(seed + i, FARM_KINDS[i % len(FARM_KINDS)], None) for i in range(n)]
    by_kind: dict[str, list[dict[str, Any]]] = {}
    for f in sorted(gen, key=lambda f: (int(f.get("points", 0)), int(f["seed"]))):
        by_kind.setdefault(str(f["kind"]), []).append(f)
    order = [k for k in FARM_KINDS if k in by_kind] + sorted(set(by_kind) - set(FARM_KINDS))
    out: list[tuple[int, str, str | None]] = []
    depth = 0
    while len(out) < min(n, len(gen)):  # the smallest of each kind, then the next smallest, ...
        out += [(int(by_kind[k][depth]["seed"]), k, by_kind[k][depth].get("view_forced"))
                for k in order if depth < len(by_kind[k])]
        depth += 1
    return out[:n]


def label_peaks(net: Any, s: FarmSample, p: TrainParams, threshold: float,
                device: Any = "cpu") -> tuple[F64, F64, F64]:
    """The network's plants on a labelled map's ``label_grid``, one per plant as
    ``infer.decode`` reads them: (k, 2) box centres (local frame), (k,) smaller box sides and
    (k,) scores (rounded as the instances' scores), best first."""
    from phenocli.perception.learned.data import rasterize
    from phenocli.perception.learned.infer import LearnedParams, _suppress, peaks, predict_rasters

    assert s.label_grid is not None
    g = s.label_grid
    lp = LearnedParams()
    ras = rasterize(s.xy, s.h, s.inten, g, p.raster)
    was = net.training
    net.eval()
    try:
        out = predict_rasters(net, ras, lp.tile, device)
    finally:
        net.train(was)
    iy, ix = peaks(out[0], threshold)
    r = out[1:, iy, ix]
    box = g.centers(iy, ix) + r[0:2].T * g.res
    side = np.minimum(np.exp(r[2]), np.exp(r[3])).astype(np.float64)
    score = out[0, iy, ix].astype(np.float64)
    keep = _suppress(box, side, score, lp.suppress_share)
    return box[keep], side[keep], np.round(score[keep], 4)


def _inside(s: FarmSample, q: F64) -> npt.NDArray[np.bool_]:
    """Which of (n, 2) local points lie in a labelled map's labelled cells."""
    assert s.label_grid is not None and s.labelled is not None
    g = s.label_grid
    if len(q) == 0:
        return np.zeros(0, bool)
    iy, ix = g.index(q)
    on = (q[:, 0] >= g.x0) & (q[:, 0] < g.x0 + g.nx * g.res) & (q[:, 1] >= g.y0) & (q[:, 1] < g.y0 + g.ny * g.res)
    return on & s.labelled[iy, ix]


def spare_unlabelled(net: Any, s: FarmSample, core: Any, radius: float, threshold: float, p: TrainParams,
                     device: Any = "cpu") -> F64:
    """(k, 3) discs (x, y local, radius) round the plants the network sees in the margin of the
    labelled part (outside ``core``, the hull of the labels' boxes, shapely, local frame) with
    no label within ``radius``: to leave out of the labelled part (``leave_out``,
    ``TrainParams.spare_unlabelled``). Each disc is half the plant's smaller box side, at most
    halfway to the nearest label, at least a cell."""
    from scipy.spatial import cKDTree
    from shapely import contains_xy

    assert s.label_grid is not None and s.labelled is not None
    box, side, _ = label_peaks(net, s, p, threshold, device)
    if len(box) == 0 or len(s.box) == 0:
        return np.zeros((0, 3))
    d, _ = cKDTree(s.box).query(box)
    cand = (d > radius) & ~np.asarray(contains_xy(core, box[:, 0], box[:, 1]), bool) & _inside(s, box)
    rad = np.maximum(np.minimum(0.5 * side[cand], 0.5 * d[cand]), s.label_grid.res)
    return np.column_stack([box[cand], rad])


def leave_out(s: FarmSample, discs: F64) -> FarmSample:
    """``s`` with the labelled cells within (k, 3) ``discs`` (x, y local, radius) unlabelled."""
    from scipy.spatial import cKDTree

    assert s.label_grid is not None and s.labelled is not None
    if len(discs) == 0:
        return s
    ly, lx = np.nonzero(s.labelled)
    dist, k = cKDTree(discs[:, :2]).query(s.label_grid.centers(ly, lx))
    off = dist <= discs[k, 2]
    mask = s.labelled.copy()
    mask[ly[off], lx[off]] = False
    return s._replace(labelled=mask)


def calibrate_threshold(net: Any, s: FarmSample, truth_xy: F64, radius: float, p: TrainParams,
                        device: Any = "cpu", prior: float | None = None) -> dict[str, Any] | None:
    """The heatmap score threshold for a model, from its F1 on the labelled part of a labelled map.

    ``s``: the map as ``label_sample`` makes it (``labelled`` cells on ``label_grid``);
    ``truth_xy``: (k, 2) the labelled plants' box centres, local frame (``s.box``: where the
    heatmap peaks); a peak (one per plant, as ``infer.decode`` suppresses them) is a hit within
    ``radius`` of one (one-to-one). Thresholds from ``p.threshold_range`` every
    ``THRESHOLD_STEP``; the best F1's run is the longest run of thresholds within a hair of it.
    ``prior`` (the starting model's threshold; None: ``LearnedParams.DEFAULT_SCORE_THRESHOLD``)
    is kept when its F1 is within ``p.calibration_tie`` labels' worth of the best, else the
    middle of the best run is taken. None when the labelled part holds no plant. Returns
    ``score_threshold``, its ``f1``, ``recall``, ``precision``, ``kept`` (the prior kept), the
    best F1 and its run (``best_f1``, ``best_from``, ``best_to``), the prior and its F1, and the
    counts.
    """
    from phenocli.evaluation.detect import match
    from phenocli.perception.learned.infer import LearnedParams

    assert s.labelled is not None and s.label_grid is not None
    lo, hi = p.threshold_range
    xy, _, score = label_peaks(net, s, p, lo, device)
    truth = truth_xy[_inside(s, truth_xy)]
    if len(truth) == 0:
        return None
    on = _inside(s, xy)
    xy, score = xy[on], score[on]
    ts = np.round(np.arange(lo, hi + THRESHOLD_STEP / 2, THRESHOLD_STEP), 4)

    def figures(t: float) -> tuple[float, float, float, int]:
        d = xy[score >= t]
        tp = len(match(d, truth, radius)) if len(d) else 0
        return 2 * tp / (len(d) + len(truth)), tp / len(truth), tp / max(len(d), 1), len(d)

    rows = [figures(float(t)) for t in ts]  # a few dozen thresholds, each a matching of a few dozen plants
    f1 = np.array([r[0] for r in rows])
    best = np.isclose(f1, f1.max())
    # the longest run of thresholds at the best F1: its middle is the farthest from a change
    edges = np.flatnonzero(np.diff(np.concatenate([[0], best.astype(np.int8), [0]])))
    starts, ends = edges[::2], edges[1::2]
    k = int(np.argmax(ends - starts))
    a, b = int(starts[k]), int(ends[k]) - 1
    mid = (a + b) // 2
    t0 = LearnedParams.DEFAULT_SCORE_THRESHOLD if prior is None else float(prior)
    at_prior = figures(t0)
    kept = at_prior[0] >= f1.max() - p.calibration_tie / len(truth) - 1e-9
    thr, (f, rec, prec, nd) = (t0, at_prior) if kept else (float(ts[mid]), rows[mid])
    return {"score_threshold": round(thr, 4), "f1": round(f, 4), "recall": round(rec, 4),
            "precision": round(prec, 4), "kept": bool(kept), "prior": round(t0, 4),
            "prior_f1": round(at_prior[0], 4), "best_f1": round(float(f1.max()), 4),
            "best_from": float(ts[a]), "best_to": float(ts[b]), "labels": len(truth), "detections": int(nd),
            "radius": round(float(radius), 4)}


# -- the run ----------------------------------------------------------------------------------------
@dataclass
class StepInfo:
    step: int
    total: int | None
    loss: float
    parts: dict[str, float]
    seconds: float


def _cosine(step: int, total: int, lr: float) -> float:
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(step / max(total, 1), 1.0))))


class Trainer:
    """One training run (resumable)."""

    def __init__(self, out: str | Path, params: TrainParams, init: str | None = None,
                 labels: Path | None = None, map_path: Path | None = None, resume: bool = False,
                 rng_seed: int = 0) -> None:
        import torch

        from phenocli.io.detector import read_detector, resolve_model
        from phenocli.perception.learned.infer import _device
        from phenocli.perception.learned.model import BevNet, ModelConfig

        self.out = Path(out)
        self.partial = self.out.with_name(self.out.name + ".partial.pt")
        self.log_path = self.out.with_name(self.out.stem + ".log.jsonl")
        self.device = _device(params.device)
        if params.threads > 0:
            torch.set_num_threads(params.threads)
        if (labels is None) != (map_path is None):
            raise InputError("--labels and --map go together")
        ck = None
        if resume:
            src = self.partial if self.partial.is_file() else self.out if self.out.is_file() else None
            if src is None:
                raise InputError(f"--resume: no {self.partial.name} or {self.out.name} to resume from", self.out.parent)
            ck = read_detector(src, self.device)
            stored = ck["training"]
            params = TrainParams(**{**stored["params"], "steps": params.steps, "minutes": params.minutes,
                                    "device": params.device, "threads": params.threads})
            init = stored.get("init")
            labels = Path(stored["labels"]) if stored.get("labels") else None
            map_path = Path(stored["map"]) if stored.get("map") else None
        self.params = p = params
        self.labels, self.map_path, self.init = labels, map_path, init
        self.fine_tune = labels is not None
        init_ck = read_detector(resolve_model(init), self.device) if init is not None and ck is None else None
        if init_ck is not None:  # the raster settings and network of the model it starts from
            p.raster = RasterParams.from_dict(init_ck["raster"])
            self.cfg = ModelConfig(**init_ck["model"])
        elif ck is not None:
            self.cfg = ModelConfig(**ck["model"])
        else:
            self.cfg = ModelConfig(in_channels=p.raster.channels, width=p.width, levels=p.levels)
        if p.tile % self.cfg.stride:
            raise InputError(f"tile must be a multiple of {self.cfg.stride} for this network")
        self.total = p.steps or (None if p.minutes else (200 if self.fine_tune else 1500))
        self.lr = p.lr / 4 if self.fine_tune else p.lr
        torch.manual_seed(rng_seed)
        self.net = BevNet(self.cfg).to(self.device)
        if init_ck is not None:
            self.net.load_state_dict(init_ck["weights"])
        self.opt = torch.optim.AdamW(self.net.parameters(), lr=self.lr, weight_decay=p.weight_decay)
        self.rng = np.random.default_rng(rng_seed)
        self.step, self.seconds, self.cpu_seconds = 0, 0.0, 0.0
        self.history: list[dict[str, Any]] = []
        self.stop_requested = False
        self.samples: list[tuple[FarmSample, Blocks]] = []
        """The user's labelled map first (fine-tuning: ``n_user`` of them), then the farms."""
        self.n_user = 0
        self.label_radius: float | None = None
        """Fine-tuning: the matching radius of the user's labels (``evaluation.detect.default_radius``)."""
        self.farms: list[dict[str, Any]] = []
        self.calibration: dict[str, Any] | None = None
        # the farms the model it starts from learned: the replay farms are drawn from them
        self.trained_on: list[dict[str, Any]] = list(init_ck["training"].get("farms") or []) if init_ck else []
        self.resumed_replay: list[tuple[int, str, str | None]] | None = None
        self.resumed_spared: list[list[float]] | None = None
        # the threshold of the model it starts from: the calibration keeps it unless the labels disagree
        self.init_threshold: float | None = init_ck.get("score_threshold") if init_ck else None
        if ck is not None:
            self.net.load_state_dict(ck["weights"])
            if "optimizer" in ck:
                self.opt.load_state_dict(ck["optimizer"])
            if "rng" in ck:
                self.rng.bit_generator.state = json.loads(ck["rng"])
            self.step, self.seconds = int(ck["training"]["steps"]), float(ck["training"]["seconds"])
            self.cpu_seconds = float(ck["training"].get("cpu_seconds", 0.0))
            self.history = list(ck.get("history", []))
            # the replay farms of the run resumed, as it recorded them
            self.resumed_replay = [(int(f["seed"]), str(f["kind"]), f.get("view_forced"))
                                   for f in ck["training"]["farms"] if f.get("replay")]
            self.init_threshold = ck["training"].get("init_threshold")
            self.resumed_spared = next((f.get("spared") for f in ck["training"]["farms"] if "labels" in f), None)
            log.info(f"resumed {self.out} at step {self.step} ({self.seconds:.0f} s trained)")

    # -- data --------------------------------------------------------------------------------------
    def load_data(self, callback: Callable[[int, int, dict[str, Any]], None] | None = None) -> None:
        """Synthesise (or read from the cache) the farms, or read the labelled map."""
        p = self.params
        if self.fine_tune:
            assert self.labels is not None and self.map_path is not None
            s = label_sample(self.map_path, self.labels, p)
            inst, regions = read_labels(self.labels)
            from phenocli.evaluation.detect import default_radius

            self.label_radius = default_radius(inst)
            discs = np.zeros((0, 3))
            if self.resumed_spared is not None:  # as the run resumed found them (map frame)
                discs = np.asarray(self.resumed_spared, np.float64).reshape(-1, 3) - np.r_[s.origin[:2], 0.0]
            elif p.spare_unlabelled and not regions:  # with the starting model's eyes
                from phenocli.perception.learned.infer import LearnedParams

                corners = np.vstack([i.corners_xy() for i in inst.instances]) - s.origin[:2]
                core, _ = label_area(s.box, corners, 0.0)
                thr = LearnedParams.DEFAULT_SCORE_THRESHOLD if self.init_threshold is None else self.init_threshold
                discs = spare_unlabelled(self.net, s, core, self.label_radius, thr, p, self.device)
                if len(discs):
                    log.info(f"{len(discs)} plants the starting model sees in the labels' margin, unlabelled, are "
                             "left out of the labelled part (spare_unlabelled)")
            s = leave_out(s, discs)
            self.samples = [(s, Blocks(s.xy))]
            self.n_user = 1
            self.farms = [{"labels": str(self.labels), "map": str(self.map_path), "plants": len(s.stem),
                           "labelled_cells": int(s.labelled.sum()) if s.labelled is not None else None,
                           "spared": np.round(discs + np.r_[s.origin[:2], 0.0], 4).tolist()}]
            farms = (self.resumed_replay if self.resumed_replay is not None
                     else replay_farms(self.trained_on, p.replay_farms, p.seed) if p.replay_share > 0 else [])
        else:
            farms = training_farms(p.farms, p.seed, p.airborne_share)
        cache = Path(p.cache)
        for i, (seed, kind, forced) in enumerate(farms):
            s, meta = synth_farm(seed, kind, cache, p.raster, forced)
            rec: dict[str, Any] = {"seed": seed, "kind": kind, "view": meta["view"], "plants": len(s.stem),
                                   "points": len(s.xy)}
            if forced is not None:  # drawn with --view: another farm than the generator's own draw
                rec["view_forced"] = forced
            if self.fine_tune:
                rec["replay"] = True
            self.farms.append(rec)
            self.samples.append((s, Blocks(s.xy)))
            if callback is not None:
                callback(i + 1, len(farms), rec)
        # validation tiles: fixed, unaugmented, from the farms in turn
        self._val = self._val_tiles()

    def _val_tiles(self) -> list[tuple[Any, Any, Any]]:
        rng = np.random.default_rng(12345)
        off = Augment(enabled=False)
        out = []
        for k in range(VAL_TILES):
            s, b = self.samples[self._val_source(k)]
            out.append(cut_tile(s, self.params.tile, self.params.raster, rng, off, blocks=b))
        return out

    def _val_source(self, k: int) -> int:
        """Validation tile ``k``'s sample: the farms in turn; fine-tuning with replay, the user's
        map for the first half and the replay farms in turn for the rest."""
        n_rep = len(self.samples) - self.n_user
        if self.n_user == 0 or n_rep == 0:
            return k % len(self.samples)
        return k % self.n_user if k < VAL_TILES // 2 else self.n_user + k % n_rep

    def sources(self) -> list[int] | None:
        """Fine-tuning with replay farms: the samples one batch's tiles are cut from (indices
        into ``samples``): ``replay_share`` of the batch (rounded, at least one tile, at most all
        but one) from random replay farms, the rest from the user's labelled map(s). None
        otherwise: each tile's farm is drawn as its turn comes (``batch``)."""
        p = self.params
        n_rep = len(self.samples) - self.n_user
        if self.n_user == 0 or n_rep == 0 or p.batch < 2:
            return None
        k = min(p.batch - 1, max(1, round(p.replay_share * p.batch)))
        user = self.rng.integers(self.n_user, size=p.batch - k)
        rep = self.n_user + self.rng.integers(n_rep, size=k)
        return [int(i) for i in np.concatenate([user, rep])]

    def batch(self, tiles: list[tuple[Any, Any, Any]] | None = None) -> dict[str, Any]:
        import torch

        p = self.params
        src: list[int] = []
        if tiles is None:
            tiles = []
            mixed = self.sources()
            for j in range(p.batch):
                i = mixed[j] if mixed is not None else int(self.rng.integers(len(self.samples)))
                src.append(i)
                s, b = self.samples[i]
                ras, t, valid = cut_tile(s, p.tile, p.raster, self.rng, p.augment, blocks=b)
                if p.augment.enabled and self.rng.random() < INTENSITY_OFF:
                    ras[4] = 0.0  # maps without intensity
                tiles.append((ras, t, valid))
        dev = self.device

        def st(xs: list[Any]) -> Any:
            return torch.from_numpy(np.stack(xs)).to(dev)

        return {"x": st([a for a, _, _ in tiles]), "heat": st([t.heat for _, t, _ in tiles]),
                "reg": st([t.reg for _, t, _ in tiles]), "reg_mask": st([t.reg_mask for _, t, _ in tiles]),
                "stem_mask": st([t.stem_mask for _, t, _ in tiles]), "valid": st([v for _, _, v in tiles]),
                "source": np.asarray(src, np.int64)}

    # -- loop ----------------------------------------------------------------------------------------
    def done(self) -> bool:
        p = self.params
        return ((self.total is not None and self.step >= self.total)
                or (p.minutes is not None and self.seconds >= 60 * p.minutes))

    def train_step(self) -> dict[str, float]:
        import torch

        from phenocli.perception.learned.model import centernet_loss

        b = self.batch()
        total = self.total or max(1, int(self.step * 1.2) + 100)
        for g in self.opt.param_groups:
            g["lr"] = _cosine(self.step, total, self.lr)
        self.net.train()
        if self.fine_tune:  # a few plants of one map: keep the batch-norm statistics of the farms
            for mod in self.net.modules():
                if isinstance(mod, torch.nn.BatchNorm2d):
                    mod.eval()
        out = self.net(b["x"])
        ls = centernet_loss(out, b["heat"], b["reg"], b["reg_mask"], b["stem_mask"], b["valid"])
        self.opt.zero_grad(set_to_none=True)
        ls["loss"].backward()
        self.opt.step()
        self.step += 1
        return {k: float(v.detach()) for k, v in ls.items()}

    def validate(self) -> dict[str, float]:
        """Loss and peak recall / precision on the fixed validation tiles."""
        import torch

        from phenocli.evaluation.detect import match
        from phenocli.perception.learned.infer import peaks
        from phenocli.perception.learned.model import centernet_loss

        tiles = getattr(self, "_val", None) or self._val_tiles()
        b = self.batch(tiles)
        self.net.eval()
        with torch.no_grad():
            out = self.net(b["x"])
            ls = centernet_loss(out, b["heat"], b["reg"], b["reg_mask"], b["stem_mask"], b["valid"])
            prob = torch.sigmoid(out[:, 0]).cpu().numpy()
        tp = n_det = n_true = 0
        res = self.params.raster.res
        for k, (_, t, valid) in enumerate(tiles):
            ty, tx = np.nonzero((t.heat >= 0.999) & (valid > 0))
            iy, ix = peaks(prob[k], 0.35)
            keep = valid[iy, ix] > 0
            iy, ix = iy[keep], ix[keep]
            tp += len(match(np.column_stack([ix, iy]) * res, np.column_stack([tx, ty]) * res, VAL_RADIUS))
            n_det, n_true = n_det + len(iy), n_true + len(ty)
        self.net.train()
        return {"val_loss": float(ls["loss"]), "val_recall": tp / max(n_true, 1), "val_precision": tp / max(n_det, 1)}

    def run(self, callback: Callable[[StepInfo], None] | None = None) -> None:
        p = self.params
        if not self.samples:
            self.load_data()
        while not self.done() and not self.stop_requested:
            t0, c0 = time.perf_counter(), time.process_time()
            parts = self.train_step()
            if not math.isfinite(parts["loss"]):
                raise RunError(f"training diverged at step {self.step} (loss {parts['loss']}); try a lower lr")
            self.seconds += time.perf_counter() - t0
            self.cpu_seconds += time.process_time() - c0
            rec: dict[str, Any] = {"step": self.step, **{k: round(v, 5) for k, v in parts.items()},
                                   "seconds": round(self.seconds, 1), "cpu_seconds": round(self.cpu_seconds, 1)}
            if self.step % p.eval_every == 0:
                rec.update({k: round(v, 4) for k, v in self.validate().items()})
            self.history.append(rec)
            if self.step % p.checkpoint_every == 0:
                self.save(self.partial, with_state=True)
            if callback is not None:
                callback(StepInfo(self.step, self.total, parts["loss"], parts, self.seconds))

    # -- outputs -------------------------------------------------------------------------------------
    def payload(self, with_state: bool) -> dict[str, Any]:
        p = self.params
        d: dict[str, Any] = {
            "model": self.cfg.to_dict(), "raster": asdict(p.raster), "weights": self.net.state_dict(),
            "training": {"params": _plain(asdict(p)), "farms": self.farms, "init": self.init,
                         "labels": str(self.labels) if self.labels else None,
                         "map": str(self.map_path) if self.map_path else None,
                         "steps": self.step, "seconds": round(self.seconds, 1),
                         "cpu_seconds": round(self.cpu_seconds, 1), "device": str(self.device),
                         "init_threshold": self.init_threshold, "calibration": self.calibration},
            "figures": self.history[-1] if self.history else {},
            "history": self.history,
        }
        if self.calibration is not None:  # detect's threshold for this model (LearnedParams.score_threshold)
            d["score_threshold"] = self.calibration["score_threshold"]
        if with_state:
            d["optimizer"] = self.opt.state_dict()
            d["rng"] = json.dumps(self.rng.bit_generator.state)
        return d

    def save(self, path: Path, with_state: bool = False) -> None:
        from phenocli.io.detector import write_detector

        write_detector(path, self.payload(with_state))

    def calibrate(self) -> dict[str, Any] | None:
        """Fine-tuning: the score threshold of the best F1 on the labelled part of the user's map
        (``calibrate_threshold``), kept in ``calibration`` for the checkpoint."""
        if not self.fine_tune or self.n_user == 0:
            return None
        assert self.label_radius is not None
        s = self.samples[0][0]
        self.calibration = calibrate_threshold(self.net, s, s.box, self.label_radius, self.params, self.device,
                                               self.init_threshold)
        if self.calibration is None:
            log.warning("no labelled plant in the labelled part of the map: score_threshold not calibrated")
        else:
            c = self.calibration
            how = "the starting model's kept" if c["kept"] else f"moved from {c['prior']:g}"
            log.info(f"score_threshold {c['score_threshold']:.2f} calibrated on {c['labels']} labels ({how}): "
                     f"F1 {c['f1']:.3f} (recall {c['recall']:.3f}, precision {c['precision']:.3f}; best F1 "
                     f"{c['best_f1']:.3f} from {c['best_from']:.2f} to {c['best_to']:.2f})")
        return self.calibration

    def write_outputs(self) -> dict[str, Any]:
        """The final model (no optimiser state: small enough to ship), the log; the resume file
        goes. Fine-tuning: the calibrated score threshold goes in too (``calibrate``)."""
        from phenocli.io.atomic import write_text

        if not self.history or "val_recall" not in self.history[-1]:
            self.history.append({"step": self.step, **{k: round(v, 4) for k, v in self.validate().items()},
                                 "seconds": round(self.seconds, 1)})
        if self.fine_tune and self.params.calibrate:
            self.calibrate()
        self.save(self.out)
        write_text(self.log_path, "".join(json.dumps(r) + "\n" for r in self.history))
        self.partial.unlink(missing_ok=True)
        return self.history[-1]


INTENSITY_OFF = 0.3
"""Share of training tiles whose intensity channel is blanked: the model must work on maps
without intensity too."""


def _plain(d: Any) -> Any:
    """Tuples as lists (the checkpoint holds plain containers only)."""
    if isinstance(d, dict):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_plain(v) for v in d]
    return d
