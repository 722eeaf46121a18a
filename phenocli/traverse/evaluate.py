"""Traversability against the synthetic farm's truth: ditch recall and slope error."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from phenocli.io.grid import TraverseGrid
from phenocli.io.truth import Truth

__all__ = ["evaluate_traverse", "truth_slope_grid"]


def truth_slope_grid(grid: TraverseGrid, truth: Truth) -> np.ndarray:
    """(ny, nx) float64 slope (radians) of the truth terrain mesh per cell (face-area weighted
    mean of the faces whose centroid falls in the cell); NaN where no face falls."""
    import trimesh

    m = trimesh.load(truth.root / truth.terrain, force="mesh", process=False)
    v = np.asarray(m.vertices)
    f = np.asarray(m.faces)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = np.linalg.norm(n, axis=1)
    ok = area > 0
    s = np.arccos(np.clip(np.abs(n[ok, 2]) / area[ok], 0, 1))
    cen = v[f[ok]].mean(axis=1)[:, :2]
    inside = grid.inside(cen)
    iy, ix = grid.cell_of(cen[inside])
    ny, nx = grid.shape
    k = iy * nx + ix
    w = area[ok][inside]
    num = np.bincount(k, weights=s[inside] * w, minlength=ny * nx)
    den = np.bincount(k, weights=w, minlength=ny * nx)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (num / den).reshape(ny, nx)


def evaluate_traverse(grid: TraverseGrid, truth: Truth, margin: float = 1.0) -> dict[str, Any]:
    """Ditch recall (its cells flagged as obstacles) and the slope error on open sloped ground.

    Open ground: known cells farther than ``margin`` from any θ = 1 cell (plants, posts), from the
    ditch and from the map's unknown border (the cube there holds obstacle points or none).
    """
    import shapely
    from scipy.ndimage import binary_dilation

    out: dict[str, Any] = {"scene": truth.scene}
    ny, nx = grid.shape
    iy, ix = np.mgrid[0:ny, 0:nx]
    cen = grid.centers(iy.ravel(), ix.ravel())
    obst = grid.obstacles()
    r = max(1, math.ceil(margin / grid.resolution))
    disk = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r
    ditch_mask = np.zeros((ny, nx), bool)
    ditch = truth.meta.get("ditch")
    if ditch:
        poly = shapely.Polygon(ditch["polygon"])
        ditch_mask = shapely.contains_xy(poly, cen[:, 0], cen[:, 1]).reshape(ny, nx)
        n_d = int(ditch_mask.sum())
        out["ditch"] = {"cells": n_d, "recall": float(obst[ditch_mask].mean()) if n_d else None,
                        "recall_known_only": float((grid.cost >= grid.obstacle_threshold)[ditch_mask].mean())
                        if n_d else None, "unknown_fraction": float((~grid.known[ditch_mask]).mean())
                        if n_d else None}
    true_s = truth_slope_grid(grid, truth)
    near_bad = binary_dilation((grid.collision >= 1.0) | ditch_mask | ~grid.known, structure=disk)
    open_ground = grid.known & ~near_bad & np.isfinite(true_s)
    err = np.degrees(np.abs(grid.slope - true_s))[open_ground]
    out["slope"] = {
        "truth_slope_deg": float(truth.meta.get("slope_deg", 0.0)),
        "cells": int(open_ground.sum()),
        "true_median_deg": float(np.degrees(np.median(true_s[open_ground]))) if err.size else None,
        "est_median_deg": float(np.degrees(np.median(grid.slope[open_ground]))) if err.size else None,
        "abs_err_median_deg": float(np.median(err)) if err.size else None,
        "abs_err_p95_deg": float(np.percentile(err, 95)) if err.size else None,
        "within_2deg": float((err <= 2.0).mean()) if err.size else None,
    }
    out["known_fraction"] = float(grid.known.mean())
    out["obstacle_fraction"] = float(obst.mean())
    return out
