"""Benchmark: the learned detector against the classical one, and both fused.

- Farms training never saw: ``pheno synth --vary`` farms of seeds from ``--first-seed`` (9001;
  the shipped model trained on seeds 1-72), ``--per-kind`` of each kind, mapped as ``pheno map``
  maps them (cached under ``--work``). Per farm: recall, precision, mean position and box size
  error of classical (``pheno detect``, mode auto), learned and fused; per kind the means and
  the pass rate (recall and precision at least 0.97).
- The sample scenes (``sample_data/orchard``, ``greenhouse``).
- Real data (``../shared/data/pointclouds``): ``lidr/MixedConifer.laz`` against its ``treeID``
  tree tops (trees of 10 m or more, matched within 2 m, as bench_canopy), the ``spanner`` clips
  (ALS/UAS/MLS: the count and how the sensors agree), ``treels/pine_plot.laz`` (the count).
  The shipped model learned synthetic farms of small plants (at most 9 m forest trees, mostly
  0.3-3.5 m); real forests are another world, and the table says so as it finds it.

    .venv/bin/python bench/bench_learned.py [--model default] [--per-kind 2] [--png DIR] [--no-real]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PASS = 0.97
"""A farm passes when recall and precision are both at least this (issue 16's goal)."""
MIN_TREE = 10.0
RADIUS_TRUTH = 2.0
RADIUS_SENSORS = 1.5
PATCH_MARGIN = 1.0
"""--fine-tune: the labelled patch is the hull of the 10 plants' boxes grown by this (m)."""


def _farm(seed: int, kind: str, work: Path, view: str | None = None) -> tuple[Path, Path]:
    """(map.ply, truth folder) of a --vary farm, synthesised and mapped once."""
    from phenocli.io.pointcloud import write_cloud
    from phenocli.mapping import map_from_bag
    from phenocli.synth import synthesize
    from phenocli.synth.variety import draw_farm, farm_record, sensor_models

    d = work / (f"farm_{seed}_{kind}" + (f"_{view}" if view else ""))
    m = d / "map.ply"
    spec = draw_farm(seed, kind, view)  # type: ignore[arg-type]
    truth = d / "truth" / "truth.json"
    if m.is_file() and truth.is_file():
        def choices(rec: dict[str, Any]) -> dict[str, Any]:
            return {k: v for k, v in rec.items() if k != "key_features"}

        if choices(json.loads(truth.read_text()).get("farm", {})) == choices(json.loads(json.dumps(farm_record(spec)))):
            return m, d
        # a farm cached by an older generator (another drift, layout, ...) is not this seed's farm now
        print(f"farm {seed} {kind}: the generator draws it differently now; synthesising it again", file=sys.stderr)
        shutil.rmtree(d)
    lidar, drive = sensor_models(spec)
    res = synthesize(d, spec.scene_params(), seed, lidar, drive, "rosbag1", None)
    if res.map_file is None:
        assert res.survey_bag is not None
        cloud, _ = map_from_bag(res.survey_bag)
        write_cloud(m, cloud)
        res.survey_bag.unlink()
    return m, d


def _sample_map(scene: str, work: Path) -> tuple[Path, Path]:
    from phenocli.io.pointcloud import write_cloud
    from phenocli.mapping import map_from_bag

    m = work / f"sample_{scene}.ply"
    if not m.is_file():
        cloud, _ = map_from_bag(ROOT / "sample_data" / scene / "survey.bag")
        write_cloud(m, cloud)
    return m, ROOT / "sample_data" / scene


def _three(xyz: np.ndarray, inten: Any, model: Any, png: Path | None = None) -> dict[str, Any]:
    """Classical, learned and fused instances of a map, with seconds."""
    from phenocli.perception.detect import detect
    from phenocli.perception.learned.infer import LearnedParams, detect_learned, fuse

    t = time.perf_counter()
    cl = detect(xyz)
    t1 = time.perf_counter()
    le = detect_learned(xyz, LearnedParams(), inten, model)
    t2 = time.perf_counter()
    fu = fuse(le, cl.instances)
    if png is not None:
        _heat_png(le, cl.instances, png)
    return {"classical": (cl.instances, t1 - t), "learned": (le.instances, t2 - t1), "fused": (fu, t2 - t),
            "mode": cl.stats.get("mode")}


def _heat_png(le: Any, classical: Any, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = le.grid
    ext = (g.x0, g.x0 + g.nx * g.res, g.y0, g.y0 + g.ny * g.res)
    fig, ax = plt.subplots(figsize=(8, 8 * g.ny / max(g.nx, 1) + 0.5))
    ax.imshow(le.output[0], origin="lower", extent=ext, vmin=0, vmax=1, cmap="magma")
    lc = le.instances.centers()[:, :2] - le.origin[:2]
    cc = classical.centers()[:, :2] - le.origin[:2]
    ax.plot(cc[:, 0], cc[:, 1], "c+", ms=6, label="classical")
    ax.plot(lc[:, 0], lc[:, 1], "wx", ms=5, label="learned")
    ax.legend(loc="upper right")
    ax.set_title(path.stem)
    fig.savefig(path, dpi=80, bbox_inches="tight")
    plt.close(fig)


def _score(inst: Any, truth: Any) -> dict[str, Any]:
    from phenocli.evaluation.detect import evaluate_detection

    ev = evaluate_detection(inst, truth)
    return {"recall": ev["recall"], "precision": ev["precision"], "pos": ev["mean_position_error"],
            "size": ev["mean_box_size_error"]}


def _fmt(v: float | None, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="default")
    ap.add_argument("--first-seed", type=int, default=9001)
    ap.add_argument("--per-kind", type=int, default=2)
    ap.add_argument("--work", type=Path, default=ROOT / "work" / "bench-learned")
    ap.add_argument("--png", type=Path, default=None, help="write heatmap pictures here")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--fine-tune", metavar="KIND", default=None,
                    help="only the fine-tuning figures: label 10 plants of a KIND farm, fine-tune, score the rest")
    ap.add_argument("--fine-tune-steps", type=int, default=150)
    ap.add_argument("--fine-tune-view", choices=["ground", "airborne"], default=None,
                    help="the fine-tuning farm's view (default: drawn from its seed)")
    ap.add_argument("--fine-tune-replay", type=float, default=None, metavar="SHARE",
                    help="TrainParams.replay_share (0: the labels alone; default: the dataclass's)")
    ap.add_argument("--fine-tune-no-calibrate", action="store_true",
                    help="keep the default score threshold (TrainParams.calibrate off)")
    ap.add_argument("--fine-tune-patch", choices=["hull", "region"], default="hull",
                    help="hull (as the earlier figures): the labels as instances.json, the labelled part as "
                         "train-detector takes it (TrainParams.label_margin, spare_unlabelled); region: the labels "
                         "as a GeoJSON of boxes with the patch marked labelled, every plant in it labelled")
    ap.add_argument("--fine-tune-margin", type=float, default=None, metavar="M",
                    help="TrainParams.label_margin (default: the dataclass's)")
    ap.add_argument("--big", type=int, default=0, metavar="N",
                    help="only the timing: learned and fused on the sample orchard tiled to N points "
                         "(bench_detect's tiling)")
    args = ap.parse_args()
    if args.big:
        _big(args)
        return
    if args.fine_tune:
        _fine_tune(args)
        return
    import torch

    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.truth import read_truth
    from phenocli.perception.learned.infer import load_model
    from phenocli.synth.variety import FARM_KINDS

    torch.set_num_threads(1)
    model = load_model(args.model, "cpu")
    args.work.mkdir(parents=True, exist_ok=True)
    if args.png is not None:
        args.png.mkdir(parents=True, exist_ok=True)
    methods = ("classical", "learned", "fused")
    print(f"model {model.path} (sha256 {model.checksum[:12]}), trained on "
          f"{len(model.meta['training']['farms'])} farms, {model.meta['training']['steps']} steps")
    print(f"{'farm':<22} {'plants':>6}  " + "  ".join(f"{m:>28}" for m in methods))
    print(f"{'':<22} {'':>6}  " + "  ".join(f"{'rec   prec  pos   size':>28}" for _ in methods))
    per_kind: dict[str, list[dict[str, Any]]] = {}
    seed = args.first_seed
    for _ in range(args.per_kind):
        for kind in FARM_KINDS:
            m, d = _farm(seed, kind, args.work)
            seed += 1
            cloud = read_cloud(m)
            truth = read_truth(d).plants
            png = args.png and args.png / f"farm_{seed - 1}_{kind}.png"
            r = _three(cloud.xyz, cloud.intensity, model, png)
            scores = {k: _score(r[k][0], truth) for k in methods}
            per_kind.setdefault(kind, []).append(scores)
            view = read_truth(d).meta["farm"]["sensor"]["view"]
            print(f"{f'{kind} {seed - 1} ({view[0]})':<22} {len(truth.instances):>6}  " + "  ".join(
                f"{_fmt(s['recall'], 2):>5} {_fmt(s['precision'], 2):>5} {_fmt(s['pos'], 3):>6} {_fmt(s['size'], 3):>6}"
                .rjust(28) for s in scores.values()), flush=True)
    print("\nper kind (means over its farms; pass: recall and precision >= 0.97)")
    print(f"{'kind':<12} " + "  ".join(f"{m:>34}" for m in methods))
    allf: dict[str, list[dict[str, Any]]] = {k: [] for k in methods}
    for kind, rows in per_kind.items():
        cells = []
        for meth in methods:
            ss = [r[meth] for r in rows]
            allf[meth] += ss
            cells.append(_agg(ss))
        print(f"{kind:<12} " + "  ".join(f"{c:>34}" for c in cells))
    print(f"{'all':<12} " + "  ".join(f"{_agg(allf[m]):>34}" for m in methods))

    print("\nsample scenes")
    for scene in ("orchard", "greenhouse"):
        m, d = _sample_map(scene, args.work)
        cloud = read_cloud(m)
        truth = read_truth(d).plants
        r = _three(cloud.xyz, cloud.intensity, model, args.png and args.png / f"sample_{scene}.png")
        for meth in methods:
            s = _score(r[meth][0], truth)
            print(f"{scene:<12} {meth:<10} recall {s['recall']:.3f} precision {s['precision']:.3f} position "
                  f"{_fmt(s['pos'])} m size {_fmt(s['size'])} m  ({r[meth][1]:.1f} s)")
    if not args.no_real:
        _real(args, model)


def _agg(ss: list[dict[str, Any]]) -> str:
    rec = np.mean([s["recall"] for s in ss])
    prec = np.mean([s["precision"] for s in ss])
    pos = [s["pos"] for s in ss if s["pos"] is not None]
    size = [s["size"] for s in ss if s["size"] is not None]
    ok = np.mean([s["recall"] >= PASS and s["precision"] >= PASS for s in ss])
    return (f"{rec:.2f} {prec:.2f} {np.mean(pos) if pos else float('nan'):.3f} "
            f"{np.mean(size) if size else float('nan'):.3f} pass {100 * ok:.0f}%")


def _big(args: argparse.Namespace) -> None:
    """Seconds of the learned detector (and the rest) on a map of ``--big`` points."""
    import torch

    sys.path.insert(0, str(ROOT / "bench"))
    from bench_detect import tile_offsets, tiled, tiled_truth

    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.truth import read_truth
    from phenocli.perception.learned.infer import load_model

    torch.set_num_threads(1)
    m, d = _sample_map("orchard", args.work)
    cloud = read_cloud(m)
    off = tile_offsets(cloud.xyz, args.big)
    xyz = tiled(cloud.xyz, off, np.random.default_rng(0))
    inten = np.tile(cloud.intensity, len(off)) if cloud.intensity is not None else None
    truth = tiled_truth(read_truth(d).plants, off)
    r = _three(xyz, inten, load_model(args.model, "cpu"))
    for meth in ("classical", "learned", "fused"):
        s = _score(r[meth][0], truth)
        print(f"{len(xyz)} points ({len(off)} copies of the sample orchard): {meth:<10} {r[meth][1]:.1f} s, recall "
              f"{s['recall']:.3f} precision {s['precision']:.3f} position {_fmt(s['pos'])} m")


def _fine_tune(args: argparse.Namespace) -> None:
    """Labels of the patch round the 10 plants nearest one corner of a farm (every plant in it, as a
    user labels a patch), the shipped model fine-tuned on them (replay farms mixed in, the score
    threshold calibrated on the labels: ``TrainParams``), both scored on the farm's other plants
    (out of the labelled hull grown by the margin): before, after at the calibrated threshold,
    and after at the default one (what the replay alone does)."""
    from dataclasses import replace

    import torch
    from shapely import contains_xy
    from shapely.geometry import MultiPoint, mapping

    from phenocli.io.instances import Instance, InstanceSet, write_geojson, write_instances
    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.truth import read_truth
    from phenocli.perception.learned.infer import LearnedParams, detect_learned, load_model
    from phenocli.perception.learned.train import Trainer, TrainParams, label_area

    torch.set_num_threads(1)
    kind = args.fine_tune
    m, d = _farm(args.first_seed + 100, kind, args.work, args.fine_tune_view)
    cloud = read_cloud(m)
    truth = read_truth(d).plants
    c = truth.centers()[:, :2]
    corner = c.min(axis=0)
    near = np.argsort(np.linalg.norm(c - corner, axis=1))[:10]
    p = TrainParams(steps=args.fine_tune_steps, cache=str(ROOT / "work" / "detector-farms"))
    if args.fine_tune_replay is not None:
        p = replace(p, replay_share=args.fine_tune_replay)
    if args.fine_tune_no_calibrate:
        p = replace(p, calibrate=False)
    if args.fine_tune_margin is not None:
        p = replace(p, label_margin=args.fine_tune_margin)
    ten = [truth.instances[k] for k in near]
    hull = MultiPoint([tuple(q) for i in ten for q in i.corners_xy()]).convex_hull.buffer(PATCH_MARGIN)
    # a user labels every plant of the patch: the labelled part counts as "no other plant here"
    labels = InstanceSet([i for i in truth.instances if contains_xy(hull, i.center[0], i.center[1])], "map")
    if args.fine_tune_patch == "region":
        # boxes drawn round the crowns (on the box centres) and the patch marked labelled, as in a GIS
        lab = args.work / f"labels_{kind}.geojson"
        bc = [np.asarray(i.extra.get("box_center", i.center[:2]), float) for i in labels.instances]
        drawn = [Instance(i.id, (float(c[0]), float(c[1]), i.center[2]), i.size, i.yaw, i.height)
                 for i, c in zip(labels.instances, bc, strict=True)]
        write_geojson(lab, InstanceSet(drawn, "map"))
        gj = json.loads(lab.read_text())
        gj["features"].append({"type": "Feature", "geometry": mapping(hull), "properties": {"labelled": True}})
        lab.write_text(json.dumps(gj))
    else:
        lab = args.work / f"labels_{kind}.json"
        write_instances(lab, labels)
        # the labelled part as train-detector takes it (label_area): what lies in it is not scored
        bc = [np.asarray(i.extra.get("box_center", i.center[:2]), float) for i in labels.instances]
        hull, _ = label_area(np.array(bc), np.vstack([i.corners_xy() for i in labels.instances]), p.label_margin)
    rest = InstanceSet([i for i in truth.instances if not contains_xy(hull, i.center[0], i.center[1])], "map")

    def score(model: Any, lp: LearnedParams) -> dict[str, Any]:
        det = detect_learned(cloud.xyz, lp, cloud.intensity, model)
        keep = InstanceSet([i for i in det.instances.instances if not contains_xy(hull, i.center[0], i.center[1])])
        return {**_score(keep, rest), "threshold": lp.threshold_for(model)}

    default = LearnedParams(score_threshold=LearnedParams.DEFAULT_SCORE_THRESHOLD)
    before = score(load_model(args.model, "cpu"), LearnedParams())
    out = args.work / f"fine_{kind}.pt"
    t0 = time.perf_counter()
    t = Trainer(out, p, init=args.model, labels=lab, map_path=m)
    t.load_data()
    t1 = time.perf_counter()
    t.run()
    t2 = time.perf_counter()
    t.write_outputs()
    t3 = time.perf_counter()
    tuned = load_model(out, "cpu")
    after = score(tuned, LearnedParams())
    after_default = score(tuned, default)
    replay = [f"{f['kind']} {f['seed']}" for f in t.farms if f.get("replay")]
    print(f"fine-tuning on {kind} farm seed {args.first_seed + 100} ({args.fine_tune_view or 'drawn'} view): "
          f"{len(labels.instances)} labelled plants (the "
          f"patch round the 10 nearest a corner, {args.fine_tune_patch}, label_margin {p.label_margin}), "
          f"{len(rest.instances)} "
          f"others scored; replay share {p.replay_share:g} of {len(replay)} farms ({', '.join(replay) or '-'}); "
          f"{t.step} steps; seconds: data {t1 - t0:.0f}, training {t2 - t1:.0f}, calibration and writing "
          f"{t3 - t2:.0f} (total {t3 - t0:.0f})")
    if t.calibration is not None:
        cal = t.calibration
        how = "kept" if cal["kept"] else f"moved from {cal['prior']:g}, F1 there {cal['prior_f1']:.3f}"
        print(f"  calibrated score_threshold {cal['score_threshold']:.2f} ({how}) on the labelled part: F1 "
              f"{cal['f1']:.3f}; best F1 {cal['best_f1']:.3f} from {cal['best_from']:.2f} to {cal['best_to']:.2f}")
    for name, s in (("before", before), ("after", after), ("after at the default threshold", after_default)):
        print(f"  {name:<30} threshold {s['threshold']:.2f} recall {s['recall']:.3f} precision "
              f"{s['precision']:.3f} position {_fmt(s['pos'])} m size {_fmt(s['size'])} m")


def _real(args: argparse.Namespace, model: Any) -> None:
    import laspy

    from phenocli.evaluation.detect import agreement, segment_tops, tops_f1

    pc = args.data / "pointclouds"
    if not pc.is_dir():
        print(f"\nno real data at {pc}")
        return
    print("\nreal data (the model learned synthetic farms of small plants)")

    def load(p: Path) -> tuple[np.ndarray, Any]:
        las = laspy.read(str(p))
        return np.column_stack([las.x, las.y, las.z]).astype(np.float64), las

    def trees(inst: Any) -> np.ndarray:
        return np.array([[i.center[0], i.center[1], i.height] for i in inst.instances]).reshape(-1, 3)

    xyz, las = load(pc / "lidr" / "MixedConifer.laz")
    tops, _ = segment_tops(xyz, np.asarray(las.treeID))
    truth = tops[tops[:, 2] >= MIN_TREE]
    r = _three(xyz, np.asarray(las.intensity, np.float64), model,
               args.png and args.png / "MixedConifer.png")
    for meth in ("classical", "learned", "fused"):
        t = trees(r[meth][0])
        f = tops_f1(t[t[:, 2] >= MIN_TREE], truth, RADIUS_TRUTH)
        allf = tops_f1(t, truth, RADIUS_TRUTH)
        print(f"MixedConifer {meth:<10} found {len(t):>4} ({int((t[:, 2] >= MIN_TREE).sum())} of 10 m+), "
              f"F1 {f['f1']:.3f} on trees of 10 m+ (all found: recall {allf['recall']:.3f}); "
              f"truth {len(truth)}; {r[meth][1]:.1f} s")
    found: dict[str, dict[str, np.ndarray]] = {"classical": {}, "learned": {}}
    for s in ("ALS", "UAS", "MLS"):
        xyz, las = load(pc / "spanner" / f"{s}_Clip.laz")
        r = _three(xyz, np.asarray(las.intensity, np.float64), model, args.png and args.png / f"spanner_{s}.png")
        for meth in found:
            found[meth][s] = trees(r[meth][0])
        print(f"spanner {s}: classical {len(found['classical'][s])} ({r['mode']}), "
              f"learned {len(found['learned'][s])} ({r['learned'][1]:.1f} s)")
    for meth, f in found.items():
        for a, b in (("ALS", "UAS"), ("ALS", "MLS"), ("UAS", "MLS")):
            g = agreement(f[a], f[b], RADIUS_SENSORS)
            print(f"spanner {a}-{b} {meth:<10} {g['n_a']}/{g['n_b']}: count {100 * g['count_difference']:.0f} %, "
                  f"matched {100 * g['matched_share']:.0f} %")
    xyz, las = load(pc / "treels" / "pine_plot.laz")
    r = _three(xyz, None, model, args.png and args.png / "pine_plot.png")
    print(f"pine_plot: classical {len(r['classical'][0].instances)} ({r['mode']}), learned "
          f"{len(r['learned'][0].instances)}, fused {len(r['fused'][0].instances)} ({r['learned'][1]:.1f} s)")


if __name__ == "__main__":
    sys.exit(main())
