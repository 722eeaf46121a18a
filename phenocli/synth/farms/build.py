"""The builder of a drawn farm (``variety.FarmSpec``): terrain with its features, the yard's
hazards, plants by form, posts, trellis wires, pipes, benches and ground cover, as the parts of
a ``Scene``; ``scene.build_scene`` calls ``build_farm_scene`` when ``SceneParams.farm`` is set."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.synth.farms.truth import STEP_HAZARD
from phenocli.synth.scene import (
    Part,
    PlantTruth,
    Scene,
    SceneParams,
    Terrain,
    _blob,
    _cylinder,
    _potted,
    _rotz,
    plant_truth,
)
from phenocli.synth.variety import FarmSpec, PlantSpec, YardItem

__all__ = ["boxes", "build_farm_scene"]

F64 = npt.NDArray[np.float64]
I32 = npt.NDArray[np.int32]

TERRAIN_RES = 0.1
"""Heightfield spacing (m): a step or a platform edge is one cell wide, as sharp as the grid's cells."""
TERRAIN_MARGIN = 6.0
"""Terrain beyond the outer plants and posts (m): the headland the survey turns in, and more."""
YARD_GAP = 1.0
"""The yard starts this far past the outer aisle's centre line (m)."""
MIN_YARD_LENGTH = 14.0
"""The yard is at least this long (m), past the rows' ends when they are short, so its items fit."""
DITCH_HAZARD_DEPTH = 0.1
"""A ditch is a hazard where it is this deep or more (m): a wheel drops in; its rims are drivable."""
DITCH_END_TAPER = 0.3
"""A ditch rises to the ground over this length at its ends (m)."""
FEATURE_GAP = 0.8
"""Free ground between yard features (m), so each is seen on its own."""

def _unit_box() -> tuple[F64, I32]:
    import trimesh

    m = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    verts = np.asarray(m.vertices, dtype=np.float64) + np.array([0.0, 0.0, 0.5])
    return verts, np.asarray(m.faces, dtype=np.int32)


def boxes(base: F64, size: F64, angle: F64, material: str, plant: int = -1) -> Part:
    """Oriented boxes as one part. base (n, 3): centre of each bottom face; size (n, 3): length
    (along ``angle``), width, height; angle (n,) radians about z."""
    base, size = np.atleast_2d(base), np.atleast_2d(size)
    angle = np.atleast_1d(angle)
    uv, uf = _unit_box()
    v = uv[None] * size[:, None, :]
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x, y = v[..., 0] * c - v[..., 1] * s, v[..., 0] * s + v[..., 1] * c
    verts = np.stack([x, y, v[..., 2]], axis=-1) + base[:, None, :]
    faces = (uf[None] + (np.arange(len(base)) * len(uv))[:, None, None]).reshape(-1, 3)
    return Part(verts.reshape(-1, 3), faces.astype(np.int32), material, plant)


def _segments(p0: F64, p1: F64, section: float, material: str) -> Part:
    """Thin boxes from p0 to p1 (n, 3 each): wires, rails and pipes."""
    d = p1 - p0
    length = np.hypot(d[:, 0], d[:, 1])
    base = (p0 + p1) / 2 - [0.0, 0.0, section / 2]
    size = np.column_stack([length, np.full(len(d), section), np.full(len(d), section)])
    return boxes(base, size, np.arctan2(d[:, 1], d[:, 0]), material)


def _rect(cu: float, cv: float, length: float, width: float, angle: float) -> F64:
    """(4, 2) corners of an oriented rectangle."""
    c, s = math.cos(angle), math.sin(angle)
    a = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * [length / 2, width / 2]
    return np.column_stack([cu + a[:, 0] * c - a[:, 1] * s, cv + a[:, 0] * s + a[:, 1] * c])


def _hull(xy: F64) -> F64:
    """(k, 2) convex outline of points (a boulder's footprint)."""
    import shapely

    return np.asarray(shapely.MultiPoint(xy).convex_hull.exterior.coords, dtype=np.float64)[:-1]


