"""Detection with the learned BEV network: the map's points in, an ``InstanceSet`` out (the same
``instances.json`` as the classical path, each instance with the network's score).

1. Local origin and ground as the classical path (``data.heights``).
2. The rasters of the whole map (``data.rasterize``), run through the network in tiles of
   ``LearnedParams.tile`` cells, each with ``ModelConfig.margin`` cells of context on every
   side that are cut off again: the core of a tile sees everything its receptive field
   reaches, so the stitched output is that of one pass over the whole map, for any map size.
3. Centres: the heatmap's local maxima (3 x 3) above ``score_threshold``, one per plant
   (``suppress_share``); per centre the box
   size, yaw, height and stem offset read at its cell; the instance's centre is the stem, on
   the ground.

``fuse`` joins a learned and a classical result (``--method fused``), each confirming the
other: learned centres placed on the classical stem (and box) that confirms them; learned centres
without a stem only when the network is sure (``alone_score``); classical plants the network
scored under its threshold where the heatmap there is at least ``confirm_score``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.instances import Instance, InstanceSet
from phenocli.log import get_logger
from phenocli.perception.bev import Grid
from phenocli.perception.learned.data import RasterParams, heights, normalised_intensity, rasterize

__all__ = ["METHODS", "LearnedDetection", "LearnedParams", "LoadedModel", "detect_learned", "detect_method", "fuse",
           "load_model", "predict_rasters"]

METHODS = ("classical", "learned", "fused")
"""``pheno detect --method``: the classical path (``DetectParams.mode``), the network, or both."""

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
log = get_logger("learned")


@dataclass
class LearnedParams:
    """Settings of the learned detector (the ``[detect.learned]`` table of ``--config``)."""

    model: str = "default"
    """Model file (``pheno train-detector``), or ``default``: the shipped model."""
    DEFAULT_SCORE_THRESHOLD: ClassVar[float] = 0.35
    """``score_threshold`` for a model whose checkpoint stores none (the shipped model)."""
    score_threshold: float | None = None
    """A heatmap peak at least this high is a plant. None (not set): the model's own, the
    threshold that fine-tuning calibrated on the user's labels and stored in its checkpoint,
    else ``DEFAULT_SCORE_THRESHOLD`` (0.35); a value set here wins over the model's."""
    suppress_share: float = 0.5
    """A peak nearer a better one than this share of the better one's smaller box side is the
    same plant (0: every 3 x 3 local maximum is a plant)."""
    tile: int = 512
    """Cells per side of a tile's core (rounded up to the network's stride); each tile adds the
    model's margin of context on every side, so larger tiles waste less."""
    device: str = "auto"
    """cpu, cuda, cuda:N or auto."""
    threads: int = 1
    """CPU threads for torch (the machine is shared; 0: torch's default)."""
    confirm_score: float = 0.3
    """fused: a classical plant that the network gives at least this score is kept (just under the
    network's own peak threshold: it nearly saw a plant there). 0.1 kept crates, boulders and posts
    that the stem path took for plants: farm matrix ground farms passing 6 -> 9 of 20, and 2 -> 3 of
    9 on other unseen farms (bench_learned's seeds 9001-9009), mean precision 0.75 -> 0.79."""
    confirm_score_crown: float = 0.2
    """fused: the same for a classical plant found by its crown alone (no stem seen: a bush whose
    foliage hides its stem, a tree seen from above). What the stem path mistakes for plants (crates,
    boulders, posts, bench legs, platform edges) are columns, found as stems; a crown-seeded plant
    is already a blob of foliage, so less of the network's word is needed. On the farm matrix's
    ground farms, classical plants at a heat of 0.2-0.3 that no learned centre confirms: 18 true
    and 0 false found by the crown, 26 true and 11 false found by a stem."""
    alone_score: float = 0.6
    """fused: a learned plant no classical stem confirms is kept from this score up."""
    fuse_radius: float = 0.5
    """fused: a classical stem confirms a learned centre within this share of the learned
    box's smaller side (m per m), at most ``max_fuse_distance``."""
    max_fuse_distance: float = 1.0
    """fused: the farthest a confirming stem may be from the learned centre (m)."""
    min_agreement: float = 0.5
    """fused: where the network confirms fewer than this share of the classical plants (a learned
    centre on them or a heatmap of ``confirm_score`` under them), and the classical stems confirm
    fewer than this share of its own plants, it does not know this kind of map (tall trees seen
    from above: it finds none, or others than the crowns) and the classical plants are kept as they
    are, with a warning. 0: always fuse. Both ways: where the classical path is the one astray (a
    greenhouse's bench legs, walls and crates taken for plants, bench_learned's farm 9008: 53
    classical plants, P 0.44), the network confirms few of its plants but its own plants are the
    classical stems' (28 of 49); on the real forests (MixedConifer, the spanner clips) the stems
    confirm 0-15 % of the network's."""

    def __post_init__(self) -> None:
        thr = self.DEFAULT_SCORE_THRESHOLD if self.score_threshold is None else self.score_threshold
        if (not isinstance(thr, (int, float)) or not 0 < thr < 1 or not 0 <= self.confirm_score < 1
                or not 0 < self.alone_score <= 1):
            raise InputError("score_threshold must be in (0, 1), confirm_score in [0, 1), alone_score in (0, 1]")
        if not 0 <= self.confirm_score_crown < 1:
            raise InputError(f"confirm_score_crown must be in [0, 1), got {self.confirm_score_crown}")
        if self.tile < 16:
            raise InputError(f"tile must be at least 16 cells, got {self.tile}")
        if self.suppress_share < 0:
            raise InputError(f"suppress_share must be >= 0, got {self.suppress_share}")
        if not 0 <= self.min_agreement <= 1:
            raise InputError(f"min_agreement must be in [0, 1], got {self.min_agreement}")
        if self.threads < 0 or not self.fuse_radius > 0 or not self.max_fuse_distance > 0:
            raise InputError("threads must be >= 0, fuse_radius and max_fuse_distance positive")

    def threshold_for(self, model: LoadedModel) -> float:
        """The score threshold in force with ``model``: ``score_threshold`` when set, else the
        model's calibrated one, else ``DEFAULT_SCORE_THRESHOLD``."""
        if self.score_threshold is not None:
            return float(self.score_threshold)
        own = model.meta.get("score_threshold")
        if own is None:
            return self.DEFAULT_SCORE_THRESHOLD
        if not 0 < float(own) < 1:
            raise InputError(f"the model's score_threshold {own!r} is not in (0, 1)", model.path)
        return float(own)


