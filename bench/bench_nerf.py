"""Benchmark of ``pheno train-nerf`` on a plant: held-out PSNR after 2, 5 and 10 minutes, the
FreeNeRF occlusion term on and off (all views, ~10 views), throughput and occupancy-grid savings.

The plants: the robot's views of one plant per sample scene, as ``make demo`` extracts them
(``work/<scene>/plants/plant_*/transforms.json``, the plant with the most frames) when they exist,
and always our own render of the orchard's ground-truth plant 0 (48 views at 200x200 on
a 3 m square of soil, the rest an environment at infinity: sky and distant ground;
``phenocli.nerf.testscene.plant_dataset``) in ``work/bench/nerf/plant0``.

``--clock cpu`` measures the budgets in CPU seconds of the process (one torch thread), which is
what a quiet machine would give in wall time when the machine is shared; ``--clock wall`` is
plain wall time. Evaluation time is never counted.

    .venv/bin/python bench/bench_nerf.py                       # everything (long)
    .venv/bin/python bench/bench_nerf.py --only curve --marks 2,5,10
    .venv/bin/python bench/bench_nerf.py --only occ --occ-minutes 3
    .venv/bin/python bench/bench_nerf.py --only speed --repeats 3
    .venv/bin/python bench/bench_nerf.py --eval work/nerf/ground --threads 1   # 8 views at 320x240
    .venv/bin/python bench/bench_nerf.py --only mesh --scene ground --scene lit --budget 6 --clock cpu

The issue-14 scenes (``phenocli.nerf.scenes``: ground, infinity, greenhouse, pass, rows, topdown,
lit) with
``--scene KIND`` (built into ``work/bench/nerf/scenes/KIND`` on first use), and the peer:

    .venv/bin/python bench/bench_nerf.py --peer nerfacto --scene ground --budget 2 --clock cpu
    .venv/bin/python bench/bench_nerf.py --peer nerfacto --data work/orchard/plants/plant_0003/transforms.json

``--peer nerfacto`` makes nerfstudio's venv on first use (``--peer-venv``, default
``work/peers/nerfstudio``: ``python -m venv``, ``pip install torch==2.14.1 torchvision==0.29.1``,
``pip install nerfstudio``; about 8 GB; never a dependency of phenocli), then trains both on the
same transforms.json, split (every 8th view held out) and budget with the same pinned threads
(``--threads``), and prints them side by side (PSNR and SSIM by phenocli's metrics on both
methods' renders; on a synthetic scene also phenocli's mesh without a map, ``pheno mesh`` and
``pheno eval mesh`` against its truth plant: Chamfer, height and crown errors). See
``bench/peers/nerfacto/runner.py`` for what differs from ``ns-train nerfacto`` (the budget, CPU
settings, the data manager, LPIPS stubbed since its weights cannot be downloaded offline).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def plant_data(out: Path) -> list[Path]:
    from phenocli.nerf.testscene import plant_dataset

    ours = out / "plant0" / "transforms.json"
    if not ours.is_file():
        plant_dataset(out / "plant0", ROOT / "sample_data" / "orchard" / "truth" / "plants" / "plant_0000.ply",
                      n_views=48, size=200)
    # the robot's own views of a plant: what `make demo` extracts from the sample phenotyping bags
    # (the plant with the most frames in each scene)
    found = []
    for scene in sorted((ROOT / "work").glob("*/plants")):
        plants = sorted(scene.glob("plant_*/transforms.json"),
                        key=lambda t: (-len(json.loads(t.read_text())["frames"]), t.parent.name))
        found += plants[:1]
    return [ours, *found]


def demo_box(data: Path) -> Any:
    """The plant's box for a plant that `make demo` extracted (its scene's instances.json), as
    the demo trains it; None for other datasets (the box comes from the poses)."""
    from phenocli.nerf.data import plant_box

    inst = data.parent.parent.parent / "instances.json"
    return plant_box(inst, data) if data.parent.parent.name == "plants" and inst.is_file() else None


def clock(tr: Any, kind: str) -> float:
    return float(tr.train_cpu_seconds if kind == "cpu" else tr.train_seconds)


def run(data: Path, out: Path, marks_s: list[float], kind: str, log_every: int = 100,
        **settings: Any) -> list[dict[str, Any]]:
    """Train until the last mark; evaluate the held-out views at each mark."""
    from phenocli.nerf.train import NerfSettings, Trainer

    s = NerfSettings(**{"preset": "cpu", "steps": 10**7, "threads": 1, "checkpoint_every": 10**9,
                        "box": demo_box(data), **settings})
    tr = Trainer(data, out, s)
    pending, rows = list(marks_s), []

    def cb(info: Any, t: Any) -> None:
        c = clock(t, kind)
        if info.step % log_every == 0:
            print(f"    step {info.step}: batch PSNR {info.psnr:.2f}, {c:.0f} s ({kind}), "
                  f"{info.samples_per_ray:.1f} samples/ray, grid {t.model.grid.fraction():.3f}", file=sys.stderr)
        if pending and c >= pending[0]:
            t0 = time.perf_counter()
            ev = t.evaluate()
            rows.append({"mark_s": pending.pop(0), "steps": info.step, "psnr": ev["psnr_test"],
                         "psnr_aligned": ev["psnr_test_aligned"], "ssim": ev["ssim_test"],
                         "eval_s": time.perf_counter() - t0,
                         "wall_s": t.train_seconds, "cpu_s": t.train_cpu_seconds, **t.throughput()})
            print(f"    -> {rows[-1]['mark_s'] / 60:.1f} min: step {info.step}, PSNR {ev['psnr_test']:.2f} dB",
                  file=sys.stderr)
            if not pending:
                t.stop_requested = True

    tr.run(cb)
    run.last_trainer = tr  # type: ignore[attr-defined]
    return rows


def curve(data: Path, out: Path, marks_min: list[float], kind: str, repeats: int) -> dict[str, Any]:
    runs = [run(data, out / f"curve{r}", [60 * m for m in marks_min], kind, seed=r) for r in range(repeats)]
    print(f"\nheld-out PSNR vs training time on {data.parent.name} ({kind} clock, median of {repeats}; "
          f"preset cpu, 1 thread)")
    print(f"{'minutes':>8}{'steps':>8}{'PSNR dB':>9}{'aligned':>9}{'SSIM':>7}{'samples/ray':>13}{'grid occ.':>10}"
          f"{'wall s':>8}")
    table = []
    for k, m in enumerate(marks_min):
        rows = [r[k] for r in runs if len(r) > k]
        med = {key: statistics.median(row[key] for row in rows) for key in
               ("steps", "psnr", "psnr_aligned", "ssim", "samples_per_ray", "grid_occupied", "wall_s")}
        table.append({"minutes": m, **med})
        print(f"{m:>8.1f}{med['steps']:>8.0f}{med['psnr']:>9.2f}{med['psnr_aligned']:>9.2f}{med['ssim']:>7.3f}"
              f"{med['samples_per_ray']:>13.1f}{med['grid_occupied']:>10.3f}{med['wall_s']:>8.0f}")
    return {"curve": table}


def occlusion(data: Path, out: Path, minutes: float, kind: str, sparse: int, repeats: int,
              sets: tuple[str, ...] = ("all", "sparse"), **extra: Any) -> dict[str, Any]:
    print(f"\nocclusion term on/off after {minutes} min ({kind} clock, median of {repeats})", file=sys.stderr)
    table = []
    for views in [None if s == "all" else sparse for s in sets]:
        for w in (0.0, 0.01):
            ps = []
            for r in range(repeats):
                rows = run(data, out / f"occ_{views}_{w}_{r}", [60 * minutes], kind, occ_weight=w, train_views=views,
                           seed=r, **extra)
                ps.append(rows[-1]["psnr"])
            table.append({"train_views": views or "all", "occ_weight": w, "psnr": statistics.median(ps)})
    print(f"\nocclusion term on {data.parent.name}: held-out PSNR after {minutes} min ({kind} clock, {extra})")
    print(f"{'train views':>12}{'λ_occ = 0':>11}{'λ_occ = 0.01':>14}{'gain dB':>9}")
    for k in range(0, len(table), 2):
        off, on = table[k]["psnr"], table[k + 1]["psnr"]
        print(f"{table[k]['train_views']!s:>12}{off:>11.2f}{on:>14.2f}{on - off:>+9.2f}")
    return {"occlusion": table}


def speed(data: Path, out: Path, kind: str, repeats: int, minutes: float) -> dict[str, Any]:
    """Training throughput, then rendering the held-out views densely, with the grid, with the
    grid and early termination: samples per ray and seconds."""
    import torch

    from phenocli.nerf.data import view_rays
    from phenocli.nerf.render import RenderOptions, render_rays

    rows = run(data, out / "speed", [60 * minutes], kind)
    tr = run.last_trainer  # type: ignore[attr-defined]
    m = tr.model
    o, d = zip(*(view_rays(v, tr.box) for v in tr.test_views), strict=True)
    origins, dirs = torch.cat(o), torch.cat(d)
    modes = {"dense (no grid, no early stop)": (None, 0.0), "occupancy grid": (m.grid, 0.0),
             "grid + early termination": (m.grid, m.render_options.early_stop)}
    res = {}
    ref = None
    for name, (grid, es) in modes.items():
        times, spr = [], 0.0
        for _ in range(repeats):
            opts = RenderOptions(n_steps=m.render_options.n_steps, early_stop=es)
            t0, c0 = time.perf_counter(), time.process_time()
            n = 0
            rgb = []
            with torch.no_grad():
                for i in range(0, len(origins), 2**14):
                    r = render_rays(m.field, m.background, grid, origins[i:i + 2**14], dirs[i:i + 2**14], opts)
                    n += r.n_samples
                    rgb.append(r.rgb)
            times.append(time.process_time() - c0 if kind == "cpu" else time.perf_counter() - t0)
            spr = n / len(origins)
        img = torch.cat(rgb)
        ref = img if ref is None else ref
        res[name] = {"seconds": statistics.median(times), "samples_per_ray": spr,
                     "max_diff": float((img - ref).abs().max()), "mean_diff": float((img - ref).abs().mean())}
    th = rows[-1]
    print(f"\nthroughput on {data.parent.name} ({kind} clock, preset cpu, 1 thread, after {minutes} min)")
    print(f"  training: {th['samples_per_cpu_second' if kind == 'cpu' else 'samples_per_second']:,.0f} samples/s, "
          f"{th['rays_per_second'] * th['wall_s'] / max(th['cpu_s' if kind == 'cpu' else 'wall_s'], 1e-9):,.0f} "
          f"rays/s, {th['samples_per_ray']:.1f} samples/ray evaluated of {th['candidates_per_ray']:.1f} in the box "
          f"({th['after_grid_per_ray']:.1f} after the grid; grid {th['grid_occupied']:.1%} occupied)")
    print(f"  rendering the {len(tr.test_views)} held-out views ({len(origins):,} rays, median of {repeats}):")
    print(f"  {'mode':<34}{'samples/ray':>12}{'seconds':>9}{'speed-up':>9}{'max |Δ|':>9}{'mean |Δ|':>10}")
    base = res["dense (no grid, no early stop)"]["seconds"]
    for name, row in res.items():
        print(f"  {name:<34}{row['samples_per_ray']:>12.1f}{row['seconds']:>9.2f}{base / row['seconds']:>8.1f}x"
              f"{row['max_diff']:>9.4f}{row['mean_diff']:>10.5f}")
    return {"throughput": th, "render": res}


EVAL_VIEWS, EVAL_SIZE = 8, (320, 240)
"""Issue 14's evaluation goal: 8 held-out views at 320x240 in at most 30 s."""


