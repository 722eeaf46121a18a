"""Benchmark of mesh extraction: a 256³ density grid and a 2048² texture.

Prints the split between grid queries, marching cubes, clean-up, UV unwrapping and baking
(medians of --repeats runs). The field is a trained NeRF folder when given (``--nerf DIR``), with
its training cameras as ``pheno mesh`` uses them (the surface threshold, closing unseen space,
dropping faces no camera sees), else an analytic tree-shaped field, so the meshing cost is
measured on its own.

    .venv/bin/python bench/bench_mesh.py [--nerf nerf/plant_3] [--uv lscm|xatlas] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any


def _field(nerf: str | None) -> Any:
    if nerf:
        from phenocli.meshing.nerf_field import NerfRadianceField

        return NerfRadianceField(nerf)
    from phenocli.meshing.field import AnalyticField

    return AnalyticField([[0, 0, 1.5], [0, 0, 0.5]], [[0.6, 0.45, 0.5], [0.06, 0.06, 0.5]],
                         [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2]])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nerf", default=None)
    ap.add_argument("--uv", default="lscm", choices=["lscm", "xatlas"])
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--texture", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from phenocli.meshing.pipeline import MeshSettings, extract_mesh

    f = _field(args.nerf)
    cams = None
    if args.nerf:
        from phenocli.meshing.nerf_field import cameras

        cams = cameras(args.nerf)
    runs: list[dict[str, float]] = []
    faces = 0
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = extract_mesh(f, MeshSettings(resolution=args.resolution, texture_size=args.texture, uv=args.uv), cams)
        res.timings["total"] = time.perf_counter() - t0
        runs.append(res.timings)
        faces = len(res.artefact.faces)
    keys = ["grid_query", "fill_unseen", "marching_cubes", "clean_decimate", "vertex_colors", "uv", "bake_raster",
            "bake_query", "bake_pad", "total"]
    med = {k: statistics.median(r.get(k, 0.0) for r in runs) for k in keys}
    src = f"NeRF {args.nerf} ({len(cams or [])} cameras)" if args.nerf else "analytic field"
    print(f"mesh extraction: {args.resolution}^3 grid, {args.texture}^2 texture, --uv {args.uv}, {src}, "
          f"{faces} faces (median of {args.repeats})")
    print(f"{'stage':<20}{'seconds':>10}{'share':>8}")
    for k in keys:
        print(f"{k:<20}{med[k]:>10.2f}{med[k] / med['total']:>8.0%}")


if __name__ == "__main__":
    main()
