"""Benchmark of ``pheno map``: points per second, and rosbags' reading vs our decoding/transform.

Makes (once) a dense survey bag with the real sensor defaults (32 x 1024 LiDAR at 10 Hz) in
work/bench/, then maps it several times and prints a table of medians.

    .venv/bin/python bench/bench_map.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "work" / "bench" / "map")
    args = ap.parse_args()
    bag = args.out / "survey.bag"
    if not bag.exists():
        subprocess.run([sys.executable, "-m", "phenocli.cli.main", "synth", str(args.out), "--rows", "3",
                        "--plants-per-row", "6", "--seed", "3", "-q"], check=True)

    from phenocli.mapping import MapSettings, map_from_bag
    from phenocli.ros.bag import iter_messages, open_bag

    rows = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        with open_bag(bag) as (reader, _info):
            n = sum(1 for _ in iter_messages(reader, ["/lidar/points"], bag))
        t_read_only = time.perf_counter() - t0
        t0 = time.perf_counter()
        cloud, rep = map_from_bag(bag, MapSettings(voxel=0.05))
        total = time.perf_counter() - t0
        rows.append((total, rep.seconds_reading, rep.seconds_processing, t_read_only, rep.points_in, len(cloud), n))
    med = [statistics.median(r[k] for r in rows) for k in range(4)]
    pts, out, scans = rows[0][4], rows[0][5], rows[0][6]
    print(f"pheno map on {bag.relative_to(ROOT)}: {scans} scans, {pts:,} points in, {out:,} voxels out "
          f"(median of {args.repeats})")
    print(f"{'measure':<44}{'seconds':>10}{'share':>8}")
    print(f"{'total':<44}{med[0]:>10.2f}{1:>8.0%}")
    print(f"{'  rosbags: read + deserialise messages':<44}{med[1]:>10.2f}{med[1] / med[0]:>8.0%}")
    print(f"{'  phenocli: decode, filter, transform, voxel':<44}{med[2]:>10.2f}{med[2] / med[0]:>8.0%}")
    print(f"{'rosbags alone (iterate + deserialise)':<44}{med[3]:>10.2f}")
    print(f"{'points per second (total)':<44}{pts / med[0]:>10,.0f}")


if __name__ == "__main__":
    main()