def eval_speed(nerf: Path, data: Path, threads: int) -> dict[str, Any]:
    """Time the held-out evaluation of a trained NeRF folder: ``EVAL_VIEWS`` held-out views (cycled
    when there are fewer) re-projected to ``EVAL_SIZE`` with the same field of view, rendered as
    ``Trainer.evaluate`` renders them; and on the dataset's own held-out views, the PSNR of that
    path against the reference that evaluates every sample the occupancy grid keeps (no early
    termination)."""
    from dataclasses import replace

    import numpy as np
    import torch

    from phenocli.io.transforms import Intrinsics
    from phenocli.nerf.data import load_views, split
    from phenocli.nerf.metrics import psnr
    from phenocli.nerf.model import load_nerf

    torch.set_num_threads(threads)
    m = load_nerf(nerf)
    cfg = json.loads((nerf / "config.json").read_text())
    views = load_views(data, float(cfg["settings"].get("downscale") or 1.0))
    test = [views[i] for i in split(len(views), int(cfg["settings"]["holdout"]))[1]]
    w, h = EVAL_SIZE
    big = []
    for v in (test * EVAL_VIEWS)[:EVAL_VIEWS]:
        K, f = v.K, EVAL_SIZE[0] / v.K.w
        big.append(replace(v, K=Intrinsics(K.fl_x * f, K.fl_y * f, w / 2, h / 2, w, h)))
    m.render_view(big[0])  # warm-up (allocator, first-call costs)
    t0, c0 = time.perf_counter(), time.process_time()
    m.render_views(big)  # as `pheno train-nerf` evaluates: chunks of every view on `threads` workers
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    fast, slow = [], []
    ref = replace(m.render_options)
    for v in test:
        fast.append(psnr(m.render_view(v)["rgb"], v.image[:, :, :3]))
        m.render_options = replace(ref, early_stop=0.0)
        slow.append(psnr(m.render_view(v)["rgb"], v.image[:, :, :3]))
        m.render_options = ref
    row = {"views": EVAL_VIEWS, "size": list(EVAL_SIZE), "threads": threads, "wall_s": wall, "cpu_s": cpu,
           "psnr_fast": float(np.mean(fast)), "psnr_reference": float(np.mean(slow)), "n_psnr_views": len(test)}
    print(f"\nevaluation of {nerf}: {EVAL_VIEWS} views at {w}x{h}, {threads} thread(s): {wall:.1f} s wall, "
          f"{cpu:.1f} CPU-s; held-out PSNR {row['psnr_fast']:.3f} dB (every sample the grid keeps: "
          f"{row['psnr_reference']:.3f} dB, {len(test)} views)")
    return row


