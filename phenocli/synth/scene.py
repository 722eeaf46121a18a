"""Scene geometry of the synthetic farm: terrain, plants, posts and grass as triangle meshes.

Scenes are built in a local farm frame (u along the rows, v across, z up) and placed in the map
frame by a yaw and an origin, so rows need not run along the map axes. Everything is drawn from
one ``numpy.random.Generator``, so a seed gives the same farm.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from phenocli.synth.variety import FarmSpec

__all__ = ["COVER_MATERIALS", "MATERIALS", "Part", "PlantTruth", "Scene", "SceneParams", "Terrain", "build_scene",
           "plant_truth"]

F64 = npt.NDArray[np.float64]
SceneKind = Literal["orchard", "greenhouse", "vineyard", "nursery", "forest", "field"]
"""The sample scenes are orchard and greenhouse; every kind can be drawn by ``variety.draw_farm``."""

# Lidar reflectivity of each material (0..1) and its base colour for the camera (issue 5).
MATERIALS: dict[str, tuple[float, tuple[int, int, int]]] = {
    "ground": (0.25, (120, 100, 70)),
    "floor": (0.45, (150, 150, 145)),
    "grass": (0.45, (70, 130, 50)),
    "bark": (0.35, (95, 70, 45)),
    "leaf": (0.55, (60, 140, 55)),
    "post": (0.85, (180, 180, 175)),
    "pot": (0.6, (170, 80, 40)),
    # the farm generator's (synth/variety.py) clutter and ground cover
    "stone": (0.4, (130, 125, 118)),
    "wood": (0.5, (150, 115, 75)),
    "concrete": (0.6, (175, 172, 165)),
    "metal": (0.8, (160, 165, 170)),
    "pipe": (0.3, (40, 40, 45)),
    "mulch": (0.2, (90, 60, 35)),
    "residue": (0.5, (190, 170, 110)),
}
COVER_MATERIALS = frozenset({"grass", "mulch", "residue"})
"""Ground cover a robot drives through or over (written to the truth's grass.ply)."""


@dataclass
class Part:
    """One mesh in the local frame. vertices (n, 3) float64; faces (m, 3) int32."""

    vertices: F64
    faces: npt.NDArray[np.int32]
    material: str
    plant: int = -1


@dataclass
class PlantTruth:
    id: int
    row: int
    slot: int
    stem_uv: tuple[float, float]
    ground_z: float
    top_z: float
    extent_uv: tuple[float, float, float, float]  # umin, umax, vmin, vmax of the plant mesh
    crown_uv: tuple[float, float]


@dataclass
class Terrain:
    """Heightfield z(u, v) on a regular grid in the local frame."""

    u0: float
    v0: float
    res: float
    z: F64  # (nv, nu)

    def height(self, u: npt.ArrayLike, v: npt.ArrayLike) -> F64:
        from scipy.ndimage import map_coordinates

        uu = np.atleast_1d((np.asarray(u, float) - self.u0) / self.res)
        vv = np.atleast_1d((np.asarray(v, float) - self.v0) / self.res)
        out = map_coordinates(self.z, [vv.ravel(), uu.ravel()], order=1, mode="nearest")
        return out.reshape(np.shape(u)) if np.ndim(u) else out[:1].reshape(())

    def mesh(self, material: str) -> Part:
        nv, nu = self.z.shape
        uu, vv = np.meshgrid(self.u0 + self.res * np.arange(nu), self.v0 + self.res * np.arange(nv))
        verts = np.column_stack([uu.ravel(), vv.ravel(), self.z.ravel()])
        idx = np.arange(nu * nv).reshape(nv, nu)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
        faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])]).astype(np.int32)
        return Part(verts, faces, material)


@dataclass
class SceneParams:
    kind: SceneKind = "orchard"
    rows: int = 4
    plants_per_row: int = 7
    spacing: float = 2.0
    """Plant spacing along a row (m)."""
    row_spacing: float = 3.0
    missing: int = 2
    """Plant slots left empty (never at a row end)."""
    yaw_deg: float = 30.0
    """Direction of the rows in the map frame."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Map coordinates of the farm's local origin (e.g. UTM easting, northing, altitude)."""
    slope_deg: float = 3.0
    """Ground slope along the rows (orchard)."""
    grass_density: float = 4.0
    """Grass tufts per square metre (orchard)."""
    farm: FarmSpec | None = None
    """A farm drawn by ``variety.draw_farm``: when set it, not the fields above, shapes the scene."""

    @classmethod
    def defaults(cls, kind: SceneKind) -> SceneParams:
        if kind == "greenhouse":
            return cls(kind="greenhouse", rows=4, plants_per_row=10, spacing=0.5, row_spacing=1.3,
                       missing=1, yaw_deg=-20.0, slope_deg=0.0, grass_density=0.0)
        return cls()


