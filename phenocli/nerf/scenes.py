"""NeRF test scenes that users photograph, rendered with the project's camera (issue 14).

Each scene is one plant (a stem and about 700 leaves in a lobed crown, 1.4 m tall) in a setting,
seen by 48 cameras, written in the instant-ngp / nerfstudio ``transforms.json`` layout with PNG
images, the plant's truth mesh and its traits:

- ``ground``: on an open textured ground plane that runs to the horizon under a sky gradient,
  two rings of cameras (the scene the issue found failing);
- ``infinity``: on a small square of soil, everything else an environment at infinity (sky);
- ``greenhouse``: on a floor between near walls and benches, sky above (no roof);
- ``pass``: on open ground, seen by a robot passing along one side at two heights (no view
  from behind), with two neighbouring plants in the row;
- ``rows``: the row with neighbours and trellis posts between the plants, seen by a robot
  passing along both sides at two heights;
- ``topdown``: on open ground, seen from 2.6 m by a top-down pass (three lines flown back and
  forth, the cameras tilted a little towards the plant, as a drone or a gantry sees it);
- ``lit``: the ground scene with light that changes between views, as a capture of some
  minutes outdoors has: clouds pass (the direct sunlight falls to half and comes back, the
  shadows soften), and the camera's auto-exposure and white balance change from shot to shot.
  What each view got is in ``scene.json`` (``lighting``).

Rendered by ``phenocli.synth.camera.CameraRenderer`` (procedural texture fixed on the surfaces,
sun and cast shadows, sky where nothing is hit), supersampled ``SUPERSAMPLE`` x per axis and
averaged, as a camera's pixel integrates its footprint (the far ground would alias otherwise).
Deterministic: the same kind and seed give the same files.

    from phenocli.nerf.scenes import build_nerf_scene
    info = build_nerf_scene("ground", "work/scenes/ground")   # info.transforms, info.truth_mesh
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.transforms import CameraFrame, Transforms, write_transforms
from phenocli.nerf.testscene import look_at

__all__ = ["SCENE_KINDS", "NerfScene", "build_nerf_scene", "plant_mesh", "scan_scene_map"]

F64 = npt.NDArray[np.float64]
SceneKind = Literal["ground", "infinity", "greenhouse", "pass", "rows", "topdown", "lit"]
SCENE_KINDS: tuple[str, ...] = get_args(SceneKind)

SUPERSAMPLE = 2
"""Rays per pixel and axis, averaged (a pixel's footprint; the horizon's texture aliases with one)."""
HFOV_DEG = 56.0
"""The cameras' horizontal field of view (a phone's main camera)."""
FAR_GROUND = 2000.0
"""Half-side (m) of the open ground plane: past the horizon for every camera here."""
GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenGL camera axes (x right, y up, looking down -z) from the optical ones (x right, y down, z ahead)."""


@dataclass
class NerfScene:
    kind: str
    transforms: Path
    truth_mesh: Path
    height: float
    """The plant's height (m), ground to top."""
    crown_diameter: tuple[float, float]
    """The crown's widths (m) along x and y."""
    ground_z: float
    center: tuple[float, float, float]
    """Where the cameras look (the plant's middle)."""
    lighting: list[dict[str, float]] | None = None
    """``lit``: per view, the sun's strength, the exposure gain and the white balance (r, g, b)."""