PEER_TORCH = ("torch==2.14.1", "torchvision==0.29.1")
"""Installed first, so that nerfstudio's requirements do not pull another torch."""
RUNNER = ROOT / "bench" / "peers" / "nerfacto" / "runner.py"


def peer_venv(venv: Path) -> Path:
    """nerfstudio's own venv (made on first use; ``.installed`` marks a finished install)."""
    import subprocess

    py = venv / "bin" / "python"
    if not (venv / ".installed").is_file():
        print(f"making the nerfstudio venv in {venv} (about 8 GB, several minutes)", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", *PEER_TORCH], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "nerfstudio"], check=True)
        (venv / ".installed").touch()
    return py


def scene_data(kind: str, out: Path) -> Path:
    """The transforms.json of an issue-14 scene, built on first use."""
    from phenocli.nerf.scenes import build_nerf_scene

    path = out / "scenes" / kind / "transforms.json"
    if not path.is_file():
        build_nerf_scene(kind, path.parent)
    return path


def score_renders(data: Path, renders: Path, frames: list[str]) -> dict[str, float]:
    """Mean PSNR / SSIM of ``renders/<stem>.png`` against the dataset's images (phenocli's metrics)."""
    import numpy as np

    from phenocli.nerf.data import load_views
    from phenocli.nerf.metrics import color_aligned, psnr, ssim

    truth = {Path(v.name).name: v.image[:, :, :3] for v in load_views(data)}
    ps, ss, pa = [], [], []
    for name in frames:
        import cv2

        raw = cv2.imread(str(renders / (Path(name).stem + ".png")))
        if raw is None:
            raise SystemExit(f"the peer wrote no render for {name}")
        img = raw[:, :, ::-1].astype(np.float32) / 255
        t = truth[Path(name).name]
        ps.append(psnr(img, t))
        ss.append(ssim(img, t))
        pa.append(psnr(color_aligned(img, t), t))
    return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "psnr_aligned": float(np.mean(pa))}