class LoadedModel(NamedTuple):
    net: Any
    raster: RasterParams
    path: Path
    checksum: str
    device: Any
    meta: dict[str, Any]


def _device(name: str) -> Any:
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("device cuda asked for but torch sees no CUDA device")
    return torch.device(name)


def load_model(name: str | Path, device: str = "auto") -> LoadedModel:
    """The network of a model file (``default``: the shipped one), ready for inference."""
    from phenocli.io.detector import checksum, read_detector, resolve_model
    from phenocli.perception.learned.model import BevNet, ModelConfig

    path = resolve_model(name)
    dev = _device(device)
    ck = read_detector(path)
    try:
        cfg = ModelConfig(**ck["model"])
        raster = RasterParams.from_dict(ck["raster"])
        net = BevNet(cfg)
        net.load_state_dict(ck["weights"])
    except (TypeError, RuntimeError, KeyError) as exc:
        raise InputError(f"detector model does not fit this phenocli's network ({str(exc)[:120]})", path) from exc
    net.to(dev).eval()
    meta = {k: ck.get(k) for k in ("training", "figures", "score_threshold")}
    return LoadedModel(net, raster, path, checksum(path), dev, meta)


def predict_rasters(net: Any, ras: F32, tile: int, device: Any = "cpu") -> F32:
    """(1 + N_REG, ny, nx) network output for (C, ny, nx) rasters, in tiles of ``tile`` cells
    (rounded up to the stride) with the model's margin of context; the heatmap as a
    probability (sigmoid)."""
    import torch

    cfg = net.cfg
    s, m = cfg.stride, cfg.margin
    t = max(s, math.ceil(tile / s) * s)
    _, ny, nx = ras.shape
    ty, tx = math.ceil(ny / t), math.ceil(nx / t)
    pad = np.zeros((ras.shape[0], ty * t + 2 * m, tx * t + 2 * m), np.float32)
    pad[:, m:m + ny, m:m + nx] = ras
    out = np.zeros((net.out_channels, ty * t, tx * t), np.float32)
    with torch.no_grad():
        for a in range(ty):
            for b in range(tx):
                x = torch.from_numpy(pad[None, :, a * t:a * t + t + 2 * m, b * t:b * t + t + 2 * m]).to(device)
                y = net(x)[0, :, m:m + t, m:m + t]
                out[:, a * t:(a + 1) * t, b * t:(b + 1) * t] = y.float().cpu().numpy()
    out = out[:, :ny, :nx]
    out[0] = 1.0 / (1.0 + np.exp(-out[0]))
    return out