@dataclass
class _Build:
    """What the builder gathers: parts, features (local frame) and the plants' stems."""

    parts: list[Part] = field(default_factory=list)
    features: list[dict[str, Any]] = field(default_factory=list)
    stems: list[tuple[float, float, float]] = field(default_factory=list)
    excluded: list[F64] = field(default_factory=list)
    holes: list[tuple[float, float, float]] = field(default_factory=list)

    def feature(self, kind: str, poly: F64, hazard: bool, **extra: Any) -> None:
        self.features.append({"kind": kind, "polygon_uv": np.asarray(poly, dtype=np.float64), "hazard": hazard,
                              **extra})


def _layout(spec: FarmSpec, rng: np.random.Generator) -> tuple[list[float], list[F64], set[tuple[int, int]]]:
    lay = spec.layout
    row_v = [r * lay.row_spacing for r in range(lay.rows)]
    slots = []
    for _ in range(lay.rows):
        gaps = lay.spacing * np.clip(1 + lay.spacing_jitter * rng.normal(size=lay.plants_per_row - 1), 0.6, 1.4)
        slots.append(np.concatenate([[0.0], np.cumsum(gaps)]))
    inner = [(r, s) for r in range(lay.rows) for s in range(1, lay.plants_per_row - 1)]
    pick = rng.random(len(inner)) < lay.missing_fraction
    return row_v, slots, {inner[k] for k in np.flatnonzero(pick)}


def _yard_layout(spec: FarmSpec, rng: np.random.Generator, u_lo: float, u_hi: float,
                 v_lo: float) -> list[tuple[YardItem, float, float]]:
    """Centres of the yard items, apart from each other (fences run along the far edge)."""
    placed: list[tuple[YardItem, float, float]] = []
    circles: list[tuple[float, float, float]] = []
    w = spec.clutter.yard_width
    for item in spec.clutter.yard:
        if item.kind == "fence":
            placed.append((item, (u_lo + u_hi) / 2, v_lo + w - 0.3))
            continue
        r = math.hypot(item.length, item.width) / 2 + (item.width if item.kind == "crate" else 0.0)
        if item.ramp_deg:  # the ramp hangs off one end
            r = math.hypot(item.length / 2 + item.height / math.tan(math.radians(item.ramp_deg)), item.width / 2)
        for _ in range(40):
            cu = float(rng.uniform(u_lo + r, max(u_lo + r, u_hi - r)))
            cv = float(rng.uniform(v_lo + min(r, w / 2), v_lo + max(w - r, w / 2)))
            if all(math.hypot(cu - a, cv - b) > r + ra + FEATURE_GAP for a, b, ra in circles):
                circles.append((cu, cv, r))
                placed.append((item, cu, cv))
                break
    return placed


def _local(uu: F64, vv: F64, cu: float, cv: float, angle_deg: float) -> tuple[F64, F64]:
    a = math.radians(angle_deg)
    du, dv = uu - cu, vv - cv
    return du * math.cos(a) + dv * math.sin(a), -du * math.sin(a) + dv * math.cos(a)