def _ours(data: Path, out: Path, seconds: float, kind: str, threads: int) -> dict[str, Any]:
    """Train phenocli for ``seconds`` (``kind`` clock) and write the NeRF folder (``pheno mesh``
    reads it); a folder already trained for that budget and threads is reused."""
    from phenocli.nerf.train import NerfSettings, Trainer

    done = out / "metrics.json"
    if done.is_file():
        m = json.loads(done.read_text())
        if m.get("budget_s") == seconds and m.get("clock") == kind and m.get("threads") == threads:
            return dict(m)
    s = NerfSettings(preset="cpu", steps=10**7, threads=threads, checkpoint_every=10**9, box=demo_box(data))
    tr = Trainer(data, out, s)

    def cb(info: Any, t: Any) -> None:
        if info.step % 100 == 0:
            print(f"    phenocli step {info.step}: {clock(t, kind):.0f} s ({kind})", file=sys.stderr)
        t.stop_requested = clock(t, kind) >= seconds

    out.mkdir(parents=True, exist_ok=True)
    tr.run(cb)
    m = tr.write_outputs()
    m.update(budget_s=seconds, clock=kind, holdout=tr.settings.holdout)
    done.write_text(json.dumps(m, indent=2, default=str) + "\n")
    return m


def mesh_scores(nerf: Path, truth: Path, out: Path) -> dict[str, float]:
    """``pheno mesh`` on a phenocli NeRF folder as a user with photos and no map runs it, scored
    with ``pheno eval mesh`` against the scene's truth mesh: Chamfer and trait errors (%)."""
    from phenocli.meshing.pipeline import mesh_nerf_folder

    mesh_nerf_folder(nerf, out)
    return _mesh_errors(out, truth)


