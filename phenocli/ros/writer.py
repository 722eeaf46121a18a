"""Writing bags with rosbags' Writer: ROS1 ``.bag``, or ROS2 with sqlite3 or mcap storage.

Messages are built from the typestore's own classes, so what we write is what ROS tools read.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from phenocli.io.atomic import atomic_dir, atomic_path
from phenocli.ros.pointcloud2 import encode_fields

__all__ = ["BagFormat", "BagWriter", "bag_path_for"]

BagFormat = Literal["rosbag1", "mcap", "sqlite3"]


def bag_path_for(stem: Path, fmt: BagFormat) -> Path:
    """ROS1 bags are files ``stem.bag``; ROS2 bags are folders ``stem/``."""
    return stem.with_suffix(".bag") if fmt == "rosbag1" else stem


class BagWriter:
    """Context manager; written atomically (a temporary name, renamed on success)."""

    def __init__(self, path: str | Path, fmt: BagFormat = "rosbag1", compress: bool = True) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.fmt = fmt
        self.compress = compress
        self.ts = get_typestore(Stores.ROS1_NOETIC if fmt == "rosbag1" else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # not in rosbags' ROS1 store
            from rosbags.typesys import get_types_from_msg

            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                "tf2_msgs/msg/TFMessage"))
        self.types = self.ts.types
        self._conns: dict[str, Any] = {}
        self._ctx: Any = None
        self._writer: Any = None

    def __enter__(self) -> BagWriter:
        if self.fmt == "rosbag1":
            from rosbags.rosbag1 import Writer as Writer1

            self._ctx = atomic_path(self.path)
            tmp = self._ctx.__enter__()
            tmp.unlink()  # rosbags refuses to overwrite
            self._writer = Writer1(tmp)
            if self.compress:
                self._writer.set_compression(Writer1.CompressionFormat.LZ4)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            self._ctx = atomic_dir(self.path)
            tmp = self._ctx.__enter__()
            shutil.rmtree(tmp)
            plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(tmp, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            self._writer.close()
            if et is None and self.fmt != "rosbag1":
                self._name_storage_file(self._writer.path)
        finally:
            self._ctx.__exit__(et, ev, tb)

    def _name_storage_file(self, folder: Path) -> None:
        """rosbags names the storage file after the (temporary) folder it writes: give it the
        bag's own name, as ``ros2 bag record`` does (``survey/survey_0.mcap``)."""
        meta = folder / "metadata.yaml"
        text = meta.read_text()
        for f in folder.iterdir():
            if f.suffix in (".mcap", ".db3"):
                name = f"{self.path.name}_0{f.suffix}"
                f.rename(folder / name)
                text = text.replace(f.name, name)
        meta.write_text(text)

    # -- writing ---------------------------------------------------------------------------------
    def write(self, topic: str, msgtype: str, msg: Any, record_ns: int, latching: bool = False) -> None:
        if topic not in self._conns:
            if self.fmt == "rosbag1":
                self._conns[topic] = self._writer.add_connection(
                    topic, msgtype, typestore=self.ts, latching=1 if latching else None)
            else:
                self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=self.ts)
        data = (self.ts.serialize_ros1(msg, msgtype) if self.fmt == "rosbag1"
                else self.ts.serialize_cdr(msg, msgtype))
        self._writer.write(self._conns[topic], int(record_ns), data)

    # -- message builders ------------------------------------------------------------------------
    def header(self, stamp_ns: int, frame: str, seq: int = 0) -> Any:
        T = self.types
        stamp = T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000),
                                                 nanosec=int(stamp_ns % 1_000_000_000))
        if self.fmt == "rosbag1":
            return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def pose_msg(self, q_xyzw: npt.ArrayLike, t: npt.ArrayLike) -> Any:
        T = self.types
        q, p = np.asarray(q_xyzw, float), np.asarray(t, float)
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    def transform_stamped(self, stamp_ns: int, parent: str, child: str, q_xyzw: npt.ArrayLike,
                          t: npt.ArrayLike) -> Any:
        T = self.types
        q, p = np.asarray(q_xyzw, float), np.asarray(t, float)
        return T["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))

    def path_msg(self, stamp_ns: int, frame: str, xy: npt.ArrayLike, yaw: npt.ArrayLike,
                 stamps_ns: npt.ArrayLike | None = None) -> Any:
        """nav_msgs/Path of planar poses: xy (n, 2), yaw (n,) radians, optional per-pose stamps."""
        T = self.types
        xy, yaw = np.asarray(xy, float).reshape(-1, 2), np.asarray(yaw, float).reshape(-1)
        st = np.full(len(xy), stamp_ns, dtype=np.int64) if stamps_ns is None else np.asarray(stamps_ns)
        poses = [T["geometry_msgs/msg/PoseStamped"](
            header=self.header(int(st[k]), frame, k),
            pose=self.pose_msg((0.0, 0.0, np.sin(yaw[k] / 2), np.cos(yaw[k] / 2)), (xy[k, 0], xy[k, 1], 0.0)))
            for k in range(len(xy))]
        return T["nav_msgs/msg/Path"](header=self.header(stamp_ns, frame), poses=poses)

    def tf_message(self, transforms: list[Any]) -> Any:
        return self.types["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def odometry(self, stamp_ns: int, parent: str, child: str, q_xyzw: npt.ArrayLike,
                 t: npt.ArrayLike, lin_vel: npt.ArrayLike = (0, 0, 0), ang_vel: npt.ArrayLike = (0, 0, 0)) -> Any:
        T = self.types
        v, w = np.asarray(lin_vel, float), np.asarray(ang_vel, float)
        return T["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose_msg(q_xyzw, t),
                                                          covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=v[0], y=v[1], z=v[2]),
                    angular=T["geometry_msgs/msg/Vector3"](x=w[0], y=w[1], z=w[2])),
                covariance=np.zeros(36)))

    def pointcloud2(self, stamp_ns: int, frame: str, points: npt.NDArray[np.void]) -> Any:
        """An unorganised cloud from a structured array (field names and types from its dtype)."""
        T = self.types
        names = points.dtype.names or ()
        fields, step = encode_fields([(n, points.dtype[n].str) for n in names])
        packed = np.zeros(len(points), dtype=np.dtype(
            {"names": list(names), "formats": [points.dtype[n] for n in names],
             "offsets": [f[1] for f in fields], "itemsize": step}))
        for n in names:
            packed[n] = points[n]
        pf = T["sensor_msgs/msg/PointField"]
        return T["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp_ns, frame), height=1, width=len(points),
            fields=[pf(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
            is_bigendian=False, point_step=step, row_step=step * len(points),
            data=np.frombuffer(packed.tobytes(), dtype=np.uint8), is_dense=True)

    # -- camera messages (issue 5) -----------------------------------------------------------------
    def compressed_image(self, stamp_ns: int, frame: str, jpeg: bytes, fmt: str = "jpeg") -> Any:
        """sensor_msgs/CompressedImage from encoded bytes (``format`` as image_transport writes it)."""
        return self.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, frame), format=fmt, data=np.frombuffer(jpeg, dtype=np.uint8))

    def image(self, stamp_ns: int, frame: str, pixels: npt.NDArray[Any], encoding: str) -> Any:
        """sensor_msgs/Image from an (h, w) or (h, w, c) array whose layout matches ``encoding``
        (rgb8, bgr8, mono8, mono16, ...); little-endian."""
        a = np.ascontiguousarray(pixels)
        h, w = a.shape[:2]
        return self.types["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, frame), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=int(a.strides[0]), data=np.frombuffer(a.astype(a.dtype.newbyteorder("<")).tobytes(), dtype=np.uint8))

    def camera_info(self, stamp_ns: int, frame: str, width: int, height: int, K: npt.ArrayLike,
                    D: npt.ArrayLike = (0, 0, 0, 0, 0), distortion_model: str = "plumb_bob") -> Any:
        """sensor_msgs/CameraInfo; K (3, 3) in the ROS/OpenCV pixel convention (pixel centres at
        integer coordinates); R identity and P = [K | 0] (a monocular camera)."""
        T = self.types
        k = np.asarray(K, dtype=np.float64).reshape(3, 3)
        p = np.hstack([k, np.zeros((3, 1))])
        arrays = {"D": np.asarray(D, dtype=np.float64), "K": k.ravel(), "R": np.eye(3).ravel(), "P": p.ravel()}
        if self.fmt != "rosbag1":
            arrays = {name.lower(): v for name, v in arrays.items()}
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp_ns, frame), height=int(height), width=int(width),
            distortion_model=distortion_model, binning_x=0, binning_y=0, roi=roi, **arrays)
