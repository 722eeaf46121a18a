"""Benchmark: pheno detect on a synthetic map of at least 5 million points, against its truth.

The sample orchard's map is tiled (whole copies shifted along and across the map, with a
little jitter so no point repeats) until it holds ``--points`` points; its true plants are
tiled the same way, so every run prints recall, precision and the mean errors as well as the
time. The copies follow the ground plane of the source map (least squares through its lowest
point per square metre): a copy shifted by (dx, dy) is raised by the plane's rise over
(dx, dy), so the tiled farm is one sloped field, as a real one is. ``--steps`` leaves the
copies at the source's height instead: the ground then drops by the field's rise (2 m on the
sample orchard) at every seam, a terrace the flat CSF preset is not made for.

Prints a table of where the time goes, and the wall and user CPU time of each run with their
medians (the machine is shared: user CPU time is what load from others hardly changes).

Without ``--map`` it uses ``work/orchard/map.ply`` (``make demo``'s) when there is one, else
it makes the sample orchard's map itself (``pheno map sample_data/orchard/survey.bag``, kept in
the temporary folder for the next run).

    .venv/bin/python bench/bench_detect.py [--map MAP.ply --truth TRUTH/] [--points 5000000]
        [--repeats 1] [--steps] [--slope] [--mode auto|stems|canopy] [--method classical|learned|fused]

``--method learned`` or ``fused`` times ``pheno detect --method`` with the shipped model (torch
on one thread, as ``LearnedParams.threads``), on the same tiled map.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def ground_plane(xyz: F64, cell: float = 1.0) -> F64:
    """(3,) a, b, c of the plane z = a x + b y + c through the lowest point of each cell."""
    ij = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / cell).astype(np.int64)
    key = ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1]
    order = np.lexsort((xyz[:, 2], key))
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    low = xyz[first]
    a = np.column_stack([low[:, 0], low[:, 1], np.ones(len(low))])
    coef, *_ = np.linalg.lstsq(a, low[:, 2], rcond=None)
    return np.asarray(coef, dtype=np.float64)


def tile_offsets(xyz: F64, n_target: int, follow_ground: bool = True) -> F64:
    """(k, 3) shifts of the k whole copies that hold at least ``n_target`` points."""
    k = math.ceil(n_target / len(xyz))
    side = math.ceil(math.sqrt(k))
    span = np.ptp(xyz[:, :2], axis=0) + 2.0
    t = np.arange(k)
    off = np.column_stack([(t % side) * span[0], (t // side) * span[1], np.zeros(k)])
    if follow_ground:
        a, b, _ = ground_plane(xyz)
        off[:, 2] = a * off[:, 0] + b * off[:, 1]
    return off


def tiled(xyz: F64, offsets: F64, rng: np.random.Generator) -> F64:
    return np.vstack([xyz + off + rng.normal(0, 0.002, xyz.shape) for off in offsets])


def tiled_truth(truth: Any, offsets: F64) -> Any:
    """The InstanceSet of true plants copied to every tile."""
    from phenocli.io.instances import InstanceSet

    out: list[Any] = []
    for off in offsets:
        for i in truth.instances:
            c = (i.center[0] + off[0], i.center[1] + off[1], i.center[2] + off[2])
            out.append(dataclasses.replace(i, id=len(out), center=c))
    return InstanceSet(out, truth.frame, {})


ROOT = Path(__file__).resolve().parents[1]


def sample_map() -> Path:
    """The sample orchard's map: ``make demo``'s, or made here once (kept in the temp folder)."""
    demo = ROOT / "work" / "orchard" / "map.ply"
    if demo.is_file():
        return demo
    out = Path(tempfile.gettempdir()) / "phenocli-bench" / "orchard-map.ply"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        bag = ROOT / "sample_data" / "orchard" / "survey.bag"
        print(f"making the map: pheno map {bag} -o {out}", flush=True)
        subprocess.run([sys.executable, "-m", "phenocli.cli.main", "map", str(bag), "-o", str(out), "-q"],
                       check=True, cwd=ROOT)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", type=Path, default=None, help="map to tile (default: the sample orchard's)")
    ap.add_argument("--truth", type=Path, default=None,
                    help="truth folder of that map (default: sample_data/orchard/truth with the default map)")
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--steps", action="store_true",
                    help="copies at the source's height: a ground step at every seam")
    ap.add_argument("--slope", action="store_true", help="detect with the CSF slope preset")
    ap.add_argument("--mode", default="auto", choices=["auto", "stems", "canopy"], help="classical mode")
    ap.add_argument("--method", default="classical", choices=["classical", "learned", "fused"],
                    help="pheno detect --method")
    args = ap.parse_args()
    from phenocli.evaluation.detect import evaluate_detection
    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.truth import read_truth
    from phenocli.perception.detect import DetectParams
    from phenocli.perception.learned.infer import detect_method

    src, truth_dir = args.map, args.truth
    if src is None:
        src = sample_map()
        if truth_dir is None:
            truth_dir = ROOT / "sample_data" / "orchard" / "truth"
    base = read_cloud(src).xyz
    offsets = tile_offsets(base, args.points, follow_ground=not args.steps)
    xyz = tiled(base, offsets, np.random.default_rng(0))
    truth = tiled_truth(read_truth(truth_dir).plants, offsets) if truth_dir is not None else None
    print(f"map {src}: {len(base)} points, {len(offsets)} copies, {len(xyz)} points "
          f"over {np.ptp(xyz[:, 0]):.0f} x {np.ptp(xyz[:, 1]):.0f} m"
          + (" (ground steps at the seams)" if args.steps else " (one sloped field)"))
    if truth is not None:
        print(f"truth {truth_dir}: {len(truth.instances)} plants")
    params = DetectParams(mode=args.mode, slope=args.slope)
    walls: list[float] = []
    users: list[float] = []
    for r in range(args.repeats):
        u0 = resource.getrusage(resource.RUSAGE_SELF).ru_utime
        t0 = time.perf_counter()
        det = detect_method(xyz, args.method, params)
        total = time.perf_counter() - t0
        user = resource.getrusage(resource.RUSAGE_SELF).ru_utime - u0
        walls.append(total)
        users.append(user)
        secs = det.stats.get("seconds") or {}
        print(f"\nrun {r + 1}: {len(det.instances.instances)} instances in {total:.2f} s wall, "
              f"{user:.2f} s user CPU; mode {det.stats['mode']}, stem band {det.stats.get('stem_band')}")
        if truth is not None:
            m = evaluate_detection(det.instances, truth)
            print(f"recall {m['recall']:.3f}, precision {m['precision']:.3f}, "
                  f"mean position error {m['mean_position_error']:.3f} m, "
                  f"box size {m['mean_box_size_error']:.3f} m, height {m['mean_height_error']:.3f} m")
        print(f"{'step':<28}{'seconds':>10}{'share':>8}")
        for k, v in secs.items():
            print(f"{k:<28}{v:>10.3f}{100 * v / total:>7.1f}%")
        print(f"{'total':<28}{total:>10.3f}{'':>8}")
    wall, user = statistics.median(walls), statistics.median(users)
    print(f"\nmedian of {len(walls)}: {wall:.2f} s wall, {user:.2f} s user CPU "
          f"(load average {os.getloadavg()[0]:.1f})")
    print("target: <= 30 s on the 2-core machine:", "met" if wall <= 30 else "NOT met")


if __name__ == "__main__":
    main()
