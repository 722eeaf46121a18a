"""PointCloud2 decoding through a numpy dtype built from the message's fields."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from phenocli.ros.pointcloud2 import decode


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