def _mesh_errors(mesh: Path, truth: Path) -> dict[str, float]:
    """``pheno eval mesh`` of a mesh folder against a truth mesh, with its own defaults: Chamfer
    and trait errors (%)."""
    from phenocli.evaluation.mesh import evaluate_mesh_files

    r = evaluate_mesh_files(mesh, truth)
    e = r["trait_errors"]
    return {"chamfer_pct": 100 * r["chamfer_rel_height"], "height_pct": 100 * e["height_m_rel_error"],
            "crown_pct": 100 * e["crown_diameter_m_rel_error"]}


def mesh_scores_map(nerf: Path, data: Path, out: Path) -> dict[str, float]:
    """``pheno mesh`` on a NeRF of a synthetic scene as a user with the robot's map runs it: the
    scene's LiDAR map (``scan_scene_map``, made once), ``pheno detect`` on it, and the instance
    nearest to where the cameras look (the plant photographed); scored as ``mesh_scores``."""
    import numpy as np

    from phenocli.io.instances import read_instances, write_instances
    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.transforms import read_transforms
    from phenocli.meshing.ground import look_point
    from phenocli.meshing.pipeline import mesh_nerf_folder
    from phenocli.nerf.scenes import scan_scene_map
    from phenocli.perception.detect import DetectParams, detect

    folder = data.parent
    kind = json.loads((folder / "scene.json").read_text())["kind"]
    cloud = folder / "map.ply"
    if not cloud.is_file():
        scan_scene_map(kind, cloud)
    inst = out.parent / f"{out.name}_instances.json"
    c = read_cloud(cloud)
    write_instances(inst, detect(c.xyz, DetectParams(), c.intensity).instances)
    look = look_point(np.stack([fr.transform_matrix for fr in read_transforms(data).frames]))
    plant = min(read_instances(inst).instances, key=lambda i: float(np.hypot(*(np.asarray(i.center[:2]) - look[:2]))))
    mesh_nerf_folder(nerf, out, instances=inst, plant=plant.id, map_path=cloud)
    return _mesh_errors(out, folder / "truth" / "plant.ply")


