"""``instances.json``: the plant instances found in a map (SPEC.md), plus a GeoJSON copy."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, require, schema_tag
from phenocli.io.atomic import write_json

__all__ = ["DETECTORS", "SCHEMA", "Instance", "InstanceSet", "read_instance_labels", "read_instances", "write_geojson",
           "write_instances"]

KIND, VERSION = "instances", 1
SCHEMA = schema_tag(KIND, VERSION)
DETECTORS = ("stems", "canopy", "learned", "fused")
"""What made an ``instances.json`` (SPEC.md): the classical stem path, the canopy path, a
learned detector, or several fused."""
_LEGACY_DETECTORS = {"bev-classical": "stems"}
"""Names written before the ``detector`` field had its values."""


@dataclass
class Instance:
    """One plant. ``center`` is [x, y, z_ground] (stem or crown centre), ``size`` [sx, sy, sz]
    of the box in its own frame (x along ``yaw``), ``height`` top minus ground under the centre."""

    id: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    height: float
    score: float = 1.0
    extra: dict[str, Any] = field(default_factory=dict)

    def corners_xy(self, margin: float = 0.0) -> np.ndarray:
        """(4, 2) float64: box corners grown by ``margin``, counter-clockwise from (-x, -y)."""
        hx, hy = self.size[0] / 2 + margin, self.size[1] / 2 + margin
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        R = np.array([[c, -s], [s, c]])
        return local @ R.T + np.asarray(self.center[:2])

    def bounds(self, margin: float = 0.0) -> tuple[float, float, float, float, float, float]:
        """World box (xmin, ymin, zmin, xmax, ymax, zmax) of the plant: its oriented box's corners
        grown by ``margin``, from the ground under it to its top."""
        xy = self.corners_xy(margin)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        g = float(self.center[2])
        return (float(lo[0]), float(lo[1]), g, float(hi[0]), float(hi[1]), g + float(self.height))

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "id": int(self.id),
            "center": [float(v) for v in self.center],
            "size": [float(v) for v in self.size],
            "yaw": float(self.yaw),
            "height": float(self.height),
            "score": float(self.score),
        }
        d.update(self.extra)
        return d


@dataclass
class InstanceSet:
    instances: list[Instance]
    frame: str = "map"
    meta: dict[str, Any] = field(default_factory=dict)
    detector: str | None = None
    """Which detector made them (one of ``DETECTORS``); None: not recorded (older files,
    ground truth)."""

    def by_id(self) -> dict[int, Instance]:
        return {i.id: i for i in self.instances}

    def centers(self) -> np.ndarray:
        """(n, 3) float64."""
        return np.array([i.center for i in self.instances], dtype=np.float64).reshape(-1, 3)


def _vec(obj: Any, key: str, n: int, path: Path, where: str) -> tuple[float, ...]:
    v = require(obj, key, list, path, where)
    if len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise InputError(f"field '{where}.{key}' must be {n} numbers", path)
    if not all(math.isfinite(x) for x in v):
        raise InputError(f"field '{where}.{key}' has a non-finite number", path)
    return tuple(float(x) for x in v)


def read_instances(path: str | Path) -> InstanceSet:
    p = Path(path)
    data = load_json(p)
    check_schema(data, KIND, (VERSION,), p)
    items = require(data, "instances", list, p)
    out: list[Instance] = []
    seen: set[int] = set()
    known = {"id", "center", "size", "yaw", "height", "score"}
    for k, item in enumerate(items):
        where = f"instances[{k}]"
        iid = require(item, "id", int, p, where)
        if iid in seen:
            raise InputError(f"duplicate instance id {iid}", p)
        seen.add(iid)
        out.append(
            Instance(
                id=iid,
                center=_vec(item, "center", 3, p, where),  # type: ignore[arg-type]
                size=_vec(item, "size", 3, p, where),  # type: ignore[arg-type]
                yaw=require(item, "yaw", float, p, where),
                height=require(item, "height", float, p, where),
                score=float(item.get("score", 1.0)),
                extra={k2: v for k2, v in item.items() if k2 not in known},
            )
        )
    meta = {k: v for k, v in data.items() if k not in ("schema", "frame", "instances", "detector")}
    detector = data.get("detector")
    if detector is not None and not isinstance(detector, str):
        raise InputError("field 'detector' must be a string", p)
    detector = _LEGACY_DETECTORS.get(detector, detector) if detector is not None else None
    return InstanceSet(out, str(data.get("frame", "map")), meta, detector)


def read_instance(path: str | Path, plant: int) -> Instance:
    """One plant of an ``instances.json`` by id (an error that lists the ids when it is absent)."""
    by_id = read_instances(path).by_id()
    if plant not in by_id:
        raise InputError(f"no instance {plant} (ids: {sorted(by_id)[:20]})", Path(path))
    return by_id[plant]


def write_instances(path: str | Path, inst: InstanceSet) -> None:
    data: dict[str, Any] = {"schema": SCHEMA, "frame": inst.frame}
    if inst.detector is not None:
        data["detector"] = inst.detector
    data.update({k: v for k, v in inst.meta.items() if k != "detector"})
    data["instances"] = [i.to_json() for i in inst.instances]
    write_json(path, data)


def write_geojson(path: str | Path, inst: InstanceSet, crs: str | None = None) -> None:
    """GeoJSON FeatureCollection: each instance as its box polygon with the fields as properties.

    Coordinates are the map frame's; ``crs`` (e.g. ``EPSG:32633``) is recorded when known.
    """
    features = []
    for i in inst.instances:
        ring = i.corners_xy().tolist()
        ring.append(ring[0])
        props = i.to_json()
        features.append(
            {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [ring]},
             "properties": props}
        )
    data: dict[str, Any] = {"type": "FeatureCollection", "features": features}
    if crs:
        data["crs"] = {"type": "name", "properties": {"name": crs}}
    write_json(path, data)


def read_instance_labels(path: str | Path) -> tuple[InstanceSet, list[Any]]:
    """A user's labels: instances (``instances.json``, or a GeoJSON of boxes, each box's centre,
    size and yaw from its polygon, which a GIS may have moved or drawn anew) and the polygons
    marked ``"labelled": true`` (shapely), empty when none."""
    from shapely.geometry import shape

    p = Path(path)
    data = load_json(p)
    if isinstance(data, dict) and data.get("type") != "FeatureCollection":
        return read_instances(p), []
    if not isinstance(data, dict) or not isinstance(data.get("features"), list):
        raise InputError("expected instances.json or a GeoJSON FeatureCollection", p)
    inst: list[Instance] = []
    regions: list[Any] = []
    for k, f in enumerate(data["features"]):
        props = f.get("properties") or {}
        try:
            geom = shape(f["geometry"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"feature {k}: no readable geometry", p) from exc
        if geom.geom_type not in ("Polygon", "MultiPolygon") or geom.is_empty:
            raise InputError(f"feature {k}: expected a polygon, got {geom.geom_type}", p)
        if props.get("labelled") is True:
            regions.append(geom)
            continue
        rect = geom.minimum_rotated_rectangle
        xy = np.asarray(rect.exterior.coords)[:4]
        e0, e1 = xy[1] - xy[0], xy[2] - xy[1]
        c = np.asarray(rect.centroid.coords[0])
        yaw = math.atan2(e0[1], e0[0])
        z = float(props["center"][2]) if isinstance(props.get("center"), list) and len(props["center"]) == 3 else 0.0
        height = props.get("height")
        inst.append(Instance(k, (float(c[0]), float(c[1]), z), (float(np.hypot(*e0)), float(np.hypot(*e1)),
                                                                   float(height or 0.0)),
                             yaw, float(height) if isinstance(height, (int, float)) else float("nan")))
    hs = np.array([i.height for i in inst])
    fill = float(np.nanmedian(hs)) if np.isfinite(hs).any() else 1.0
    for i in inst:
        if not math.isfinite(i.height):  # a box drawn anew in a GIS: no height given
            i.height, i.size = fill, (i.size[0], i.size[1], fill)
    if not inst:
        raise InputError("no labelled plant (polygons) in the labels", p)
    return InstanceSet(inst, "map"), regions
