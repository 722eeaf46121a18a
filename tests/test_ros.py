"""PointCloud2 decoding, the transform buffer and pose interpolation."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from phenocli.geometry.se3 import Trajectory, from_quat_trans, invert
from phenocli.ros.pointcloud2 import decode
from phenocli.ros.tf import TfBuffer


def _field(name: str, offset: int, datatype: int) -> SimpleNamespace:
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=1)


def test_decode_with_padding_row_step_and_big_endian() -> None:
    # x, y, z float32 at 0, 4, 8; 4 bytes padding; intensity uint16 at 16; point_step 20
    pts = np.zeros(6, dtype=np.dtype({"names": ["x", "y", "z", "intensity"],
                                      "formats": [">f4", ">f4", ">f4", ">u2"],
                                      "offsets": [0, 4, 8, 16], "itemsize": 20}))
    pts["x"], pts["y"], pts["z"], pts["intensity"] = np.arange(6), 2 * np.arange(6), -1.0, 7
    rows = pts.tobytes()
    # 2 rows of 3 points, each row padded with 8 bytes
    data = rows[:60] + b"\0" * 8 + rows[60:] + b"\0" * 8
    msg = SimpleNamespace(height=2, width=3, point_step=20, row_step=68, is_bigendian=True,
                          fields=[_field("x", 0, 7), _field("y", 4, 7), _field("z", 8, 7),
                                  _field("intensity", 16, 4)],
                          data=np.frombuffer(data, np.uint8))
    out = decode(msg)
    assert np.array_equal(out["x"], np.arange(6)) and np.array_equal(out["y"], 2 * np.arange(6))
    assert np.all(out["intensity"] == 7)


def test_trajectory_slerp_midpoint() -> None:
    q = Rotation.from_euler("z", [[0], [90]], degrees=True).as_quat()
    traj = Trajectory.from_arrays([0, 2_000_000_000], from_quat_trans(q, [[0, 0, 0], [2, 4, 0]]))
    T = traj.interpolate([1_000_000_000])[0]
    assert np.allclose(T[:3, 3], [1, 2, 0])
    assert np.isclose(Rotation.from_matrix(T[:3, :3]).as_euler("zyx", degrees=True)[0], 45)


def test_tf_chain_static_and_timed() -> None:
    buf = TfBuffer()
    buf.add_static("base_link", "lidar", [0, 0, 0, 1], [0.2, 0, 1.0])
    q = Rotation.from_euler("z", [[0], [180]], degrees=True).as_quat()
    for k, stamp in enumerate([0, 10_000_000_000]):
        buf.add_timed("map", "base_link", stamp, q[k], [10.0 * k, 0, 0])
    T = buf.lookup("map", "lidar", [5_000_000_000])[0]
    # halfway: base at x=5 turned 90 degrees, lidar 0.2 m ahead of base -> +y
    assert np.allclose(T[:3, 3], [5, 0.2, 1.0], atol=1e-9)
    T_inv = buf.lookup("lidar", "map", [5_000_000_000])[0]
    assert np.allclose(T_inv, invert(T))
    assert buf.coverage("map", "lidar", [-1, 0, 11_000_000_000], 0).tolist() == [False, True, False]
