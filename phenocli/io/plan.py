"""``plan.json``: the planned route (SPEC.md), plus its CSV.

``{"schema": "phenocli.plan/1", "frame", "targets", "skipped": {id: why}, "global_path": [node
ids], "trajectory": {"t": [ns], "x", "y", "yaw", "v", "mode": ["transit"|"sample"], "instance"},
"viewpoints": [[x, y]], "robot": {...}, "stats": {...}}``; the trajectory arrays have equal length.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, require, schema_tag
from phenocli.io.atomic import write_json, write_text

__all__ = ["SCHEMA", "PlanRecord", "read_plan", "write_plan", "write_plan_csv"]

KIND, VERSION = "plan", 1
SCHEMA = schema_tag(KIND, VERSION)
TRAJ_KEYS = ("t", "x", "y", "yaw", "v", "mode", "instance")


@dataclass
class PlanRecord:
    targets: list[int]
    global_path: list[str]
    t_ns: npt.NDArray[np.int64]
    x: npt.NDArray[np.float64]
    y: npt.NDArray[np.float64]
    yaw: npt.NDArray[np.float64]
    v: npt.NDArray[np.float64]
    mode: list[str]
    instance: npt.NDArray[np.int64]
    stats: dict[str, Any] = field(default_factory=dict)
    skipped: dict[int, str] = field(default_factory=dict)
    viewpoints: list[list[float]] = field(default_factory=list)
    robot: dict[str, Any] = field(default_factory=dict)
    frame: str = "map"


def write_plan(path: str | Path, p: PlanRecord) -> None:
    n = len(p.t_ns)
    for name in ("x", "y", "yaw", "v", "instance"):
        if len(getattr(p, name)) != n:
            raise ValueError(f"trajectory array {name} has length {len(getattr(p, name))}, t has {n}")
    write_json(path, {
        "schema": SCHEMA, "frame": p.frame, "targets": [int(t) for t in p.targets],
        "skipped": {str(k): v for k, v in p.skipped.items()},
        "global_path": list(p.global_path),
        "trajectory": {
            "t": [int(v) for v in p.t_ns], "x": np.round(p.x, 4).tolist(), "y": np.round(p.y, 4).tolist(),
            "yaw": np.round(p.yaw, 5).tolist(), "v": np.round(p.v, 4).tolist(), "mode": list(p.mode),
            "instance": [int(v) for v in p.instance]},
        "viewpoints": [[round(float(a), 4), round(float(b), 4)] for a, b in p.viewpoints],
        "robot": p.robot, "stats": p.stats})


def write_plan_csv(path: str | Path, p: PlanRecord) -> None:
    lines = ["t_ns,x,y,yaw,v,mode,instance"]
    lines += [f"{int(t)},{x:.4f},{y:.4f},{a:.5f},{v:.4f},{m},{int(i)}"
              for t, x, y, a, v, m, i in zip(p.t_ns, p.x, p.y, p.yaw, p.v, p.mode, p.instance, strict=True)]
    write_text(path, "\n".join(lines) + "\n")


def read_plan(path: str | Path) -> PlanRecord:
    pth = Path(path)
    data = load_json(pth)
    check_schema(data, KIND, (VERSION,), pth)
    traj = require(data, "trajectory", dict, pth)
    arrs = {k: require(traj, k, list, pth, "trajectory") for k in TRAJ_KEYS}
    n = len(arrs["t"])
    for k, v in arrs.items():
        if len(v) != n:
            raise InputError(f"trajectory.{k} has {len(v)} entries, trajectory.t has {n}", pth)
    bad = sorted(set(arrs["mode"]) - {"transit", "sample"})
    if bad:
        raise InputError(f"trajectory.mode has unknown values {bad}", pth)
    try:
        x = np.asarray(arrs["x"], dtype=np.float64)
        y = np.asarray(arrs["y"], dtype=np.float64)
        yaw = np.asarray(arrs["yaw"], dtype=np.float64)
        v = np.asarray(arrs["v"], dtype=np.float64)
        t = np.asarray(arrs["t"], dtype=np.int64)
        inst = np.asarray(arrs["instance"], dtype=np.int64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"trajectory holds a non-number: {exc}", pth) from exc
    if len(t) > 1 and (np.diff(t) < 0).any():
        raise InputError("trajectory.t is not increasing", pth)
    return PlanRecord(
        targets=[int(v_) for v_ in require(data, "targets", list, pth)],
        global_path=[str(s) for s in require(data, "global_path", list, pth)],
        t_ns=t, x=x, y=y, yaw=yaw, v=v, mode=[str(m) for m in arrs["mode"]], instance=inst,
        stats=dict(data.get("stats", {})), skipped={int(k): str(w) for k, w in data.get("skipped", {}).items()},
        viewpoints=list(data.get("viewpoints", [])), robot=dict(data.get("robot", {})),
        frame=str(data.get("frame", "map")))
