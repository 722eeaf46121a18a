"""The farm matrix: seeded farms from ``pheno synth --vary``, each run through the chain as a user
runs it, scored against its truth with the project's own ``pheno eval`` commands.

    python bench/bench_farms.py                      # 30 farms (seeds 0-29) in a temporary folder
    python bench/bench_farms.py --farms 40 --work /tmp/farms --json farms.json
    python bench/bench_farms.py --seeds 3,7,11       # these seeds only
    python bench/bench_farms.py --quick              # 3 farms

Each farm is ``pheno synth OUT --vary --seed S --kind K``: the kind of seed S is kind S mod 6
(orchard, greenhouse, vineyard, nursery, forest, field), so all kinds are alike in the matrix
(``--any-kind`` draws the kind from the seed too).

Per farm: ``synth --vary`` -> ``map`` (the airborne view writes map.ply itself) -> ``detect`` ->
``eval detect`` -> ``graph`` -> ``traverse`` -> ``eval traverse`` -> ``plan --all``. A stage that
fails is a row entry (its exit code and last error line), never the end of the benchmark; later
stages that need its output are skipped. Pass marks:

- detect: recall and precision >= 0.95 and mean position error <= 0.06 m;
- traverse: hazard-vs-safe ranking AUC of the cost >= 0.99 (farms with hazards), every ramp's
  median slope error <= 2°;
- plan: every target that the planner did not skip as unreachable is covered, no turn-round in
  an aisle, clearance kept (the share of all targets covered is reported beside it); scored
  only on farms whose every aisle leaves room for the robot by the truth (``_aisle_room``: the
  narrowest gap between two facing crowns of neighbouring rows at least the robot's width plus
  its margins plus a traverse cell on each side, since a crown's edge marks its whole cell), the
  rest are "n/a".
  ``plan_pass_all_targets`` is the stricter rate: every detected target covered, none skipped.

With ``--methods`` (default ``classical,learned,fused``) the map is also detected by each other
method of ``pheno detect --method`` and all are scored by one ``pheno eval detect`` on the same
truth: the table gets an R/P/pass column per method, the pass rates a line per method. The chain
(graph, plan) runs on the classical instances. Farms whose seed and kind are among the shipped
model's training farms are marked ``seen`` (the learned pass rate is also given without them).

Prints one row per farm and the pass rate per stage, and writes every row as JSON. Columns: R, P
and pos (mean position error, m) of ``eval detect``; AUC, safe-ob (share of safe cells marked
obstacle) and ramp° (worst ramp's median slope error) of ``eval traverse``; cov (share of the
detected targets covered), covR (of those the planner did not skip), turn (turn-rounds in
aisles) and skip (targets skipped as unreachable) of ``plan --all``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phenocli.synth.variety import FARM_KINDS, draw_farm, farm_record  # noqa: E402
from phenocli.traverse.risk import TraverseParams  # noqa: E402

QUICK_SEEDS = (31, 152, 26)
"""An orchard with a platform, terrace and boulders (ground, UTM), a curved vineyard, an airborne orchard."""
STAGE_TIMEOUT_S = 1200
"""A stage running longer than this counts as failed (s)."""


@dataclass(frozen=True)
class Marks:
    """The issue's goals."""

    recall: float = 0.95
    precision: float = 0.95
    position_error: float = 0.06
    auc: float = 0.99
    ramp_error_deg: float = 2.0
    robot_width: float = 0.6
    robot_margin: float = 0.1
    """Plan's RobotParams defaults (the greenhouse recipe's for greenhouses)."""


def _pheno(args: list[str], log: Path) -> tuple[int, float, str]:
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-m", "phenocli.cli.main", *args], capture_output=True, text=True,
                              cwd=ROOT, timeout=STAGE_TIMEOUT_S)
        rc, err = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired:
        rc, err = 124, f"timed out after {STAGE_TIMEOUT_S} s"
    dt = time.perf_counter() - t0
    with log.open("a") as f:
        f.write(f"$ pheno {' '.join(args)}\n(rc {rc}, {dt:.1f} s)\n{err}\n")
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    errs = [ln for ln in lines if ln.startswith("error")]
    last = (errs[-1] if errs else lines[-1] if lines else "")[:300]
    return rc, dt, last