@dataclass
class Scene:
    params: SceneParams
    parts: list[Part]
    plants: list[PlantTruth]
    terrain: Terrain
    row_v: list[float]
    row_u: tuple[float, float]  # first and last slot along u
    posts_uv: list[tuple[float, float]]
    ditch: dict[str, float] | None = None  # v_center, width, depth (orchard)
    extra: dict[str, object] = field(default_factory=dict)
    curve: tuple[float, float, float] | None = None
    """Curved rows: amplitude (m), period (m) and phase (rad) of the rows' offset across v."""

    @property
    def yaw(self) -> float:
        return math.radians(self.params.yaw_deg)

    def to_map(self, pts: npt.ArrayLike) -> F64:
        """(n, 2 or 3) local -> map."""
        p = np.asarray(pts, dtype=np.float64)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        out = p.copy()
        out[..., 0] = c * p[..., 0] - s * p[..., 1] + self.params.origin[0]
        out[..., 1] = s * p[..., 0] + c * p[..., 1] + self.params.origin[1]
        if p.shape[-1] == 3:
            out[..., 2] = p[..., 2] + self.params.origin[2]
        return out

    def T_map_local(self) -> F64:
        T = np.eye(4)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = self.params.origin
        return T

    def row_offset(self, u: npt.ArrayLike) -> F64:
        """Offset across the rows (v) of curved rows at ``u``; zeros for straight rows."""
        uu = np.asarray(u, dtype=np.float64)
        if self.curve is None:
            return np.zeros_like(uu)
        a, period, phase = self.curve
        return np.asarray(a * np.sin(2 * np.pi * uu / period + phase))

    def aisles_v(self) -> list[float]:
        """Centre lines of the aisles: between rows and one beyond each outer row."""
        rs = self.params.row_spacing
        v = self.row_v
        return [v[0] - rs / 2] + [(a + b) / 2 for a, b in itertools.pairwise(v)] + [v[-1] + rs / 2]


# -- primitives ------------------------------------------------------------------------------------
def _cylinder(radius: float, z0: float, z1: float, sections: int = 12) -> tuple[F64, npt.NDArray[np.int32]]:
    import trimesh

    m = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=sections)
    v = np.asarray(m.vertices, dtype=np.float64) + np.array([0.0, 0.0, (z0 + z1) / 2])
    return v, np.asarray(m.faces, dtype=np.int32)


def _cone_frustum(r0: float, r1: float, z0: float, z1: float, sections: int = 16) -> tuple[F64, npt.NDArray[np.int32]]:
    a = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring0 = np.column_stack([r0 * np.cos(a), r0 * np.sin(a), np.full(sections, z0)])
    ring1 = np.column_stack([r1 * np.cos(a), r1 * np.sin(a), np.full(sections, z1)])
    v = np.vstack([ring0, ring1, [[0, 0, z0], [0, 0, z1]]])
    k = np.arange(sections)
    k1 = (k + 1) % sections
    side = np.concatenate([np.column_stack([k, k1, sections + k1]), np.column_stack([k, sections + k1, sections + k])])
    bottom = np.column_stack([np.full(sections, 2 * sections), k1, k])
    top = np.column_stack([np.full(sections, 2 * sections + 1), sections + k, sections + k1])
    return v, np.concatenate([side, bottom, top]).astype(np.int32)


def _box(sx: float, sy: float, z0: float, z1: float) -> tuple[F64, npt.NDArray[np.int32]]:
    import trimesh

    m = trimesh.creation.box(extents=[sx, sy, z1 - z0])
    v = np.asarray(m.vertices, dtype=np.float64) + np.array([0.0, 0.0, (z0 + z1) / 2])
    return v, np.asarray(m.faces, dtype=np.int32)


