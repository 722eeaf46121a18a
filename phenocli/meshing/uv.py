"""UV unwrapping: xatlas (its own charts and packing) or LSCM charts with libigl, as the paper.

For LSCM the mesh is cut into charts by normal direction (six axis-aligned clusters, split into
connected pieces), each piece is flattened by least-squares conformal maps (``igl.lscm``),
scaled to its true area, and the charts are packed on shelves. libigl has the map but no
chart segmentation or packing, which is why those two parts are written here.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

from phenocli.errors import DependencyError, RunError

__all__ = ["unwrap"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
UvMethod = Literal["xatlas", "lscm"]


def unwrap(v: F64, f: I64, method: UvMethod = "xatlas", resolution: int = 2048,
           padding_px: int = 4) -> tuple[F64, I64, F64]:
    """Return new vertices (seams duplicated), faces, and per-vertex UVs in [0, 1]."""
    if method == "xatlas":
        return _xatlas(v, f, resolution, padding_px)
    return _lscm(v, f, resolution, padding_px)


def _xatlas(v: F64, f: I64, resolution: int, padding_px: int) -> tuple[F64, I64, F64]:
    try:
        import xatlas
    except ImportError as exc:  # pragma: no cover
        raise DependencyError("--uv xatlas needs the xatlas package: pip install xatlas") from exc
    atlas = xatlas.Atlas()
    atlas.add_mesh(v.astype(np.float32), f.astype(np.uint32))
    po = xatlas.PackOptions()
    po.resolution = resolution
    po.padding = padding_px
    po.bilinear = True
    atlas.generate(pack_options=po)
    vmap, faces, uvs = atlas[0]
    return v[vmap], faces.astype(np.int64), uvs.astype(np.float64)


def _charts(v: F64, f: I64) -> npt.NDArray[np.int64]:
    import trimesh

    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    cluster = np.argmax(n @ axes.T, axis=1)
    adj = trimesh.graph.face_adjacency(f)
    same = cluster[adj[:, 0]] == cluster[adj[:, 1]]
    return trimesh.graph.connected_component_labels(adj[same], node_count=len(f))


def _lscm(v: F64, f: I64, resolution: int, padding_px: int) -> tuple[F64, I64, F64]:
    try:
        import igl
    except ImportError as exc:  # pragma: no cover
        raise DependencyError("--uv lscm needs libigl: pip install libigl") from exc
    labels = _charts(v, f)
    verts, faces, uvs = [], [], []
    off = 0
    for lab in np.unique(labels):
        cf = f[labels == lab]
        used, inv = np.unique(cf, return_inverse=True)
        cv = v[used]
        cf_local = inv.reshape(-1, 3).astype(np.int64)
        uv = None
        if len(cf_local) >= 2:
            try:
                b = igl.boundary_loop(cf_local)
                if len(b) >= 2:
                    d = np.linalg.norm(cv[b][:, None] - cv[b][None], axis=2)
                    i, j = np.unravel_index(np.argmax(d), d.shape)
                    bnd = np.array([b[i], b[j]], np.int64)
                    bc = np.array([[0.0, 0.0], [float(d[i, j]), 0.0]])
                    uv, _ = igl.lscm(cv, cf_local, bnd, bc)
            except RuntimeError:
                uv = None
        if uv is None or not np.isfinite(uv).all():  # closed or degenerate piece: planar projection
            c = cv - cv.mean(axis=0)
            _, _, vt = np.linalg.svd(c, full_matrices=False)
            uv = c @ vt[:2].T
        verts.append(cv)
        faces.append(cf_local + off)
        uvs.append(uv - uv.min(axis=0))
        off += len(cv)
    return _pack(verts, faces, uvs, resolution, padding_px)


def _shelves(sizes: F64, scale: float, pad: float) -> F64 | None:
    """Lower-left corner of each chart on shelves (tallest first), or None when they overflow."""
    order = np.argsort(-sizes[:, 1])
    x = y = shelf_h = 0.0
    pos = np.zeros((len(sizes), 2))
    for k in order:
        w, h = sizes[k] * scale
        if x + w + pad > 1.0:
            x, y = 0.0, y + shelf_h + pad
            shelf_h = 0.0
        if y + h + pad > 1.0 or w + pad > 1.0:
            return None
        pos[k] = (x + pad / 2, y + pad / 2)
        x += w + pad
        shelf_h = max(shelf_h, h)
    return pos


def _pack(verts: list[F64], faces: list[I64], uvs: list[F64], resolution: int,
          padding_px: int) -> tuple[F64, I64, F64]:
    """Shelf packing of charts (uv in metres) into the unit square: the largest scale that fits,
    found by shrinking; the padding shrinks too when many small charts would drown in it."""
    sizes = np.array([u.max(axis=0) for u in uvs]) + 1e-9
    total = float(np.sum(sizes[:, 0] * sizes[:, 1]))
    for pad_px in sorted({padding_px, max(1, padding_px // 2), 1}, reverse=True):
        pad = pad_px / resolution
        scale = np.sqrt(0.8 / total)  # metres -> atlas units
        for _ in range(60):
            pos = _shelves(sizes, scale, pad)
            if pos is not None:
                out_uv = [u * scale + pos[k] for k, u in enumerate(uvs)]
                return np.vstack(verts), np.vstack(faces), np.vstack(out_uv)
            scale *= 0.9
    raise RunError(f"could not pack {len(uvs)} UV charts into a {resolution} px texture")