def _aisle_room(truth_json: Path, robot_width: float, margin: float,
                cell: float = TraverseParams.resolution) -> tuple[float, bool]:
    """The narrowest aisle of the farm by its truth (m) and whether the robot fits through every
    aisle: per pair of neighbouring rows, the least gap across the rows between two crowns that
    face each other (their boxes overlap along the row), less nothing; roomy when that is at
    least the robot's width, its margins and one traverse cell on each side (a crown's edge marks
    its whole cell as collision). The outer sides of the first and last rows are open."""
    d = json.loads(truth_json.read_text())
    th = float(d["row_yaw"])
    along, across = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
    rows: dict[int, list[dict[str, Any]]] = {}
    for pl in d["plants"]:
        rows.setdefault(int(pl["row"]), []).append(pl)
    keys = sorted(rows)
    gaps = []
    for a, b in itertools.pairwise(keys):
        ca = np.array([q["center"][:2] for q in rows[a]])
        cb = np.array([q["center"][:2] for q in rows[b]])
        sa = np.array([q["size"][:2] for q in rows[a]])
        sb = np.array([q["size"][:2] for q in rows[b]])
        dd = cb[None] - ca[:, None]
        face = np.abs(dd @ along) < 0.5 * (sa[:, None, 0] + sb[None, :, 0])
        gap = np.abs(dd @ across) - 0.5 * (sa[:, None, 1] + sb[None, :, 1])
        if face.any():
            gaps.append(float(gap[face].min()))
    free = min(gaps) if gaps else math.inf
    return round(free, 3), free >= robot_width + 2 * margin + 2 * cell


def _training_farms(model: str = "default") -> set[tuple[int, str]]:
    """(seed, kind) of the farms the detector model was trained on (recorded in it)."""
    from phenocli.perception.learned.infer import load_model

    farms = (load_model(model, "cpu").meta.get("training") or {}).get("farms") or []
    # a farm drawn with a forced view is another farm than the generator's own draw of its seed
    return {(int(f["seed"]), str(f["kind"])) for f in farms if "seed" in f and not f.get("view_forced")}


def _score(e: dict[str, Any], marks: Marks) -> dict[str, Any]:
    out = {"recall": e["recall"], "precision": e["precision"], "position_error": e["mean_position_error"],
           "true": e["true"], "detected": e["detected"]}
    out["pass"] = bool(e["recall"] >= marks.recall and e["precision"] >= marks.precision
                       and e["mean_position_error"] is not None and e["mean_position_error"] <= marks.position_error)
    return out