def peaks(heat: F32, threshold: float) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """(iy, ix) of the heatmap's 3 x 3 local maxima at or above ``threshold``."""
    from scipy import ndimage as ndi

    top = (heat == ndi.maximum_filter(heat, size=3, mode="constant")) & (heat >= threshold)
    # a plateau (equal neighbours) is one peak: its first cell
    lab, n = ndi.label(top)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    first = ndi.minimum_position(np.arange(heat.size).reshape(heat.shape), lab, np.arange(1, n + 1))
    iy, ix = np.array(first, np.int64).reshape(-1, 2).T
    return iy, ix


@dataclass
class LearnedDetection:
    instances: InstanceSet
    origin: F64
    grid: Grid
    """The rasters' grid (local frame)."""
    output: F32
    """(1 + N_REG, ny, nx) the network's output on ``grid`` (heatmap as probability)."""
    terrain: Any
    stats: dict[str, Any]


def _suppress(box: F64, side: F64, score: F64, share: float) -> npt.NDArray[np.int64]:
    """Indices of the peaks kept, best first: a peak nearer a better kept one than ``share``
    of that one's smaller box side is the same plant (two peaks on one broad crown)."""
    order = np.argsort(-score, kind="stable")
    if share <= 0 or len(order) < 2:
        return order
    from scipy.spatial import cKDTree

    tree = cKDTree(box)
    gone = np.zeros(len(box), bool)
    keep = []
    for j in order:  # over the peaks (a few hundred), not over cells
        if gone[j]:
            continue
        keep.append(j)
        gone[tree.query_ball_point(box[j], share * side[j])] = True
    return np.asarray(keep, np.int64)


def decode(out: F32, grid: Grid, terrain: Any, origin: F64, threshold: float,
           suppress: float = 0.0) -> list[Instance]:
    """Instances (map frame) at the heatmap's peaks (``suppress``: see ``_suppress``)."""
    iy, ix = peaks(out[0], threshold)
    r = out[1:, iy, ix]
    c = grid.centers(iy, ix)
    box = c + r[0:2].T * grid.res
    stem = box + r[7:9].T
    sx, sy, hgt = np.exp(r[2]), np.exp(r[3]), np.exp(r[6])
    yaw = 0.5 * np.arctan2(r[4], r[5])
    z = terrain.height(stem) if len(stem) else np.zeros(0)
    score = out[0, iy, ix]
    order = _suppress(box, np.minimum(sx, sy), score, suppress)
    inst = []
    for k, j in enumerate(order):
        inst.append(Instance(id=k, center=(float(stem[j, 0] + origin[0]), float(stem[j, 1] + origin[1]),
                                           float(z[j] + origin[2])),
                             size=(float(sx[j]), float(sy[j]), float(hgt[j])), yaw=float(yaw[j]),
                             height=float(hgt[j]), score=round(float(score[j]), 4)))
    return inst


def detect_learned(xyz_map: F64, params: LearnedParams | None = None, intensity: npt.ArrayLike | None = None,
                   model: LoadedModel | None = None, ground: Any = None) -> LearnedDetection:
    """Detect plants in a map with the learned network.

    xyz_map : (n, 3) float64, map frame; intensity : (n,) or None; ground: the map's
    ``detection_ground`` (default CSF settings, the model's terrain resolution) when the caller
    has it already.
    """
    import torch

    p = params or LearnedParams()
    stats: dict[str, Any] = {"points": len(xyz_map), "seconds": {}}
    t0 = time.perf_counter()
    if p.threads > 0:
        torch.set_num_threads(p.threads)
    lm = model or load_model(p.model, p.device)
    rp = lm.raster
    xyz, h, g, origin = heights(np.asarray(xyz_map, np.float64), rp, ground)
    t1 = time.perf_counter()
    stats["seconds"]["ground"] = round(t1 - t0, 3)
    grid = Grid.around(xyz[:, :2], rp.res, pad=2)
    ras = rasterize(xyz[:, :2], h, normalised_intensity(intensity, len(xyz)), grid, rp)
    out = predict_rasters(lm.net, ras, p.tile, lm.device)
    t2 = time.perf_counter()
    stats["seconds"]["network"] = round(t2 - t1, 3)
    thr = p.threshold_for(lm)
    inst = decode(out, grid, g.terrain, origin, thr, p.suppress_share)
    stats["instances"] = len(inst)
    stats["grid"] = [grid.ny, grid.nx]
    meta = {"origin": [float(v) for v in origin], "ground": g.kind, "model": lm.path.name,
            "model_sha256": lm.checksum, "score_threshold": thr}
    if not inst:
        log.warning(f"the learned detector found no plant: heatmap peak {float(out[0].max()):.2f} under the "
                    f"threshold {thr:g} (score_threshold in [detect.learned] of --config); the "
                    "shipped model knows synthetic farms of small plants only: try --method classical")
    return LearnedDetection(InstanceSet(inst, "map", meta, detector="learned"), origin, grid, out, g.terrain, stats)


