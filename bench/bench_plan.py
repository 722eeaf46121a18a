"""Benchmark of ``pheno plan``: 100 targets in a farm of 400 plants (20 rows x 20).

Also, with --scenes, the measured properties on the sample scenes (all plants and 20 random
target sets each, against the greedy A* baseline) from their map/graph/grid in --work.

    .venv/bin/python bench/bench_plan.py [--repeats 3] [--scenes --work /tmp/t4]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np


def farm(rows: int = 20, per_row: int = 20) -> tuple:
    from phenocli.io.grid import TraverseGrid
    from phenocli.io.instances import Instance, InstanceSet
    from phenocli.perception.graph import build_graph

    spacing, row_gap, size = 2.0, 3.0, 0.9
    inst = [Instance(r * per_row + s, (s * spacing, r * row_gap, 0.0), (size, size, 1.5), 0.0, 1.5)
            for r in range(rows) for s in range(per_row)]
    res = 0.1
    x0, y0 = -8.0, -6.0
    nx, ny = int((per_row * spacing + 14) / res), int((rows * row_gap + 10) / res)
    iy, ix = np.mgrid[0:ny, 0:nx]
    cx, cy = x0 + (ix + 0.5) * res, y0 + (iy + 0.5) * res
    # rasterise the boxes: the cells within half a size of a plant centre
    sx = np.clip(np.round(cx / spacing), 0, per_row - 1) * spacing
    sy = np.clip(np.round(cy / row_gap), 0, rows - 1) * row_gap
    theta = ((np.abs(cx - sx) <= size / 2) & (np.abs(cy - sy) <= size / 2)).astype(np.float32)
    z = np.zeros_like(theta)
    grid = TraverseGrid(theta.copy(), theta, z, z.copy(), np.ones_like(theta, bool), (x0, y0), res,
                        params={"obstacle": 1.0})
    gi = InstanceSet(inst)
    return gi, grid, build_graph(gi, clearance=0.45)


def bench(repeats: int) -> None:
    from phenocli.planning import PlanParams, plan_route

    gi, grid, gm = farm()
    rng = np.random.default_rng(0)
    targets = sorted(rng.choice(len(gi.instances), 100, replace=False).tolist())
    times, st = [], {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = plan_route(gm, grid, targets, params=PlanParams())
        times.append(time.perf_counter() - t0)
        st = r.stats
    print("| plants | targets | covered | length m | plan s (median) | grid | feas. | global | initial | "
          "chomp | spline+speed | measure | target |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    tm = st["timings"]
    print(f"| {len(gi.instances)} | {len(targets)} | {st['covered']} | {st['length_m']:.0f} | "
          f"{statistics.median(times):.2f} | {tm['grid_s']:.2f} | {tm['feasibility_s']:.2f} | {tm['global_s']:.2f} | "
          f"{tm['initial_s']:.2f} | {tm['chomp_s']:.2f} | {tm['bspline_speed_s']:.2f} | {tm['measure_s']:.2f} "
          "| <= 5 s |")


def scenes(work: Path) -> None:
    from phenocli.io.graph import read_graph
    from phenocli.io.grid import read_grid
    from phenocli.planning import PlanningGrid, PlanParams, RobotParams, plan_baseline, plan_route

    robots = {"orchard": RobotParams(), "greenhouse": RobotParams(width=0.3, length=0.5, margin=0.06,
                                                                  min_turn_radius=0.4)}
    rows = []
    for scene, robot in robots.items():
        gm = read_graph(work / scene / "graph.json")
        grid = read_grid(work / scene / "traverse.npz")
        p = PlanParams(robot=robot)
        pg = PlanningGrid(grid, robot, p.risk_weight)
        ids = sorted({int(d["instance"]) for _, d in gm.graph.nodes(data=True) if d["kind"] == "corner"})
        rng = np.random.default_rng(1)
        sets = [("all", ids)] + [(f"random{k}", sorted(rng.choice(ids, int(rng.integers(2, max(3, len(ids) // 2))),
                                                                  replace=False).tolist())) for k in range(20)]
        for name, t in sets:
            r = plan_route(gm, grid, t, params=p, pg=pg)
            b = plan_baseline(gm, grid, r.targets, params=p, pg=pg)
            s, bs = r.stats, b.stats
            rows.append({"scene": scene, "set": name, "targets": len(t), "covered": s["covered"],
                         "fully": s["fully_covered_by_trajectory"], "skipped": s["skipped"],
                         "min_clear": s["min_clearance_m"], "req_clear": s["required_clearance_m"],
                         "turns": s["turn_rounds_in_aisles"], "max_k": s["max_curvature"],
                         "k_viol": s["curvature_violations"], "v_s": s["max_speed_sample"],
                         "v_t": s["max_speed_transit"], "a": s["max_abs_accel"],
                         "len": s["length_m"], "time": s["duration_s"],
                         "b_turns": bs["turn_rounds_in_aisles"], "b_len": bs["length_m"], "b_time": bs["duration_s"],
                         "b_clear": bs["min_clearance_m"]})
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r[k]) for k in keys) + " |")
    for scene in robots:
        sel = [r for r in rows if r["scene"] == scene]
        summ = {
            "sets": len(sel), "all_fully_covered": sum(r["fully"] == r["targets"] for r in sel),
            "clearance_ok": sum(r["min_clear"] >= r["req_clear"] for r in sel),
            "no_turn_rounds": sum(r["turns"] == 0 for r in sel),
            "curvature_ok": sum(r["k_viol"] == 0 for r in sel),
            "speed_ok": sum(r["v_s"] <= 0.2 + 1e-9 and r["v_t"] <= 1.0 + 1e-9 and r["a"] <= 0.5 + 1e-6 for r in sel),
            "turn_rounds": sum(r["turns"] for r in sel), "baseline_turn_rounds": sum(r["b_turns"] for r in sel),
            "length_m": round(sum(r["len"] for r in sel), 1),
            "baseline_length_m": round(sum(r["b_len"] for r in sel), 1),
            "time_s": round(sum(r["time"] for r in sel), 1), "baseline_time_s": round(sum(r["b_time"] for r in sel), 1),
        }
        print(scene, json.dumps(summ))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenes", action="store_true")
    ap.add_argument("--work", type=Path, default=Path("work"))
    args = ap.parse_args()
    bench(args.repeats)
    if args.scenes:
        scenes(args.work)


if __name__ == "__main__":
    main()