def run_farm(seed: int, work: Path, marks: Marks, kind: str | None = None,
             methods: tuple[str, ...] = ("classical",), seen: frozenset[tuple[int, str]] = frozenset()
             ) -> dict[str, Any]:
    spec = draw_farm(seed, kind)  # type: ignore[arg-type]
    rec = farm_record(spec)
    d = work / f"farm_{seed:03d}"
    d.mkdir(parents=True, exist_ok=True)
    log = d / "chain.log"
    log.write_text("")
    row: dict[str, Any] = {"seed": seed, "kind": spec.kind, "view": spec.sensor.view, "rows": spec.layout.rows,
                           "features": rec["key_features"][3:], "stages": {}}
    st = row["stages"]

    def stage(name: str, args: list[str]) -> bool:
        rc, dt, err = _pheno(args, log)
        st[name] = {"rc": rc, "s": round(dt, 1)} | ({"error": err} if rc else {})
        return rc == 0

    ok = stage("synth", ["synth", str(d), "--vary", "--seed", str(seed), *(["--kind", kind] if kind else []),
                         "--no-phenotyping", "-q"])
    if not ok:
        return row
    truth_json = d / "truth" / "truth.json"
    row["plants"] = len(json.loads(truth_json.read_text())["plants"])
    placed = json.loads(truth_json.read_text())["farm"]["key_features"]
    row["features"] = placed[3:]
    m = d / "map.ply"
    map_ok = spec.sensor.view == "airborne" or stage("map", ["map", str(d / "survey.bag"), "-o", str(m), "-q"])
    row["seen_in_training"] = (seed, spec.kind) in seen
    if map_ok and stage("detect", ["detect", str(m), "-o", str(d / "instances.json"), "-q"]):
        others = [mt for mt in methods if mt != "classical"
                  and stage(f"detect_{mt}", ["detect", str(m), "-o", str(d / f"instances_{mt}.json"),
                                             "--method", mt, "-q"])]
        files = [str(d / "instances.json"), *(str(d / f"instances_{mt}.json") for mt in others)]
        if stage("eval_detect", ["eval", "detect", *files, "--truth", str(d),
                                 "-o", str(d / "detect_eval.json"), "-q"]):
            e = json.loads((d / "detect_eval.json").read_text())
            runs = e.get("runs", [e])
            row["detect"] = _score(runs[0], marks)
            row["detect_by_method"] = {mt: _score(r, marks) for mt, r in zip(["classical", *others], runs,
                                                                              strict=True)}
        stage("graph", ["graph", str(d / "instances.json"), "-o", str(d / "graph.json"), "-q"])
    if map_ok and stage("traverse", ["traverse", str(m), "-o", str(d / "traverse.npz"), "-q"]) and stage(
            "eval_traverse", ["eval", "traverse", str(d / "traverse.npz"), "--truth", str(d),
                              "-o", str(d / "traverse_eval.json"), "-q"]):
        hz = json.loads((d / "traverse_eval.json").read_text()).get("hazards", {})
        ramps = [r["abs_err_median_deg"] for r in hz.get("ramps", [])
                 if r["abs_err_median_deg"] is not None and r.get("scored", True)]
        row["traverse"] = {"auc": hz.get("auc"), "safe_obstacle_fraction": hz.get("safe_obstacle_fraction"),
                           "hazard_obstacle_fraction": hz.get("hazard_obstacle_fraction"),
                           "ramp_err_deg": ramps, "hazard_cells": hz.get("hazard_cells"),
                           "by_kind": {k: v["obstacle_fraction"] for k, v in hz.get("by_kind", {}).items()}}
        auc_ok = hz.get("auc") is None or hz["auc"] >= marks.auc
        row["traverse"]["pass"] = bool(auc_ok and all(r <= marks.ramp_error_deg for r in ramps))
    if (d / "graph.json").is_file() and (d / "traverse.npz").is_file():
        gh = spec.kind == "greenhouse"
        site = ["--config", str(ROOT / "recipes" / "greenhouse.toml")] if gh else []
        width, margin = (0.3, 0.06) if gh else (marks.robot_width, marks.robot_margin)
        free, roomy = _aisle_room(truth_json, width, margin)
        ok = stage("plan", ["plan", str(d / "graph.json"), "--traverse", str(d / "traverse.npz"), "--all",
                            "-o", str(d / "plan.json"), *site, "-q"])
        row["plan"] = {"aisle_free_m": free, "roomy": roomy}
        if ok:
            s = json.loads((d / "plan.json").read_text()).get("stats", {})
            skipped = int(s.get("skipped", 0))  # targets the planner named unreachable, with their reasons
            reachable = int(s.get("targets", 0)) - skipped
            row["plan"].update({
                "targets": s.get("targets"), "covered": s.get("covered"), "skipped": skipped,
                "coverage": (s.get("covered", 0) / s["targets"]) if s.get("targets") else None,
                "coverage_of_reachable": (s.get("covered", 0) / reachable) if reachable > 0 else None,
                "min_clearance_m": s.get("min_clearance_m"), "required_clearance_m": s.get("required_clearance_m"),
                "turn_rounds_in_aisles": s.get("turn_rounds_in_aisles")})
            p = row["plan"]
            complete = (p["coverage_of_reachable"] == 1.0 and p["turn_rounds_in_aisles"] == 0
                        and p["min_clearance_m"] is not None and p["required_clearance_m"] is not None
                        and p["min_clearance_m"] >= p["required_clearance_m"] - 1e-3)
            p["pass"] = bool(complete) if roomy else None
        else:
            row["plan"]["pass"] = False if roomy else None
    return row


