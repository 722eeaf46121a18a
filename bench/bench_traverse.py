"""Benchmark of ``pheno traverse``: a 5-million-point map (sloped field with grass, plants, a
trench).

    .venv/bin/python bench/bench_traverse.py [--points 5000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np


def field(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points over 60 x 40 m: 3° slope, grass 0-0.18 m at 60 returns/m², a 1 m trench
    without points, 200 trunks+crowns."""
    rng = np.random.default_rng(seed)
    n_plants = 200
    n_plant_pts = n // 5
    n_grass = 60 * 60 * 40
    xy = rng.uniform([0, 0], [60, 40], size=(n - n_plant_pts - n_grass, 2))
    xy = xy[np.abs(xy[:, 1] - 37.0) > 0.5]
    z = math.tan(math.radians(3)) * xy[:, 0] + rng.normal(0, 0.01, len(xy))
    gr = rng.uniform([0, 0], [60, 40], size=(n_grass, 2))
    gr = gr[np.abs(gr[:, 1] - 37.0) > 0.5]
    g = np.vstack([np.column_stack([xy, z]),
                   np.column_stack([gr, math.tan(math.radians(3)) * gr[:, 0] + rng.uniform(0, 0.18, len(gr))])])
    c = np.column_stack([np.repeat(np.arange(20) * 3.0 + 1.5, 10), np.tile(np.arange(10) * 3.0 + 3, 20)])
    k = rng.integers(0, n_plants, n_plant_pts)
    off = rng.normal(0, 0.35, (n_plant_pts, 2))
    h = rng.uniform(0.0, 2.0, n_plant_pts)
    p = np.column_stack([c[k] + off, math.tan(math.radians(3)) * c[k, 0] + h])
    return np.vstack([g, p])


def main() -> None:
    from phenocli.traverse import TraverseParams, compute_traverse, obstacle_polygons

    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    xyz = field(args.points)
    times, poly_t = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        grid, stats = compute_traverse(xyz, TraverseParams())
        t1 = time.perf_counter()
        polys = obstacle_polygons(grid)
        poly_t.append(time.perf_counter() - t1)
        times.append(t1 - t0)
    print(f"| points | grid | csf s | surface s | risk s | traverse s (median of {args.repeats}) | polygons s "
          "| target |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {len(xyz):,} | {grid.shape[1]} x {grid.shape[0]} | {stats['csf_s']:.2f} | {stats['surface_s']:.2f} "
          f"| {stats['risk_s']:.2f} | {statistics.median(times):.2f} | {statistics.median(poly_t):.2f} ({len(polys)}) "
          "| <= 20 s |")


if __name__ == "__main__":
    main()