def mesh_matrix(datasets: list[Path], out: Path, minutes: float, kind: str, threads: int) -> dict[str, Any]:
    """phenocli trained for ``minutes`` on each synthetic scene (a run of that budget is reused),
    then ``pheno mesh`` without and with a map: one table row each."""
    import torch

    torch.set_num_threads(threads)
    rows = []
    for data in datasets:
        nerf = out / "mesh" / data.parent.name / "ours"
        m = _ours(data, nerf, 60 * minutes, kind, threads)
        row = {"scene": data.parent.name, "steps": m["steps"], "psnr": m["psnr_test"]}
        rows.append({**row, "with": "no map",
                     **mesh_scores(nerf, data.parent / "truth" / "plant.ply", nerf.parent / "mesh")})
        rows.append({**row, "with": "map", **mesh_scores_map(nerf, data, nerf.parent / "mesh_map")})
    print(f"\npheno mesh on phenocli's NeRF ({minutes:g} min, {kind} clock, {threads} thread(s)); errors over the "
          "truth plant's height / crown (goals: 2 / 3 / 5 %)")
    print(f"{'scene':<12}{'steps':>7}{'PSNR dB':>9}  {'with':<8}{'Chamfer %':>10}{'height %':>9}{'crown %':>8}")
    for r in rows:
        print(f"{r['scene']:<12}{r['steps']:>7}{r['psnr']:>9.2f}  {r['with']:<8}{r['chamfer_pct']:>10.2f}"
              f"{r['height_pct']:>9.2f}{r['crown_pct']:>8.2f}")
    return {"mesh": rows}