def _fmt(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _mark(ok: bool | None) -> str:
    return "n/a" if ok is None else ("ok" if ok else "FAIL")


def _methods(rows: list[dict[str, Any]]) -> list[str]:
    return [mt for mt in ("learned", "fused") if any(mt in r.get("detect_by_method", {}) for r in rows)]


def print_table(rows: list[dict[str, Any]]) -> None:
    extra = _methods(rows)
    head = (f"{'seed':>4} {'kind':<10} {'view':<8} {'rows':>4} {'R':>5} {'P':>5} {'pos':>6} {'det':>4} "
            + "".join(f"{mt[0] + 'R':>5} {mt[0] + 'P':>5} {mt[0] + 'pos':>6} {mt[:3]:>4} " for mt in extra) +
            f"{'AUC':>6} {'safe-ob':>7} {'ramp°':>6} {'trv':>4} {'cov':>5} {'covR':>5} {'turn':>4} {'plan':>4} "
            f"{'skip':>4}  failed / features")
    print(head)
    for r in rows:
        dt, tr, pl = r.get("detect", {}), r.get("traverse", {}), r.get("plan", {})
        failed = [f"{k}: {v.get('error', '')[:90]}" for k, v in r["stages"].items() if v["rc"]]
        ramp = max(tr.get("ramp_err_deg") or [float("nan")]) if tr.get("ramp_err_deg") else None
        print(f"{r['seed']:>4} {r['kind']:<10} {r['view']:<8} {r['rows']:>4} {_fmt(dt.get('recall')):>5} "
              f"{_fmt(dt.get('precision')):>5} {_fmt(dt.get('position_error'), 3):>6} "
              f"{_mark(dt.get('pass')) if dt else '-':>4} "
              + "".join(f"{_fmt(bm.get('recall')):>5} {_fmt(bm.get('precision')):>5} "
                        f"{_fmt(bm.get('position_error'), 3):>6} {_mark(bm.get('pass')) if bm else '-':>4} "
                        for bm in (r.get("detect_by_method", {}).get(mt, {}) for mt in extra))
              + f"{_fmt(tr.get('auc'), 3):>6} "
              f"{_fmt(tr.get('safe_obstacle_fraction'), 3):>7} {_fmt(ramp, 1):>6} "
              f"{_mark(tr.get('pass')) if tr else '-':>4} {_fmt(pl.get('coverage')):>5} "
              f"{_fmt(pl.get('coverage_of_reachable')):>5} "
              f"{_fmt(pl.get('turn_rounds_in_aisles')):>4} {_mark(pl.get('pass')) if pl else '-':>4} "
              f"{_fmt(pl.get('skipped')):>4}  "
              f"{'(seen) ' if r.get('seen_in_training') else ''}"
              f"{'; '.join(failed) if failed else ' '.join(r.get('features', []))}")


def pass_rates(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"farms": len(rows)}
    for stage in ("synth", "map", "detect", "graph", "traverse", "plan"):
        ran = [r for r in rows if stage in r["stages"]]
        out[f"{stage}_ran_ok"] = f"{sum(r['stages'][stage]['rc'] == 0 for r in ran)}/{len(ran)}"
    for key in ("detect", "traverse", "plan"):
        for view in ("all", "ground", "airborne"):
            scored = [r[key]["pass"] for r in rows if key in r and r[key].get("pass") is not None
                      and view in ("all", r["view"])]
            name = f"{key}_pass" + ("" if view == "all" else f"_{view}")
            out[name] = _rate(scored)
    # stricter: every detected target covered, none skipped as unreachable
    strict = [bool(r["plan"]["pass"]) and r["plan"].get("coverage") == 1.0 for r in rows
              if r.get("plan", {}).get("pass") is not None]
    out["plan_pass_all_targets"] = _rate(strict)
    for mt in _methods(rows) + (["classical"] if _methods(rows) else []):
        for view in ("all", "ground", "airborne"):
            scored = [r["detect_by_method"][mt]["pass"] for r in rows if mt in r.get("detect_by_method", {})
                      and view in ("all", r["view"])]
            out[f"detect_pass_{mt}" + ("" if view == "all" else f"_{view}")] = _rate(scored)
        unseen = [r["detect_by_method"][mt]["pass"] for r in rows
                  if mt in r.get("detect_by_method", {}) and not r.get("seen_in_training")]
        out[f"detect_pass_{mt}_unseen_farms"] = _rate(unseen)
    return out


def _rate(scored: list[bool]) -> str:
    return f"{sum(scored)}/{len(scored)}" + (f" ({100 * sum(scored) / len(scored):.0f} %)" if scored else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, help="Folder for the farms (default: a temporary one, removed after).")
    ap.add_argument("--farms", type=int, default=30, help="Number of farms, seeds 0..N-1.")
    ap.add_argument("--seeds", help="Comma-separated seeds instead of --farms.")
    ap.add_argument("--quick", action="store_true", help=f"Three farms (seeds {QUICK_SEEDS}).")
    ap.add_argument("--json", type=Path, help="Write every row here (default WORK/farms.json).")
    ap.add_argument("--show", type=Path, help="Only print the table of a JSON this benchmark wrote.")
    ap.add_argument("--any-kind", action="store_true",
                    help="Draw each farm's kind too; by default seed S is of kind S mod 6 "
                    f"({', '.join(FARM_KINDS)}), so every kind is in the matrix alike.")
    ap.add_argument("--methods", default="classical,learned,fused",
                    help="Detection methods to score side by side (pheno detect --method); the chain uses "
                         "classical.")
    a = ap.parse_args()
    methods = tuple(mt.strip() for mt in a.methods.split(",") if mt.strip())
    seen = frozenset(_training_farms()) if set(methods) - {"classical"} else frozenset()
    if a.show:
        shown = json.loads(a.show.read_text())["rows"]
        print_table(shown)
        print("\npass rates: " + ", ".join(f"{k} {v}" for k, v in pass_rates(shown).items()))
        return
    seeds = list(QUICK_SEEDS) if a.quick else ([int(s) for s in a.seeds.split(",")] if a.seeds
                                               else list(range(a.farms)))
    tmp = None if a.work else tempfile.TemporaryDirectory(prefix="farms-")
    work = a.work or Path(tmp.name)  # type: ignore[union-attr]
    work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    out = a.json or work / "farms.json"
    for k, seed in enumerate(seeds):
        kind = None if a.any_kind or a.quick else FARM_KINDS[seed % len(FARM_KINDS)]
        row = run_farm(seed, work, Marks(), kind, methods, seen)
        rows.append(row)
        print(f"[{k + 1}/{len(seeds)}] seed {seed} {row['kind']} done, {time.perf_counter() - t0:.0f} s",
              file=sys.stderr, flush=True)
        out.write_text(json.dumps({"rows": rows, "pass_rates": pass_rates(rows)}, indent=1))
    print_table(rows)
    rates = pass_rates(rows)
    print("\npass rates: " + ", ".join(f"{k} {v}" for k, v in rates.items()))
    print(f"total {time.perf_counter() - t0:.0f} s; rows in {out}")
    if tmp is not None and a.json is None:
        print("(the temporary work folder is removed; pass --work or --json to keep the rows)")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
