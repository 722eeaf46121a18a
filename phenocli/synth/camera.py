"""A pinhole RGB camera for the synthetic farm, rendered by ray casting the scene with open3d.

Every pixel's ray finds its first hit; the colour is the material's base colour modulated by
procedural 3D value noise evaluated at the hit point (so the texture is fixed on the surface and
consistent between views, which SfM and a NeRF need), a per-plant tint, Lambert shading with a
sun, cast shadows and ambient light; rays that miss see a sky gradient. Motion blur is rendered
as a camera shake during the exposure: several sub-frames rotated along a streak, averaged.

Conventions: camera poses are ``T_local_cam`` in the scene's local frame with the camera in the
optical convention (x right, y down, z forward; REP-103 ``*_optical_frame``). Intrinsics are
kept in the nerfstudio / COLMAP pixel convention (pixel centres at ``i + 0.5``, so a centred
camera has ``cx = w / 2``); ROS CameraInfo uses centres at integers, ``cx_ros = cx - 0.5``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from phenocli.io.transforms import Intrinsics
from phenocli.synth.scene import MATERIALS, Scene

__all__ = ["CameraModel", "CameraRenderer", "value_noise"]

F64 = npt.NDArray[np.float64]


@dataclass
class CameraModel:
    width: int = 320
    height: int = 240
    hfov_deg: float = 90.0
    """Horizontal field of view (an action camera's linear mode)."""
    rate_hz: float = 10.0
    jpeg_quality: int = 88
    blur_fraction: float = 0.08
    """Share of frames taken during a shake (motion-blurred)."""
    blur_px: float = 14.0
    """Length of the blur streak in pixels."""

    def __post_init__(self) -> None:
        from phenocli.errors import InputError

        if self.width < 16 or self.height < 16 or not self.rate_hz > 0 or not 10 <= self.hfov_deg < 170 \
                or not 0 <= self.blur_fraction <= 1 or not 1 <= self.jpeg_quality <= 100:
            raise InputError("the camera needs a size of at least 16x16, camera_rate > 0, camera_fov 10..170, "
                             "blur_fraction 0..1 and jpeg_quality 1..100")

    def intrinsics(self) -> Intrinsics:
        """Intrinsics in the nerfstudio / COLMAP convention (cx = w / 2 for a centred camera)."""
        f = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        return Intrinsics(f, f, self.width / 2, self.height / 2, self.width, self.height)

    def K_ros(self) -> F64:
        """(3, 3) K as ROS CameraInfo carries it (pixel centres at integer coordinates)."""
        K = self.intrinsics().K()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        return K


def _hash01(ix: npt.NDArray[np.int64], iy: npt.NDArray[np.int64], iz: npt.NDArray[np.int64],
            seed: int) -> F64:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float64) / 65536.0


def value_noise(p: F64, freq: npt.ArrayLike, seed: int = 0) -> F64:
    """Smooth 3D value noise in [0, 1] at points ``p`` (n, 3) metres; ``freq`` cycles per metre,
    a scalar or one per axis (anisotropic: bark streaks run along z)."""
    q = p * np.asarray(freq, dtype=np.float64)
    i = np.floor(q).astype(np.int64)
    f = q - i
    f = f * f * (3 - 2 * f)
    out = np.zeros(len(p))
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += wx * wy * wz * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def _fbm(p: F64, freqs: list[float | tuple[float, float, float]], seed: int) -> F64:
    """Sum of octaves, each half the weight of the one before, normalised to [0, 1]."""
    total, wsum = np.zeros(len(p)), 0.0
    for k, fr in enumerate(freqs):
        w = 0.5**k
        total += w * value_noise(p, fr, seed + 17 * k)
        wsum += w
    return total / wsum


# texture per material: (octave frequencies per metre, contrast, second colour or None)
_TEXTURE: dict[str, tuple[list[float | tuple[float, float, float]], float, tuple[int, int, int] | None]] = {
    "ground": ([3.0, 11.0, 37.0], 0.55, (150, 125, 90)),
    "floor": ([2.0, 9.0, 31.0], 0.35, (120, 120, 118)),
    "grass": ([9.0, 29.0], 0.5, (110, 160, 60)),
    "bark": ([(23.0, 23.0, 3.0), (61.0, 61.0, 9.0), 41.0], 0.7, (60, 45, 30)),
    "leaf": ([5.0, 17.0, 43.0], 0.75, (125, 170, 60)),
    "post": ([7.0, 29.0], 0.25, None),
    "pot": ([5.0, 23.0], 0.3, (140, 60, 30)),
}


