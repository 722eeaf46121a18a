"""Logging and progress for the library. The CLI decides the verbosity; the library only logs.

Progress bars (rich) show on a terminal and stay out of logs; ``-q`` silences them.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

__all__ = ["configure", "get_logger", "progress"]

T = TypeVar("T")
_state = {"quiet": False}


def get_logger(name: str) -> logging.Logger:
    return logging.getLogger(name if name.startswith("phenocli") else f"phenocli.{name}")


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.levelno >= logging.ERROR:
            return f"error: {msg}"
        if record.levelno >= logging.WARNING:
            return f"warning: {msg}"
        return msg


def configure(verbose: int = 0, quiet: bool = False) -> None:
    """Route phenocli's log records to stderr: warnings by default, info with -v, debug with -vv."""
    _state["quiet"] = quiet
    root = logging.getLogger("phenocli")
    root.handlers.clear()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter())
    root.addHandler(handler)
    root.propagate = False
    if quiet:
        root.setLevel(logging.ERROR)
    else:
        root.setLevel(logging.DEBUG if verbose >= 2 else logging.INFO if verbose == 1 else logging.WARNING)


def progress(items: Iterable[T], total: int | None = None, description: str = "working") -> Iterator[T]:
    """Iterate ``items`` with a rich progress bar when stderr is a terminal and not quiet."""
    if _state["quiet"] or not sys.stderr.isatty():
        yield from items
        return
    from rich.progress import BarColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        "[progress.description]{task.description}", BarColumn(), "{task.completed}/{task.total}",
        TimeElapsedColumn(), TimeRemainingColumn(), transient=True,
    ) as bar:
        task = bar.add_task(description, total=total)
        for item in items:
            yield item
            bar.advance(task)
