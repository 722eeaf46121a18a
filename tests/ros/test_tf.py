"""The transform buffer and pose interpolation."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from phenocli.geometry.se3 import Trajectory, from_quat_trans, invert
from phenocli.ros.tf import TfBuffer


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