def _blob(rng: np.random.Generator, radii: tuple[float, float, float], shape: str,
          subdivisions: int = 3) -> tuple[F64, npt.NDArray[np.int32]]:
    """A closed, irregular crown: an icosphere scaled to ``radii`` and shaped, with low-frequency
    radial noise so crowns differ from each other."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    d = np.asarray(m.vertices)
    t = (d[:, 2] + 1) / 2  # 0 at the bottom, 1 at the top
    if shape == "cone":
        scale_xy = 1.15 - 0.85 * t
    elif shape == "vase":
        scale_xy = 0.75 + 0.35 * t
    else:
        scale_xy = np.ones_like(t)
    noise = np.zeros(len(d))
    for _ in range(4):
        k = rng.normal(size=3)
        k *= rng.uniform(1.5, 3.5) / np.linalg.norm(k)
        noise += rng.uniform(0.02, 0.06) * np.sin(d @ k + rng.uniform(0, 2 * np.pi))
    r = 1.0 + noise
    v = np.column_stack([d[:, 0] * scale_xy * radii[0], d[:, 1] * scale_xy * radii[1], d[:, 2] * radii[2]]) * r[:, None]
    return v, np.asarray(m.faces, dtype=np.int32)


def _rotz(v: F64, angle: float) -> F64:
    c, s = math.cos(angle), math.sin(angle)
    return v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])


# -- scenes ----------------------------------------------------------------------------------------
def _layout(p: SceneParams, rng: np.random.Generator) -> tuple[list[float], F64, set[tuple[int, int]]]:
    row_v = [k * p.row_spacing for k in range(p.rows)]
    slots_u = np.arange(p.plants_per_row) * p.spacing
    inner = [(r, s) for r in range(p.rows) for s in range(1, p.plants_per_row - 1)]
    pick = rng.choice(len(inner), size=min(p.missing, len(inner)), replace=False)
    return row_v, slots_u.astype(np.float64), {inner[int(k)] for k in pick}


def _terrain(p: SceneParams, rng: np.random.Generator, row_v: list[float], slots_u: F64,
             ditch: dict[str, float] | None) -> Terrain:
    margin = 6.0
    res = 0.1 if ditch else 0.25
    u0, u1 = slots_u[0] - margin, slots_u[-1] + margin
    v0, v1 = row_v[0] - margin, row_v[-1] + margin
    nu, nv = math.ceil((u1 - u0) / res) + 1, math.ceil((v1 - v0) / res) + 1
    uu, vv = np.meshgrid(u0 + res * np.arange(nu), v0 + res * np.arange(nv))
    z = math.tan(math.radians(p.slope_deg)) * uu
    if p.slope_deg:
        z += math.tan(math.radians(p.slope_deg / 3)) * vv
        for _ in range(3):  # gentle undulation, a few centimetres
            k = rng.normal(size=2) * 0.25
            z += 0.02 * np.sin(k[0] * uu + k[1] * vv + rng.uniform(0, 6.3))
    if ditch:
        d = np.abs(vv - ditch["v_center"])
        half, depth = ditch["width"] / 2, ditch["depth"]
        bottom = half * 0.4
        prof = np.where(d <= bottom, 1.0, np.clip((half - d) / (half - bottom), 0, 1))
        z -= depth * prof
    return Terrain(u0, v0, res, z)


def _grass(p: SceneParams, rng: np.random.Generator, terrain: Terrain, row_v: list[float],
           slots_u: F64, ditch: dict[str, float] | None) -> Part:
    u0, u1 = slots_u[0] - 4.0, slots_u[-1] + 4.0
    v0, v1 = row_v[0] - 4.0, row_v[-1] + 4.0
    n = int(p.grass_density * (u1 - u0) * (v1 - v0))
    u = rng.uniform(u0, u1, n)
    v = rng.uniform(v0, v1, n)
    if ditch:
        keep = np.abs(v - ditch["v_center"]) > ditch["width"] / 2
        u, v = u[keep], v[keep]
        n = len(u)
    h = rng.uniform(0.04, 0.16, n)
    r = rng.uniform(0.04, 0.09, n)
    g = terrain.height(u, v)
    a = rng.uniform(0, 2 * np.pi, n)
    # each tuft a tetrahedron-like pyramid: three base points and an apex
    verts = np.empty((n, 4, 3))
    for k in range(3):
        ang = a + k * 2 * np.pi / 3
        verts[:, k] = np.column_stack([u + r * np.cos(ang), v + r * np.sin(ang), g - 0.01])
    verts[:, 3] = np.column_stack([u + rng.normal(0, 0.02, n), v + rng.normal(0, 0.02, n), g + h])
    base = (np.arange(n) * 4)[:, None, None]
    faces = (base + np.array([[0, 1, 3], [1, 2, 3], [2, 0, 3]])[None]).reshape(-1, 3)
    return Part(verts.reshape(-1, 3), faces.reshape(-1, 3).astype(np.int32), "grass")


def _tree(rng: np.random.Generator, u: float, v: float, g: float, pid: int) -> list[Part]:
    height = rng.uniform(1.6, 2.7)
    crown_base = rng.uniform(0.45, 0.75)
    rx, ry = rng.uniform(0.45, 0.75), rng.uniform(0.45, 0.75)
    rz = (height - crown_base) / 2
    shape = str(rng.choice(["ellipsoid", "cone", "vase"]))
    lean = rng.normal(0, 0.05, 2)
    trunk_r = rng.uniform(0.04, 0.075)
    tv, tf = _cylinder(trunk_r, -0.1, crown_base + rz * 0.6, sections=10)
    cv, cf = _blob(rng, (rx, ry, rz), shape)
    cv = _rotz(cv, rng.uniform(0, np.pi))
    cv += [lean[0], lean[1], crown_base + rz]
    # the crown top must be where the height says: rescale z about the crown base
    top = cv[:, 2].max()
    cv[:, 2] = crown_base + (cv[:, 2] - crown_base) * (height - crown_base) / (top - crown_base)
    return [Part(tv + np.array([u, v, g]), tf, "bark", pid), Part(cv + np.array([u, v, g]), cf, "leaf", pid)]


def _potted(rng: np.random.Generator, u: float, v: float, g: float, pid: int, spacing: float) -> list[Part]:
    pot_h = rng.uniform(0.18, 0.24)
    pv, pf = _cone_frustum(0.09, 0.125, 0.0, pot_h)
    stem_top = pot_h + rng.uniform(0.1, 0.25)
    sv, sf = _cylinder(0.012, pot_h - 0.02, stem_top + 0.05, sections=8)
    ra = spacing / 2 * rng.uniform(0.88, 0.99)  # canopies nearly touch along the row
    rb = rng.uniform(0.2, 0.3)
    rz = rng.uniform(0.14, 0.28)
    cv, cf = _blob(rng, (ra, rb, rz), str(rng.choice(["ellipsoid", "vase"])), subdivisions=3)
    cv += [rng.normal(0, 0.01), rng.normal(0, 0.02), stem_top + rz]
    return [Part(pv + np.array([u, v, g]), pf, "pot", pid), Part(sv + np.array([u, v, g]), sf, "bark", pid),
            Part(cv + np.array([u, v, g]), cf, "leaf", pid)]


def plant_truth(pid: int, row: int, slot: int, u: float, v: float, g: float, plant_parts: list[Part]) -> PlantTruth:
    """A plant's truth from its meshes (the last part is the crown)."""
    allv = np.vstack([pp.vertices for pp in plant_parts])
    above = allv[allv[:, 2] >= g - 0.02]
    crown = plant_parts[-1].vertices
    return PlantTruth(
        id=pid, row=row, slot=slot, stem_uv=(u, v), ground_z=g, top_z=float(allv[:, 2].max()),
        extent_uv=(float(above[:, 0].min()), float(above[:, 0].max()),
                   float(above[:, 1].min()), float(above[:, 1].max())),
        crown_uv=(float(crown[:, 0].mean()), float(crown[:, 1].mean())))


