"""Phenotypic traits of a plant mesh (metres, square metres, cubic metres)."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["plant_traits"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def _footprint_area(v: F64, f: I64, cell: float) -> float:
    """Area of the union of the faces projected on the ground: vertical rays cast down on a grid
    of ``cell`` metres (open3d), each ray that hits the mesh counts one cell."""
    import open3d as o3d

    lo = v.min(axis=0)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor((v - lo).astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    ext = v.max(axis=0) - lo
    nx, ny = (np.ceil(ext[:2] / cell).astype(int) + 1).tolist()
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * cell, (np.arange(ny) + 0.5) * cell)
    rays = np.zeros((nx * ny, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = X.ravel(), Y.ravel(), ext[2] + 1.0, -1.0
    hit = np.isfinite(rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
    return float(hit.sum()) * cell * cell


def _diameters(xy: F64) -> tuple[float, float, float]:
    """Largest horizontal extent, the extent perpendicular to it, and the hull area."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(xy)
    h = xy[hull.vertices]
    d = np.linalg.norm(h[:, None] - h[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    axis = (h[j] - h[i]) / max(d[i, j], 1e-12)
    perp = np.array([-axis[1], axis[0]])
    proj = h @ perp
    return float(d[i, j]), float(proj.max() - proj.min()), float(hull.volume)


def plant_traits(v: F64, f: I64, ground_z: float | None = None, cell: float = 0.005) -> dict[str, Any]:
    """Height above the ground, crown diameters, projected crown area, volumes, surface area.

    ``ground_z`` is the ground under the plant (from the map or the instance); without it the
    lowest vertex is taken."""
    import trimesh
    from scipy.spatial import ConvexHull

    m = trimesh.Trimesh(v, f, process=False)
    g = float(v[:, 2].min()) if ground_z is None else float(ground_z)
    dmax, dperp, hull_area = _diameters(v[:, :2])
    out: dict[str, Any] = {
        "height_m": float(v[:, 2].max() - g),
        "ground_z": g,
        "crown_diameter_m": dmax,
        "crown_diameter_perpendicular_m": dperp,
        "crown_area_m2": _footprint_area(v, f, cell),
        "crown_hull_area_m2": hull_area,
        "hull_volume_m3": float(ConvexHull(v).volume),
        "surface_area_m2": float(m.area),
        "watertight": bool(m.is_watertight),
        "volume_m3": float(abs(m.volume)) if m.is_watertight else None,
        "faces": len(f),
    }
    return out
