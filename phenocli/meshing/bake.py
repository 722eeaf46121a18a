"""Texture baking: each texel's surface point is found by ray casting the mesh laid out in UV
space (open3d), the field's colour is queried there, and the charts are padded outward so
bilinear filtering and mip-maps show no seams."""

from __future__ import annotations

import time

import numpy as np
import numpy.typing as npt

from phenocli.meshing.field import RadianceField

__all__ = ["bake_texture", "pad_charts", "vertex_normals", "view_directions"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def vertex_normals(v: F64, f: I64) -> F64:
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area-weighted
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / (np.linalg.norm(vn, axis=1, keepdims=True) + 1e-30)


def pad_charts(tex: npt.NDArray[np.uint8], filled: npt.NDArray[np.bool_], pixels: int = 8) -> npt.NDArray[np.uint8]:
    """Copy each empty texel within ``pixels`` of a chart from its nearest filled texel."""
    from scipy.ndimage import distance_transform_edt

    if filled.all() or not filled.any():
        return tex
    dist, (iy, ix) = distance_transform_edt(~filled, return_indices=True)
    out = tex.copy()
    near = (~filled) & (dist <= pixels)
    out[near] = tex[iy[near], ix[near]]
    return out


def view_directions(pts: F64, normals: F64, camera_centers: F64 | None) -> F64:
    """The direction to look at each surface point from: from the training camera that faces it
    most squarely (largest cosine between the normal and the way to the camera), else along the
    inward normal. The NeRF's colour depends on the view; asked from where no camera stood (the
    top of a crown, straight down) it extrapolates and comes out wrong."""
    if camera_centers is None or len(camera_centers) == 0:
        return -normals
    out = np.empty_like(pts)
    for s in range(0, len(pts), 1 << 16):
        p, n = pts[s:s + (1 << 16)], normals[s:s + (1 << 16)]
        to_cam = camera_centers[None, :, :] - p[:, None, :]
        to_cam /= np.linalg.norm(to_cam, axis=2, keepdims=True) + 1e-30
        best = np.argmax(np.einsum("pcd,pd->pc", to_cam, n), axis=1)
        out[s:s + len(p)] = -to_cam[np.arange(len(p)), best]
    return out


def bake_texture(field: RadianceField, v: F64, f: I64, uv: F64, size: int = 2048, chunk: int = 1 << 18,
                 timings: dict[str, float] | None = None,
                 camera_centers: F64 | None = None) -> npt.NDArray[np.uint8]:
    """(size, size, 3) uint8 texture; row 0 is the top (v = 1), as image files store it. Each
    texel is the NeRF's colour at its surface point, seen from ``camera_centers``'s best view of
    it (:func:`view_directions`)."""
    import open3d as o3d

    t0 = time.perf_counter()
    rc = o3d.t.geometry.RaycastingScene()
    flat = np.column_stack([uv, np.zeros(len(uv))]).astype(np.float32)
    rc.add_triangles(o3d.core.Tensor(flat), o3d.core.Tensor(f.astype(np.uint32)))
    px = (np.arange(size) + 0.5) / size
    U, V = np.meshgrid(px, 1.0 - px)  # image rows run downward in v
    rays = np.zeros((size * size, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = U.ravel(), V.ravel(), 1.0, -1.0
    ans = rc.cast_rays(o3d.core.Tensor(rays))
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    bary = ans["primitive_uvs"].numpy().astype(np.float64)
    hit = prim != np.iinfo(np.uint32).max
    idx = np.flatnonzero(hit)
    fi = f[prim[idx]]
    w1, w2 = bary[idx, 0], bary[idx, 1]
    w0 = 1.0 - w1 - w2
    pts = w0[:, None] * v[fi[:, 0]] + w1[:, None] * v[fi[:, 1]] + w2[:, None] * v[fi[:, 2]]
    vn = vertex_normals(v, f)
    nrm = w0[:, None] * vn[fi[:, 0]] + w1[:, None] * vn[fi[:, 1]] + w2[:, None] * vn[fi[:, 2]]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-30
    t1 = time.perf_counter()
    rgb = np.zeros((size * size, 3), np.float32)
    for s in range(0, len(idx), chunk):
        sl = slice(s, s + chunk)
        # look at the surface from just outside it
        rgb[idx[sl]] = field.color(pts[sl] + 0.002 * nrm[sl], view_directions(pts[sl], nrm[sl], camera_centers))
    t2 = time.perf_counter()
    tex = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(size, size, 3)
    tex = pad_charts(tex, hit.reshape(size, size))
    if timings is not None:
        timings["bake_raster"] = t1 - t0
        timings["bake_query"] = t2 - t1
        timings["bake_pad"] = time.perf_counter() - t2
    return tex
