"""Benchmark: ``pheno detect`` beyond the sample farm, on the real clouds of ../shared/data.

- ``lidr/MixedConifer.laz`` (airborne, height-normalised, lidR's own tree segmentation as a
  ``treeID`` per point): trees of 10 m or more, the truth's tree top the highest point of each
  segment, detections (their tree tops) matched one-to-one within 2 m (Hungarian): F1 of ours
  (``auto``, which chooses canopy) against the peer, a plain local-maximum filter with fixed windows of 3, 4 and
  5 m on the same canopy height model (``bench/peers/lmf.py``).
- ``spanner/{ALS,UAS,MLS}_Clip.laz``: one pine plot from the air, a drone and a handheld mobile
  scanner (same UTM frame; the TLS clip is in a local frame and skipped): trees of 10 m or
  more found from each, and how each pair agrees (count difference, share of the instance
  centres matched within 1.5 m), with ``auto`` and with ``--mode canopy`` forced.
- ``treels/pine_plot.laz`` (terrestrial, stems seen: ``auto`` should choose stems) and
  ``lidr/Megaplot.laz`` (airborne, no truth): the count and the mode chosen.

Prints one table: dataset, method, n found, F1 or agreement, seconds.

    .venv/bin/python bench/bench_canopy.py [--data ../shared/data] [--png DIR] [--method classical|learned|fused]
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

MIN_TREE = 10.0
"""Trees of this height (m) or more are scored (the issue's dominant trees)."""
RADIUS_TRUTH = 2.0
RADIUS_SENSORS = 1.5


def _las(path: Path) -> tuple[np.ndarray, Any]:
    import laspy

    las = laspy.read(str(path))
    return np.column_stack([las.x, las.y, las.z]).astype(np.float64), las


def _ours(xyz: np.ndarray, mode: str = "auto", png: Path | None = None,
          title: str = "", top: bool = False, method: str = "classical") -> tuple[np.ndarray, str, float]:
    """(k, 4) x, y, height, at the footprint's edge (0/1) of the trees found, the mode used,
    seconds. The position is the instance's centre (the crown's centre on the canopy path), or
    with ``top`` the tree top (``extra["top"]``: what a treeID segment's highest point is)."""
    from phenocli.perception.detect import DetectParams, detect

    t = time.perf_counter()
    det = detect(xyz, DetectParams(mode=mode, method=method))  # type: ignore[arg-type]
    sec = time.perf_counter() - t
    inst = det.instances.instances
    out = np.array([[*(i.extra.get("top", i.center[:2]) if top else i.center[:2]), i.height,
                     float(i.extra.get("at_edge", False))] for i in inst]).reshape(-1, 4)
    if png is not None:
        from phenocli.io.pointcloud import Cloud
        from phenocli.perception.preview import render_detection

        render_detection(det, png, Cloud(xyz), title=title)
    return out, str(det.stats["mode"]), sec


def row(rows: list[list[str]], *cells: Any) -> None:
    rows.append([str(c) for c in cells])
    print("  ".join(f"{c:<14}" for c in rows[-1]), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    ap.add_argument("--png", type=Path, default=None, help="write crown pictures here")
    ap.add_argument("--method", default="classical", choices=["classical", "learned", "fused"],
                    help="pheno detect --method for our rows (default classical)")
    args = ap.parse_args()
    from peers.lmf import lmf_trees

    from phenocli.evaluation.detect import agreement, segment_tops, tops_f1

    pc = args.data / "pointclouds"
    if not pc.is_dir():
        print(f"no real data at {pc} (a user's clone has none): skipped")
        return
    png = args.png
    if png is not None:
        png.mkdir(parents=True, exist_ok=True)
    rows: list[list[str]] = []
    row(rows, "dataset", "method", "n found", "F1/agreement", "seconds")

    xyz, las = _las(pc / "lidr" / "MixedConifer.laz")
    tops, _ = segment_tops(xyz, np.asarray(las.treeID))
    truth = tops[tops[:, 2] >= MIN_TREE]
    ours, mode, sec = _ours(xyz, png=png and png / "MixedConifer.png", title="MixedConifer", top=True,
                            method=args.method)
    m = tops_f1(ours[ours[:, 2] >= MIN_TREE], truth, RADIUS_TRUTH)
    row(rows, "MixedConifer", f"ours ({mode})", m["detected"], f"F1 {m['f1']:.3f}", f"{sec:.2f}")
    for ws in (3.0, 4.0, 5.0):
        t = time.perf_counter()
        peer = lmf_trees(xyz, ws)
        sec = time.perf_counter() - t
        m = tops_f1(peer[peer[:, 2] >= MIN_TREE], truth, RADIUS_TRUTH)
        row(rows, "MixedConifer", f"lmf ws={ws:g}", m["detected"], f"F1 {m['f1']:.3f}", f"{sec:.2f}")
    print(f"  (truth: {len(truth)} treeID segments of {MIN_TREE:g} m or more; "
          f"recall/precision of ours in the F1)")

    for mode in ("auto", "canopy"):
        found = {}
        for s in ("ALS", "UAS", "MLS"):
            xyz, _ = _las(pc / "spanner" / f"{s}_Clip.laz")
            trees, used, sec = _ours(xyz, mode, png=png and png / f"spanner_{s}_{mode}.png", method=args.method,
                                     title=f"spanner {s} ({mode})")
            found[s] = trees[trees[:, 2] >= MIN_TREE]
            row(rows, f"spanner {s}", f"ours ({used})", len(found[s]), "", f"{sec:.2f}")
        for a, b in itertools.combinations(found, 2):
            g = agreement(found[a], found[b], RADIUS_SENSORS)
            row(rows, f"spanner {a}-{b}", f"ours ({mode})", f"{g['n_a']}/{g['n_b']}",
                f"count {100 * g['count_difference']:.0f} %, matched {100 * g['matched_share']:.0f} %", "")

    for name, path in (("pine_plot", pc / "treels" / "pine_plot.laz"),
                       ("Megaplot", pc / "lidr" / "Megaplot.laz")):
        xyz, _ = _las(path)
        trees, used, sec = _ours(xyz, png=png and png / f"{name}.png", title=name, method=args.method)
        row(rows, name, f"ours ({used})", len(trees),
            f"{int((trees[:, 2] >= MIN_TREE).sum())} of {MIN_TREE:g} m+", f"{sec:.2f}")


if __name__ == "__main__":
    main()
