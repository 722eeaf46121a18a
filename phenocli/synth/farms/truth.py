"""The truth of a drawn farm beyond its meshes: the hazard / safe / slope grid
(``truth/terrain.npz``), the placed features in the map frame, and the airborne view."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.synth.scene import Scene
from phenocli.synth.variety import SensorSpec

__all__ = ["EXCLUDE_BUFFER", "GRID_RES", "SAFE_MARGIN", "SLOPE_HAZARD_DEG", "STEP_HAZARD", "airborne_points",
           "features_map", "terrain_truth"]

F64 = npt.NDArray[np.float64]

GRID_RES = 0.1
"""Cell side of truth/terrain.npz (m), the traverse grid's default."""
STEP_HAZARD = 0.15
"""A height gap to a neighbour cell above this is a step the robot cannot drive (m)."""
SLOPE_HAZARD_DEG = 20.0
"""Steeper ground than this is a hazard (degrees); ramps are drawn up to it."""
SAFE_MARGIN = 0.2
"""Cells this close to a hazard or a left-out cell are neither safe nor hazard (m): voxels and
cells blur an edge by a cell or two."""
EXCLUDE_BUFFER = 0.1
"""Plant crowns, wires and pipes are left out of the scoring with this buffer (m)."""


def _neighbour_gap(z: F64) -> F64:
    ny, nx = z.shape
    p = np.pad(z, 1, mode="edge")
    best = np.zeros_like(z)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                best = np.maximum(best, np.abs(z - p[1 + dy:1 + dy + ny, 1 + dx:1 + dx + nx]))
    return best


def terrain_truth(scene: Scene, res: float = GRID_RES) -> dict[str, Any]:
    """The hazard / safe / slope grid of a drawn farm in the map frame (truth/terrain.npz)."""
    import shapely
    from scipy.ndimage import distance_transform_edt

    t = scene.terrain
    nv, nu = t.z.shape
    u1, v1 = t.u0 + t.res * (nu - 1), t.v0 + t.res * (nv - 1)
    corners = scene.to_map(np.array([[t.u0, t.v0], [u1, t.v0], [u1, v1], [t.u0, v1]]))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    x0, y0 = np.floor(lo / res) * res
    nx, ny = (np.ceil((hi - [x0, y0]) / res)).astype(int)
    xs, ys = x0 + (np.arange(nx) + 0.5) * res, y0 + (np.arange(ny) + 0.5) * res
    X, Y = np.meshgrid(xs, ys)
    c, s = math.cos(scene.yaw), math.sin(scene.yaw)
    dx, dy = X - scene.params.origin[0], Y - scene.params.origin[1]
    U, V = c * dx + s * dy, -s * dx + c * dy
    on = (t.u0 <= U) & (u1 >= U) & (t.v0 <= V) & (v1 >= V)
    z = t.height(U.ravel(), V.ravel()).reshape(ny, nx)
    gy, gx = np.gradient(z, res)
    slope_deg = np.degrees(np.arctan(np.hypot(gx, gy)))
    hazard = (_neighbour_gap(z) > STEP_HAZARD) | (slope_deg > SLOPE_HAZARD_DEG)
    uu, vv = U.ravel(), V.ravel()
    feats = scene.extra.get("features", [])
    assert isinstance(feats, list)
    polys = [shapely.Polygon(f["polygon_uv"]) for f in feats if f["hazard"] and f["kind"] != "step"]
    stems = np.asarray(scene.extra.get("stems", np.zeros((0, 3))))
    if len(stems):
        polys += list(shapely.buffer(shapely.points(stems[:, :2]), np.maximum(stems[:, 2], res / 2)))
    if polys:
        hazard |= shapely.contains_xy(shapely.union_all(polys), uu, vv).reshape(ny, nx)
    excl = [shapely.box(p.extent_uv[0], p.extent_uv[2], p.extent_uv[1], p.extent_uv[3]).buffer(EXCLUDE_BUFFER)
            for p in scene.plants]
    lines = scene.extra.get("excluded_lines", [])
    assert isinstance(lines, list)
    excl += [shapely.LineString(ln).buffer(EXCLUDE_BUFFER) for ln in lines if len(ln) >= 2]
    excluded = ~on
    if excl:
        excluded |= shapely.contains_xy(shapely.union_all(excl), uu, vv).reshape(ny, nx)
    hazard &= on
    far = distance_transform_edt(~(hazard | excluded)) * res > SAFE_MARGIN
    safe = far & ~hazard & ~excluded
    return {"hazard": hazard, "safe": safe, "slope_deg": slope_deg.astype(np.float32),
            "origin": np.array([x0, y0], dtype=np.float64), "resolution": np.float64(res)}


def features_map(scene: Scene) -> list[dict[str, Any]]:
    """The placed features with map-frame polygons (for truth.json)."""
    out = []
    feats = scene.extra.get("features", [])
    assert isinstance(feats, list)
    for f in feats:
        rec = {k: v for k, v in f.items() if k != "polygon_uv"}
        rec["polygon"] = np.round(scene.to_map(f["polygon_uv"]), 4).tolist()
        out.append(rec)
    return out


def airborne_points(scene: Scene, sensor: SensorSpec, rng: np.random.Generator) -> tuple[F64, F64]:
    """Canopy-only view: first returns of rays from high above, ``sensor.airborne_density`` per m²
    over the terrain, off nadir up to ``sensor.airborne_off_nadir_deg``. Returns map-frame points
    (n, 3) and intensities (n,)."""
    from phenocli.synth.lidar import Raycaster

    t = scene.terrain
    nv, nu = t.z.shape
    u1, v1 = t.u0 + t.res * (nu - 1), t.v0 + t.res * (nv - 1)
    n = int(sensor.airborne_density * (u1 - t.u0) * (v1 - t.v0))
    tgt = np.column_stack([rng.uniform(t.u0, u1, n), rng.uniform(t.v0, v1, n)])
    theta = np.radians(rng.uniform(0, sensor.airborne_off_nadir_deg, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    d = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)])
    alt = float(t.z.max()) + 100.0  # flying height above the highest ground
    ground = t.height(tgt[:, 0], tgt[:, 1])
    s = (alt - ground) / np.cos(theta)
    o = np.column_stack([tgt, ground]) - d * s[:, None]
    caster = Raycaster(scene)
    dist, gid, nrm = caster.cast(o, d)
    hit = gid >= 0
    dist, gid, nrm, o, d = dist[hit], gid[hit], nrm[hit], o[hit], d[hit]
    r = dist + rng.normal(0, sensor.range_noise, len(dist))
    pts = o + d * r[:, None]
    cos_inc = np.abs(np.einsum("ij,ij->i", nrm, d))
    inten = np.clip(255 * caster.reflectivity[gid] * (0.3 + 0.7 * cos_inc) + rng.normal(0, 2.0, len(r)), 0, 255)
    return scene.to_map(pts), inten
