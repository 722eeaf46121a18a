"""Rigid transforms as (…, 4, 4) float64 arrays, and pose trajectories interpolated with slerp.

Naming: ``T_a_b`` maps points from frame b to frame a (p_a = T_a_b @ p_b).
Quaternions are (x, y, z, w), as ROS and scipy write them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

__all__ = ["Trajectory", "apply", "from_quat_trans", "invert", "to_quat_trans", "yaw_of"]

F64 = npt.NDArray[np.float64]


def from_quat_trans(quat_xyzw: npt.ArrayLike, trans: npt.ArrayLike) -> F64:
    """(…, 4) quaternions and (…, 3) translations to (…, 4, 4) transforms."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    t = np.asarray(trans, dtype=np.float64)
    shape = q.shape[:-1]
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*shape, 3, 3)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def to_quat_trans(T: npt.ArrayLike) -> tuple[F64, F64]:
    M = np.asarray(T, dtype=np.float64)
    shape = M.shape[:-2]
    q = Rotation.from_matrix(M[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(*shape, 4)
    return q, M[..., :3, 3].copy()


def invert(T: npt.ArrayLike) -> F64:
    M = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(M)
    R = M[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, M[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply(T: npt.ArrayLike, points: npt.ArrayLike) -> F64:
    """Apply one (4, 4) transform to (n, 3) points."""
    M = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ M[:3, :3].T + M[:3, 3]


def yaw_of(T: npt.ArrayLike) -> F64:
    M = np.asarray(T, dtype=np.float64)
    return np.arctan2(M[..., 1, 0], M[..., 0, 0])


@dataclass
class Trajectory:
    """Timed poses T_parent_child, interpolated linearly in translation and by slerp in rotation.

    stamps_ns : (n,) int64, strictly increasing
    T : (n, 4, 4) float64
    """

    stamps_ns: npt.NDArray[np.int64]
    T: F64

    @classmethod
    def from_arrays(cls, stamps_ns: npt.ArrayLike, T: npt.ArrayLike) -> Trajectory:
        s = np.asarray(stamps_ns, dtype=np.int64)
        M = np.asarray(T, dtype=np.float64)
        order = np.argsort(s, kind="stable")
        s, M = s[order], M[order]
        keep = np.ones(len(s), dtype=bool)
        keep[1:] = s[1:] != s[:-1]  # duplicated stamps: keep the first
        return cls(s[keep], M[keep])

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def span_ns(self) -> tuple[int, int]:
        return int(self.stamps_ns[0]), int(self.stamps_ns[-1])

    def covers(self, stamps_ns: npt.ArrayLike, tolerance_ns: int = 0) -> npt.NDArray[np.bool_]:
        s = np.asarray(stamps_ns, dtype=np.int64)
        lo, hi = self.span_ns
        return (s >= lo - tolerance_ns) & (s <= hi + tolerance_ns)

    @cached_property
    def _key_t(self) -> F64:
        # Relative seconds in float64 keep nanosecond resolution over days of data.
        return (self.stamps_ns - self.stamps_ns[0]).astype(np.float64) * 1e-9

    @cached_property
    def _slerp(self) -> Slerp:
        return Slerp(self._key_t, Rotation.from_matrix(self.T[:, :3, :3]))

    def interpolate(self, stamps_ns: npt.ArrayLike) -> F64:
        """(m, 4, 4) poses at ``stamps_ns``; stamps outside the span are clamped to its ends."""
        s = np.asarray(stamps_ns, dtype=np.int64)
        if len(self) == 1:
            return np.repeat(self.T, len(s), axis=0)
        t0 = self.stamps_ns[0]
        key_t = self._key_t
        q_t = np.clip((s - t0).astype(np.float64) * 1e-9, key_t[0], key_t[-1])
        rot = self._slerp(q_t)
        trans = np.column_stack([np.interp(q_t, key_t, self.T[:, k, 3]) for k in range(3)])
        out = np.zeros((len(s), 4, 4))
        out[:, :3, :3] = rot.as_matrix()
        out[:, :3, 3] = trans
        out[:, 3, 3] = 1.0
        return out