def peer(data: Path, out: Path, minutes: float, kind: str, threads: int, venv: Path) -> dict[str, Any]:
    """phenocli and nerfacto on the same data, split, budget and threads, side by side."""
    import subprocess

    import torch

    py = peer_venv(venv)
    torch.set_num_threads(threads)
    ours_dir = out / "ours"
    metrics = _ours(data, ours_dir, 60 * minutes, kind, threads)
    ours = {"method": "phenocli", "steps": metrics["steps"], "psnr": metrics["psnr_test"],
            "psnr_aligned": metrics.get("psnr_test_aligned"), "ssim": metrics["ssim_test"],
            "train_s": metrics["train_cpu_seconds" if kind == "cpu" else "train_seconds"],
            "eval_s": metrics["eval_seconds"], "threads": metrics["threads"], "n_test": len(metrics["test_frames"])}
    pout = out / "nerfacto"
    budget = ["--cpu-seconds" if kind == "cpu" else "--wall-seconds", str(60 * minutes)]
    cmd = [str(py), str(RUNNER), str(data), str(pout), *budget, "--threads", str(threads),
           "--holdout", str(metrics["holdout"])]
    env = {**__import__("os").environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    subprocess.run(cmd, check=True, env=env)
    res = json.loads((pout / "result.json").read_text())
    sc = score_renders(data, pout / "renders", res["eval_frames"])
    theirs = {"method": "nerfacto", "steps": res["steps"], **sc,
              "train_s": res["train_cpu_seconds" if kind == "cpu" else "train_seconds"],
              "eval_s": res["eval_seconds"], "threads": res["threads"], "n_test": len(res["eval_frames"])}
    truth = data.parent / "truth" / "plant.ply"  # a synthetic scene of phenocli.nerf.scenes
    if truth.is_file():  # nerfacto's field is not one pheno mesh reads: its mesh columns stay empty
        ours.update(mesh_scores(ours_dir, truth, out / "ours_mesh"))
    label = data.parent.name
    print(f"\n{label}: {minutes:g} min ({kind} clock), same split and threads"
          + ("; mesh without a map (pheno mesh), errors over the truth plant's" if truth.is_file() else ""))
    print(f"{'method':<10}{'threads':>8}{'steps':>7}{'PSNR dB':>9}{'aligned':>9}{'SSIM':>7}{'train s':>9}{'eval s':>8}"
          f"{'views':>6}{'Chamfer %':>10}{'height %':>9}{'crown %':>8}")
    for r in (ours, theirs):
        m = "".join(f"{r[k]:>{w}.2f}" if k in r else f"{'-':>{w}}"
                    for k, w in (("chamfer_pct", 10), ("height_pct", 9), ("crown_pct", 8)))
        al = f"{r['psnr_aligned']:>9.2f}" if r.get("psnr_aligned") is not None else f"{'-':>9}"
        print(f"{r['method']:<10}{r['threads']:>8}{r['steps']:>7}{r['psnr']:>9.2f}{al}{r['ssim']:>7.3f}"
              f"{r['train_s']:>9.0f}{r['eval_s']:>8.0f}{r['n_test']:>6}{m}")
    return {"peer": [ours, theirs], "minutes": minutes}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=ROOT / "work" / "bench" / "nerf")
    ap.add_argument("--only", choices=["curve", "occ", "speed", "mesh"], action="append",
                    help="mesh: pheno mesh without and with a map on each --scene (--budget minutes)")
    ap.add_argument("--eval", type=Path, metavar="NERF", help="time the held-out evaluation of this trained NeRF "
                    "folder (8 views at 320x240; --data: its transforms.json) and nothing else")
    ap.add_argument("--marks", default="2,5,10", help="minutes at which to evaluate")
    ap.add_argument("--clock", choices=["cpu", "wall"], default="wall")
    ap.add_argument("--occ-minutes", type=float, default=3.0)
    ap.add_argument("--speed-minutes", type=float, default=2.0)
    ap.add_argument("--sparse", type=int, default=10)
    ap.add_argument("--occ-sets", default="all,sparse", help="all and/or sparse (--sparse training views)")
    ap.add_argument("--downscale", type=float, default=1.0, help="for the occlusion runs")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--data", type=Path, help="a transforms.json (default: the plant datasets)")
    ap.add_argument("--scene", action="append", help="an issue-14 scene kind (ground, infinity, greenhouse, "
                    "pass, rows, topdown, lit); repeat for several")
    ap.add_argument("--peer", choices=["nerfacto"], help="run this peer beside phenocli (and nothing else)")
    ap.add_argument("--peer-venv", type=Path, default=ROOT / "work" / "peers" / "nerfstudio")
    ap.add_argument("--budget", type=float, default=2.0, help="--peer: minutes of training for each method")
    ap.add_argument("--threads", type=int, default=1, help="--peer: torch threads for both methods; --eval: "
                    "torch threads")
    args = ap.parse_args()
    datasets = [args.data] if args.data else []
    datasets += [scene_data(k, args.out) for k in args.scene or []]
    if args.eval:
        data = datasets[0] if datasets else Path(json.loads((args.eval / "config.json").read_text())["transforms"])
        row = eval_speed(args.eval, data, args.threads)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results_eval.json").write_text(json.dumps({str(args.eval): row}, indent=2) + "\n")
        return
    datasets = datasets or plant_data(args.out)
    if args.peer:
        res = {str(d): peer(d, args.out / "peer" / d.parent.name, args.budget, args.clock, args.threads,
                            args.peer_venv) for d in datasets}
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"results_peer_{args.clock}.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
        return
    only = set(args.only or ["curve", "occ", "speed"])
    if "mesh" in only:
        res = mesh_matrix(datasets, args.out, args.budget, args.clock, args.threads)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"results_mesh_{args.clock}.json").write_text(json.dumps(res, indent=2, default=str) + "\n")
        return
    import torch

    torch.set_num_threads(1)
    results: dict[str, Any] = {"clock": args.clock}
    for data in datasets:
        print(f"dataset {data.relative_to(ROOT) if data.is_relative_to(ROOT) else data}", file=sys.stderr)
        r: dict[str, Any] = {}
        if "curve" in only:
            r.update(curve(data, args.out, [float(x) for x in args.marks.split(",")], args.clock, args.repeats))
        if "occ" in only:
            r.update(occlusion(data, args.out, args.occ_minutes, args.clock, args.sparse, args.repeats,
                               tuple(args.occ_sets.split(",")), downscale=args.downscale))
        if "speed" in only:
            r.update(speed(data, args.out, args.clock, args.repeats, args.speed_minutes))
        results[str(data)] = r
    args.out.mkdir(parents=True, exist_ok=True)
    name = "results_" + "_".join(sorted(only)) + f"_{args.clock}.json"
    (args.out / name).write_text(json.dumps(results, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
