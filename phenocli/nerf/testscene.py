"""Small posed-image datasets rendered from meshes with known cameras (tests and benchmarks).

Ray cast with open3d's ``RaycastingScene``: face colours, Lambert shading with an ambient term,
two-sided (leaves), a sky gradient where nothing is hit. Written as a ``transforms.json`` with
PNG images, the same files ``pheno pose`` writes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from phenocli.io.transforms import CameraFrame, Intrinsics, Transforms, write_transforms

__all__ = ["look_at", "orbit_poses", "plant_dataset", "render_mesh", "sphere_dataset", "write_dataset"]

SKY_HORIZON = np.array([0.86, 0.90, 0.95])
SKY_ZENITH = np.array([0.38, 0.58, 0.88])
LIGHT = np.array([0.4, 0.3, 0.86]) / np.linalg.norm([0.4, 0.3, 0.86])


def look_at(eye: npt.ArrayLike, target: npt.ArrayLike, up: npt.ArrayLike = (0, 0, 1)) -> npt.NDArray[np.float64]:
    """(4, 4) camera-to-world, OpenGL convention (looking down -z), at ``eye`` towards ``target``."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = right, np.cross(back, right), back, eye
    return M


def orbit_poses(n: int, radius: float, center: npt.ArrayLike, heights: tuple[float, float],
                turns: float = 1.0) -> list[npt.NDArray[np.float64]]:
    """``n`` cameras on a ring (or a helix between ``heights``) around ``center``, looking at it."""
    c = np.asarray(center, np.float64)
    out = []
    for k in range(n):
        a = 2 * np.pi * turns * k / n
        z = heights[0] + (heights[1] - heights[0]) * (0.5 - 0.5 * np.cos(2 * np.pi * 3 * k / n))
        out.append(look_at([c[0] + radius * np.cos(a), c[1] + radius * np.sin(a), z], c))
    return out


GROUND_HORIZON = np.array([0.55, 0.52, 0.42])
GROUND_NADIR = np.array([0.36, 0.30, 0.20])


