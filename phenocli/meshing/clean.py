"""Floater removal and decimation of an extracted mesh."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["clip_to_footprint", "decimate", "gather_loose", "keep_large_components", "keep_visible",
           "remove_unreferenced"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

GROW = 0.15
"""The plant's footprint is grown by this fraction of its size for loose leaves above it."""
FOOTPRINT_ROUNDS = 3
"""Times the footprint grows to take the loose components over it."""


def remove_unreferenced(v: F64, f: I64) -> tuple[F64, I64]:
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def gather_loose(corners: F64, labels: I64, cxy: F64, over: npt.NDArray[np.bool_],
                 sheet: npt.NDArray[np.bool_] | None = None, wide: F64 | None = None) -> npt.NDArray[np.bool_]:
    """``over`` (components kept) with the loose pieces over them: those whose centre ``cxy``
    (n_comp, 2) lies within the kept ones' footprint (the convex hull of their faces'
    ``corners`` (m, 3, 2) on the ground, face component ``labels`` (m,)) grown by ``GROW``,
    ``FOOTPRINT_ROUNDS`` times (leaves over the plant, then those over them); a ``sheet``
    wider (``wide``) than the footprint is not taken (haze or a floor over the plant)."""
    from matplotlib.path import Path as MplPath
    from scipy.spatial import ConvexHull

    over = over.copy()
    for _ in range(FOOTPRINT_ROUNDS):
        pts = corners[over[labels]].reshape(-1, 2)
        try:
            hull = pts[ConvexHull(pts).vertices]
        except Exception:  # a degenerate footprint (a flat sliver): what is kept so far
            break
        c = hull.mean(0)
        grown = MplPath(c + (hull - c) * (1 + GROW)).contains_points(cxy)
        if sheet is not None and wide is not None:
            grown &= ~(sheet & (wide > float(np.max(np.ptp(hull, axis=0)))))
        if not (grown & ~over).any():
            break
        over |= grown
    return over


def keep_large_components(v: F64, f: I64, min_fraction: float = 0.02,
                          footprint: npt.NDArray[np.float64] | None = None) -> tuple[F64, I64]:
    """Drop connected components with less than ``min_fraction`` of the largest one's area, and,
    with ``footprint`` ((k, 2) polygon of the plant's box), those whose centre lies outside it:
    a neighbour's crown or a post that reaches into the region is not this plant. The small
    pieces over the large ones stay (:func:`gather_loose`, z up): a loose crown's NeRF meshes
    as a body and a rim of leaf clumps, each under 2 % of the body, most within 1-2 cm of a
    leaf (the greenhouse scene's plant in its box: 327 pieces, the rim 24 % of the surface,
    crown -16.6 % without it; the ground scene's without a map: -9.8 %)."""
    import trimesh

    if len(f) == 0:
        return v, f
    labels = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(f), node_count=len(f))
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    comp_area = np.bincount(labels, area)
    ok = np.ones(len(comp_area), bool)
    sums = np.column_stack([np.bincount(labels, area * tri[:, :, k].mean(axis=1)) for k in range(2)])
    cent = sums / np.maximum(comp_area, 1e-30)[:, None]
    if footprint is not None:
        from matplotlib.path import Path as MplPath

        ok = MplPath(footprint).contains_points(cent)
        if not ok.any():
            ok[:] = True  # nothing centred on the plant: keep what there is rather than nothing
    big = comp_area >= min_fraction * comp_area[ok].max()
    keep = (ok & gather_loose(tri[:, :, :2], labels, cent, ok & big))[labels]
    return remove_unreferenced(v, f[keep])


def clip_to_footprint(v: F64, f: I64, footprint: npt.NDArray[np.float64]) -> tuple[F64, I64]:
    """Keep the faces whose centre lies inside the plant's footprint polygon (k, 2): where
    canopies touch, the detector's split of the footprint is the plant's own share."""
    from matplotlib.path import Path as MplPath

    if len(f) == 0:
        return v, f
    inside = MplPath(footprint).contains_points(v[f][:, :, :2].mean(axis=1))
    return remove_unreferenced(v, f[inside])


def keep_visible(v: F64, f: I64, camera_centers: F64, max_cameras: int = 24) -> tuple[F64, I64]:
    """Drop faces that no camera sees (line of sight from a camera centre to the face centre).

    Floaters inside the plant or under the ground, which no training view constrained, go."""
    import open3d as o3d

    if len(f) == 0 or len(camera_centers) == 0:
        return v, f
    cams = camera_centers[np.linspace(0, len(camera_centers) - 1, min(max_cameras, len(camera_centers))).astype(int)]
    origin = v.mean(axis=0)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor((v - origin).astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    cent = v[f].mean(axis=1) - origin
    seen = np.zeros(len(f), bool)
    for c in cams - origin:
        d = cent - c
        dist = np.linalg.norm(d, axis=1)
        rays = np.hstack([np.broadcast_to(c, d.shape), d / dist[:, None]]).astype(np.float32)
        hit = rc.cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy().astype(np.int64)
        seen |= hit == np.arange(len(f))
    return remove_unreferenced(v, f[seen])


def decimate(v: F64, f: I64, max_faces: int) -> tuple[F64, I64]:
    """Quadric decimation (open3d) down to ``max_faces``."""
    if len(f) <= max_faces:
        return v, f
    import open3d as o3d

    origin = v.mean(axis=0)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v - origin),
                                  o3d.utility.Vector3iVector(f.astype(np.int32)))
    m = m.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
    m.remove_degenerate_triangles()
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices) + origin, np.asarray(m.triangles, dtype=np.int64)