def _terrain(spec: FarmSpec, rng: np.random.Generator, bounds: tuple[float, float, float, float],
             row_v: list[float], curve: tuple[float, float, float] | None,
             yard: list[tuple[YardItem, float, float]], b: _Build, row_u: tuple[float, float]) -> Terrain:
    t, lay = spec.terrain, spec.layout
    u0, u1, v0, v1 = bounds
    res = TERRAIN_RES
    nu, nv = math.ceil((u1 - u0) / res) + 1, math.ceil((v1 - v0) / res) + 1
    uu, vv = np.meshgrid(u0 + res * np.arange(nu), v0 + res * np.arange(nv))
    d = math.radians(t.slope_dir_deg)
    z = math.tan(math.radians(t.slope_deg)) * (math.cos(d) * uu + math.sin(d) * vv)
    if t.bump_amplitude > 0:
        for _ in range(4):  # bumps: a few crossing waves of 2-6 m
            k = rng.normal(size=2)
            k *= 2 * np.pi / rng.uniform(2.0, 6.0) / np.linalg.norm(k)
            z += t.bump_amplitude / 2 * np.sin(k[0] * uu + k[1] * vv + rng.uniform(0, 2 * np.pi))
    if t.furrow_amplitude > 0:
        z += t.furrow_amplitude * np.cos(2 * np.pi * vv / t.furrow_period)
    off = np.zeros_like(uu) if curve is None else curve[0] * np.sin(2 * np.pi * uu / curve[1] + curve[2])
    if t.bed_height > 0:
        # a bed runs along its row and ends past the row's ends, sloping down as at its sides:
        # the headlands stay open for turning from one aisle into the next
        bu0, bu1 = row_u
        dist = np.min(np.abs(vv[..., None] - off[..., None] - np.asarray(row_v)), axis=-1)
        along = np.clip(np.minimum(uu - bu0, bu1 - uu) / t.bed_side + 1.0, 0.0, 1.0)
        z += t.bed_height * np.clip((t.bed_top_width / 2 + t.bed_side - dist) / t.bed_side, 0.0, 1.0) * along
        for r in row_v:
            poly = np.array([[bu0, r - t.bed_top_width / 2], [bu1, r - t.bed_top_width / 2],
                             [bu1, r + t.bed_top_width / 2], [bu0, r + t.bed_top_width / 2]])
            b.feature("bed", poly, False, height=t.bed_height)
    for st in t.steps:
        v_step = row_v[st.after_row] + lay.row_spacing / 4
        z += st.height * (vv - off > v_step)
        us = np.linspace(u0, u1, 200)
        bend = np.zeros_like(us) if curve is None else curve[0] * np.sin(2 * np.pi * us / curve[1] + curve[2])
        line = v_step + bend
        outline = np.vstack([np.column_stack([us, line - 0.05]), np.column_stack([us, line + 0.05])[::-1]])
        b.feature("step", outline, st.height > STEP_HAZARD, height=st.height)
    for item, cu, cv in yard:
        if item.kind == "platform":
            a, c = _local(uu, vv, cu, cv, item.angle_deg)
            ramp_len = item.height / math.tan(math.radians(item.ramp_deg))
            top = (np.abs(a) <= item.length / 2) & (np.abs(c) <= item.width / 2)
            on_ramp = (a > item.length / 2) & (a <= item.length / 2 + ramp_len) & (np.abs(c) <= item.width / 2)
            rise = np.where(top, item.height, 0.0)
            rise = np.where(on_ramp, item.height * (1 - (a - item.length / 2) / ramp_len), rise)
            z += rise
            ang = math.radians(item.angle_deg)
            b.feature("platform", _rect(cu, cv, item.length, item.width, ang), False, height=item.height)
            shift = (item.length + ramp_len) / 2
            b.feature("ramp", _rect(cu + shift * math.cos(ang), cv + shift * math.sin(ang), ramp_len, item.width, ang),
                      False, slope_deg=item.ramp_deg, height=item.height, length=round(ramp_len, 4))
        elif item.kind == "ditch":
            a, c = _local(uu, vv, cu, cv, item.angle_deg)
            half, bottom = item.width / 2, item.width / 5
            prof = np.where(np.abs(c) <= bottom, 1.0, np.clip((half - np.abs(c)) / (half - bottom), 0, 1))
            prof = prof * np.clip((item.length / 2 - np.abs(a)) / DITCH_END_TAPER, 0, 1)
            z -= item.height * prof
            # the hazard is where the ditch is DITCH_HAZARD_DEPTH deep or more (its rims are drivable)
            f = min(1.0, DITCH_HAZARD_DEPTH / item.height)
            deep = _rect(cu, cv, item.length - 2 * DITCH_END_TAPER * f, item.width - 2 * f * (half - bottom),
                         math.radians(item.angle_deg))
            b.feature("ditch", deep, True,
                      depth=item.height, width=item.width)
    return Terrain(u0, v0, res, z)


