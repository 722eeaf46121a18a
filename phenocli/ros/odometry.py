"""nav_msgs/Odometry read in place from its serialised bytes (ROS1 or CDR), without deserialising.

A pass over a long bag that only needs each Odometry's frames, stamp and pose spends most of its
time in rosbags' deserialiser; the fixed layout of the message's head lets us read those fields
straight from the bytes. Anything that does not parse, or parses to a pose that is not one (a
quaternion off unit length, a non-finite value), gives None and the caller deserialises.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

__all__ = ["OdometryPose", "odometry_from_raw"]

_ROS1_HEAD = struct.Struct("<IiII")
"""ROS1 header: seq, stamp sec, stamp nsec, length of frame_id."""
QUAT_UNIT_TOL = 1e-3
"""How far |q|² may be from 1 before the bytes are taken not to hold a pose."""


class OdometryPose(NamedTuple):
    frame_id: str
    child_frame_id: str
    stamp_ns: int
    q_xyzw: tuple[float, float, float, float]
    position: tuple[float, float, float]


def odometry_from_raw(raw: bytes | memoryview, cdr: bool) -> OdometryPose | None:
    """The frames, stamp and pose of a serialised nav_msgs/Odometry (``cdr``: ROS2 CDR, else
    ROS1), read in place; None when the bytes do not parse."""
    try:
        if not cdr:
            _seq, sec, nsec, n = _ROS1_HEAD.unpack_from(raw, 0)
            o = _ROS1_HEAD.size
            frame = bytes(raw[o:o + n]).decode()
            o += n
            (n2,) = struct.unpack_from("<I", raw, o)
            o += 4
            child = bytes(raw[o:o + n2]).decode()
            o += n2
            v = struct.unpack_from("<7d", raw, o)
        else:
            e = "<" if raw[1] == 1 else ">"  # the encapsulation header's byte order
            sec, nsec, n = struct.unpack_from(e + "iII", raw, 4)
            o = 16
            frame = bytes(raw[o:o + n]).rstrip(b"\0").decode()
            o += n
            o = 4 + ((o - 4 + 3) & ~3)  # CDR aligns from after the 4-byte encapsulation header
            (n2,) = struct.unpack_from(e + "I", raw, o)
            o += 4
            child = bytes(raw[o:o + n2]).rstrip(b"\0").decode()
            o += n2
            o = 4 + ((o - 4 + 7) & ~7)
            v = struct.unpack_from(e + "7d", raw, o)
    except (struct.error, UnicodeDecodeError, IndexError):
        return None
    q = (v[3], v[4], v[5], v[6])
    qn = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    if not math.isfinite(sum(v)) or abs(qn - 1.0) > QUAT_UNIT_TOL or nsec >= 1_000_000_000:
        return None
    return OdometryPose(frame, child, int(sec) * 1_000_000_000 + int(nsec), q, (v[0], v[1], v[2]))
