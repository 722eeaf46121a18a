"""nav_msgs/Odometry read in place from its bytes, against rosbags' own deserialiser."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError
from phenocli.ros.bag import deserialize, open_bag
from phenocli.ros.odometry import odometry_from_raw
from phenocli.ros.writer import BagWriter


@pytest.mark.parametrize("fmt", ["rosbag1", "mcap", "sqlite3"])
def test_odometry_read_in_place(tmp_path: Path, fmt: str) -> None:
    """The one pass reads Odometry from the raw bytes (ROS1 and CDR) exactly as rosbags would."""
    bag = tmp_path / ("o.bag" if fmt == "rosbag1" else "o")
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    with BagWriter(bag, fmt) as bw:  # type: ignore[arg-type]
        for k, (parent, child) in enumerate([("map", "base_link"), ("odom", "b"), ("world_frame", "")]):
            t = 1_000_000_000 + 123_456_789 * k
            msg = bw.odometry(t, parent, child, q, (1.5 + k, -2.0, 0.25), lin_vel=(0.1, 0, 0), ang_vel=(0, 0, 0.2))
            bw.write("/odom", "nav_msgs/msg/Odometry", msg, t)
    with open_bag(bag) as (reader, _info):
        n = 0
        for conn, _rec, raw in reader.messages(connections=list(reader.connections)):
            m = reader.deserialize(raw, conn.msgtype)
            od = odometry_from_raw(raw, bool(reader.is2))
            assert od is not None
            p, o = m.pose.pose.position, m.pose.pose.orientation
            assert (od.frame_id, od.child_frame_id, od.stamp_ns) == (
                m.header.frame_id, m.child_frame_id, m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            assert od.q_xyzw == (o.x, o.y, o.z, o.w) and od.position == (p.x, p.y, p.z)
            n += 1
    assert n == 3
    assert odometry_from_raw(b"\x00" * 10, False) is None
    # damaged bytes that do not deserialise: one InputError naming the bag (what the callers fall back on)
    with open_bag(bag) as (reader, _info), pytest.raises(InputError, match="damaged or truncated"):
        deserialize(reader, b"\x01\x02", "nav_msgs/msg/Odometry", bag)