FUSE_MIN_PLANTS = 5
"""The agreement test of ``fuse`` needs this many classical plants to say anything."""


def _same_as_kept(c: Instance, kept: list[Instance], share: float) -> bool:
    """A left-over classical plant nearer a kept plant than ``share`` of the larger of their
    smaller box sides is a piece of that plant (a bush split into several 'stems'), not another."""
    if not kept or share <= 0:
        return False
    xy = np.array([k.center[:2] for k in kept], dtype=float)
    side = np.array([min(k.size[0], k.size[1]) for k in kept], dtype=float)
    d = np.hypot(*(xy - np.asarray(c.center[:2], dtype=float)).T)
    return bool(np.any(d < share * np.maximum(side, min(c.size[0], c.size[1]))))


CROWN_LEARNED_SHARE = 0.5
"""fused: a confirmed classical plant found by its crown alone (no stem seen: a bush hiding its
stem, a tree seen from above) moves this share of the way to the network's centre. Both are then
estimates of the stem from the crown, made differently, and their mean is nearer than either:
on the 30 farms of the matrix (M17), fused positions with the classical crown centre / the mean /
the network's, in m: nursery 3 0.078 / 0.058 / 0.047, airborne orchard 0 0.083 / 0.063 / 0.070,
vineyard 26 0.086 / 0.060 / 0.056, nursery 27 0.165 / 0.128 / 0.095, forest 10 0.102 / 0.106 /
0.141, forest 28 0.096 / 0.102 / 0.134 (the network's tall trees are its weakest); fused passes
18 / 19 / 19 of 30, the mean never far from the better of the two. Where a stem is seen its
position stands (0.002-0.02 m on the ground farms)."""

KEEP_TRUNKS = True
"""fused: a classical plant left over whose stem is a fitted trunk ring stays, under any heat."""


