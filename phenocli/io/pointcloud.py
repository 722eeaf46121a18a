"""Point-cloud maps: PLY, PCD, LAS and LAZ, with intensity and colour kept.

Coordinates stay float64 end to end, so maps in UTM (far from the origin) keep millimetres.
PLY and PCD go through open3d's tensor I/O (custom attributes such as ``intensity`` survive);
LAS and LAZ through laspy (LAZ with the lazrs backend).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from phenocli.errors import DependencyError, InputError
from phenocli.io.atomic import atomic_path

__all__ = ["CLOUD_SUFFIXES", "Cloud", "read_cloud", "write_cloud"]

CLOUD_SUFFIXES = (".ply", ".pcd", ".las", ".laz")


@dataclass
class Cloud:
    """A point cloud in one frame.

    xyz : (n, 3) float64, metres
    intensity : (n,) float32 or None, sensor units (kept as read)
    rgb : (n, 3) uint8 or None
    """

    xyz: npt.NDArray[np.float64]
    intensity: npt.NDArray[np.float32] | None = None
    rgb: npt.NDArray[np.uint8] | None = None
    frame: str = "map"

    def __post_init__(self) -> None:
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float64).reshape(-1, 3)
        n = len(self.xyz)
        if self.intensity is not None:
            self.intensity = np.asarray(self.intensity, dtype=np.float32).reshape(-1)
            if len(self.intensity) != n:
                raise ValueError("intensity length differs from the point count")
        if self.rgb is not None:
            self.rgb = np.asarray(self.rgb, dtype=np.uint8).reshape(-1, 3)
            if len(self.rgb) != n:
                raise ValueError("rgb length differs from the point count")

    def __len__(self) -> int:
        return len(self.xyz)

    def select(self, mask: npt.NDArray[np.bool_] | npt.NDArray[np.intp]) -> Cloud:
        return Cloud(
            self.xyz[mask],
            None if self.intensity is None else self.intensity[mask],
            None if self.rgb is None else self.rgb[mask],
            self.frame,
        )


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(
            f"unknown point-cloud format {suffix or '(none)'!r}; use one of "
            + ", ".join(CLOUD_SUFFIXES),
            path,
        )
    return suffix


def read_cloud(path: str | Path, *, allow_nan: bool = False) -> Cloud:
    """Read a PLY, PCD, LAS or LAZ file. An empty cloud or NaN coordinates are refused.

    With ``allow_nan`` the points with a non-finite coordinate are dropped instead.
    """
    p = Path(path)
    suffix = _suffix(p)
    if not p.is_file():
        raise InputError("no such file", p)
    cloud = _read_las(p) if suffix in (".las", ".laz") else _read_o3d(p)
    if len(cloud) == 0:
        raise InputError("the point cloud is empty (or not a readable " + suffix[1:].upper() + ")", p)
    finite = np.asarray(np.isfinite(cloud.xyz).all(axis=1), dtype=bool)
    if not finite.all():
        bad = int((~finite).sum())
        if not allow_nan:
            raise InputError(
                f"{bad} of {len(cloud)} points have NaN or infinite coordinates "
                "(pass --drop-nan to drop them)",
                p,
            )
        cloud = cloud.select(finite)
    return cloud


def _read_o3d(p: Path) -> Cloud:
    import open3d as o3d

    head = p.read_bytes()[:4096]
    if p.suffix.lower() == ".ply" and not head.startswith(b"ply"):
        raise InputError("not a PLY file (no 'ply' magic)", p)
    if p.suffix.lower() == ".pcd" and b"DATA" not in head:
        raise InputError("not a PCD file (no DATA line in the header)", p)
    pcd = o3d.t.io.read_point_cloud(str(p))
    attrs = set(pcd.point)
    if "positions" not in attrs:
        return Cloud(np.empty((0, 3)))
    xyz = pcd.point.positions.numpy().astype(np.float64)
    intensity = None
    for name in ("intensity", "intensities", "scalar_intensity", "reflectivity"):
        if name in attrs:
            intensity = pcd.point[name].numpy().reshape(-1).astype(np.float32)
            break
    rgb = None
    if "colors" in attrs:
        c = pcd.point.colors.numpy()
        rgb = (np.clip(c, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8) if c.dtype.kind == "f" else c.astype(np.uint8)
    return Cloud(xyz, intensity, rgb)


def _read_las(p: Path) -> Cloud:
    try:
        import laspy
    except ImportError as exc:  # pragma: no cover - laspy is a dependency
        raise DependencyError("reading LAS/LAZ needs laspy: pip install 'laspy[lazrs]'") from exc
    try:
        las = laspy.read(str(p))
    except laspy.errors.LaspyException as exc:
        raise InputError(f"cannot read LAS/LAZ: {exc}", p) from exc
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    dims = set(las.point_format.dimension_names)
    intensity = np.asarray(las.intensity, dtype=np.float32) if "intensity" in dims else None
    rgb = None
    if {"red", "green", "blue"} <= dims:
        c = np.column_stack([las.red, las.green, las.blue]).astype(np.uint32)
        rgb = (c >> 8).astype(np.uint8) if c.max(initial=0) > 255 else c.astype(np.uint8)
    return Cloud(xyz, intensity, rgb)


def write_cloud(path: str | Path, cloud: Cloud) -> None:
    """Write ``cloud`` atomically; the format follows the suffix."""
    p = Path(path)
    suffix = _suffix(p)
    with atomic_path(p) as tmp:
        if suffix in (".las", ".laz"):
            _write_las(tmp, cloud)
        else:
            _write_o3d(tmp, cloud)


def _write_o3d(tmp: Path, cloud: Cloud) -> None:
    import open3d as o3d

    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(cloud.xyz, o3d.core.float64))
    if cloud.intensity is not None:
        pcd.point.intensity = o3d.core.Tensor(cloud.intensity.reshape(-1, 1))
    if cloud.rgb is not None:
        pcd.point.colors = o3d.core.Tensor(np.ascontiguousarray(cloud.rgb))
    if not o3d.t.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False):
        raise OSError(f"open3d could not write {tmp}")


def _write_las(tmp: Path, cloud: Cloud) -> None:
    import laspy

    header = laspy.LasHeader(point_format=3 if cloud.rgb is not None else 1, version="1.4")
    lo = cloud.xyz.min(axis=0) if len(cloud) else np.zeros(3)
    header.offsets = np.floor(lo)
    header.scales = np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2]
    if cloud.intensity is not None:
        las.intensity = np.clip(cloud.intensity, 0, 65535).astype(np.uint16)
    if cloud.rgb is not None:
        rgb16 = cloud.rgb.astype(np.uint16) * 257
        las.red, las.green, las.blue = rgb16[:, 0], rgb16[:, 1], rgb16[:, 2]
    las.write(str(tmp))
