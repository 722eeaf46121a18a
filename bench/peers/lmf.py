"""Peer: a plain local-maximum filter (lidR's ``lmf(ws)`` with a fixed window) on a canopy
height model, the classical baseline of tree detection from airborne LiDAR.

Every cell that is the highest in the circular window of diameter ``ws`` around it, and at
least ``min_height`` tall, is a tree top (a flat top of equal cells is one top at its middle).
No window that follows the height, no crowns, no pit filling beyond the CHM's own.

    .venv/bin/python bench/peers/lmf.py CLOUD.laz [--ws 4] [--res 0.5]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


def lmf_tops(chm: F64, res: float, ws: float, min_height: float = 2.0) -> tuple[F64, F64]:
    """Tree tops of a CHM (ny, nx) with cells of ``res``: (k, 2) pixel positions (iy, ix) and
    (k,) heights, for a fixed window of diameter ``ws`` (m)."""
    from scipy import ndimage as ndi

    r = ws / (2 * res)
    k = math.ceil(r)
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    fp = xx * xx + yy * yy <= r * r + 1e-9
    peak = (chm >= ndi.maximum_filter(chm, footprint=fp, mode="nearest")) & (chm >= min_height)
    lab, n = ndi.label(peak, structure=np.ones((3, 3)))
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0)
    idx = np.arange(1, n + 1)
    pix = np.asarray(ndi.center_of_mass(peak, lab, idx), dtype=np.float64).reshape(-1, 2)
    return pix, np.asarray(ndi.maximum(chm, lab, idx), dtype=np.float64).reshape(-1)


def lmf_trees(xyz: F64, ws: float, res: float = 0.5, min_height: float = 2.0) -> F64:
    """(k, 3) tree tops (x, y, height) of a cloud, map frame: phenocli's ground and canopy
    height model (the same CHM the canopy path uses), then the plain filter."""
    from phenocli.perception.canopy import canopy_height_model
    from phenocli.perception.detect import DetectParams
    from phenocli.perception.ground import detection_ground

    p = DetectParams()
    origin = np.floor(xyz.min(axis=0))
    local = xyz - origin
    g = detection_ground(local, float(origin[2]), p.csf, p.terrain_resolution)
    chm = canopy_height_model(local[:, :2], g.terrain.above(local), res)
    pix, height = lmf_tops(chm.z, res, ws, min_height)
    xy = chm.grid.centers(pix[:, 0], pix[:, 1]) + origin[:2]
    return np.column_stack([xy, height])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("cloud", type=Path)
    ap.add_argument("--ws", type=float, default=4.0, help="window diameter (m)")
    ap.add_argument("--res", type=float, default=0.5, help="CHM cell (m)")
    args = ap.parse_args()
    from phenocli.io.pointcloud import read_cloud

    trees = lmf_trees(read_cloud(args.cloud).xyz, args.ws, args.res)
    print(f"{len(trees)} tree tops (window {args.ws:g} m, cells {args.res:g} m)")


if __name__ == "__main__":
    main()