def fuse(learned: LearnedDetection, classical: InstanceSet, p: LearnedParams | None = None) -> InstanceSet:
    """Learned centres confirmed by classical stems (``--method fused``).

    Each learned plant takes the position, ground and box of the nearest classical stem within
    ``fuse_radius`` times its box's smaller side (one stem per plant, the pairs of least total
    distance; for a classical plant found by its crown alone, the position moves
    ``CROWN_LEARNED_SHARE`` of the way to the network's centre); a learned plant no stem
    confirms stays when its score reaches ``alone_score``; a classical plant left over stays
    where the heatmap under it reaches ``confirm_score`` (``confirm_score_crown`` for one found
    by its crown alone: the network saw a plant there, under its threshold) unless it lies
    within a kept plant (``suppress_share``, as between two peaks: a piece of that plant).
    """
    from phenocli.evaluation.detect import match

    p = p or LearnedParams()
    li, ci = learned.instances.instances, classical.instances
    lc = learned.instances.centers()[:, :2]
    cc = classical.centers()[:, :2]
    pairs = match(lc, cc, p.max_fuse_distance) if len(lc) and len(cc) else []
    lim = np.array([min(p.max_fuse_distance, p.fuse_radius * min(i.size[0], i.size[1])) for i in li])
    out: list[Instance] = []
    used_c: set[int] = set()
    by_l = {i: (j, d) for i, j, d in pairs if d <= lim[i]}
    for k, inst in enumerate(li):
        if k in by_l:
            j = by_l[k][0]
            used_c.add(j)
            c = ci[j]  # the classical plant's stem and box (measured from its points), the network's score
            centre = c.center
            if not c.extra.get("stem_visible", True):
                w = CROWN_LEARNED_SHARE
                mid = [float((1 - w) * a + w * b) for a, b in zip(c.center, inst.center, strict=True)]
                centre = (mid[0], mid[1], mid[2])
            out.append(Instance(len(out), centre, c.size, c.yaw, c.height, inst.score, {"confirmed": True}))
        elif inst.score >= p.alone_score:
            out.append(Instance(len(out), inst.center, inst.size, inst.yaw, inst.height, inst.score,
                                {"confirmed": False}))
    rest = [j for j in range(len(ci)) if j not in used_c]
    if rest:
        g = learned.grid
        xy = cc[rest] - learned.origin[:2]
        iy, ix = g.index(xy)
        inside = ((xy[:, 0] >= g.x0) & (xy[:, 0] < g.x0 + g.nx * g.res)
                  & (xy[:, 1] >= g.y0) & (xy[:, 1] < g.y0 + g.ny * g.res))
        from scipy import ndimage as ndi

        local = ndi.maximum_filter(learned.output[0], size=3)[iy, ix]
        seen_rest = int(np.sum(inside & (local >= p.confirm_score)))
        share = (len(used_c) + seen_rest) / len(ci)
        back = len(by_l) / len(li) if li else 0.0  # the network's plants that classical stems confirm
        if len(ci) >= FUSE_MIN_PLANTS and share < p.min_agreement and back < p.min_agreement:
            log.warning(f"fused: the network confirms {100 * share:.0f} % of the {len(ci)} classical plants and "
                        f"the classical stems {100 * back:.0f} % of its {len(li)} (both under min_agreement "
                        f"{p.min_agreement:g}): it does not know this kind of map, so the classical plants are kept "
                        "as they are")
            return InstanceSet(list(ci), "map", {**classical.meta, "fused": "classical kept",
                                                 "network_agreement": round(share, 3),
                                                 "classical_agreement": round(back, 3)}, detector="fused")
        for j, sc, ok in zip(rest, local, inside, strict=True):
            need = p.confirm_score if ci[j].extra.get("stem_visible", True) else p.confirm_score_crown
            # a trunk's ring fitted (thin, hollow, upright through the stem band) is a tree's own
            # word, whatever the network makes of its crown (tall trees it never learned)
            trunk = KEEP_TRUNKS and ci[j].extra.get("stem_diameter") is not None
            if ok and (sc >= need or trunk) and not _same_as_kept(ci[j], out, p.suppress_share):
                c = ci[j]
                out.append(Instance(len(out), c.center, c.size, c.yaw, c.height, round(float(sc), 4),
                                    {"confirmed": True}))
    meta = {**learned.instances.meta, "classical": classical.detector}
    return InstanceSet(out, "map", meta, detector="fused")


def detect_method(xyz_map: F64, method: str, params: Any = None, learned: LearnedParams | None = None,
                  intensity: npt.ArrayLike | None = None) -> Any:
    """``detect``'s ``Detection`` by ``method``: ``classical`` (``perception.detect.detect`` with
    ``params``, a ``DetectParams``), ``learned`` or ``fused`` (both, ``fuse``)."""
    from dataclasses import replace

    from phenocli.perception.detect import Detection, DetectParams, detect

    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    p = params or DetectParams()
    if method == "classical":
        return detect(xyz_map, replace(p, method="classical") if hasattr(p, "method") else p, intensity=intensity)
    lp = learned or LearnedParams()
    lm = load_model(lp.model, lp.device)
    if method == "learned":
        le = detect_learned(xyz_map, lp, intensity, model=lm)
        inst, stats = le.instances, dict(le.stats)
    else:
        shared = None
        if p.csf == DetectParams().csf and p.terrain_resolution == lm.raster.terrain_resolution:
            from phenocli.perception.ground import detection_ground, to_local

            xyz, origin = to_local(np.asarray(xyz_map, np.float64))  # one ground for both paths
            shared = detection_ground(xyz, float(origin[2]), p.csf, p.terrain_resolution)
        # the two paths side by side: torch's network runs outside the GIL while the classical
        # path's numpy/scipy work runs here, so on two cores fused takes about the longer of the two
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=1) as pool:
            job = pool.submit(detect_learned, xyz_map, lp, intensity, lm, shared)
            cl = detect(xyz_map, replace(p, method="classical") if hasattr(p, "method") else p, intensity=intensity,
                        ground=shared)
            le = job.result()
        inst, stats = fuse(le, cl.instances, lp), dict(le.stats)
        stats["classical"] = cl.stats
        stats["confirmed"] = sum(bool(i.extra.get("confirmed")) for i in inst.instances)
    stats["mode"] = method
    stats["instances"] = len(inst.instances)
    labels = np.zeros(le.grid.shape, np.int32)
    return Detection(inst, le.origin, le.terrain, le.grid, labels, stats, None)
