"""The farm registry (``registry.json``, ``phenocli.registry/1``) and a visit's matched instances
(``matched.json``, ``phenocli.matched/1``), SPEC.md "Across visits".

The registry holds the farm's plants by ``farm_id`` in the registry's frame (the first visit's map
frame), with the visits that saw them; each visit that ``pheno match`` aligns extends it. A visit's
matched instances are its ``instances.json`` with ``farm_id`` and ``status`` on each instance, the
registry's plants this visit did not see (``missing``) and the 4x4 ``transform`` from the visit's
map frame to the registry's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, require, schema_tag
from phenocli.io.atomic import write_json
from phenocli.io.instances import Instance, InstanceSet

__all__ = ["MATCHED_SCHEMA", "SCHEMA", "STATUSES", "Matched", "MatchedInstance", "RegisteredPlant", "Registry",
           "VisitRecord", "read_matched", "read_registry", "write_matched", "write_registry"]

KIND, VERSION = "registry", 1
SCHEMA = schema_tag(KIND, VERSION)
MATCHED_KIND, MATCHED_VERSION = "matched", 1
MATCHED_SCHEMA = schema_tag(MATCHED_KIND, MATCHED_VERSION)
Status = Literal["matched", "new"]
STATUSES: tuple[Status, ...] = ("matched", "new")

F64 = npt.NDArray[np.float64]


@dataclass
class RegisteredPlant:
    """One plant of the farm: ``position`` [x, y, z_ground] in the registry's frame (the mean over
    the visits that saw it), the first and last visit that saw it, and how many did."""

    farm_id: int
    position: tuple[float, float, float]
    first_visit: str
    last_visit: str
    n_seen: int = 1
    height: float | None = None
    """Height on the last visit that saw it (m): the plant's own height where ``pheno match`` had the
    visit's map (``season.match.own_heights``: neighbours' overhang left out), else its box height; a
    tie-breaker for alignment and the identity gate, not a trait."""
    crown: float | None = None
    """Mean crown width (the box's sides) on the last visit that saw it (m); a tie-breaker too."""
    removed: str | None = None
    """The visit whose map showed the plant's spot bare (ground seen, nothing standing on it): the
    plant was taken out then and is not matched again (optional; absent while it may only have
    been missed)."""

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"farm_id": int(self.farm_id), "position": [float(v) for v in self.position],
                             "first_visit": self.first_visit, "last_visit": self.last_visit,
                             "n_seen": int(self.n_seen)}
        for k in ("height", "crown"):
            if getattr(self, k) is not None:
                d[k] = float(getattr(self, k))
        if self.removed is not None:
            d["removed"] = self.removed
        return d


@dataclass
class VisitRecord:
    """A visit the registry has taken in: its name, date, matched-instances file and the 4x4
    transform from its map frame to the registry's."""

    name: str
    date: str | None
    transform: F64
    matched: str | None = None
    map: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "date": self.date, "matched": self.matched, "map": self.map,
                "transform": np.asarray(self.transform, dtype=np.float64).tolist()}


@dataclass
class Registry:
    plants: list[RegisteredPlant] = field(default_factory=list)
    visits: list[VisitRecord] = field(default_factory=list)
    frame: str = "map"
    """The registry's frame: the first visit's map frame."""
    reference_map: str | None = None
    """The first visit's map (as given to ``pheno match --map``), for ICP of later visits."""

    def by_id(self) -> dict[int, RegisteredPlant]:
        return {p.farm_id: p for p in self.plants}

    def positions(self) -> F64:
        """(n, 3) float64, registry frame."""
        return np.array([p.position for p in self.plants], dtype=np.float64).reshape(-1, 3)

    def heights(self) -> F64:
        """(n,) float64, NaN where unknown."""
        return np.array([np.nan if p.height is None else p.height for p in self.plants], dtype=np.float64)

    def crowns(self) -> F64:
        """(n,) float64 mean crown widths, NaN where unknown."""
        return np.array([np.nan if p.crown is None else p.crown for p in self.plants], dtype=np.float64)

    def next_id(self) -> int:
        return max((p.farm_id for p in self.plants), default=-1) + 1

    def visit_names(self) -> list[str]:
        return [v.name for v in self.visits]


@dataclass
class MatchedInstance:
    """A visit's instance with its farm-wide id and status."""

    instance: Instance
    farm_id: int
    status: Status
    distance: float | None = None
    """Distance (m) to the registry plant it was matched to, in the registry's frame; None for new."""

    def to_json(self) -> dict[str, Any]:
        d = self.instance.to_json()
        d["farm_id"] = int(self.farm_id)
        d["status"] = self.status
        if self.distance is not None:
            d["match_distance"] = float(self.distance)
        return d


@dataclass
class Matched:
    visit: str
    date: str | None
    instances: list[MatchedInstance]
    missing: list[RegisteredPlant]
    transform: F64
    """(4, 4) from the visit's map frame to the registry's."""
    frame: str = "map"
    registry: str | None = None
    alignment: dict[str, Any] = field(default_factory=dict)
    """How the transform was found (method, inliers, ICP fitness, ...)."""
    meta: dict[str, Any] = field(default_factory=dict)

    def by_farm_id(self) -> dict[int, MatchedInstance]:
        return {m.farm_id: m for m in self.instances}

    def instance_set(self) -> InstanceSet:
        return InstanceSet([m.instance for m in self.instances], self.frame)


def _transform(obj: Any, key: str, path: Path, where: str = "") -> F64:
    t = require(obj, key, list, path, where)
    try:
        T = np.asarray(t, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"field '{key}' must be a 4x4 matrix of numbers", path) from exc
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError(f"field '{key}' must be a finite 4x4 matrix", path)
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise InputError(f"field '{key}' is not a rigid transform", path)
    return T


