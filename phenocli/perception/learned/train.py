"""Training the learned detector (``pheno train-detector``): on farms drawn from the varied
generator, or fine-tuning on a user's labels of their own map.

Farms: ``farms`` farms, farm ``i`` drawn by ``pheno synth --vary --seed (seed + i) --kind K``
with the kinds taken in turn (``FARM_KINDS``), mapped, reduced to rasters' inputs and cached
(``data.synth_farm``). Each step cuts ``batch`` random tiles from random farms with the BEV
augmentations (``data.Augment``). Labels: the user's corrected instances (``instances.json``
or its GeoJSON edited in a GIS: boxes moved, added, deleted) over their map; only the labelled
part of the map counts: the polygons marked ``"labelled": true`` in the GeoJSON, else the hull
of the labels grown by ``label_margin``. Elsewhere nothing is taken as background.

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

__all__ = ["StepInfo", "TrainParams", "Trainer", "label_sample", "read_labels"]

read_labels = read_instance_labels  # the io module is the one reader of label files

log = get_logger("train-detector")
F64 = npt.NDArray[np.float64]

MIN_LABEL_POINTS = 5
"""A label box with fewer map points than this above the ground has nothing of the map under it."""
MIN_LABELS_ON_MAP = 0.5
"""At least this share of the labels must have map points under them, else the labels are
taken to be in another frame than the map."""
VAL_TILES = 8
"""Validation tiles (no augmentation) cut once from the training data."""
VAL_RADIUS = 0.3
"""A validation peak within this of a true centre is a hit (m)."""


@dataclass
class TrainParams:
    """Settings of ``pheno train-detector`` (the ``[train-detector]`` table of ``--config``)."""

    farms: int = 24
    """Generator farms to train on (kinds in turn)."""
    seed: int = 1
    """Generator seed of the first farm; farm i is seed + i."""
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
    label_margin: float = 1.0
    """The labelled part of a map: the hull of the labels grown by this (m), unless the GeoJSON
    marks polygons ``"labelled": true``."""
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
        if self.tile < 32 or self.tile % 2 ** self.levels:
            raise InputError(f"tile must be >= 32 and a multiple of 2^levels, got {self.tile}")
        if not self.lr > 0 or self.weight_decay < 0 or self.label_margin < 0 or self.threads < 0:
            raise InputError("lr must be positive; weight_decay, label_margin and threads >= 0")
        if isinstance(self.raster, dict):
            self.raster = RasterParams(**self.raster)
        if isinstance(self.augment, dict):
            self.augment = Augment(**self.augment)


# -- labels ---------------------------------------------------------------------------------------
def label_sample(map_path: Path, labels_path: Path, p: TrainParams) -> FarmSample:
    """The user's map with their labels as a ``FarmSample`` whose ``labelled`` cells are the
    labelled part of the map."""
    from shapely.geometry import MultiPoint, Polygon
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

    veg = s.h > p.raster.ground_band
    tree = cKDTree(s.xy[veg])
    r = np.array([max(0.1, 0.5 * min(i.size[0], i.size[1])) for i in inst.instances])
    counts = np.array([len(x) for x in tree.query_ball_point(s.stem, r)])
    on = counts >= MIN_LABEL_POINTS
    if on.mean() < MIN_LABELS_ON_MAP:
        raise InputError(f"{int((~on).sum())} of {len(on)} labels have no map points above the ground under them: "
                         "labels in another frame than the map, or of another map?", labels_path)
    if regions:
        area = unary_union([Polygon(np.asarray(g.exterior.coords) - s.origin[:2]) if g.geom_type == "Polygon"
                            else unary_union([Polygon(np.asarray(q.exterior.coords) - s.origin[:2]) for q in g.geoms])
                            for g in regions])
    else:
        corners = np.vstack([i.corners_xy() for i in inst.instances]) - s.origin[:2]
        area = MultiPoint([tuple(q) for q in corners]).convex_hull.buffer(p.label_margin)
    grid = Grid.around(s.xy, p.raster.res, pad=2)
    from shapely import contains_xy

    iy, ix = np.mgrid[0:grid.ny, 0:grid.nx]
    cc = grid.centers(iy.ravel(), ix.ravel())
    mask = np.asarray(contains_xy(area, cc[:, 0], cc[:, 1])).reshape(grid.shape)
    return s._replace(labelled=mask, label_grid=grid)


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
        self.farms: list[dict[str, Any]] = []
        if ck is not None:
            self.net.load_state_dict(ck["weights"])
            if "optimizer" in ck:
                self.opt.load_state_dict(ck["optimizer"])
            if "rng" in ck:
                self.rng.bit_generator.state = json.loads(ck["rng"])
            self.step, self.seconds = int(ck["training"]["steps"]), float(ck["training"]["seconds"])
            self.cpu_seconds = float(ck["training"].get("cpu_seconds", 0.0))
            self.history = list(ck.get("history", []))
            log.info(f"resumed {self.out} at step {self.step} ({self.seconds:.0f} s trained)")

    # -- data --------------------------------------------------------------------------------------
    def load_data(self, callback: Callable[[int, int, dict[str, Any]], None] | None = None) -> None:
        """Synthesise (or read from the cache) the farms, or read the labelled map."""
        from phenocli.synth.variety import FARM_KINDS

        p = self.params
        if self.fine_tune:
            assert self.labels is not None and self.map_path is not None
            s = label_sample(self.map_path, self.labels, p)
            self.samples = [(s, Blocks(s.xy))]
            self.farms = [{"labels": str(self.labels), "map": str(self.map_path), "plants": len(s.stem),
                           "labelled_cells": int(s.labelled.sum()) if s.labelled is not None else None}]
            return
        cache = Path(p.cache)
        for i in range(p.farms):
            seed, kind = p.seed + i, FARM_KINDS[i % len(FARM_KINDS)]
            s, meta = synth_farm(seed, kind, cache, p.raster)
            rec = {"seed": seed, "kind": kind, "view": meta["view"], "plants": len(s.stem), "points": len(s.xy)}
            self.farms.append(rec)
            self.samples.append((s, Blocks(s.xy)))
            if callback is not None:
                callback(i + 1, p.farms, rec)
        # validation tiles: fixed, unaugmented, from the farms in turn
        self._val = self._val_tiles()

    def _val_tiles(self) -> list[tuple[Any, Any, Any]]:
        rng = np.random.default_rng(12345)
        off = Augment(enabled=False)
        out = []
        for k in range(VAL_TILES):
            s, b = self.samples[k % len(self.samples)]
            out.append(cut_tile(s, self.params.tile, self.params.raster, rng, off, blocks=b))
        return out

    def batch(self, tiles: list[tuple[Any, Any, Any]] | None = None) -> dict[str, Any]:
        import torch

        p = self.params
        if tiles is None:
            tiles = []
            for _ in range(p.batch):
                s, b = self.samples[int(self.rng.integers(len(self.samples)))]
                ras, t, valid = cut_tile(s, p.tile, p.raster, self.rng, p.augment, blocks=b)
                if p.augment.enabled and self.rng.random() < INTENSITY_OFF:
                    ras[4] = 0.0  # maps without intensity
                tiles.append((ras, t, valid))
        dev = self.device

        def st(xs: list[Any]) -> Any:
            return torch.from_numpy(np.stack(xs)).to(dev)

        return {"x": st([a for a, _, _ in tiles]), "heat": st([t.heat for _, t, _ in tiles]),
                "reg": st([t.reg for _, t, _ in tiles]), "reg_mask": st([t.reg_mask for _, t, _ in tiles]),
                "stem_mask": st([t.stem_mask for _, t, _ in tiles]), "valid": st([v for _, _, v in tiles])}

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
                         "cpu_seconds": round(self.cpu_seconds, 1), "device": str(self.device)},
            "figures": self.history[-1] if self.history else {},
            "history": self.history,
        }
        if with_state:
            d["optimizer"] = self.opt.state_dict()
            d["rng"] = json.dumps(self.rng.bit_generator.state)
        return d

    def save(self, path: Path, with_state: bool = False) -> None:
        from phenocli.io.detector import write_detector

        write_detector(path, self.payload(with_state))

    def write_outputs(self) -> dict[str, Any]:
        """The final model (no optimiser state: small enough to ship), the log; the resume file goes."""
        from phenocli.io.atomic import write_text

        if not self.history or "val_recall" not in self.history[-1]:
            self.history.append({"step": self.step, **{k: round(v, 4) for k, v in self.validate().items()},
                                 "seconds": round(self.seconds, 1)})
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