def _terrain_part(terrain: Terrain, material: str, holes: list[tuple[float, float, float]]) -> Part:
    part = terrain.mesh(material)
    if holes:  # no faces there: rays pass into nothing, as into a shaft the sensor cannot see
        cen = part.vertices[part.faces].mean(axis=1)
        keep = np.ones(len(cen), bool)
        for hu, hv, r in holes:
            keep &= np.hypot(cen[:, 0] - hu, cen[:, 1] - hv) > r
        part.faces = part.faces[keep]
    return part


def _yard_parts(spec: FarmSpec, rng: np.random.Generator, terrain: Terrain,
                yard: list[tuple[YardItem, float, float]], u_lo: float, u_hi: float, b: _Build) -> None:
    for item, cu, cv in yard:
        ang = math.radians(item.angle_deg)
        if item.kind == "boulder":
            bv, bf = _blob(rng, (item.length / 2, item.width / 2, item.height * 0.65), "ellipsoid", subdivisions=2)
            bv = _rotz(bv, ang)
            g = float(terrain.height(cu, cv))
            bv += [cu, cv, g + item.height * 0.35]  # sunk a third into the ground
            b.parts.append(Part(bv, bf, "stone"))
            # the hazard: where the stone stands higher than a wheel climbs (its low flanks are not)
            high = bv[bv[:, 2] - terrain.height(bv[:, 0], bv[:, 1]) > STEP_HAZARD]
            b.feature("boulder", _hull((high if len(high) >= 3 else bv)[:, :2]), True, height=item.height)
        elif item.kind == "hole":
            b.holes.append((cu, cv, item.length / 2))
            a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
            b.feature("hole", np.column_stack([cu + item.length / 2 * np.cos(a), cv + item.length / 2 * np.sin(a)]),
                      True, diameter=item.length)
        elif item.kind in ("wall", "crate"):
            corners = _rect(cu, cv, item.length, item.width, ang)
            g = float(terrain.height(corners[:, 0], corners[:, 1]).min()) - 0.05
            n = 1 if item.kind == "wall" else int(rng.integers(1, 3))  # crates: stacks of one or two
            base = np.array([[cu, cv, g + k * item.height] for k in range(n)])
            size = np.tile([item.length, item.width, item.height + (0.05 if n == 1 else 0.0)], (n, 1))
            size[0, 2] = item.height + 0.05
            b.parts.append(boxes(base, size, np.full(n, ang), "concrete" if item.kind == "wall" else "wood"))
            b.feature(item.kind, corners, True, height=round(item.height * n, 4))
        elif item.kind == "fence":
            us = np.arange(u_lo, u_hi + 1e-9, 2.5)
            gf = terrain.height(us, np.full(len(us), cv))
            posts = np.column_stack([us, np.full(len(us), cv), gf - 0.2])
            size = np.tile([0.1, 0.1, item.height + 0.2], (len(us), 1))
            b.parts.append(boxes(posts, size, np.zeros(len(us)), "wood"))
            for h in (0.4, item.height - 0.1):
                p = np.column_stack([us, np.full(len(us), cv), gf + h])
                b.parts.append(_segments(p[:-1], p[1:], 0.05, "wood"))
            end = float(us[-1])  # the posts and rails stop at the last post, and so does the hazard
            b.feature("fence", np.array([[u_lo, cv - 0.06], [end, cv - 0.06], [end, cv + 0.06], [u_lo, cv + 0.06]]),
                      True, height=item.height)


