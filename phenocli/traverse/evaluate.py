"""Traversability against the synthetic farm's truth: ditch recall and slope error; on a drawn
farm (``pheno synth --vary``) also the ranking of hazard against safe cells by cost (AUC), the
share of safe cells marked obstacle, and each ramp's slope error, from ``truth/terrain.npz``."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from phenocli.io.grid import TraverseGrid
from phenocli.io.truth import Truth

__all__ = ["RAMP_EDGE", "RAMP_MIN_CELLS", "RAMP_MIN_SHARE", "evaluate_hazards", "evaluate_traverse", "ranking_auc",
           "truth_slope_grid"]

RAMP_MIN_CELLS = 20
"""A ramp seen on fewer cells (0.2 m² at 0.1 m) is listed but not scored: one hidden behind its
platform leaves a few rim cells whose plane is the platform's."""
RAMP_MIN_SHARE = 0.25
"""... nor one seen on under this share of its cells (matrix farm 6: 32 cells along one rim of a
ramp the survey passed behind its platform, 8.4° off; the rest unknown, so an obstacle)."""

RAMP_EDGE = 0.25
"""A ramp's slope is scored this far inside its outline (m): at its foot, top and sides the plane
fit sees the ground, the platform or the drop beside it."""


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
    hz = evaluate_hazards(grid, truth)
    if hz is not None:
        out["hazards"] = hz
    return out


def ranking_auc(positive: np.ndarray, negative: np.ndarray) -> float | None:
    """P(a positive scores above a negative), ties counting half: the Mann-Whitney U over
    n_pos * n_neg (the ROC AUC); None when either side is empty."""
    from scipy.stats import rankdata

    n_p, n_n = len(positive), len(negative)
    if n_p == 0 or n_n == 0:
        return None
    ranks = rankdata(np.concatenate([positive, negative]).astype(np.float64))
    u = float(ranks[:n_p].sum()) - n_p * (n_p + 1) / 2
    return u / (n_p * n_n)


def evaluate_hazards(grid: TraverseGrid, truth: Truth) -> dict[str, Any] | None:
    """Hazard truth of a drawn farm against the grid; None when the truth has no terrain grid.

    Every grid cell takes the truth cell under its centre. Hazard cells count whether the map saw
    them or not (an unseen hole keeps the unknown cost); safe cells count where the map saw them
    (``known``), since ground hidden behind a wall is no error of the grid.
    """
    import shapely

    from phenocli.io.npz import read_npz

    name = truth.meta.get("terrain_grid")
    if not name:
        return None
    t = read_npz(truth.root / str(name), required=("hazard", "safe", "slope_deg", "origin", "resolution"))
    ny, nx = grid.shape
    iy, ix = np.mgrid[0:ny, 0:nx]
    cen = grid.centers(iy.ravel(), ix.ravel())
    o, r = t["origin"], float(t["resolution"])
    ty = np.floor((cen[:, 1] - o[1]) / r).astype(np.intp)
    tx = np.floor((cen[:, 0] - o[0]) / r).astype(np.intp)
    th, tw = t["hazard"].shape
    inside = (ty >= 0) & (ty < th) & (tx >= 0) & (tx < tw)
    hazard = np.zeros(ny * nx, bool)
    safe = np.zeros(ny * nx, bool)
    hazard[inside] = t["hazard"][ty[inside], tx[inside]]
    safe[inside] = t["safe"][ty[inside], tx[inside]]
    cost = grid.cost.ravel().astype(np.float64)
    known = grid.known.ravel()
    safe_seen = safe & known
    obst = cost >= grid.obstacle_threshold
    out: dict[str, Any] = {
        "hazard_cells": int(hazard.sum()), "safe_cells": int(safe_seen.sum()),
        "safe_unseen_fraction": float((safe & ~known).sum() / max(int(safe.sum()), 1)),
        "auc": ranking_auc(cost[hazard], cost[safe_seen]),
        "safe_obstacle_fraction": float(obst[safe_seen].mean()) if safe_seen.any() else None,
        "hazard_obstacle_fraction": float(obst[hazard].mean()) if hazard.any() else None,
    }
    by_kind: dict[str, list[int]] = {}
    ramps = []
    for f in truth.meta.get("features", []):
        poly = shapely.Polygon(f["polygon"])
        if f["kind"] == "ramp":
            core = poly.buffer(-RAMP_EDGE)
            on = shapely.contains_xy(core, cen[:, 0], cen[:, 1]) if not core.is_empty else np.zeros(ny * nx, bool)
            m = on & known
            est = np.degrees(grid.slope.ravel()[m])
            # scored against the truth surface under each cell: a ramp built on a hill is steeper (or
            # gentler) than its nominal slope, and the wheels meet the surface, not the nominal value
            true_s = np.full(ny * nx, np.nan)
            true_s[inside] = t["slope_deg"][ty[inside], tx[inside]]
            ts = true_s[m]
            ok = np.isfinite(ts)
            # the ramp's median against the truth's median over the same cells: the truth's slope
            # per 0.1 m face alternates where the ramp's plane crosses the terrain mesh's grid
            err = np.abs([np.median(est[ok]) - np.median(ts[ok])]) if ok.any() else np.zeros(0)
            ramps.append({"slope_deg": float(f["slope_deg"]), "cells": int(est.size),
                          "seen_share": float(est.size / max(int(on.sum()), 1)),
                          "scored": bool(est.size >= RAMP_MIN_CELLS and est.size >= RAMP_MIN_SHARE * on.sum()),
                          "true_median_deg": float(np.median(ts[ok])) if ok.any() else None,
                          "est_median_deg": float(np.median(est)) if est.size else None,
                          "abs_err_median_deg": float(np.median(err)) if err.size else None,
                          "abs_err_nominal_median_deg": float(np.median(np.abs(est - f["slope_deg"])))
                          if est.size else None,
                          "obstacle_fraction": float(obst[m].mean()) if est.size else None})
        elif f.get("hazard"):
            m = shapely.contains_xy(poly.buffer(r / 2), cen[:, 0], cen[:, 1])
            k = by_kind.setdefault(f["kind"], [0, 0])
            k[0] += int(m.sum())
            k[1] += int(obst[m].sum())
    out["by_kind"] = {k: {"cells": c, "obstacle_fraction": n / c if c else None} for k, (c, n) in by_kind.items()}
    out["ramps"] = ramps
    return out
