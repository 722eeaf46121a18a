"""A spinning multi-beam LiDAR cast against the scene with open3d's RaycastingScene.

Occlusion is real (first hit along each ray); ranges get Gaussian noise; intensity follows the
material's reflectivity, the incidence angle and the range. Each revolution starts at a random
azimuth, as real sensors drift in phase, so an accumulated map fills in between columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from phenocli.synth.scene import MATERIALS, Scene

__all__ = ["LidarModel", "Raycaster"]

F64 = npt.NDArray[np.float64]


@dataclass
class LidarModel:
    beams: int = 32
    fov_min_deg: float = -15.0
    fov_max_deg: float = 15.0
    columns: int = 1024
    rate_hz: float = 10.0
    range_noise: float = 0.01
    min_range: float = 0.3
    max_range: float = 40.0

    def __post_init__(self) -> None:
        from phenocli.errors import InputError

        if self.beams < 1 or self.columns < 8 or not self.rate_hz > 0:
            raise InputError("the LiDAR needs beams >= 1, lidar_columns >= 8 and lidar_rate > 0")
        if self.range_noise < 0 or not 0 <= self.min_range < self.max_range:
            raise InputError("the LiDAR needs range_noise >= 0 and 0 <= min_range < max_range")

    def directions(self, azimuth0: float) -> tuple[F64, npt.NDArray[np.uint16]]:
        """Unit ray directions in the lidar frame (beams * columns, 3) and each ray's ring."""
        el = np.radians(np.linspace(self.fov_min_deg, self.fov_max_deg, self.beams))
        az = azimuth0 + np.linspace(0, 2 * np.pi, self.columns, endpoint=False)
        E, A = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1)
        ring = np.repeat(np.arange(self.beams, dtype=np.uint16), self.columns)
        return d.reshape(-1, 3), ring


class Raycaster:
    """The scene as one RaycastingScene, one geometry per material (for intensity and colour)."""

    def __init__(self, scene: Scene) -> None:
        import open3d as o3d

        self._rc = o3d.t.geometry.RaycastingScene()
        by_mat: dict[str, list[tuple[F64, np.ndarray]]] = {}
        for part in scene.parts:
            by_mat.setdefault(part.material, []).append((part.vertices, part.faces))
        self.materials: list[str] = []
        for mat, items in by_mat.items():
            verts, faces, off = [], [], 0
            for v, f in items:
                verts.append(v)
                faces.append(f + off)
                off += len(v)
            gid = self._rc.add_triangles(
                o3d.core.Tensor(np.vstack(verts).astype(np.float32)),
                o3d.core.Tensor(np.vstack(faces).astype(np.uint32)))
            assert gid == len(self.materials)
            self.materials.append(mat)
        self.reflectivity = np.array([MATERIALS[m][0] for m in self.materials])
        self.colors = np.array([MATERIALS[m][1] for m in self.materials], dtype=np.float64)

    def cast(self, origins: F64, dirs: F64) -> tuple[F64, npt.NDArray[np.int64], F64]:
        """First hits: distance (inf when none), geometry id (-1 when none), hit normal."""
        import open3d as o3d

        rays = np.hstack([origins, dirs]).astype(np.float32)
        ans = self._rc.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid[~np.isfinite(t)] = -1
        return t, gid, ans["primitive_normals"].numpy().astype(np.float64)

    def distance(self, points: F64) -> F64:
        """Unsigned distance of each point to the nearest surface of the scene."""
        import open3d as o3d

        return self._rc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)

    def scan(self, model: LidarModel, T_local_lidar: F64, rng: np.random.Generator) -> npt.NDArray[np.void]:
        """One revolution: structured array (x, y, z, intensity, ring) in the lidar frame."""
        d_l, ring = model.directions(rng.uniform(0, 2 * np.pi))
        R, o = T_local_lidar[:3, :3], T_local_lidar[:3, 3]
        d_w = d_l @ R.T
        t, gid, nrm = self.cast(np.broadcast_to(o, d_w.shape), d_w)
        hit = (gid >= 0) & (t >= model.min_range) & (t <= model.max_range)
        t, gid, nrm, d_l, d_w, ring = t[hit], gid[hit], nrm[hit], d_l[hit], d_w[hit], ring[hit]
        r = t + rng.normal(0, model.range_noise, len(t))
        cos_inc = np.abs(np.einsum("ij,ij->i", nrm, d_w))
        inten = 255 * self.reflectivity[gid] * (0.3 + 0.7 * cos_inc) / (1 + (t / 30) ** 2)
        inten = np.clip(inten + rng.normal(0, 2.0, len(t)), 0, 255)
        out = np.zeros(len(t), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                      ("intensity", "<f4"), ("ring", "<u2")])
        p = d_l * r[:, None]
        out["x"], out["y"], out["z"] = p[:, 0], p[:, 1], p[:, 2]
        out["intensity"] = inten
        out["ring"] = ring
        return out
