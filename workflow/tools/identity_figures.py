"""Identity across synthetic seasons: visits 0..K-1 of each scene made by synth/visits.py, each
mapped, detected and matched with ``pheno`` (in-process), scored against the visits' truth.

    .venv/bin/python workflow/tools/identity_figures.py WORKDIR [--visits 4] [--seeds 1 2] [--no-maps]
        [--kinds orchard greenhouse] [--config C]

Prints one line per visit and a summary per scene as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from phenocli.cli.main import main as pheno
from phenocli.io.registry import read_matched
from phenocli.io.truth import read_truth
from phenocli.season.evaluate import score_season
from phenocli.synth.lidar import LidarModel
from phenocli.synth.scene import SceneParams
from phenocli.synth.survey import DriveParams
from phenocli.synth.visits import VisitParams, synthesize_visit


def run(work: Path, kind: str, seed: int, n_visits: int, maps: bool, origin: tuple[float, float, float],
        config: Path | None = None) -> dict:
    p = SceneParams.defaults(kind)  # type: ignore[arg-type]
    p.origin = origin
    root = work / f"{kind}-{seed}"
    matched, truths = [], []
    for k in range(n_visits):
        v = root / f"v{k}"
        if not (v / "truth" / "truth.json").exists():
            synthesize_visit(v, p, seed, VisitParams(visit=k), LidarModel(columns=180, rate_hz=2.0, max_range=20.0),
                             DriveParams(speed=1.5))
        for args in (["map", f"{v}/survey.bag", "-o", f"{v}/map.ply"],
                     ["detect", f"{v}/map.ply", "-o", f"{v}/instances.json"]):
            if not Path(args[3]).exists():
                assert pheno([*args, "-q"]) == 0, args
        m = ["match", f"{v}/instances.json", "--registry", f"{root}/registry_v{k - 1}.json",
             "--registry-out", f"{root}/registry_v{k}.json", "-o", f"{v}/matched.json", "--visit", f"v{k}", "-q",
             "--date", VisitParams(visit=k).date(k)]
        if maps:
            m += ["--map", f"{v}/map.ply"]
        if config is not None:
            m += ["--config", str(config)]
        t0 = time.perf_counter()
        rc = pheno(m)
        tm = time.perf_counter() - t0
        if rc != 0:  # a visit refused (no plausible alignment): the season is scored up to it
            print(f"  {kind} seed {seed} v{k}: pheno match refused the visit (exit {rc})", flush=True)
            break
        matched.append(read_matched(v / "matched.json"))
        truths.append(read_truth(v))
        print(f"  {kind} seed {seed} v{k}: match {tm:.2f} s", flush=True)
    spacing = p.spacing
    score = score_season(matched, truths, radius=0.4 * spacing)
    for rec in score.visits:
        print("   ", json.dumps(rec))
    return score.summary()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("work", type=Path)
    ap.add_argument("--visits", type=int, default=4)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--no-maps", action="store_true")
    ap.add_argument("--kinds", nargs="+", default=["orchard", "greenhouse"], choices=["orchard", "greenhouse"])
    ap.add_argument("--utm", action="store_true", help="farm at +500000 m, +4000000 m")
    ap.add_argument("--config", type=Path, help="a pheno --config for pheno match (e.g. [match] own_reach = 0)")
    a = ap.parse_args()
    origin = (500000.0, 4000000.0, 100.0) if a.utm else (0.0, 0.0, 0.0)
    for kind in a.kinds:
        for seed in a.seeds:
            s = run(a.work, kind, seed, a.visits, not a.no_maps, origin, a.config)
            print(kind, seed, json.dumps(s), flush=True)


if __name__ == "__main__":
    main()