def sky(d: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The environment at infinity: a sky gradient above the horizon, distant ground below."""
    t = np.clip(d[:, 2], 0, 1)[:, None] ** 0.6
    g = np.clip(-d[:, 2], 0, 1)[:, None] ** 0.5
    up = SKY_HORIZON * (1 - t) + SKY_ZENITH * t
    down = GROUND_HORIZON * (1 - g) + GROUND_NADIR * g
    return np.where(d[:, 2:3] >= 0, up, down)


def render_mesh(vertices: npt.NDArray, faces: npt.NDArray, face_colors: npt.NDArray, c2w: npt.NDArray,
                K: Intrinsics) -> npt.NDArray[np.float32]:
    """(h, w, 3) float image of a face-coloured mesh seen by a pinhole camera (OpenGL c2w)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    u, v = np.meshgrid(np.arange(K.w) + 0.5, np.arange(K.h) + 0.5)
    dc = np.stack([(u - K.cx) / K.fl_x, -(v - K.cy) / K.fl_y, -np.ones_like(u)], -1).reshape(-1, 3)
    d = dc @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    n = hit["primitive_normals"].numpy().astype(np.float64)
    miss = ~np.isfinite(hit["t_hit"].numpy())
    shade = 0.35 + 0.65 * np.abs(n @ LIGHT)
    col = np.where(miss[:, None], sky(d), face_colors[np.where(miss, 0, prim)] * shade[:, None])
    return np.clip(col, 0, 1).reshape(K.h, K.w, 3).astype(np.float32)


def write_dataset(folder: str | Path, images: list[npt.NDArray], poses: list[npt.NDArray], K: Intrinsics,
                  camera_model: str = "OPENCV") -> Path:
    """PNG images in ``folder/images`` and ``folder/transforms.json``; returns the JSON path."""
    import cv2

    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for k, (img, M) in enumerate(zip(images, poses, strict=True)):
        name = f"images/frame_{k:04d}.png"
        cv2.imwrite(str(folder / name), (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)[:, :, ::-1])
        frames.append(CameraFrame(name, np.asarray(M, np.float64)))
    path = folder / "transforms.json"
    write_transforms(path, Transforms(K, frames, camera_model, "synthetic", {}, folder))
    return path


def _sphere(radius: float, subdiv: int = 3) -> tuple[npt.NDArray, npt.NDArray]:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return np.asarray(m.vertices), np.asarray(m.faces)


def sphere_dataset(folder: str | Path, n_views: int = 20, size: int = 32, seed: int = 0) -> Path:
    """A coloured sphere on a block, on sky: a tiny scene that trains in seconds."""
    import trimesh

    rng = np.random.default_rng(seed)
    v, f = _sphere(0.45, 2)
    v = v + np.array([0, 0, 0.25])
    box = trimesh.creation.box(extents=[0.8, 0.8, 0.3])
    bv, bf = np.asarray(box.vertices) + np.array([0, 0, -0.35]), np.asarray(box.faces) + len(v)
    cen = v[f].mean(1)
    fc = np.clip(0.5 + 0.5 * cen / 0.45 + rng.normal(0, 0.03, cen.shape), 0, 1)
    colors = np.concatenate([fc, np.tile([0.55, 0.35, 0.2], (len(bf), 1))])
    fl = 0.5 * size / np.tan(np.radians(25))
    K = Intrinsics(fl, fl, size / 2, size / 2, size, size)
    poses = orbit_poses(n_views, 2.2, [0, 0, 0], (0.4, 1.6))
    images = [render_mesh(np.concatenate([v, bv]), np.concatenate([f, bf]), colors, M, K) for M in poses]
    return write_dataset(folder, images, poses, K)


def plant_colors(vertices: npt.NDArray, faces: npt.NDArray, rng: np.random.Generator) -> npt.NDArray:
    """Bark brown for the stem (faces near the vertical axis, low), leaf greens for the crown."""
    cen = vertices[faces].mean(1)
    axis = np.median(vertices[:, :2], 0)
    r = np.linalg.norm(cen[:, :2] - axis, axis=1)
    zmin = vertices[:, 2].min()
    height = vertices[:, 2].max() - zmin
    stem = (r < 0.12) & (cen[:, 2] < zmin + 0.55 * height)
    leaf = np.array([0.22, 0.50, 0.16]) * rng.uniform(0.7, 1.25, (len(faces), 1))
    leaf[:, 0] += rng.uniform(-0.05, 0.12, len(faces))  # some yellowish leaves
    bark = np.array([0.42, 0.28, 0.16]) * rng.uniform(0.85, 1.1, (len(faces), 1))
    return np.clip(np.where(stem[:, None], bark, leaf), 0, 1)


def ground_grid(center: npt.NDArray[np.float64], z: float, half: float = 8.0, cell: float = 0.25,
                rng: np.random.Generator | None = None) -> tuple[npt.NDArray, npt.NDArray, npt.NDArray]:
    """A square ground of ``cell`` quads around ``center`` at height ``z``, soil colours that vary
    smoothly (metres) with a little per-cell noise."""
    rng = rng or np.random.default_rng(0)
    n = round(2 * half / cell)
    g = np.linspace(-half, half, n + 1)
    X, Y = np.meshgrid(g + center[0], g + center[1], indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], -1)
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (ii * (n + 1) + jj).ravel()
    b, c, d = a + (n + 1), a + 1, a + n + 2
    F = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)])
    cen = V[F].mean(1)
    s = 0.5 + 0.25 * np.sin(cen[:, 0] * 1.3) * np.cos(cen[:, 1] * 0.9) + 0.15 * np.sin(cen[:, 0] * 0.4 + cen[:, 1])
    base = np.array([0.45, 0.36, 0.25]) * (0.75 + 0.4 * s)[:, None]
    grass = np.array([0.35, 0.45, 0.22])
    mix = np.clip(0.5 + 0.5 * np.sin(cen[:, 1] * 0.7 + cen[:, 0] * 0.2), 0, 1)[:, None] * 0.5
    col = base * (1 - mix) + grass * mix + rng.normal(0, 0.02, (len(F), 3))
    return V, F, np.clip(col, 0, 1)


def plant_dataset(folder: str | Path, mesh_path: str | Path, n_views: int = 48, size: int = 200,
                  seed: int = 0, radius: float | None = None, soil: float = 1.5) -> Path:
    """A plant mesh on a square of soil (half-side ``soil`` metres), seen from a helix of
    ``n_views`` cameras around it; beyond, an environment at infinity (sky, distant ground)."""
    import trimesh

    rng = np.random.default_rng(seed)
    m = trimesh.load(mesh_path, force="mesh")
    pv, pf = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    lo, hi = pv.min(0), pv.max(0)
    center = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.5 * (hi[2] - lo[2])])
    height = hi[2] - lo[2]
    gv, gf, gc = ground_grid(center, lo[2] + 0.02, half=soil, cell=0.1, rng=rng)
    V = np.concatenate([pv, gv])
    F = np.concatenate([pf, gf + len(pv)])
    C = np.concatenate([plant_colors(pv, pf, rng), gc])
    fl = 0.5 * size / np.tan(np.radians(28))
    K = Intrinsics(fl, fl, size / 2, size / 2, size, size)
    r = radius if radius is not None else 1.15 * height
    poses = orbit_poses(n_views, r, center, (lo[2] + 0.35 * height, lo[2] + 1.05 * height), turns=1.0)
    images = [render_mesh(V, F, C, M, K) for M in poses]
    return write_dataset(folder, images, poses, K)