def _leaf(centre: F64, normal: F64, along: F64, length: float, width: float) -> tuple[F64, npt.NDArray[np.int32]]:
    """A diamond leaf (two triangles) in the plane of ``normal``, pointing along ``along``."""
    a = along - normal * (along @ normal)
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    v = np.array([centre - a * length / 2, centre + b * width / 2, centre + a * length / 2, centre - b * width / 2])
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def plant_mesh(seed: int = 0, height: float = 1.4, crown: float = 0.93, n_leaves: int = 700,
               base: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[tuple[F64, npt.NDArray[np.int32], str]]:
    """A stem and ``n_leaves`` leaves in a lobed crown, ``height`` tall with a crown about
    ``crown`` wide, standing at ``base``: ``(vertices, faces, material)`` parts."""
    import trimesh

    rng = np.random.default_rng(seed)
    b = np.asarray(base, np.float64)
    crown_h = 0.62 * height  # the crown's vertical extent; the bare stem below it
    zc = height - crown_h / 2
    stem = trimesh.creation.cylinder(radius=0.018 * height, height=zc, sections=12)
    sv = np.asarray(stem.vertices) + np.array([0.0, 0.0, zc / 2])
    parts: list[tuple[F64, npt.NDArray[np.int32], str]] = [(sv + b, np.asarray(stem.faces, np.int32), "bark")]
    # leaves in a lobed ellipsoid: radius factor 1 + lobes(azimuth, elevation), biased to the shell
    d = rng.normal(size=(n_leaves, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    az, el = np.arctan2(d[:, 1], d[:, 0]), np.arcsin(d[:, 2])
    lobe = 1.0 + 0.22 * np.cos(5 * az + 0.7) * np.cos(el) + 0.12 * np.sin(3 * el)
    r = lobe * rng.uniform(0.5, 1.0, n_leaves) ** 0.5
    semi = np.array([crown / 2, crown / 2, crown_h / 2]) / 1.22  # the lobes reach 1.22
    pos = d * r[:, None] * semi + [0, 0, zc]
    vs, fs = [], []
    length = 0.1 * crown
    for k in range(n_leaves):  # 700 small leaves: building them is not the hot path
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        v, f = _leaf(pos[k], n, d[k] + rng.normal(0, 0.3, 3), length * rng.uniform(0.7, 1.2),
                     0.5 * length * rng.uniform(0.7, 1.2))
        fs.append(f + 4 * k)
        vs.append(v)
    lv = np.concatenate(vs)
    lv[:, 2] = zc + (lv[:, 2] - zc) * (height - zc) / (lv[:, 2].max() - zc)  # exactly `height` tall
    parts.append((lv + b, np.concatenate(fs).astype(np.int32), "leaf"))
    # twigs from the stem to a fifth of the leaves, so the crown is one connected plant
    twig = trimesh.creation.cylinder(radius=0.004 * height, height=1.0, sections=5)
    tv0, tf0 = np.asarray(twig.vertices), np.asarray(twig.faces, np.int32)
    tv, tf = [], []
    for k, p in enumerate(lv.reshape(-1, 4, 3).mean(1)[:: 5]):
        start = np.array([0.0, 0.0, np.clip(p[2], zc - crown_h / 2, zc + crown_h / 3)])
        seg = p - start
        ln = float(np.linalg.norm(seg))
        T = trimesh.geometry.align_vectors([0, 0, 1], seg / max(ln, 1e-9))
        v = (tv0 * [1, 1, ln]) @ T[:3, :3].T + (start + p) / 2
        tv.append(v)
        tf.append(tf0 + len(tv0) * k)
    parts.append((np.concatenate(tv) + b, np.concatenate(tf).astype(np.int32), "bark"))
    return parts


def _quad(cx: float, cy: float, half_x: float, half_y: float, z: float) -> tuple[F64, npt.NDArray[np.int32]]:
    v = np.array([[cx - half_x, cy - half_y, z], [cx + half_x, cy - half_y, z], [cx + half_x, cy + half_y, z],
                  [cx - half_x, cy + half_y, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int32)


def _box(lo: F64 | list[float], hi: F64 | list[float]) -> tuple[F64, npt.NDArray[np.int32]]:
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    return np.asarray(m.vertices) + (lo + hi) / 2, np.asarray(m.faces, np.int32)


def _setting(kind: str, rng: np.random.Generator) -> list[tuple[F64, npt.NDArray[np.int32], str, int]]:
    """The parts around the plant (which stands at the origin on z = 0): (v, f, material, plant)."""
    if kind == "infinity":
        return [(*_quad(0, 0, 1.5, 1.5, 0.0), "ground", -1)]
    if kind == "greenhouse":
        out = [(*_quad(0, 0, 4.0, 3.0, 0.0), "floor", -1)]
        for lo, hi in (([-4.0, -3.1, 0], [4.0, -3.0, 2.6]), ([-4.0, 3.0, 0], [4.0, 3.1, 2.6]),
                       ([-4.1, -3.0, 0], [-4.0, 3.0, 2.6]), ([4.0, -3.0, 0], [4.1, 3.0, 2.6])):
            out.append((*_box(lo, hi), "concrete", -1))
        for y in (-1.3, 1.3):  # benches beside the plant, with pots on them
            out.append((*_box([-2.5, y - 0.4, 0.75], [2.5, y + 0.4, 0.8]), "wood", -1))
            for x in np.linspace(-2.0, 2.0, 5):
                out.append((*_box([x - 0.12, y - 0.12, 0.8], [x + 0.12, y + 0.12, 1.0]), "pot", -1))
        return out
    out = [(*_quad(0, 0, FAR_GROUND, FAR_GROUND, 0.0), "ground", -1)]
    if kind in ("pass", "rows"):  # the row: neighbours at 1.6 m either side
        for k, x in enumerate((-1.6, 1.6)):
            for v, f, m in plant_mesh(seed=int(rng.integers(1 << 30)), height=1.2, crown=0.8, n_leaves=350,
                                      base=(x, 0.0, 0.0)):
                out.append((v, f, m, k + 1))
    if kind == "rows":  # trellis posts between the plants, and a wire along their tops
        for x in (-0.85, 0.85, -2.4, 2.4):
            out.append((*_box([x - 0.04, -0.04, 0.0], [x + 0.04, 0.04, 1.8]), "wood", -1))
        out.append((*_box([-2.4, -0.006, 1.70], [2.4, 0.006, 1.712]), "metal", -1))
    return out


def _poses(kind: str, n_views: int, centre: F64) -> list[F64]:
    """OpenGL camera-to-world poses: two rings (ground, infinity, greenhouse, lit), a pass along
    one side (pass) or both (rows), or a top-down pass (topdown)."""
    out = []
    if kind == "rows":  # four strips: each side of the row at two heights
        strip = max(n_views // 4, 1)
        for k in range(n_views):
            s, i = divmod(k, strip)
            side, high = (-1.0 if s % 2 == 0 else 1.0), s >= 2
            x = -1.5 + 3.0 * i / max(strip - 1, 1)
            out.append(look_at([x, 1.6 * side, 1.5 if high else 0.8], [x * 0.35, 0.0, centre[2]]))
        return out
    if kind == "topdown":  # three lines flown back and forth; the heading turns with each line
        line = max(n_views // 3, 1)
        for k in range(n_views):
            j, i = divmod(k, line)
            heading = 1.0 if j % 2 == 0 else -1.0
            x = heading * (-1.6 + 3.2 * i / max(line - 1, 1))
            y = (j - 1) * 0.9
            out.append(look_at([x, y, 2.6], [0.25 * x, 0.25 * y, 0.0], up=(heading, 0.0, 0.0)))
        return out
    if kind == "pass":
        half = n_views // 2
        for k in range(n_views):
            ring, i = divmod(k, half)
            x = -1.5 + 3.0 * i / max(half - 1, 1)
            z = 0.8 if ring == 0 else 1.5
            out.append(look_at([x, -1.6, z], [x * 0.35, 0.0, centre[2]]))
        return out
    radius = 1.6 if kind == "greenhouse" else 2.0
    half = n_views // 2
    for k in range(n_views):
        ring, i = divmod(k, half)
        a = 2 * np.pi * (i + 0.5 * ring) / half
        z = 0.7 if ring == 0 else 1.6
        out.append(look_at([radius * np.cos(a), radius * np.sin(a), z], centre))
    return out


def _lighting(n_views: int, rng: np.random.Generator) -> list[dict[str, float]]:
    """``lit``: per view in capture order, the direct sun's strength (clouds drift over: a smooth
    dip to about half), the auto-exposure's gain (within half a stop either way, partly
    following the light) and a white balance (a few per cent per channel, mean 1)."""
    t = np.arange(n_views) / max(n_views, 1)
    p1, p2 = rng.uniform(0, 2 * np.pi, 2)
    cloud = 0.5 + 0.25 * np.cos(2 * np.pi * 1.5 * t + p1) + 0.25 * np.cos(2 * np.pi * 0.7 * t + p2)
    sun = 1.0 - 0.5 * np.clip(cloud, 0, 1)
    gain = 2.0 ** (rng.uniform(-0.3, 0.3, n_views) + 0.4 * (0.75 - sun))
    wb = 1.0 + rng.uniform(-0.05, 0.05, (n_views, 3))
    wb /= wb.mean(1, keepdims=True)
    return [{"sun": float(sun[k]), "gain": float(gain[k]), "wb_r": float(wb[k, 0]), "wb_g": float(wb[k, 1]),
             "wb_b": float(wb[k, 2])} for k in range(n_views)]


def _scene(kind: str, seed: int) -> tuple[Any, list[tuple[F64, npt.NDArray[np.int32], str]]]:
    """The scene of ``kind`` (``phenocli.synth.scene.Scene``: the plant, id 0, and its setting)
    and the plant's parts."""
    from phenocli.synth.scene import Part, Scene, SceneParams, Terrain

    if kind not in SCENE_KINDS:
        raise InputError(f"scene kind must be one of {', '.join(SCENE_KINDS)}, got {kind!r}")
    rng = np.random.default_rng(seed)
    plant = plant_mesh(seed=seed)
    parts = [Part(v, f, m, 0) for v, f, m in plant]
    parts += [Part(v, f, m, pid) for v, f, m, pid in _setting(kind, rng)]
    return Scene(SceneParams(), parts, [], Terrain(0.0, 0.0, 1.0, np.zeros((2, 2))), [], (0.0, 0.0), []), plant


def build_nerf_scene(kind: str, folder: str | Path, n_views: int = 48, size: int = 200, seed: int = 0) -> NerfScene:
    """Render scene ``kind`` into ``folder`` (images/, transforms.json, truth/plant.ply,
    scene.json); returns where everything is and the plant's traits."""
    import cv2
    import trimesh

    from phenocli.synth.camera import CameraModel, CameraRenderer

    folder = Path(folder)
    scene, plant = _scene(kind, seed)
    renderer = CameraRenderer(scene)
    pv = np.concatenate([v for v, _, _ in plant])
    pf = np.concatenate([f + sum(len(v) for v, _, _ in plant[:k]) for k, (_, f, _) in enumerate(plant)])
    lo, hi = pv.min(0), pv.max(0)
    centre = np.array([0.0, 0.0, 0.55 * hi[2]])
    cam = CameraModel(width=size, height=size, hfov_deg=HFOV_DEG)
    big = CameraModel(width=size * SUPERSAMPLE, height=size * SUPERSAMPLE, hfov_deg=HFOV_DEG)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    frames = []
    lighting = _lighting(n_views, np.random.default_rng(seed + 101)) if kind == "lit" else None
    for k, c2w in enumerate(_poses(kind, n_views, centre)):
        if lighting is not None:
            renderer.sun_strength = lighting[k]["sun"]
        fine = renderer.render(c2w @ GL_FROM_OPTICAL, big).astype(np.float32)
        img = np.asarray(cv2.resize(fine, (size, size), interpolation=cv2.INTER_AREA))
        if lighting is not None:  # the camera's exposure and white balance, before quantising
            img = img * lighting[k]["gain"] * np.array([lighting[k][c] for c in ("wb_r", "wb_g", "wb_b")])
        name = f"images/frame_{k:04d}.png"
        cv2.imwrite(str(folder / name), np.clip(np.round(img), 0, 255).astype(np.uint8)[:, :, ::-1])
        frames.append(CameraFrame(name, c2w))
    path = folder / "transforms.json"
    write_transforms(path, Transforms(cam.intrinsics(), frames, "OPENCV", "synthetic", {}, folder))
    mesh_path = folder / "truth" / "plant.ply"
    trimesh.Trimesh(pv, pf, process=False).export(mesh_path)
    info = NerfScene(kind, path, mesh_path, float(hi[2] - lo[2]), (float(hi[0] - lo[0]), float(hi[1] - lo[1])),
                     0.0, (float(centre[0]), float(centre[1]), float(centre[2])), lighting)
    d = asdict(info)
    d.update(transforms=str(path), truth_mesh=str(mesh_path))
    (folder / "scene.json").write_text(json.dumps(d, indent=2) + "\n")
    return info


MAP_BEAMS = 64
"""``scan_scene_map``: the LiDAR's beams, from ``MAP_FOV_DEG[0]`` to ``MAP_FOV_DEG[1]`` of elevation."""
MAP_FOV_DEG = (-60.0, 30.0)
"""A LiDAR on a phenotyping mast looks down at the plants it passes (a level ±15° one from a
camera's height sees the ground only metres away)."""
MAP_RADIUS = 6.0
"""``scan_scene_map`` keeps returns within this horizontal distance (m) of the plant."""


def scan_scene_map(kind: str, path: str | Path, seed: int = 0, n_views: int = 48) -> Path:
    """A LiDAR map of scene ``kind`` (what ``pheno map`` would give the robot that took the
    photos): one revolution of a ``MAP_BEAMS``-beam LiDAR at each camera's position, cast against
    the scene with occlusion and 1 cm range noise, returns within ``MAP_RADIUS`` of the plant,
    in the frame of the scene's transforms.json; written to ``path`` (PLY with intensity)."""
    from phenocli.io.pointcloud import Cloud, write_cloud
    from phenocli.synth.lidar import LidarModel, Raycaster

    scene, plant = _scene(kind, seed)
    top = float(max(v[:, 2].max() for v, _, _ in plant))
    caster = Raycaster(scene)
    lidar = LidarModel(beams=MAP_BEAMS, fov_min_deg=MAP_FOV_DEG[0], fov_max_deg=MAP_FOV_DEG[1], columns=720)
    rng = np.random.default_rng(seed + 202)
    xyz, inten = [], []
    for c2w in _poses(kind, n_views, np.array([0.0, 0.0, 0.55 * top])):
        T = np.eye(4)
        T[:3, 3] = c2w[:3, 3]
        rev = caster.scan(lidar, T, rng)
        p = np.column_stack([rev["x"], rev["y"], rev["z"]]).astype(np.float64) + T[:3, 3]
        keep = np.hypot(p[:, 0], p[:, 1]) <= MAP_RADIUS
        xyz.append(p[keep])
        inten.append(rev["intensity"][keep])
    out = Path(path)
    write_cloud(out, Cloud(np.concatenate(xyz), np.concatenate(inten)))
    return out
