"""The learned detector's checkpoint (``phenocli.detector/1``, SPEC.md).

A ``torch.save`` dictionary: ``schema``, ``model`` (``ModelConfig`` fields), ``raster``
(``RasterParams`` fields: a model is used with the rasters it was trained on), ``weights``
(the state dict), ``training`` (the generator farms by seed and kind, or the label files and
map with the replay farms mixed in, ``"replay": true``; the model it started from, the
settings, steps and seconds), ``figures`` (its measured figures), in a fine-tuned model
``score_threshold`` (the heatmap threshold calibrated on the labels, ``pheno detect``'s unless
the user sets one) and, in a run's resume file, ``optimizer`` and ``rng``. Written atomically;
read with ``weights_only=True`` (plain tensors and containers, no pickled code runs on load).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from phenocli.errors import InputError
from phenocli.io.atomic import atomic_path

__all__ = ["DEFAULT_MODEL", "SCHEMA", "checksum", "read_detector", "resolve_model", "write_detector"]

KIND = "detector"
VERSIONS = (1,)
SCHEMA = f"phenocli.{KIND}/1"
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "perception" / "learned" / "default.pt"
"""The shipped model (``make model`` remakes it)."""
_REQUIRED = ("model", "raster", "weights")


def resolve_model(name: str | Path) -> Path:
    """``default`` is the shipped model; anything else a path."""
    return DEFAULT_MODEL if str(name) == "default" else Path(name)


def checksum(path: str | Path) -> str:
    """sha256 of a model file (recorded in the instances it makes)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_detector(path: str | Path, payload: dict[str, Any]) -> None:
    """Save ``payload`` with the schema tag, atomically."""
    import torch

    with atomic_path(path) as tmp:
        torch.save({"schema": SCHEMA, **payload}, tmp)


def read_detector(path: str | Path, map_location: Any = "cpu") -> dict[str, Any]:
    """Load a detector checkpoint; refuse a missing, corrupted or foreign file and an unknown
    version, each with a one-line reason."""
    from phenocli.io.checkpoint import load_tagged

    p = Path(path)
    data = load_tagged(p, KIND, VERSIONS, "detector model", map_location,
                       " (make model remakes the shipped one)" if p == DEFAULT_MODEL else "")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise InputError(f"detector model lacks {', '.join(missing)}", p)
    return data
