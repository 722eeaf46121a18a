"""A small field with every kind of ground traverse must judge, and its truth per region.

Built in a local (u, v) frame, then rotated by 23° and offset to UTM-sized coordinates:
bumpy ground with a gentle slope, grass 0-0.18 m at 60 returns/m² over all of it (the ground
seen below it), a platform 0.5 m up reached by a 20° ramp, a 0.3 m terrace step, a boulder,
a post, a crate, a hole without returns, and single speckle returns above and below ground.
Returns come on a jittered 5 cm lattice (as a voxelised map has them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

ANGLE_DEG = 23.0
OFFSET = np.array([500_000.0, 4_000_000.0, 120.0])
SLOPE = (math.tan(math.radians(3.0)), math.tan(math.radians(1.5)))  # dz/du, dz/dv
RAMP_DEG = 20.0
PLATFORM = (6.0, 10.0, 4.0, 8.0, 0.5)  # u0, u1, v0, v1, height
RAMP_U0 = PLATFORM[0] - PLATFORM[4] / (math.tan(math.radians(RAMP_DEG)) - math.tan(math.radians(3.0)))
RAMP_V = (5.0, 7.0)
TERRACE_U, TERRACE_H = 16.0, 0.3
BOULDER = (3.0, 2.5, 0.45, 0.4)  # u, v, radius, height
POST = (12.5, 2.5, 0.06, 1.2)  # u, v, half side, height
CRATE = (13.0, 10.0, 0.3, 0.2, 0.45)  # u, v, half sizes, height
HOLE = (3.0, 10.0, 0.6)  # u, v, radius
SIZE = (20.0, 13.0)


@dataclass
class Field:
    xyz: np.ndarray
    """(n, 3) map-frame points (rotated, UTM-offset)"""
    speckle_uv: np.ndarray
    """(m, 2) where the single speckle returns are (local frame)"""

    @staticmethod
    def to_local(xy: np.ndarray) -> np.ndarray:
        a = math.radians(ANGLE_DEG)
        d = xy - OFFSET[:2]
        return np.column_stack([math.cos(a) * d[:, 0] + math.sin(a) * d[:, 1],
                                -math.sin(a) * d[:, 0] + math.cos(a) * d[:, 1]])


def ground_z(u: np.ndarray, v: np.ndarray, raised: bool = True) -> np.ndarray:
    """The terrain without objects: slope, bumps, the terrace, and (``raised``) the platform
    and its ramp."""
    z = SLOPE[0] * u + SLOPE[1] * v + 0.03 * np.sin(1.3 * u) * np.cos(0.9 * v)
    z = z + np.where(u >= TERRACE_U, TERRACE_H, 0.0)
    if not raised:
        return np.asarray(z)
    u0, u1, v0, v1, h = PLATFORM
    on_p = (u >= u0) & (u < u1) & (v >= v0) & (v < v1)
    on_r = (u >= RAMP_U0) & (u < u0) & (v >= RAMP_V[0]) & (v < RAMP_V[1])
    # the ramp climbs RAMP_DEG over the field's own slope along u
    ramp = (u - RAMP_U0) * (math.tan(math.radians(RAMP_DEG)) - SLOPE[0])
    rise = np.where(on_p, h, 0.0) + np.where(on_r, ramp, 0.0)
    return np.asarray(z + rise)


def _lattice(rng: np.random.Generator, u0: float, u1: float, v0: float, v1: float,
             step: float = 0.05, keep: float = 0.7) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(u0, u1, step), np.arange(v0, v1, step))
    uv = np.column_stack([uu.ravel(), vv.ravel()]) + rng.uniform(0, step, (uu.size, 2))
    return uv[rng.random(len(uv)) < keep]


def _wall(rng: np.random.Generator, a: tuple[float, float], b: tuple[float, float], height: float,
          step: float = 0.05, lift: float = 0.0) -> np.ndarray:
    """Points on a vertical face from a to b, from the ground without the platform (+ lift) up
    by height."""
    n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / step))
    t = np.repeat(np.linspace(0, 1, n), max(2, int(height / step)))
    s = np.tile(np.linspace(0, 1, max(2, int(height / step))), n)
    u = a[0] + t * (b[0] - a[0])
    v = a[1] + t * (b[1] - a[1])
    base = ground_z(u, v, raised=False) + lift
    return np.column_stack([u, v, base + s * height + rng.normal(0, 0.005, len(u))])


def build_field(seed: int = 0) -> Field:
    rng = np.random.default_rng(seed)
    uv = _lattice(rng, 0, SIZE[0], 0, SIZE[1])
    hu, hv, hr = HOLE
    uv = uv[np.hypot(uv[:, 0] - hu, uv[:, 1] - hv) > hr]
    bu, bv, br, bh = BOULDER
    cu, cv, cx, cy, ch = CRATE
    pu, pv, ps, ph = POST
    in_crate = (np.abs(uv[:, 0] - cu) < cx) & (np.abs(uv[:, 1] - cv) < cy)
    in_post = (np.abs(uv[:, 0] - pu) < ps) & (np.abs(uv[:, 1] - pv) < ps)
    uv = uv[~in_crate & ~in_post]
    z = ground_z(uv[:, 0], uv[:, 1]) + rng.normal(0, 0.008, len(uv))
    rb = np.hypot(uv[:, 0] - bu, uv[:, 1] - bv)
    z = z + np.where(rb < br, bh * np.sqrt(np.clip(1 - (rb / br) ** 2, 0, 1)), 0.0)
    parts = [np.column_stack([uv, z])]
    # grass: 60 returns per m² up to 0.18 m, everywhere but on objects and in the hole
    n_g = int(60 * SIZE[0] * SIZE[1])
    g = rng.uniform([0, 0], SIZE, (n_g, 2))
    off = ((np.hypot(g[:, 0] - hu, g[:, 1] - hv) > hr) & (np.hypot(g[:, 0] - bu, g[:, 1] - bv) > br)
           & ~((np.abs(g[:, 0] - cu) < cx) & (np.abs(g[:, 1] - cv) < cy)))
    g = g[off]
    parts.append(np.column_stack([g, ground_z(g[:, 0], g[:, 1]) + rng.uniform(0.0, 0.18, len(g))]))
    # crate top and sides, post sides, the platform's and the terrace's faces
    top = _lattice(rng, cu - cx, cu + cx, cv - cy, cv + cy, keep=0.9)
    parts.append(np.column_stack([top, ground_z(top[:, 0], top[:, 1]) + ch]))
    for a, b in [((cu - cx, cv - cy), (cu + cx, cv - cy)), ((cu - cx, cv - cy), (cu - cx, cv + cy))]:
        parts.append(_wall(rng, a, b, ch))
    for a, b in [((pu - ps, pv - ps), (pu + ps, pv - ps)), ((pu - ps, pv - ps), (pu - ps, pv + ps)),
                 ((pu + ps, pv - ps), (pu + ps, pv + ps))]:
        parts.append(_wall(rng, a, b, ph, step=0.03))
    u0, u1, v0, v1, h = PLATFORM
    for a, b in [((u0, v0), (u1, v0)), ((u1, v0), (u1, v1)), ((u0, v1), (u1, v1)),
                 ((u0, v0), (u0, RAMP_V[0])), ((u0, RAMP_V[1]), (u0, v1))]:
        parts.append(_wall(rng, a, b, h))
    parts.append(_wall(rng, (TERRACE_U - 1e-6, 0.0), (TERRACE_U - 1e-6, SIZE[1]), TERRACE_H))
    # speckle: single returns floating 0.4-1.0 m up in the open, and 0.5 m under the ground
    sp = np.array([[1.5, 6.0], [2.5, 12.0], [11.0, 6.5], [14.5, 7.0], [18.0, 5.0], [19.0, 11.0],
                   [4.5, 5.0], [11.5, 12.0], [18.5, 8.0], [1.0, 1.0]])
    dz = np.r_[rng.uniform(0.4, 1.0, 6), np.full(4, -0.5)]
    parts.append(np.column_stack([sp, ground_z(sp[:, 0], sp[:, 1]) + dz]))
    loc = np.vstack(parts)
    a = math.radians(ANGLE_DEG)
    x = math.cos(a) * loc[:, 0] - math.sin(a) * loc[:, 1]
    y = math.sin(a) * loc[:, 0] + math.cos(a) * loc[:, 1]
    xyz = np.column_stack([x, y, loc[:, 2]]) + OFFSET
    return Field(xyz, sp)


def regions(uv: np.ndarray) -> dict[str, np.ndarray]:
    """Masks of the cell centres ``uv`` (local frame): what each cell is, with margins so that
    a cell on a region's border counts for neither side."""
    u, v = uv[:, 0], uv[:, 1]
    m = 0.35  # margin around objects and edges (m)
    e = 0.07  # a cell of 0.1 m at 23° reaches this far from its centre across an edge
    inner = (u > m) & (u < SIZE[0] - m) & (v > m) & (v < SIZE[1] - m)
    u0, u1, v0, v1, _ = PLATFORM
    bu, bv, br, _ = BOULDER
    pu, pv, ps, _ = POST
    cu, cv, cx, cy, _ = CRATE
    hu, hv, hr = HOLE
    d_plat = np.maximum(np.maximum(u0 - u, u - u1), np.maximum(v0 - v, v - v1))  # > 0 outside
    d_ramp = np.maximum(np.maximum(RAMP_U0 - u, u - u0), np.maximum(RAMP_V[0] - v, v - RAMP_V[1]))
    r_b = np.hypot(u - bu, v - bv)
    d_post = np.maximum(np.abs(u - pu), np.abs(v - pv))
    d_crate = np.maximum(np.abs(u - cu) - cx, np.abs(v - cv) - cy)
    r_h = np.hypot(u - hu, v - hv)
    out = {
        "platform_top": (d_plat < -m),
        "ramp": (d_ramp < -m) & (u > RAMP_U0 + m) & (u < u0 - m),
        "step_edge": (np.abs(u - TERRACE_U) < e) & inner,
        "platform_edge": (np.abs(d_plat) < e) & ~((d_ramp < e) & (u < u0 + e)),
        "boulder": r_b < br * 0.8,
        "post": d_post < ps + 0.05,
        "crate": d_crate < 0.0,
        "hole": r_h < hr * 0.8,
    }
    objects = (d_plat > m) & (d_ramp > m) & (r_b > br + m) & (d_post > ps + m) & (d_crate > m) & (r_h > hr + m)
    out["open"] = inner & objects & (np.abs(u - TERRACE_U) > m)
    out["hazard"] = (out["step_edge"] | out["platform_edge"] | out["boulder"] | out["post"] | out["crate"]
                     | out["hole"])
    out["safe"] = out["open"] | out["platform_top"] | out["ramp"]
    return out


@pytest.fixture(scope="session")
def field() -> Field:
    return build_field()
