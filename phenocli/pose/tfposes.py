"""Camera poses from a bag's odometry and /tf at image stamps, chained through /tf_static.

T_map_cam is in the camera's optical frame (OpenCV: x right, y down, z forward). When the image
frame is not in the transform tree (a T265 bag with odometry of the pose frame and no
/tf_static, say), the camera is taken to sit at the odometry's child frame, turned by the
REP-103 optical rotation when the frame is named ``*optical*``, with a warning.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from phenocli.errors import InputError
from phenocli.log import get_logger
from phenocli.ros.tf import TfBuffer

__all__ = ["T_LINK_OPTICAL", "CameraPoses", "camera_poses", "load_tf"]

log = get_logger(__name__)
F64 = npt.NDArray[np.float64]
T_LINK_OPTICAL = np.eye(4)
T_LINK_OPTICAL[:3, :3] = Rotation.from_quat([-0.5, 0.5, -0.5, 0.5]).as_matrix()


@dataclass
class CameraPoses:
    T_map_cam: F64
    """(n, 4, 4) camera-to-map, optical frame; identity where ``valid`` is False."""
    valid: npt.NDArray[np.bool_]
    map_frame: str
    camera_frame: str
    source: str
    """"odometry /odom", "tf", ... as the bag gave them."""
    alias: str | None = None
    """The frame the camera was taken to sit at when its own frame is not in the tree."""


def load_tf(reader: Any, info: Any, odom_topic: str | None = None) -> tuple[TfBuffer, str]:
    """Odometry (the one topic, or ``odom_topic``), /tf and /tf_static into a TfBuffer; the
    same reading ``pheno map`` does."""
    from phenocli.mapping.build import MapSettings, _load_tf

    return _load_tf(reader, info, MapSettings(odom_topic=odom_topic))


def camera_poses(buf: TfBuffer, camera_frame: str, stamps_ns: npt.ArrayLike, source: str,
                 map_frame: str | None = None, tolerance_ns: int = 50_000_000) -> CameraPoses:
    """Poses of ``camera_frame`` in ``map_frame`` (default: the root of the timed tree) at each stamp;
    stamps beyond the pose data by more than ``tolerance_ns`` are marked invalid."""
    stamps = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
    roots = buf.roots_with_timed_edges()
    if not roots:
        raise InputError("no poses: the bag has no odometry or /tf")
    mf = map_frame or roots[0]
    frame = camera_frame.lstrip("/")
    alias = None
    tail = np.eye(4)
    if frame not in buf.frames():
        base = next((c for c in buf.timed_children() if buf.root_of(c) == mf), None)
        if base is None:
            raise InputError(f"no transform from {mf!r} to the camera frame {frame!r}; frames known: "
                             + ", ".join(sorted(buf.frames())))
        optical = "optical" in frame
        log.warning(f"the camera frame {frame!r} is not in the transform tree; taking the camera to sit at "
                    f"{base!r}" + (" (turned to the optical convention)" if optical else ""))
        alias, frame = base, base
        if optical:
            tail = T_LINK_OPTICAL
    valid = buf.coverage(mf, frame, stamps, tolerance_ns)
    T = np.tile(np.eye(4), (len(stamps), 1, 1))
    if valid.any():
        T[valid] = buf.lookup(mf, frame, stamps[valid]) @ tail
    return CameraPoses(T, valid, mf, camera_frame.lstrip("/"), source, alias)
