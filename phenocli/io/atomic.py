"""Atomic writes: write to a temporary name beside the target, then rename.

A failed or interrupted step leaves the previous output intact and no partial file behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from phenocli.errors import InputError

__all__ = ["atomic_dir", "atomic_path", "check_writable", "write_json", "write_text"]


def _cannot_write(target: Path, exc: OSError, folder: Path | None = None) -> InputError:
    """The plain error for an output that cannot be written (exit 2, naming the output)."""
    folder = target.parent if folder is None else folder
    return InputError(f"cannot write the output: {folder} takes no new file "
                      f"({exc.strerror or type(exc).__name__})", target)


def check_writable(path: str | Path) -> None:
    """Refuse, before any work, an output that cannot be written: its nearest existing parent is
    a file, or does not take a new file (read-only, no permission, a pseudo file system)."""
    target = Path(path)
    base = target.parent
    while not base.exists():
        if base == base.parent:
            break
        base = base.parent
    if not base.is_dir():
        raise InputError(f"cannot write the output: {base} is a file, not a folder", target)
    try:
        fd, probe = tempfile.mkstemp(prefix=".phenocli-probe.", dir=base)
    except OSError as exc:
        raise _cannot_write(target, exc, base) from exc
    os.close(fd)
    Path(probe).unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds.

    ``suffix`` defaults to the target's own, so libraries that pick a format by extension
    (open3d, laspy, trimesh) write the right one.
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{target.name}.", suffix=".tmp" + (suffix if suffix is not None else target.suffix),
            dir=target.parent,
        )
    except OSError as exc:
        raise _cannot_write(target, exc) from exc
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        try:
            os.replace(tmp, target)
        except OSError as exc:
            raise _cannot_write(target, exc) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` when the block succeeds."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    except OSError as exc:
        raise _cannot_write(target, exc) from exc
    try:
        yield tmp
        if target.exists() and not target.is_dir():
            raise InputError("cannot write the output folder here: a file of that name exists", target)
        if target.exists():
            old = target.with_name(f".{target.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically, with a trailing newline, keys in the order given."""
    write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")
