"""``frames.json``: the frames extracted for one plant (or one cut of a bag).

``{"schema": "phenocli.frames/1", "bag", "topic", "camera_frame", "instance", "window": {"start_ns",
"stop_ns"}, "frames": [{"file", "stamp_ns", "sharpness", "instance", ...}], "stats": {...}}``;
``file`` is relative to the JSON's folder (``images/frame_00000.jpg``); ``bag`` is relative to it
too when it can be, else absolute. ``sharpness`` is the variance of the Laplacian.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, require, schema_tag
from phenocli.io.atomic import write_json

__all__ = ["SCHEMA", "FrameRecord", "FrameSet", "frames_json_path", "read_frames", "write_frames"]

KIND, VERSION = "frames", 1
SCHEMA = schema_tag(KIND, VERSION)


@dataclass
class FrameRecord:
    file: str
    stamp_ns: int
    sharpness: float
    instance: int = -1
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"file": self.file, "stamp_ns": int(self.stamp_ns), "sharpness": float(self.sharpness),
                "instance": int(self.instance), **self.extra}


@dataclass
class FrameSet:
    bag: str
    topic: str
    frames: list[FrameRecord]
    camera_frame: str = ""
    instance: int = -1
    window: tuple[int, int] | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    root: Path = Path()

    def bag_path(self) -> Path | None:
        """The bag, resolved against the JSON's folder; None when the frames came from no bag."""
        if not self.bag:
            return None
        p = Path(self.bag)
        return p if p.is_absolute() else (self.root / p).resolve()

    def image_path(self, fr: FrameRecord) -> Path:
        return self.root / fr.file


def frames_json_path(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "frames.json"
    return p


def read_frames(path: str | Path) -> FrameSet:
    """Read a frames.json (or the folder that holds one)."""
    p = frames_json_path(path)
    data = load_json(p)
    check_schema(data, KIND, (VERSION,), p)
    frames = []
    for k, fr in enumerate(require(data, "frames", list, p)):
        where = f"frames[{k}]"
        known = {"file", "stamp_ns", "sharpness", "instance"}
        frames.append(FrameRecord(
            file=require(fr, "file", str, p, where), stamp_ns=require(fr, "stamp_ns", int, p, where),
            sharpness=require(fr, "sharpness", float, p, where), instance=int(fr.get("instance", -1)),
            extra={kk: v for kk, v in fr.items() if kk not in known}))
    if not frames:
        raise InputError("frames.json lists no frames", p)
    win = data.get("window")
    window = (int(win["start_ns"]), int(win["stop_ns"])) if isinstance(win, dict) else None
    return FrameSet(bag=str(data.get("bag", "")), topic=str(data.get("topic", "")), frames=frames,
                    camera_frame=str(data.get("camera_frame", "")), instance=int(data.get("instance", -1)),
                    window=window, stats=dict(data.get("stats", {})), root=p.parent)


def write_frames(path: str | Path, fs: FrameSet) -> None:
    p = frames_json_path(path)
    bag = fs.bag
    if bag and Path(bag).is_absolute():
        with contextlib.suppress(ValueError):  # another drive on Windows: keep it absolute
            bag = os.path.relpath(bag, p.parent.resolve())
    data: dict[str, Any] = {"schema": SCHEMA, "bag": bag, "topic": fs.topic, "camera_frame": fs.camera_frame,
                            "instance": int(fs.instance)}
    if fs.window is not None:
        data["window"] = {"start_ns": int(fs.window[0]), "stop_ns": int(fs.window[1])}
    data["stats"] = fs.stats
    data["frames"] = [f.to_json() for f in fs.frames]
    write_json(p, data)