def _opt_str(obj: dict[str, Any], key: str, path: Path, where: str) -> str | None:
    v = obj.get(key)
    if v is not None and not isinstance(v, str):
        raise InputError(f"field '{where}.{key}' must be a string", path)
    return v


def _position(obj: Any, key: str, path: Path, where: str) -> tuple[float, float, float]:
    v = require(obj, key, list, path, where)
    if len(v) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                              for x in v):
        raise InputError(f"field '{where}.{key}' must be 3 finite numbers", path)
    return float(v[0]), float(v[1]), float(v[2])


def _opt_num(item: Any, key: str, p: Path, where: str) -> float | None:
    v = item.get(key) if isinstance(item, dict) else None
    if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)):
        raise InputError(f"field '{where}.{key}' must be a finite number", p)
    return None if v is None else float(v)


def _plant(item: Any, p: Path, where: str) -> RegisteredPlant:
    return RegisteredPlant(
        farm_id=require(item, "farm_id", int, p, where), position=_position(item, "position", p, where),
        first_visit=require(item, "first_visit", str, p, where), last_visit=require(item, "last_visit", str, p, where),
        n_seen=require(item, "n_seen", int, p, where) if "n_seen" in item else 1,
        height=_opt_num(item, "height", p, where), crown=_opt_num(item, "crown", p, where),
        removed=_opt_str(item, "removed", p, where))


def read_registry(path: str | Path) -> Registry:
    """Read ``registry.json``; refuse another kind, a newer schema, duplicate ids or a bad field."""
    p = Path(path)
    data = load_json(p)
    check_schema(data, KIND, (VERSION,), p)
    plants = [_plant(item, p, f"plants[{k}]") for k, item in enumerate(require(data, "plants", list, p))]
    ids = [pl.farm_id for pl in plants]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise InputError(f"duplicate farm_id {dup[0]}", p)
    visits = []
    for k, item in enumerate(require(data, "visits", list, p)):
        where = f"visits[{k}]"
        visits.append(VisitRecord(
            name=require(item, "name", str, p, where), date=_opt_str(item, "date", p, where),
            transform=_transform(item, "transform", p, where), matched=_opt_str(item, "matched", p, where),
            map=_opt_str(item, "map", p, where)))
    ref = data.get("reference_map")
    if ref is not None and not isinstance(ref, str):
        raise InputError("field 'reference_map' must be a string", p)
    return Registry(plants, visits, str(data.get("frame", "map")), ref)


def write_registry(path: str | Path, reg: Registry) -> None:
    write_json(path, {"schema": SCHEMA, "frame": reg.frame, "reference_map": reg.reference_map,
                      "visits": [v.to_json() for v in reg.visits], "plants": [pl.to_json() for pl in reg.plants]})


def read_matched(path: str | Path) -> Matched:
    """Read a visit's ``matched.json``: its instances (each with ``farm_id`` and ``status``), the
    registry's plants it missed, and its transform to the registry's frame."""
    from phenocli.io.instances import _vec  # the instance field checks live there

    p = Path(path)
    data = load_json(p)
    check_schema(data, MATCHED_KIND, (MATCHED_VERSION,), p)
    known = {"id", "center", "size", "yaw", "height", "score", "farm_id", "status", "match_distance"}
    out: list[MatchedInstance] = []
    for k, item in enumerate(require(data, "instances", list, p)):
        where = f"instances[{k}]"
        status = require(item, "status", str, p, where)
        if status not in STATUSES:
            raise InputError(f"field '{where}.status' is {status!r}, expected one of {', '.join(STATUSES)}", p)
        inst = Instance(
            id=require(item, "id", int, p, where),
            center=_vec(item, "center", 3, p, where),  # type: ignore[arg-type]
            size=_vec(item, "size", 3, p, where),  # type: ignore[arg-type]
            yaw=require(item, "yaw", float, p, where), height=require(item, "height", float, p, where),
            score=float(item.get("score", 1.0)), extra={kk: v for kk, v in item.items() if kk not in known})
        dist = item.get("match_distance")
        out.append(MatchedInstance(inst, require(item, "farm_id", int, p, where), status,  # type: ignore[arg-type]
                                   None if dist is None else float(dist)))
    fids = [m.farm_id for m in out]
    if len(set(fids)) != len(fids):
        raise InputError("two instances have the same farm_id", p)
    missing = [_plant(item, p, f"missing[{k}]") for k, item in enumerate(require(data, "missing", list, p))]
    align = data.get("alignment", {})
    meta = {k: v for k, v in data.items()
            if k not in ("schema", "visit", "date", "frame", "registry", "transform", "instances", "missing",
                         "alignment")}
    return Matched(visit=require(data, "visit", str, p), date=_opt_str(data, "date", p, ""), instances=out,
                   missing=missing, transform=_transform(data, "transform", p), frame=str(data.get("frame", "map")),
                   registry=_opt_str(data, "registry", p, ""), alignment=align if isinstance(align, dict) else {},
                   meta=meta)


def write_matched(path: str | Path, m: Matched) -> None:
    data: dict[str, Any] = {"schema": MATCHED_SCHEMA, "visit": m.visit, "date": m.date, "frame": m.frame,
                            "registry": m.registry,
                            "transform": np.asarray(m.transform, dtype=np.float64).tolist(),
                            "alignment": m.alignment}
    data.update(m.meta)
    data["instances"] = [mi.to_json() for mi in m.instances]
    data["missing"] = [pl.to_json() for pl in m.missing]
    write_json(path, data)
