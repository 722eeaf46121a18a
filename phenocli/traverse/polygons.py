"""Obstacle cells as shapely polygons (paper III-B-3 III), their GeoJSON, and φ_min queries."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.io.atomic import write_json
from phenocli.io.grid import TraverseGrid

__all__ = ["ObstacleIndex", "obstacle_polygons", "write_obstacles_geojson"]

F64 = npt.NDArray[np.float64]


def obstacle_polygons(grid: TraverseGrid, threshold: float | None = None,
                      mask: npt.NDArray[np.bool_] | None = None) -> list[Any]:
    """Polygons covering the obstacle cells (cost >= threshold, unknown cells included).

    Horizontal runs of obstacle cells become rectangles (vectorised), which GEOS then unions:
    a few thousand boxes instead of one per cell.
    """
    import shapely

    occ = grid.obstacles(threshold) if mask is None else mask
    if not occ.any():
        return []
    ny, nx = occ.shape
    p = np.zeros((ny, nx + 2), dtype=np.int8)
    p[:, 1:-1] = occ
    d = np.diff(p, axis=1)
    ys, xs0 = np.nonzero(d == 1)
    _, xs1 = np.nonzero(d == -1)  # same row order as the starts: runs never nest
    r = grid.resolution
    x0, y0 = grid.origin
    boxes = shapely.box(x0 + xs0 * r, y0 + ys * r, x0 + xs1 * r, y0 + (ys + 1) * r)
    merged = shapely.union_all(boxes, grid_size=r / 100)
    parts = list(getattr(merged, "geoms", [merged]))
    return [g for g in parts if not g.is_empty]


def write_obstacles_geojson(path: str | Path, polygons: list[Any], frame: str = "map",
                            crs: str | None = None, props: dict[str, Any] | None = None) -> None:
    import shapely

    feats = [{"type": "Feature", "id": k,
              "properties": {"id": k, "area_m2": round(float(g.area), 4)},
              "geometry": shapely.geometry.mapping(g)} for k, g in enumerate(polygons)]
    data: dict[str, Any] = {"type": "FeatureCollection", "name": "obstacles", "frame": frame}
    if crs:
        data["crs"] = {"type": "name", "properties": {"name": crs}}
    if props:
        data["properties"] = props
    data["features"] = feats
    write_json(path, _plain(data))


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, float):
        return round(obj, 4)
    return obj


class ObstacleIndex:
    """φ(Q, O): the distance of points to the nearest obstacle polygon, exact, via an STRtree."""

    def __init__(self, polygons: list[Any]) -> None:
        import shapely

        self.polygons = polygons
        # boundaries: a point inside an obstacle gets a negative distance (see ``distance``)
        self._tree = shapely.STRtree(polygons) if polygons else None

    def distance(self, xy: npt.ArrayLike) -> F64:
        """(n,) φ_min of (n, 2) points; negative inside an obstacle, inf without obstacles."""
        import shapely

        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self._tree is None or len(pts) == 0:
            return np.full(len(pts), np.inf)
        geoms = shapely.points(pts)
        (i, j), d = self._tree.query_nearest(geoms, return_distance=True, all_matches=False)
        out = np.full(len(pts), np.inf)
        out[np.asarray(i)] = d
        nearest = np.zeros(len(pts), dtype=np.intp)
        nearest[np.asarray(i)] = j
        inside = out <= 0
        if inside.any():
            idx = np.flatnonzero(inside)
            polys = np.asarray(self.polygons, dtype=object)[nearest[inside]]
            out[idx] = -shapely.distance(shapely.boundary(polys), geoms[idx])
        return out
