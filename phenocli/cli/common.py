"""Options every subcommand accepts after its name, and the settings written beside outputs."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from phenocli import __version__
from phenocli.io.atomic import write_json
from phenocli.log import configure

__all__ = ["Config", "Quiet", "Seed", "Verbose", "start", "write_settings"]

Verbose = Annotated[
    int, typer.Option("--verbose", "-v", count=True, help="More output (-vv for debug, tracebacks).")
]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="Only errors; no progress bars.")]
Seed = Annotated[int, typer.Option("--seed", help="Random seed: the same seed gives the same result.")]
Config = Annotated[
    Optional[Path],
    typer.Option(
        "--config",
        help="TOML file setting any option: top-level keys, or a table named after the command "
        "(map.voxel = 0.05). Options given on the command line win.",
    ),
]


def start(ctx: typer.Context, verbose: int, quiet: bool, seed: int) -> dict[str, Any]:
    """Configure logging and seeds for a subcommand; return its resolved settings."""
    configure(verbose, quiet)
    random.seed(seed)
    try:
        import numpy as np

        np.random.seed(seed % (2**32))  # noqa: NPY002 - seeds code that uses the global generator
    except ImportError:  # pragma: no cover
        pass
    return resolved(ctx)


def resolved(ctx: typer.Context) -> dict[str, Any]:
    skip = {"verbose", "quiet"}
    out: dict[str, Any] = {}
    for k, v in ctx.params.items():
        if k in skip:
            continue
        out[k] = str(v) if isinstance(v, Path) else v
    return out


def write_settings(output: Path, ctx: typer.Context, extra: dict[str, Any] | None = None) -> Path:
    """Write the resolved settings beside ``output``: ``<stem>.settings.json`` for a file,
    ``settings.json`` inside a folder. Returns the path written."""
    target = output / "settings.json" if output.is_dir() else output.with_name(output.stem + ".settings.json")
    data: dict[str, Any] = {
        "schema": "phenocli.settings/1",
        "command": ctx.command_path,
        "phenocli": __version__,
        "settings": resolved(ctx),
    }
    if extra:
        data.update(extra)
    write_json(target, json.loads(json.dumps(data, default=str)))
    return target


def parse_box(text: str | None, option: str) -> tuple[float, float, float, float, float, float] | None:
    """``xmin,ymin,zmin,xmax,ymax,zmax`` of an option such as --crop or --roi, checked."""
    if text is None:
        return None
    from phenocli.errors import InputError

    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError as exc:
        raise InputError(f"{option} needs six numbers xmin,ymin,zmin,xmax,ymax,zmax, got {text!r}") from exc
    if len(v) != 6 or any(v[k] >= v[k + 3] for k in range(3)):
        raise InputError(f"{option} needs xmin,ymin,zmin,xmax,ymax,zmax with min < max, got {text!r}")
    return v  # type: ignore[return-value]


def check_suffix(path: Path | None, what: str, *suffixes: str) -> None:
    """Refuse an output path whose suffix is not one of ``suffixes`` (None passes)."""
    if path is None or path.suffix.lower() in suffixes:
        return
    from phenocli.errors import InputError

    raise InputError(f"{what} must end in {' or '.join(suffixes)}", path)