def build_scene(params: SceneParams, seed: int) -> Scene:
    """The farm for ``params`` and ``seed``: meshes, terrain and each plant's truth."""
    rng = np.random.default_rng(seed)
    p = params
    if p.farm is not None:
        from phenocli.synth.farms.build import build_farm_scene

        return build_farm_scene(p, p.farm, rng)
    row_v, slots_u, missing = _layout(p, rng)
    orchard = p.kind == "orchard"
    ditch = ({"v_center": row_v[-1] + p.row_spacing * 1.25, "width": 0.9, "depth": 0.3}
             if orchard else None)
    terrain = _terrain(p, rng, row_v, slots_u, ditch)
    parts: list[Part] = [terrain.mesh("ground" if orchard else "floor")]
    plants: list[PlantTruth] = []
    pid = 0
    for r, v_row in enumerate(row_v):
        for s, u_slot in enumerate(slots_u):
            if (r, s) in missing:
                continue
            jitter = rng.normal(0, 0.04 if orchard else 0.015, 2)
            u, v = float(u_slot + jitter[0]), float(v_row + jitter[1])
            g = float(terrain.height(u, v))
            plant_parts = _tree(rng, u, v, g, pid) if orchard else _potted(rng, u, v, g, pid, p.spacing)
            plants.append(plant_truth(pid, r, s, u, v, g, plant_parts))
            parts.extend(plant_parts)
            pid += 1
    posts: list[tuple[float, float]] = []
    post_gap = 1.0 if orchard else 0.6
    for v_row in row_v:
        for u in (slots_u[0] - post_gap, slots_u[-1] + post_gap):
            g = float(terrain.height(u, v_row))
            bv, bf = _box(0.08, 0.08, -0.2, 1.8 if orchard else 2.2)
            parts.append(Part(bv + np.array([u, v_row, g]), bf, "post"))
            posts.append((float(u), float(v_row)))
    if orchard and p.grass_density > 0:
        parts.append(_grass(p, rng, terrain, row_v, slots_u, ditch))
    return Scene(p, parts, plants, terrain, row_v, (float(slots_u[0]), float(slots_u[-1])), posts, ditch)
