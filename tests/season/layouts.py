"""Plant layouts for the season tests: a planting grid with gaps, placed in a map frame."""

from __future__ import annotations

import math

import numpy as np

from phenocli.io.instances import Instance, InstanceSet

UTM = (500000.0, 4000000.0)


def grid(rows: int, per_row: int, spacing: float, row_spacing: float, seed: int, gaps: int = 2,
         noise: float = 0.03) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 2) local positions, (n,) heights, (n,) crown widths of a planting with ``gaps`` empty slots."""
    r = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(per_row) * spacing, np.arange(rows) * row_spacing)
    xy = np.column_stack([u.ravel(), v.ravel()]) + r.normal(0, noise, (rows * per_row, 2))
    keep = np.ones(len(xy), bool)
    keep[r.choice(len(xy), gaps, replace=False)] = False
    return xy[keep], r.uniform(1.6, 2.7, len(xy))[keep], r.uniform(0.9, 1.5, len(xy))[keep]


def place(xy: np.ndarray, yaw: float, t: tuple[float, float]) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.asarray(xy @ np.array([[c, -s], [s, c]]).T + np.asarray(t))


def instances(xy: np.ndarray, heights: np.ndarray, crowns: np.ndarray, ground: float = 100.0,
              ids: list[int] | None = None) -> InstanceSet:
    ids = ids if ids is not None else list(range(len(xy)))
    return InstanceSet([Instance(int(i), (float(p[0]), float(p[1]), ground), (float(c), float(c), float(h)), 0.0,
                                 float(h)) for i, p, h, c in zip(ids, xy, heights, crowns, strict=True)])


def T_of(yaw: float, t: tuple[float, float], dz: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [t[0], t[1], dz]
    return T