def _plant(rng: np.random.Generator, ps: PlantSpec, u: float, v: float, g: float, pid: int,
           spacing: float) -> tuple[list[Part], float]:
    """The plant's parts (the crown last) and its stem radius."""
    height = float(rng.uniform(*ps.height))
    r = float(rng.uniform(*ps.crown_radius))
    ra = spacing / 2 * ps.overlap if ps.touching else min(r, 0.6 * spacing)
    sr = float(rng.uniform(*ps.stem_radius))
    at = np.array([u, v, g])
    if ps.form == "potted":
        parts = _potted(rng, u, v, g, pid, spacing)
        return parts, 0.125
    if ps.form == "crop":
        sv, sf = _cylinder(sr, -0.05, height, sections=8)
        leaves_v, leaves_f, off = [], [], 0
        for k in range(int(rng.integers(3, 6))):
            lv, lf = _blob(rng, (float(rng.uniform(0.6, 1.0)) * max(r, 0.1), 0.04, 0.012), "ellipsoid", 1)
            lv = _rotz(lv + np.array([lv[:, 0].max() * 0.9, 0.0, 0.0]), float(rng.uniform(0, 2 * np.pi)))
            lv += [0.0, 0.0, height * (0.3 + 0.6 * k / 5)]
            leaves_v.append(lv)
            leaves_f.append(lf + off)
            off += len(lv)
        return [Part(sv + at, sf, "bark", pid), Part(np.vstack(leaves_v) + at, np.vstack(leaves_f), "leaf", pid)], sr
    base = float(rng.uniform(*ps.crown_base))
    rz = (height - base) / 2
    shape = "ellipsoid" if ps.form in ("vine", "bush") else str(rng.choice(["ellipsoid", "cone", "vase"]))
    rb = r if ps.form != "vine" else float(rng.uniform(0.2, 0.35))
    cv, cf = _blob(rng, (ra, rb, rz), shape)
    if ps.form == "tree":
        cv = _rotz(cv, rng.uniform(0, np.pi))
    cv += [*rng.normal(0, 0.03, 2), base + rz]
    top = cv[:, 2].max()
    cv[:, 2] = base + (cv[:, 2] - base) * (height - base) / (top - base)
    stem_top = base + rz * (0.6 if ps.form == "tree" else 0.3)
    tv, tf = _cylinder(sr, -0.1, stem_top, sections=10)
    return [Part(tv + at, tf, "bark", pid), Part(cv + at, cf, "leaf", pid)], sr


def _clutter(spec: FarmSpec, terrain: Terrain, scene_rows: list[tuple[float, F64]], probe: Scene,
             u_lo: float, u_hi: float, b: _Build) -> list[tuple[float, float]]:
    """Row-end and trellis posts, wires, pipes and benches; returns the posts (u, v)."""
    c = spec.clutter
    posts: list[tuple[float, float]] = []
    gap = max(0.6, 0.5 * spec.layout.spacing)
    for v_row, us in scene_rows:
        pu: list[float] = []
        if c.row_end_posts:
            pu += [float(us[0] - gap), float(us[-1] + gap)]
        if c.trellis:
            k = np.arange(c.trellis_every, len(us) - 1, c.trellis_every)
            pu += ((us[k - 1] + us[k]) / 2).tolist()
        pu = sorted(pu)
        if pu:
            pv = v_row + probe.row_offset(np.asarray(pu))
            g = terrain.height(np.asarray(pu), pv)
            top = max(c.wire_heights) + 0.2 if c.trellis else 1.8
            b.parts.append(boxes(np.column_stack([pu, pv, g - 0.2]), np.tile([0.08, 0.08, top + 0.2], (len(pu), 1)),
                                 np.zeros(len(pu)), "post"))
            for u, v in zip(pu, pv, strict=True):
                posts.append((u, float(v)))
                b.feature("post", _rect(u, float(v), 0.08, 0.08, 0.0), True, height=top)
        if c.trellis and len(pu) >= 2:
            wu = np.arange(pu[0], pu[-1] + 1e-9, 1.0)
            wu[-1] = pu[-1]
            wv = v_row + probe.row_offset(wu)
            wg = terrain.height(wu, wv)
            for h in c.wire_heights:
                p = np.column_stack([wu, wv, wg + h])
                b.parts.append(_segments(p[:-1], p[1:], 0.006, "metal"))
            b.excluded.append(np.column_stack([wu, wv]))
        if c.pipes:
            pu2 = np.arange(us[0] - 0.5, us[-1] + 0.5 + 1e-9, 1.0)
            pv2 = v_row + 0.2 + probe.row_offset(pu2)
            p = np.column_stack([pu2, pv2, terrain.height(pu2, pv2) + 0.03])
            b.parts.append(_segments(p[:-1], p[1:], 0.03, "pipe"))
            b.excluded.append(np.column_stack([pu2, pv2]))
        if c.benches:
            length, width = float(us[-1] - us[0]) + 0.6, 0.8
            cu = float(us[0] + us[-1]) / 2
            gb = float(terrain.height(cu, v_row))
            slab = np.array([[cu, v_row, gb + c.bench_height - 0.04]])
            b.parts.append(boxes(slab, np.array([[length, width, 0.04]]), np.zeros(1), "metal"))
            lu = np.linspace(us[0] - 0.25, us[-1] + 0.25, max(2, math.ceil(length / 1.5) + 1))
            legs = np.vstack([np.column_stack([lu, np.full(len(lu), v_row + s * 0.35), np.full(len(lu), gb)])
                              for s in (-1, 1)])
            b.parts.append(boxes(legs, np.tile([0.05, 0.05, c.bench_height - 0.04], (len(legs), 1)),
                                 np.zeros(len(legs)), "metal"))
            b.feature("bench", _rect(cu, v_row, length, width, 0.0), True, height=c.bench_height)
    if c.pipes:  # a header pipe across the headland at the row starts
        hu = u_lo + 0.5 * (min(us[0] for _, us in scene_rows) - u_lo)
        hv = np.arange(scene_rows[0][0] - spec.layout.row_spacing / 2, scene_rows[-1][0] + spec.layout.row_spacing / 2
                       + 1e-9, 1.0)
        p = np.column_stack([np.full(len(hv), hu), hv, terrain.height(np.full(len(hv), hu), hv) + 0.04])
        b.parts.append(_segments(p[:-1], p[1:], 0.08, "pipe"))
        b.excluded.append(np.column_stack([np.full(len(hv), hu), hv]))
    return posts


