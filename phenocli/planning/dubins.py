"""Dubins paths: the shortest forward-only connections of two poses with curvature at most 1/R.

Six words (LSL, RSR, LSR, RSL, RLR, LRL) in the closed form of Shkel & Lumelsky (2001); each is
three segments, arcs of radius R turning left (L) or right (R) and a straight (S). ``candidates``
returns every word that exists, shortest first, so a caller can take the first one that is free
of obstacles; ``sample`` gives points along one at a chosen spacing, exactly on the arcs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["DubinsPath", "candidates", "sample"]

F64 = npt.NDArray[np.float64]
TWO_PI = 2 * math.pi


def _mod(a: float) -> float:
    return a % TWO_PI


@dataclass(frozen=True)
class DubinsPath:
    start: tuple[float, float, float]
    """(x, y, heading) of the start pose."""
    word: str
    """Three letters of L, S, R."""
    lengths: tuple[float, float, float]
    """Length of each segment (m)."""
    radius: float

    @property
    def length(self) -> float:
        return float(sum(self.lengths))


def _words(d: float, a: float, b: float) -> list[tuple[str, float, float, float]]:
    """Segment parameters (angles for arcs, normalised length for S) of each word that exists."""
    sa, sb, ca, cb = math.sin(a), math.sin(b), math.cos(a), math.cos(b)
    cab = math.cos(a - b)
    out: list[tuple[str, float, float, float]] = []
    p2 = 2 + d * d - 2 * cab + 2 * d * (sa - sb)
    if p2 >= 0:
        tmp = math.atan2(cb - ca, d + sa - sb)
        out.append(("LSL", _mod(-a + tmp), math.sqrt(p2), _mod(b - tmp)))
    p2 = 2 + d * d - 2 * cab + 2 * d * (sb - sa)
    if p2 >= 0:
        tmp = math.atan2(ca - cb, d - sa + sb)
        out.append(("RSR", _mod(a - tmp), math.sqrt(p2), _mod(-b + tmp)))
    p2 = -2 + d * d + 2 * cab + 2 * d * (sa + sb)
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(-ca - cb, d + sa + sb) - math.atan2(-2.0, p)
        out.append(("LSR", _mod(-a + tmp), p, _mod(-_mod(b) + tmp)))
    p2 = -2 + d * d + 2 * cab - 2 * d * (sa + sb)
    if p2 >= 0:
        p = math.sqrt(p2)
        tmp = math.atan2(ca + cb, d - sa - sb) - math.atan2(2.0, p)
        out.append(("RSL", _mod(a - tmp), p, _mod(b - tmp)))
    c = (6 - d * d + 2 * cab + 2 * d * (sa - sb)) / 8
    if abs(c) <= 1:
        p = _mod(TWO_PI - math.acos(c))
        t = _mod(a - math.atan2(ca - cb, d - sa + sb) + p / 2)
        out.append(("RLR", t, p, _mod(a - b - t + p)))
    c = (6 - d * d + 2 * cab + 2 * d * (sb - sa)) / 8
    if abs(c) <= 1:
        p = _mod(TWO_PI - math.acos(c))
        t = _mod(-a + math.atan2(cb - ca, d + sa - sb) + p / 2)
        out.append(("LRL", t, p, _mod(b - a - t + p)))
    return out


def candidates(p0: tuple[float, float, float], p1: tuple[float, float, float], radius: float) -> list[DubinsPath]:
    """Every Dubins word from pose p0 to pose p1 (x, y, heading) with turning radius ``radius``,
    shortest first."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    d = math.hypot(dx, dy) / radius
    phi = math.atan2(dy, dx) if d > 1e-12 else 0.0
    a, b = _mod(p0[2] - phi), _mod(p1[2] - phi)
    out = [DubinsPath((float(p0[0]), float(p0[1]), float(p0[2])), w, (t * radius, p * radius, q * radius), radius)
           for w, t, p, q in _words(d, a, b)]
    out.sort(key=lambda c: c.length)
    return out


def sample(path: DubinsPath, ds: float) -> F64:
    """(n, 3) poses (x, y, heading) every ~ds along ``path``, both ends included: the spacing is
    length / round(length / ds), so that the points lie exactly on the arcs and lines."""
    n = max(1, round(path.length / ds))
    s = np.linspace(0.0, path.length, n + 1)
    x, y, h = path.start
    R = path.radius
    out = np.empty((n + 1, 3))
    seg_start = 0.0
    for k, (kind, ln) in enumerate(zip(path.word, path.lengths, strict=True)):
        seg_end = seg_start + ln
        sel = (s >= seg_start) & ((s < seg_end) if k < 2 else (s <= seg_end + 1e-12))
        u = s[sel] - seg_start
        if kind == "S":
            out[sel] = np.column_stack([x + u * math.cos(h), y + u * math.sin(h), np.full(len(u), h)])
            x, y = x + ln * math.cos(h), y + ln * math.sin(h)
        else:
            sgn = 1.0 if kind == "L" else -1.0
            cx, cy = x - sgn * R * math.sin(h), y + sgn * R * math.cos(h)
            hh = h + sgn * u / R
            out[sel] = np.column_stack([cx + sgn * R * np.sin(hh), cy - sgn * R * np.cos(hh), hh])
            h = h + sgn * ln / R
            x, y = cx + sgn * R * math.sin(h), cy - sgn * R * math.cos(h)
        seg_start = seg_end
    return out
