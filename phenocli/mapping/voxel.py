"""Voxel downsampling by averaging, streaming over chunks so a long bag never sits in memory whole.

Points are grouped by their integer voxel coordinates. Instead of ``np.unique(...,
return_inverse=True)`` (an argsort, slow), each voxel key is packed with the point's index into
one int64 and sorted with numpy's SIMD sort; the low bits then give the permutation. This is
several times faster on maps of millions of points and is why it is written out here.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from phenocli.io.pointcloud import Cloud

__all__ = ["VoxelAccumulator", "group_voxels", "voxel_downsample"]


def group_voxels(ijk: npt.NDArray[np.int64]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Order of the rows of ``ijk`` (n, 3) that puts equal voxels together, and group starts."""
    n = len(ijk)
    lo = ijk.min(axis=0)
    rel = ijk - lo
    bits = [max(int(rel[:, a].max()).bit_length(), 1) for a in range(3)]
    idx_bits = max(int(n - 1).bit_length(), 1)
    if sum(bits) + idx_bits <= 63:
        key = (rel[:, 0] << (bits[1] + bits[2])) | (rel[:, 1] << bits[2]) | rel[:, 2]
        packed = np.sort((key << idx_bits) | np.arange(n, dtype=np.int64))
        order = packed & ((1 << idx_bits) - 1)
        skey = packed >> idx_bits
    else:  # a map too large for the packed sort: the general (slower) way
        order = np.lexsort((rel[:, 2], rel[:, 1], rel[:, 0]))
        s = rel[order]
        skey = np.zeros(n, np.int64)
        skey[1:] = np.cumsum(np.any(s[1:] != s[:-1], axis=1))
    starts = np.flatnonzero(np.concatenate([[True], skey[1:] != skey[:-1]]))
    return order, starts


class VoxelAccumulator:
    """Running per-voxel sums. ``add`` chunks of points; ``result`` gives voxel means."""

    def __init__(self, size: float, flush_points: int = 1_000_000) -> None:
        if not size > 0:
            raise ValueError("voxel size must be positive")
        self.size = float(size)
        self.origin: npt.NDArray[np.float64] | None = None
        self.flush_points = flush_points
        self._pending: list[tuple[np.ndarray, np.ndarray | None, np.ndarray | None]] = []
        self._pending_n = 0
        # per voxel: integer coordinates, sums of xyz (relative to origin), intensity, colour, count
        self._ijk = np.zeros((0, 3), np.int64)
        self._data = np.zeros((0, 3))
        self._count = np.zeros(0, np.float64)
        self._has_i: bool | None = None
        self._has_c: bool | None = None
        self.points_in = 0

    def add(self, xyz: npt.NDArray[np.float64], intensity: np.ndarray | None = None,
            rgb: np.ndarray | None = None) -> None:
        if len(xyz) == 0:
            return
        if self.origin is None:
            self.origin = np.floor(xyz[0] / self.size) * self.size  # keeps UTM maps in range
        self._has_i = (intensity is not None) if self._has_i is None else self._has_i and intensity is not None
        self._has_c = (rgb is not None) if self._has_c is None else self._has_c and rgb is not None
        self._pending.append((xyz, intensity, rgb))
        self._pending_n += len(xyz)
        self.points_in += len(xyz)
        if self._pending_n >= self.flush_points:
            self._flush()

    def _columns(self) -> int:
        return 3 + int(bool(self._has_i)) + 3 * int(bool(self._has_c))

    def _flush(self) -> None:
        if not self._pending:
            return
        assert self.origin is not None
        cols = [np.concatenate([p[0] for p in self._pending]) - self.origin]
        if self._has_i:
            cols.append(np.concatenate([p[1] for p in self._pending]).astype(np.float64)[:, None])  # type: ignore[misc]
        if self._has_c:
            cols.append(np.concatenate([p[2] for p in self._pending]).astype(np.float64))  # type: ignore[misc]
        new = np.hstack(cols)
        self._pending, self._pending_n = [], 0
        ijk_new = np.floor(new[:, :3] / self.size).astype(np.int64)
        ncol = self._columns()
        old = self._data[:, :ncol] if self._data.shape[1] >= ncol else np.zeros((0, ncol))
        ijk = np.vstack([self._ijk, ijk_new])
        data = np.vstack([old if len(self._ijk) else np.zeros((0, ncol)), new[:, :ncol]])
        count = np.concatenate([self._count, np.ones(len(new))])
        order, starts = group_voxels(ijk)
        self._ijk = ijk[order[starts]]
        self._data = np.add.reduceat(data[order], starts, axis=0)
        self._count = np.add.reduceat(count[order], starts)

    def result(self, min_points: int = 1, frame: str = "map") -> Cloud:
        self._flush()
        keep = self._count >= min_points
        n = self._count[keep]
        mean = self._data[keep] / n[:, None]
        origin = self.origin if self.origin is not None else np.zeros(3)
        inten = mean[:, 3].astype(np.float32) if self._has_i else None
        rgb = None
        if self._has_c:
            c0 = 4 if self._has_i else 3
            rgb = np.clip(mean[:, c0:c0 + 3] + 0.5, 0, 255).astype(np.uint8)
        return Cloud(mean[:, :3] + origin, inten, rgb, frame)


def voxel_downsample(cloud: Cloud, size: float, min_points: int = 1) -> Cloud:
    """Average the points of ``cloud`` in each voxel of side ``size`` metres."""
    acc = VoxelAccumulator(size, flush_points=max(len(cloud), 1))
    acc.add(cloud.xyz, cloud.intensity, cloud.rgb)
    return acc.result(min_points, cloud.frame)
