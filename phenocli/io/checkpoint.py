"""The NeRF checkpoint: model, optimiser, occupancy grid, random state and step, in one file.

A ``torch.save`` dictionary tagged ``"schema": "phenocli.nerf-checkpoint/1"``, written atomically
(an interrupted save leaves the previous checkpoint intact) and read with ``weights_only=True``
(plain tensors and containers; no pickled code runs on load).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from phenocli.errors import InputError, SchemaError
from phenocli.io.atomic import atomic_path

__all__ = ["CHECKPOINT_SCHEMA", "load_tagged", "read_checkpoint", "read_nerf_config", "write_checkpoint"]

KIND = "nerf-checkpoint"
VERSIONS = (1,)
CHECKPOINT_SCHEMA = f"phenocli.{KIND}/1"


def write_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Save ``payload`` (tensors, numbers, strings, lists, dicts) with the schema tag, atomically."""
    import torch

    with atomic_path(path) as tmp:
        torch.save({"schema": CHECKPOINT_SCHEMA, **payload}, tmp)


def load_tagged(path: str | Path, kind: str, versions: tuple[int, ...], what: str,
                map_location: Any = "cpu", missing_hint: str = "") -> dict[str, Any]:
    """Load a ``torch.save`` artefact tagged ``phenocli.<kind>/<version>`` with ``weights_only``;
    refuse a missing, corrupted or foreign file and an unknown version, each in one line. The one
    loader of the torch artefacts (NeRF checkpoints, detector models)."""
    import pickle
    import zipfile

    import torch

    p = Path(path)
    if not p.is_file():
        raise InputError(f"no such {what}{missing_hint}", p)
    try:
        data = torch.load(p, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError, ValueError, OSError) as exc:
        raise InputError(f"not a readable {what} ({type(exc).__name__}: {str(exc)[:120]})", p) from exc
    tag = data.get("schema") if isinstance(data, dict) else None
    if not isinstance(tag, str) or not tag.startswith(f"phenocli.{kind}/"):
        raise SchemaError(f"schema is {tag!r}, expected phenocli.{kind}/N (a phenocli {what})", p)
    try:
        version = int(tag.split("/", 1)[1])
    except ValueError as exc:
        raise SchemaError(f"schema {tag!r} has no integer version", p) from exc
    if version not in versions:
        raise SchemaError(f"unknown schema version {tag!r} (this phenocli reads "
                          f"{', '.join(f'phenocli.{kind}/{v}' for v in versions)})", p)
    return dict(data)


def read_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict[str, Any]:
    """Load a checkpoint; refuse a missing file, another kind of file or an unknown version."""
    return load_tagged(path, KIND, VERSIONS, "checkpoint", map_location)


def read_nerf_config(folder: str | Path) -> dict[str, Any]:
    """The ``config.json`` beside a NeRF's checkpoint (``phenocli.nerf-config/1``: the resolved
    settings, the box and the ``transforms`` it was trained on)."""
    from phenocli.io.artefact import check_schema, load_json

    p = Path(folder) / "config.json"
    data = load_json(p)
    check_schema(data, "nerf-config", (1,), p)
    return dict(data)
