"""sensor_msgs/PointCloud2 to and from numpy, through a structured dtype built from the fields.

No Python loop over points: the message buffer is viewed as a record array.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError

__all__ = ["DATATYPES", "cloud_dtype", "decode", "encode_fields", "xyz_view"]

# sensor_msgs/PointField datatypes
DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_CODES = {v: k for k, v in DATATYPES.items()}


def cloud_dtype(fields: Any, point_step: int, big_endian: bool = False) -> np.dtype:
    """A numpy dtype with one named member per PointField, at its offset, itemsize point_step."""
    names, formats, offsets = [], [], []
    order = ">" if big_endian else "<"
    for f in fields:
        if f.datatype not in DATATYPES:
            raise InputError(f"PointField {f.name!r} has unknown datatype {f.datatype}")
        if not f.name or f.name in names:
            continue  # padding fields ('', duplicated '_') carry no data
        base = np.dtype(order + DATATYPES[f.datatype])
        names.append(f.name)
        formats.append(base if f.count <= 1 else (base, (f.count,)))
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


def decode(msg: Any) -> npt.NDArray[np.void]:
    """The points of a PointCloud2 message as a (height * width,) structured array."""
    n = int(msg.height) * int(msg.width)
    dt = cloud_dtype(msg.fields, int(msg.point_step), bool(msg.is_bigendian))
    data = np.asarray(msg.data, dtype=np.uint8)
    if n == 0:
        return np.zeros(0, dtype=dt)
    row_bytes = int(msg.width) * int(msg.point_step)
    row_step = int(msg.row_step) or row_bytes
    need = (int(msg.height) - 1) * row_step + row_bytes
    if data.size < need:
        raise InputError(f"PointCloud2 buffer holds {data.size} bytes, its header needs {need}")
    if row_step != row_bytes:  # rows padded: drop the padding, still without a loop over points
        data = data[: int(msg.height) * row_step].reshape(int(msg.height), row_step)[:, :row_bytes]
        data = np.ascontiguousarray(data).reshape(-1)
    return np.frombuffer(data, dtype=dt, count=n)  # a view: no copy of the buffer


def encode_fields(names_types: list[tuple[str, str]]) -> tuple[list[tuple[str, int, int, int]], int]:
    """Given [(name, numpy code)], the (name, offset, datatype, count) of each field and the step.

    Fields are packed without padding, as most drivers do.
    """
    out, offset = [], 0
    for name, code in names_types:
        dt = np.dtype(code)
        out.append((name, offset, _CODES[dt.str.lstrip("<>|=")], 1))
        offset += dt.itemsize
    return out, offset


def xyz_view(points: npt.NDArray[np.void]) -> npt.NDArray[np.floating]:
    """(n, 3) x, y, z of decoded points, without a copy when the fields allow it."""
    from numpy.lib import recfunctions as rfn

    names = points.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"PointCloud2 has no x, y, z fields (fields: {', '.join(names)})")
    return rfn.structured_to_unstructured(points[["x", "y", "z"]], copy=False)