def _cover(spec: FarmSpec, rng: np.random.Generator, terrain: Terrain, bounds: tuple[float, float, float, float],
           b: _Build) -> None:
    cv = spec.cover
    if cv.kind == "none":
        return
    u0, u1, v0, v1 = bounds
    import shapely

    drop = [shapely.Polygon(f["polygon_uv"]) for f in b.features if f["kind"] in ("ditch", "hole")]
    avoid = shapely.union_all(drop) if drop else None
    if cv.kind == "mulch":
        nu, nv = math.ceil((u1 - u0) / 0.25) + 1, math.ceil((v1 - v0) / 0.25) + 1
        sub = Terrain(u0, v0, 0.25, np.zeros((nv, nu)))
        part = sub.mesh("mulch")
        part.vertices[:, 2] = terrain.height(part.vertices[:, 0], part.vertices[:, 1]) + 0.03 \
            + rng.normal(0, 0.008, len(part.vertices))
        if avoid is not None:
            cen = part.vertices[part.faces].mean(axis=1)
            part.faces = part.faces[~shapely.contains_xy(avoid.buffer(0.3), cen[:, 0], cen[:, 1])]
        b.parts.append(part)
        return
    n = int(cv.density * (u1 - u0) * (v1 - v0))
    u, v = rng.uniform(u0, u1, n), rng.uniform(v0, v1, n)
    if avoid is not None:
        keep = ~shapely.contains_xy(avoid, u, v)
        u, v = u[keep], v[keep]
        n = len(u)
    g = terrain.height(u, v)
    a = rng.uniform(0, 2 * np.pi, n)
    if cv.kind == "residue":  # straw and stalks lying flat
        size = np.column_stack([rng.uniform(0.15, 0.5, n), rng.uniform(0.02, 0.04, n), rng.uniform(0.01, 0.03, n)])
        b.parts.append(boxes(np.column_stack([u, v, g - 0.005]), size, a, "residue"))
        return
    h = rng.uniform(0.3 * cv.height_max, cv.height_max, n)
    r = rng.uniform(0.04, 0.09, n)
    verts = np.empty((n, 4, 3))
    for k in range(3):  # each tuft a pyramid: three base points and an apex (as the sample orchard's)
        ang = a + k * 2 * np.pi / 3
        verts[:, k] = np.column_stack([u + r * np.cos(ang), v + r * np.sin(ang), g - 0.01])
    verts[:, 3] = np.column_stack([u + rng.normal(0, 0.02, n), v + rng.normal(0, 0.02, n), g + h])
    faces = ((np.arange(n) * 4)[:, None, None] + np.array([[0, 1, 3], [1, 2, 3], [2, 0, 3]])[None]).reshape(-1, 3)
    b.parts.append(Part(verts.reshape(-1, 3), faces.astype(np.int32), "grass"))


