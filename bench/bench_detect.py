"""Benchmark: pheno detect on a synthetic map of at least 5 million points.

The sample orchard's map is tiled (copies shifted along and across the rows, with a little
jitter so no point repeats) until it holds ``--points`` points, then detected once per repeat.
Prints a table of where the time goes, and the wall and user CPU time of each run with their
medians (the machine is shared: user CPU time is what load from others hardly changes).

    .venv/bin/python bench/bench_detect.py [--map MAP.ply] [--points 5000000] [--repeats 1]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import statistics
import time
from pathlib import Path

import numpy as np


def tiled(xyz: np.ndarray, n_target: int, rng: np.random.Generator) -> np.ndarray:
    k = math.ceil(n_target / len(xyz))
    side = math.ceil(math.sqrt(k))
    span = np.ptp(xyz[:, :2], axis=0) + 2.0
    tiles = []
    for t in range(k):
        off = np.array([(t % side) * span[0], (t // side) * span[1], 0.0])
        tiles.append(xyz + off + rng.normal(0, 0.002, xyz.shape))
    return np.vstack(tiles)[:n_target]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", type=Path, default=None, help="map to tile (default: a synth orchard)")
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    from phenocli.io.pointcloud import read_cloud
    from phenocli.perception.detect import detect

    src = args.map
    if src is None:
        for cand in (Path("work/orchard/map.ply"), Path("/tmp/orchard/map.ply")):
            if cand.is_file():
                src = cand
                break
    if src is None:
        raise SystemExit("no map: pass --map MAP.ply (e.g. from pheno synth + pheno map)")
    base = read_cloud(src).xyz
    xyz = tiled(base, args.points, np.random.default_rng(0))
    print(f"map {src}: {len(base)} points, tiled to {len(xyz)} points "
          f"over {np.ptp(xyz[:, 0]):.0f} x {np.ptp(xyz[:, 1]):.0f} m")
    walls: list[float] = []
    users: list[float] = []
    for r in range(args.repeats):
        u0 = resource.getrusage(resource.RUSAGE_SELF).ru_utime
        t0 = time.perf_counter()
        det = detect(xyz)
        total = time.perf_counter() - t0
        user = resource.getrusage(resource.RUSAGE_SELF).ru_utime - u0
        walls.append(total)
        users.append(user)
        secs = det.stats["seconds"]
        print(f"\nrun {r + 1}: {len(det.instances.instances)} instances in {total:.2f} s wall, "
              f"{user:.2f} s user CPU")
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