class CameraRenderer:
    """The scene as one RaycastingScene with one geometry per part (material and plant known)."""

    def __init__(self, scene: Scene, sun_dir: tuple[float, float, float] | None = None) -> None:
        import open3d as o3d

        # a later visit of the farm has its own sun (synth/visits.py)
        sun = sun_dir if sun_dir is not None else scene.extra.get("sun_dir", (0.45, -0.35, 0.82))

        self._rc = o3d.t.geometry.RaycastingScene()
        self.material: list[str] = []
        tint: list[F64] = []
        for part in scene.parts:
            self._rc.add_triangles(o3d.core.Tensor(part.vertices.astype(np.float32)),
                                   o3d.core.Tensor(part.faces.astype(np.uint32)))
            self.material.append(part.material)
            # each plant a slightly different hue and brightness (seeded by its id)
            r = np.random.default_rng(1000 + part.plant) if part.plant >= 0 else None
            tint.append(np.ones(3) if r is None else r.uniform([0.85, 0.85, 0.8], [1.15, 1.1, 1.2]))
        self.tint = np.array(tint)
        self.sun = np.asarray(sun, dtype=np.float64) / np.linalg.norm(np.asarray(sun, dtype=np.float64))
        self.sun_strength = 1.0
        """The direct sunlight's share of a clear sky's (below 1: a cloud passes; ambient stays)."""

    def _cast(self, origins: F64, dirs: F64) -> tuple[F64, npt.NDArray[np.int64], F64]:
        import open3d as o3d

        ans = self._rc.cast_rays(o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32)))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid[~np.isfinite(t)] = -1
        return t, gid, ans["primitive_normals"].numpy().astype(np.float64)

    def _shade(self, o: F64, d: F64) -> F64:
        """(n, 3) float RGB in [0, 255] for rays from ``o`` along unit ``d`` (local frame)."""
        t, gid, nrm = self._cast(o, d)
        rgb = np.empty((len(d), 3))
        miss = gid < 0
        el = np.clip(d[miss, 2], -0.2, 1.0)[:, None]
        horizon, zenith = np.array([205.0, 218.0, 235.0]), np.array([105.0, 155.0, 225.0])
        rgb[miss] = horizon + (zenith - horizon) * np.clip(el, 0, 1) ** 0.6
        hit = ~miss
        if not hit.any():
            return rgb
        th, gh, nh, dh = t[hit], gid[hit], nrm[hit], d[hit]
        p = o[hit] + dh * th[:, None]
        flip = np.einsum("ij,ij->i", nh, dh) > 0
        nh[flip] *= -1  # face the camera
        base = np.empty((len(p), 3))
        mats = np.array(self.material)[gh]
        for m in np.unique(mats):
            sel = mats == m
            c0 = np.array(MATERIALS[str(m)][1], dtype=np.float64)
            freqs, contrast, c1 = _TEXTURE.get(str(m), ([10.0], 0.3, None))
            n1 = _fbm(p[sel], freqs, seed=sum(map(ord, str(m))))  # stable across runs, unlike hash()
            if c1 is not None:
                mix = np.clip((n1 - 0.5) * 2.5 + 0.5, 0, 1)[:, None]
                col = c0 * (1 - mix) + np.asarray(c1, dtype=np.float64) * mix
            else:
                col = np.broadcast_to(c0, (int(sel.sum()), 3)).copy()
            fine = value_noise(p[sel], 90.0, seed=7)
            col *= (1 - contrast / 2) + contrast * (0.6 * n1 + 0.4 * fine)[:, None]
            if m == "leaf":  # leaf clusters with dark gaps between them: texture SfM can match
                cells = value_noise(p[sel], 38.0, seed=11)
                col *= (0.45 + 0.55 * np.clip((cells - 0.35) * 4.0, 0, 1))[:, None]
            base[sel] = col
        base *= self.tint[gh]
        lam = np.clip(nh @ self.sun, 0, 1)
        lit = lam > 0
        shadow = np.zeros(len(p), dtype=bool)
        if lit.any():
            so = p[lit] + nh[lit] * 2e-3
            _, sg, _ = self._cast(so, np.broadcast_to(self.sun, so.shape))
            shadow[np.flatnonzero(lit)[sg >= 0]] = True
        light = 0.42 + 0.7 * self.sun_strength * lam * ~shadow
        rgb[hit] = base * light[:, None]
        return rgb

    def rays(self, model: CameraModel) -> F64:
        """(h * w, 3) unit ray directions in the optical frame, through pixel centres."""
        k = model.intrinsics()
        u, v = np.meshgrid(np.arange(model.width) + 0.5, np.arange(model.height) + 0.5)
        d = np.stack([(u - k.cx) / k.fl_x, (v - k.cy) / k.fl_y, np.ones_like(u)], axis=-1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def render(self, T_local_cam: F64, model: CameraModel, shake: F64 | None = None,
               subframes: int = 8) -> npt.NDArray[np.uint8]:
        """(h, w, 3) uint8 RGB. ``shake``: (3,) rotation vector (radians, optical frame) swept
        symmetrically about the pose during the exposure; None for a sharp frame."""
        from scipy.spatial.transform import Rotation

        d_cam = self.rays(model)
        R, o = T_local_cam[:3, :3], T_local_cam[:3, 3]
        if shake is None:
            img = self._shade(np.broadcast_to(o, d_cam.shape), d_cam @ R.T)
        else:
            img = np.zeros((len(d_cam), 3))
            for s in np.linspace(-0.5, 0.5, subframes):
                Rs = R @ Rotation.from_rotvec(s * np.asarray(shake)).as_matrix()
                img += self._shade(np.broadcast_to(o, d_cam.shape), d_cam @ Rs.T)
            img /= subframes
        return np.clip(np.round(img), 0, 255).astype(np.uint8).reshape(model.height, model.width, 3)

    def shake_for(self, model: CameraModel, rng: np.random.Generator) -> F64:
        """A random shake whose streak is ``model.blur_px`` long, about an axis in the image plane
        mixed with some roll."""
        k = model.intrinsics()
        ang = model.blur_px / k.fl_x
        a = rng.uniform(0, 2 * np.pi)
        axis = np.array([math.cos(a), math.sin(a), 0.3 * rng.normal()])
        return ang * axis / np.linalg.norm(axis[:2])
