"""``plan.json``: the planned route (SPEC.md), plus its CSV.

``{"schema": "phenocli.plan/1", "frame", "targets", "skipped": {id: why}, "global_path": [node
ids], "trajectory": {"t": [ns], "x", "y", "yaw", "v", "mode": ["transit"|"sample"], "instance"},
"viewpoints": [[x, y]], "robot": {...}, "stats": {...}}``; the trajectory arrays have equal length
and ``t`` is integer nanoseconds (SPEC.md), from any epoch: what counts is the time since ``t[0]``.

This module is the one reader of a plan: the steps that follow a plan (``pheno extract-frames
--plan``, ``pheno synth --plan``) take its trajectory and its sampling windows from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, require, schema_tag
from phenocli.io.atomic import write_json, write_text

__all__ = ["SCHEMA", "PlanRecord", "SamplingWindow", "read_plan", "read_sampling_windows", "sampling_windows",
           "write_plan", "write_plan_csv"]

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

    @property
    def elapsed_ns(self) -> npt.NDArray[np.int64]:
        """(n,) int64 nanoseconds since the trajectory's first point."""
        return self.t_ns - self.t_ns[0] if len(self.t_ns) else self.t_ns.copy()

    def windows(self) -> list[SamplingWindow]:
        return sampling_windows(self)


class SamplingWindow(NamedTuple):
    """One stretch of the trajectory that samples one instance (``mode == "sample"``)."""

    instance: int
    start_ns: int
    """Nanoseconds from the plan's start (``t[0]``) to the window's first point."""
    stop_ns: int
    """... to its last point."""
    first: int
    """Index of its first trajectory point."""
    last: int
    """Index of its last trajectory point (inclusive)."""


def sampling_windows(p: PlanRecord) -> list[SamplingWindow]:
    """The plan's sampling windows in time order: each maximal run of points with ``mode ==
    "sample"`` and one instance >= 0. An instance passed twice (its two sides) has two windows."""
    key = np.where(np.asarray(p.mode) == "sample", p.instance, -1)
    if len(key) == 0:
        return []
    change = np.flatnonzero(np.diff(key) != 0) + 1
    first = np.concatenate([[0], change])
    last = np.concatenate([change - 1, [len(key) - 1]])
    rel = p.elapsed_ns
    return [SamplingWindow(int(key[a]), int(rel[a]), int(rel[b]), int(a), int(b))
            for a, b in zip(first, last, strict=True) if key[a] >= 0]


def read_sampling_windows(path: str | Path) -> list[SamplingWindow]:
    """The sampling windows of a plan.json; a plan without any is refused."""
    out = read_plan(path).windows()
    if not out:
        raise InputError("the plan has no sampling windows (trajectory mode 'sample' with an instance)", Path(path))
    return out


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
    not_ns = [t_ for t_ in arrs["t"] if isinstance(t_, bool) or not isinstance(t_, int)]
    if not_ns:
        raise InputError(f"trajectory.t must be integer nanoseconds, got {not_ns[0]!r} "
                         "(a plan with times in seconds is not a phenocli plan)", pth)
    try:
        x = np.asarray(arrs["x"], dtype=np.float64)
        y = np.asarray(arrs["y"], dtype=np.float64)
        yaw = np.asarray(arrs["yaw"], dtype=np.float64)
        v = np.asarray(arrs["v"], dtype=np.float64)
        t = np.asarray(arrs["t"], dtype=np.int64)
        inst = np.asarray(arrs["instance"], dtype=np.int64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"trajectory holds a non-number: {exc}", pth) from exc
    if not all(np.isfinite(a).all() for a in (x, y, yaw, v)):
        raise InputError("trajectory holds a non-finite number", pth)
    if len(t) > 1 and (np.diff(t) < 0).any():
        raise InputError("trajectory.t is not increasing", pth)
    return PlanRecord(
        targets=[int(v_) for v_ in require(data, "targets", list, pth)],
        global_path=[str(s) for s in require(data, "global_path", list, pth)],
        t_ns=t, x=x, y=y, yaw=yaw, v=v, mode=[str(m) for m in arrs["mode"]], instance=inst,
        stats=dict(data.get("stats", {})), skipped={int(k): str(w) for k, w in data.get("skipped", {}).items()},
        viewpoints=list(data.get("viewpoints", [])), robot=dict(data.get("robot", {})),
        frame=str(data.get("frame", "map")))
