"""Mesh accuracy against a ground-truth mesh: Chamfer distance, F-score, and trait errors."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["FSCORE_THRESHOLD", "SURFACE_SAMPLES", "chamfer_fscore", "compare_views", "crown_widths_on_axes",
           "evaluate_mesh_files", "point_to_mesh", "render_textured", "sample_surface", "trait_errors"]

F64 = npt.NDArray[np.float64]


def sample_surface(v: F64, f: npt.NDArray[np.int64], n: int, seed: int = 0) -> F64:
    """``n`` points uniformly distributed over the surface (area-weighted)."""
    rng = np.random.default_rng(seed)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    k = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
    return w0[:, None] * tri[k, 0] + w1[:, None] * tri[k, 1] + w2[:, None] * tri[k, 2]


def point_to_mesh(points: F64, v: F64, f: npt.NDArray[np.int64]) -> F64:
    """Unsigned distance of each point to the surface of the mesh (open3d, exact)."""
    import open3d as o3d

    origin = v.min(axis=0)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor((v - origin).astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return rc.compute_distance(o3d.core.Tensor((points - origin).astype(np.float32))).numpy().astype(np.float64)


def chamfer_fscore(pred: F64, truth: F64, threshold: float, d_pt: F64 | None = None,
                   d_tp: F64 | None = None) -> dict[str, float]:
    """Symmetric Chamfer distance (mean of both directions' mean nearest distance), and
    precision, recall, F-score of points within ``threshold`` metres.

    ``d_pt`` / ``d_tp`` may be given (point-to-surface distances) instead of point-to-point."""
    from scipy.spatial import cKDTree

    if d_pt is None:
        d_pt = cKDTree(truth).query(pred, workers=-1)[0]
    if d_tp is None:
        d_tp = cKDTree(pred).query(truth, workers=-1)[0]
    prec = float((d_pt <= threshold).mean())
    rec = float((d_tp <= threshold).mean())
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {"chamfer_m": float(0.5 * (d_pt.mean() + d_tp.mean())), "accuracy_m": float(d_pt.mean()),
            "completeness_m": float(d_tp.mean()), "precision": prec, "recall": rec, "fscore": f,
            "threshold_m": threshold}


def trait_errors(pred: dict[str, Any], truth: dict[str, Any]) -> dict[str, float]:
    """Absolute and relative error of each trait present in both."""
    out: dict[str, float] = {}
    for k, tv in truth.items():
        pv = pred.get(k)
        if isinstance(tv, (int, float)) and isinstance(pv, (int, float)) and not isinstance(tv, bool):
            out[f"{k}_error"] = float(pv - tv)
            if tv:
                out[f"{k}_rel_error"] = float((pv - tv) / tv)
    return out


def _load(path: Any) -> tuple[F64, npt.NDArray[np.int64]]:
    from pathlib import Path

    import trimesh

    from phenocli.errors import InputError

    p = Path(path)
    if p.is_dir():
        p = p / "mesh.obj"
    if not p.is_file():
        raise InputError("no such mesh", p)
    try:
        m = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:
        raise InputError(f"cannot read mesh: {exc}", p) from exc
    if len(m.faces) == 0:
        raise InputError("the mesh has no faces", p)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


FSCORE_THRESHOLD = 0.01
"""``pheno eval mesh``'s F-score distance threshold (m)."""
SURFACE_SAMPLES = 200_000
"""``pheno eval mesh``'s surface samples per mesh."""


def evaluate_mesh_files(mesh: Any, truth: Any, plant: int | None = None, threshold: float = FSCORE_THRESHOLD,
                        n_points: int = SURFACE_SAMPLES, seed: int = 0) -> dict[str, Any]:
    """Metrics of a mesh (file or mesh folder) against a truth mesh or a synthetic farm's plant."""
    from pathlib import Path

    from phenocli.errors import InputError
    from phenocli.io.meshfolder import read_traits
    from phenocli.io.truth import read_truth
    from phenocli.meshing.traits import plant_traits

    v, f = _load(mesh)
    t = Path(truth)
    ground: float | None = None
    out: dict[str, Any] = {"mesh": str(mesh)}
    if t.suffix.lower() in {".ply", ".obj", ".glb", ".stl"}:
        tv, tf = _load(t)
        out["truth"] = str(t)
    else:
        tr = read_truth(t)
        plants = tr.plants.by_id()
        if plant is None:
            c = v[:, :2].mean(axis=0)
            plant = min(plants, key=lambda k: float(np.hypot(*(np.asarray(plants[k].center[:2]) - c))))
        if plant not in plants:
            raise InputError(f"no plant {plant} in the truth (ids {min(plants)}..{max(plants)})", t)
        tv, tf = _load(tr.mesh_path(plant))
        ground = plants[plant].center[2]
        out["truth"] = str(tr.mesh_path(plant))
        out["plant"] = plant
    pred_pts = sample_surface(v, f, n_points, seed)
    truth_pts = sample_surface(tv, tf, n_points, seed + 1)
    # surface samples of each mesh against the other mesh's surface: no sampling noise in the target
    out.update(chamfer_fscore(pred_pts, truth_pts, threshold, point_to_mesh(pred_pts, tv, tf),
                              point_to_mesh(truth_pts, v, f)))
    truth_traits = plant_traits(tv, tf, ground)
    mdir = Path(mesh) if Path(mesh).is_dir() else Path(mesh).parent
    pred_traits = read_traits(mdir) if (mdir / "traits.json").is_file() else plant_traits(v, f, ground)
    out["chamfer_rel_height"] = out["chamfer_m"] / max(truth_traits["height_m"], 1e-9)
    out["traits"] = {k: pred_traits.get(k) for k in truth_traits}
    out["truth_traits"] = truth_traits
    out["trait_errors"] = trait_errors(pred_traits, truth_traits)
    out["crown_widths_on_truth_axes"] = crown_widths_on_axes(v, tv)
    return out


def crown_widths_on_axes(pred: F64, truth: F64) -> dict[str, float]:
    """Both crowns' horizontal widths along the truth's largest-extent axis and across it.

    The perpendicular crown diameter is measured across each mesh's own largest axis; on a nearly
    round crown that axis can swing by up to 90 degrees with a few millimetres of surface, and the
    two diameters then measure different directions. On the same axes they compare like with like."""
    from scipy.spatial import ConvexHull

    h = truth[ConvexHull(truth[:, :2]).vertices, :2]
    d = np.linalg.norm(h[:, None] - h[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    along = (h[j] - h[i]) / max(float(d[i, j]), 1e-12)
    across = np.array([-along[1], along[0]])
    out: dict[str, float] = {}
    for name, a in (("along", along), ("across", across)):
        wp, wt = float(np.ptp(pred[:, :2] @ a)), float(np.ptp(truth[:, :2] @ a))
        out[f"{name}_m"], out[f"{name}_truth_m"] = wp, wt
        out[f"{name}_rel_error"] = wp / max(wt, 1e-12) - 1.0
    return out


def render_textured(v: F64, f: npt.NDArray[np.int64], uv: F64, texture: npt.NDArray[np.uint8],
                    c2w_gl: F64, K: Any, background: tuple[int, int, int] = (255, 255, 255)) -> npt.NDArray[np.uint8]:
    """Ray-cast a textured mesh from a camera (OpenGL camera-to-world, pinhole ``K`` with fl_x,
    fl_y, cx, cy, w, h): each pixel takes the texel at its hit point (nearest texel)."""
    import open3d as o3d

    origin = c2w_gl[:3, 3]
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor((v - origin).astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    w, h = int(K.w), int(K.h)
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    # OpenGL camera: x right, y up, looking down -z
    d_cam = np.stack([(xs - K.cx) / K.fl_x, -(ys - K.cy) / K.fl_y, -np.ones_like(xs)], axis=-1).reshape(-1, 3)
    d = d_cam @ c2w_gl[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = np.hstack([np.zeros_like(d), d]).astype(np.float32)
    ans = rc.cast_rays(o3d.core.Tensor(rays))
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    bary = ans["primitive_uvs"].numpy().astype(np.float64)
    hit = prim != np.iinfo(np.uint32).max
    img = np.tile(np.array(background, np.uint8), (w * h, 1))
    fi = f[prim[hit]]
    b1, b2 = bary[hit, 0], bary[hit, 1]
    t = (1 - b1 - b2)[:, None] * uv[fi[:, 0]] + b1[:, None] * uv[fi[:, 1]] + b2[:, None] * uv[fi[:, 2]]
    th, tw = texture.shape[:2]
    px = np.clip((t[:, 0] * tw).astype(int), 0, tw - 1)
    py = np.clip(((1 - t[:, 1]) * th).astype(int), 0, th - 1)
    img[hit] = texture[py, px, :3]
    return img.reshape(h, w, 3)


def compare_views(mesh_dir: Any, transforms: Any, out_png: Any, n_views: int = 3,
                  n_metric_views: int = 12) -> dict[str, Any]:
    """A PNG with, for a few training cameras, the textured mesh's render above the real image;
    returns the texture's PSNR against the photos over the pixels the mesh covers (median over
    ``n_metric_views`` cameras; neighbours in front of the plant count against it)."""
    from pathlib import Path

    import cv2
    import trimesh

    from phenocli.errors import InputError
    from phenocli.io.atomic import atomic_path
    from phenocli.io.transforms import read_transforms

    m = trimesh.load(Path(mesh_dir) / "mesh.obj", process=False, force="mesh")
    tex = np.asarray(m.visual.material.image.convert("RGB"))
    v, f, uv = np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.visual.uv)
    t = read_transforms(transforms)
    show = set(np.linspace(0, len(t.frames) - 1, min(n_views, len(t.frames))).astype(int).tolist())
    measure = set(np.linspace(0, len(t.frames) - 1, min(n_metric_views, len(t.frames))).astype(int).tolist())
    cols, psnr = [], []
    for k in sorted(show | measure):
        fr = t.frames[k]
        K = t.intrinsics_of(fr)
        raw = cv2.imread(str(fr.image))
        if raw is None:
            raise InputError("cannot read image", fr.image)
        truth = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
        # a background no texel has, to tell the mesh's pixels
        render = render_textured(v, f, uv, tex, fr.transform_matrix, K, background=(255, 0, 255))
        hit = ~np.all(render == (255, 0, 255), axis=-1)
        if k in measure and hit.sum() >= 20 and truth.shape == render.shape:
            mse = float(np.mean((render[hit].astype(float) - truth[hit]) ** 2)) / 255.0**2
            psnr.append(-10 * np.log10(max(mse, 1e-10)))
        if k in show:
            render[~hit] = 255
            cols.append(np.vstack([render, truth]))
    with atomic_path(out_png, suffix=".png") as tmp:
        cv2.imwrite(str(tmp), cv2.cvtColor(np.hstack(cols), cv2.COLOR_RGB2BGR))
    return {"texture_psnr_db": float(np.median(psnr)) if psnr else None, "texture_views": len(psnr)}
