"""Voxel downsampling by averaging, streaming over chunks so a long bag never sits in memory whole.

Points are keyed by their integer voxel coordinates packed into one int64 (21 bits per axis:
about ±50 km at 5 cm), grouped with ``np.unique`` and averaged with ``np.bincount``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from phenocli.io.pointcloud import Cloud

__all__ = ["VoxelAccumulator", "voxel_downsample"]

_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def _pack(ijk: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    u = (ijk + _HALF) & _MASK
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


class VoxelAccumulator:
    """Running per-voxel sums. ``add`` chunks of points; ``result`` gives voxel means."""

    def __init__(self, size: float, origin: npt.ArrayLike | None = None, flush_points: int = 4_000_000) -> None:
        if not size > 0:
            raise ValueError("voxel size must be positive")
        self.size = float(size)
        self.origin: npt.NDArray[np.float64] | None = None if origin is None else np.asarray(origin, float)
        self.flush_points = flush_points
        self._pending: list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]] = []
        self._pending_n = 0
        self._keys = np.zeros(0, np.int64)
        self._sum = np.zeros((0, 3))
        self._isum: np.ndarray | None = None
        self._csum: np.ndarray | None = None
        self._count = np.zeros(0, np.int64)
        self.points_in = 0

    def add(self, xyz: npt.NDArray[np.float64], intensity: np.ndarray | None = None,
            rgb: np.ndarray | None = None) -> None:
        if len(xyz) == 0:
            return
        if self.origin is None:
            self.origin = np.floor(xyz[0] / self.size) * self.size  # keeps UTM maps in range
        self._pending.append((xyz, intensity, rgb))
        self._pending_n += len(xyz)
        self.points_in += len(xyz)
        if self._pending_n >= self.flush_points:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        assert self.origin is not None
        xyz = np.concatenate([p[0] for p in self._pending]) - self.origin
        has_i = all(p[1] is not None for p in self._pending)
        has_c = all(p[2] is not None for p in self._pending)
        inten = np.concatenate([p[1] for p in self._pending]).astype(np.float64) if has_i else None  # type: ignore[misc]
        rgb = np.concatenate([p[2] for p in self._pending]).astype(np.float64) if has_c else None  # type: ignore[misc]
        self._pending, self._pending_n = [], 0
        keys = _pack(np.floor(xyz / self.size).astype(np.int64))
        keys = np.concatenate([self._keys, keys])
        sums = np.concatenate([self._sum, xyz])
        counts = np.concatenate([self._count, np.ones(len(xyz), np.int64)])
        isums = None
        if inten is not None and (self._isum is not None or len(self._keys) == 0):
            isums = np.concatenate([self._isum if self._isum is not None else np.zeros(0), inten])
        csums = None
        if rgb is not None and (self._csum is not None or len(self._keys) == 0):
            csums = np.concatenate([self._csum if self._csum is not None else np.zeros((0, 3)), rgb])
        uniq, inv = np.unique(keys, return_inverse=True)
        m = len(uniq)
        self._keys = uniq
        self._sum = np.column_stack([np.bincount(inv, sums[:, k], m) for k in range(3)])
        self._count = np.bincount(inv, counts, m).astype(np.int64)
        self._isum = None if isums is None else np.bincount(inv, isums, m)
        self._csum = None if csums is None else np.column_stack([np.bincount(inv, csums[:, k], m) for k in range(3)])

    def result(self, min_points: int = 1, frame: str = "map") -> Cloud:
        self._flush()
        keep = self._count >= min_points
        n = self._count[keep].astype(np.float64)
        origin = self.origin if self.origin is not None else np.zeros(3)
        xyz = self._sum[keep] / n[:, None] + origin
        inten = None if self._isum is None else (self._isum[keep] / n).astype(np.float32)
        rgb = None if self._csum is None else np.clip(self._csum[keep] / n[:, None] + 0.5, 0, 255).astype(np.uint8)
        return Cloud(xyz, inten, rgb, frame)


def voxel_downsample(cloud: Cloud, size: float, min_points: int = 1) -> Cloud:
    """Average the points of ``cloud`` in each voxel of side ``size`` metres."""
    acc = VoxelAccumulator(size, flush_points=max(len(cloud), 1))
    acc.add(cloud.xyz, cloud.intensity, cloud.rgb)
    return acc.result(min_points, cloud.frame)
