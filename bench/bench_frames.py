"""Benchmark of ``pheno extract-frames`` and of SfM in ``pheno pose``.

1. Frames per second of extract-frames over the whole sample phenotyping bag (the one pass,
   sharpness, selection, writing) against plain rosbags reading + deserialising + decoding of
   the same messages (rosbags-image): our overhead should be small.
2. pycolmap SfM (SIFT on the CPU, sequential matching) on 60 frames of one sample plant.

    .venv/bin/python bench/bench_frames.py [--repeats 3] [--bag sample_data/orchard/phenotyping.bag]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bag", type=Path, default=ROOT / "sample_data" / "orchard" / "phenotyping.bag")
    ap.add_argument("--sfm-frames", type=int, default=60)
    args = ap.parse_args()

    from rosbags.image import compressed_image_to_cvimage

    from phenocli.frames import ExtractSettings, extract_frames
    from phenocli.io.frames import read_frames
    from phenocli.io.transforms import Intrinsics
    from phenocli.pose.sfm import run_sfm
    from phenocli.ros.bag import open_bag

    topic = "/camera/image_raw/compressed"
    plain, ours = [], []
    n = 0
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = Path(tmpd)
        for k in range(args.repeats):
            t0 = time.perf_counter()
            with open_bag(args.bag) as (reader, _info):
                conns = [c for c in reader.connections if c.topic == topic]
                n = 0
                for conn, _rec, raw in reader.messages(connections=conns):
                    compressed_image_to_cvimage(reader.deserialize(raw, conn.msgtype))
                    n += 1
            plain.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            rep = extract_frames(args.bag, tmp / f"all{k}", ExtractSettings(max_frames=100))
            ours.append(time.perf_counter() - t0)
        t_plain, t_ours = statistics.median(plain), statistics.median(ours)
        print(f"bag: {args.bag} ({n} CompressedImage frames, {rep.cuts['all']['kept']} kept)")
        print("| what | seconds (median) | frames/s |")
        print("|---|---|---|")
        print(f"| rosbags read + deserialise + decode | {t_plain:.2f} | {n / t_plain:.0f} |")
        print(f"| pheno extract-frames (whole bag, one pass, write 100) | {t_ours:.2f} | {n / t_ours:.0f} |")
        print(f"overhead: {t_ours / t_plain:.2f}x the plain read+decode "
              f"(last run: reading {rep.seconds_reading:.2f} s, decoding {rep.seconds_decoding:.2f} s, "
              f"ours {rep.seconds_ours:.2f} s, writing {rep.seconds_writing:.2f} s)")
        # SfM on one plant
        truth = args.bag.parent / "truth" / "truth.json"
        rep = extract_frames(args.bag, tmp / "plants",
                             ExtractSettings(instances=truth, max_frames=args.sfm_frames))
        best = max(rep.cuts, key=lambda c: rep.cuts[c]["kept"])
        fs = read_frames(tmp / "plants" / best)
        names = [f.file for f in fs.frames]
        ki = json.loads(truth.read_text())["phenotyping"]["intrinsics"]
        k = Intrinsics(ki["fl_x"], ki["fl_y"], ki["cx"], ki["cy"], ki["w"], ki["h"])
        t0 = time.perf_counter()
        res = run_sfm(fs.root, names, tmp / "sfm", k, matching="sequential")
        t_sfm = time.perf_counter() - t0
        print(f"SfM ({best}, {len(names)} frames, {k.w}x{k.h}, sequential): {t_sfm:.1f} s, "
              f"{len(res.T_world_cam)} registered; " + ", ".join(f"{a} {b:.1f} s" for a, b in res.seconds.items()))


if __name__ == "__main__":
    main()
