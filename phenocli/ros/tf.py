"""A small transform buffer: static edges from /tf_static, timed edges from /tf and Odometry.

Lookups compose along the path between two frames of the tree and interpolate each timed edge
at the requested stamps (slerp), so a scan is placed with the pose at its ``header.stamp``.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.geometry.se3 import Trajectory, from_quat_trans, invert
from phenocli.ros.bag import stamp_ns

__all__ = ["TfBuffer"]

TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
ODOM_TYPES = ("nav_msgs/msg/Odometry",)


def _norm(frame: str) -> str:
    return frame.lstrip("/")


@dataclass
class TfBuffer:
    static: dict[str, tuple[str, npt.NDArray[np.float64]]] = field(default_factory=dict)
    _timed: dict[str, tuple[str, list[int], list[Any]]] = field(default_factory=dict)
    _built: dict[str, tuple[str, Trajectory]] = field(default_factory=dict)

    # -- filling -------------------------------------------------------------------------------
    def add_static(self, parent: str, child: str, q_xyzw: Any, t: Any) -> None:
        self.static[_norm(child)] = (_norm(parent), from_quat_trans(q_xyzw, t))

    def add_timed(self, parent: str, child: str, stamp: int, q_xyzw: Any, t: Any) -> None:
        entry = self._timed.setdefault(_norm(child), (_norm(parent), [], []))
        entry[1].append(stamp)
        entry[2].append((tuple(q_xyzw), tuple(t)))
        self._built.pop(_norm(child), None)

    def add_message(self, msgtype: str, msg: Any, static: bool = False) -> None:
        """Feed a TFMessage or an Odometry message."""
        if msgtype in ODOM_TYPES:
            p, o = msg.pose.pose.position, msg.pose.pose.orientation
            # an empty child frame is common in simulators: it is the robot's base
            self.add_timed(msg.header.frame_id, msg.child_frame_id or "base_link", stamp_ns(msg.header),
                           (o.x, o.y, o.z, o.w), (p.x, p.y, p.z))
            return
        for tr in msg.transforms:
            r, t = tr.transform.rotation, tr.transform.translation
            if static:
                self.add_static(tr.header.frame_id, tr.child_frame_id, (r.x, r.y, r.z, r.w), (t.x, t.y, t.z))
            else:
                self.add_timed(tr.header.frame_id, tr.child_frame_id, stamp_ns(tr.header),
                               (r.x, r.y, r.z, r.w), (t.x, t.y, t.z))

    def shift_timed(self, offset_ns: int) -> None:
        """Move every timed edge by ``offset_ns`` (bags whose topics use different clocks)."""
        for child, (parent, stamps, poses) in list(self._timed.items()):
            self._timed[child] = (parent, [s + offset_ns for s in stamps], poses)
        self._built.clear()

    def timed_children(self) -> list[str]:
        return list(self._timed)

    def root_of(self, frame: str) -> str:
        return self._chain(frame)[-1]

    def timed_span(self) -> tuple[int, int] | None:
        spans = [(min(v[1]), max(v[1])) for v in self._timed.values() if v[1]]
        if not spans:
            return None
        return min(a for a, _ in spans), max(b for _, b in spans)

    # -- queries ---------------------------------------------------------------------------------
    def timed(self, child: str) -> tuple[str, Trajectory]:
        child = _norm(child)
        if child not in self._built:
            parent, stamps, poses = self._timed[child]
            q = np.array([p[0] for p in poses])
            t = np.array([p[1] for p in poses])
            self._built[child] = (parent, Trajectory.from_arrays(stamps, from_quat_trans(q, t)))
        return self._built[child]

    def parent_of(self, child: str) -> str | None:
        child = _norm(child)
        if child in self._timed:
            return self._timed[child][0]
        if child in self.static:
            return self.static[child][0]
        return None

    def frames(self) -> set[str]:
        out = set(self.static) | set(self._timed)
        out |= {p for p, _ in self.static.values()} | {v[0] for v in self._timed.values()}
        return out

    def _chain(self, frame: str) -> list[str]:
        chain, seen = [_norm(frame)], {_norm(frame)}
        while (p := self.parent_of(chain[-1])) is not None:
            if p in seen:
                raise InputError(f"the transform tree has a loop through {p!r}")
            chain.append(p)
            seen.add(p)
        return chain

    def _path(self, target: str, source: str) -> tuple[list[str], list[str]]:
        up_s, up_t = self._chain(source), self._chain(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise InputError(
                f"no transform between {target!r} and {source!r}; frames known: "
                + ", ".join(sorted(self.frames()) or ["none"])
            )
        # Frames whose edge to their parent is crossed on each side.
        return up_s[: up_s.index(common)], up_t[: up_t.index(common)]

    def _edge(self, child: str, stamps: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        if child in self._timed:
            return self.timed(child)[1].interpolate(stamps)
        return np.broadcast_to(self.static[child][1], (len(stamps), 4, 4))

    def lookup(self, target: str, source: str, stamps_ns: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(m, 4, 4) T_target_source at each stamp."""
        stamps = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
        src_side, tgt_side = self._path(target, source)
        T_common_src = np.broadcast_to(np.eye(4), (len(stamps), 4, 4)).copy()
        for f in reversed(src_side):  # compose from the common frame down to the source
            T_common_src = T_common_src @ self._edge(f, stamps)
        T_common_tgt = np.broadcast_to(np.eye(4), (len(stamps), 4, 4)).copy()
        for f in reversed(tgt_side):
            T_common_tgt = T_common_tgt @ self._edge(f, stamps)
        return invert(T_common_tgt) @ T_common_src

    def coverage(self, target: str, source: str, stamps_ns: npt.ArrayLike, tolerance_ns: int) -> npt.NDArray[np.bool_]:
        """Which stamps every timed edge on the path covers (within ``tolerance_ns``)."""
        stamps = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
        ok = np.ones(len(stamps), dtype=bool)
        src_side, tgt_side = self._path(target, source)
        for f in src_side + tgt_side:
            if f in self._timed:
                ok &= self.timed(f)[1].covers(stamps, tolerance_ns)
        return ok

    def roots_with_timed_edges(self) -> list[str]:
        """Root frames of chains that contain a timed edge (candidate fixed/map frames)."""
        roots: dict[str, int] = defaultdict(int)
        for child in self._timed:
            roots[self._chain(child)[-1]] += 1
        return sorted(roots, key=lambda r: -roots[r])