def build_farm_scene(params: SceneParams, spec: FarmSpec, rng: np.random.Generator) -> Scene:
    """The scene of a drawn farm (``build_scene`` calls this when ``params.farm`` is set)."""
    lay, b = spec.layout, _Build()
    row_v, slots, missing = _layout(spec, rng)
    curve = (lay.curve_amplitude, lay.curve_period, lay.curve_phase) if lay.curve_amplitude > 0 else None
    u_min = min(float(s[0]) for s in slots) - 1.5
    u_max = max(float(s[-1]) for s in slots) + 1.5
    v_yard = row_v[-1] + lay.row_spacing / 2 + YARD_GAP
    grow = max(0.0, MIN_YARD_LENGTH - (u_max - u_min)) / 2
    y_lo, y_hi = u_min - grow, u_max + grow
    bounds = (y_lo - TERRAIN_MARGIN + 1.5, y_hi + TERRAIN_MARGIN - 1.5, row_v[0] - TERRAIN_MARGIN,
              max(row_v[-1] + TERRAIN_MARGIN, v_yard + spec.clutter.yard_width + 2.0))
    yard = _yard_layout(spec, rng, y_lo, y_hi, v_yard)
    terrain = _terrain(spec, rng, bounds, row_v, curve, yard, b, (u_min + 0.5, u_max - 0.5))
    probe = Scene(params, [], [], terrain, row_v, (u_min + 1.5, u_max - 1.5), [], curve=curve)
    _yard_parts(spec, rng, terrain, yard, y_lo, y_hi, b)
    plants: list[PlantTruth] = []
    rows_uv: list[tuple[float, F64]] = []
    pid = 0
    for r, (v_row, us) in enumerate(zip(row_v, slots, strict=True)):
        rows_uv.append((v_row, us))
        for s, u_slot in enumerate(us):
            if (r, s) in missing:
                continue
            jit = rng.normal(0, lay.position_jitter, 2) if lay.position_jitter > 0 else np.zeros(2)
            u = float(u_slot + jit[0])
            v = float(v_row + float(probe.row_offset(u)) + jit[1])
            g = float(terrain.height(u, v)) + spec.clutter.bench_height
            parts, stem_r = _plant(rng, spec.plants, u, v, g, pid, lay.spacing)
            plants.append(plant_truth(pid, r, s, u, v, g, parts))
            b.stems.append((u, v, stem_r))
            b.parts.extend(parts)
            pid += 1
    posts = _clutter(spec, terrain, rows_uv, probe, u_min, u_max, b)
    _cover(spec, rng, terrain, bounds, b)
    ground = _terrain_part(terrain, "floor" if spec.kind == "greenhouse" else "ground", b.holes)
    parts = [ground, *[p for p in b.parts if p.plant >= 0], *[p for p in b.parts if p.plant < 0]]
    extra: dict[str, object] = {"features": b.features, "stems": np.array(b.stems).reshape(-1, 3),
                                "excluded_lines": b.excluded, "farm": spec}
    return Scene(params, parts, plants, terrain, row_v, (float(min(s[0] for s in slots)),
                                                        float(max(s[-1] for s in slots))),
                 posts, None, extra, curve)
