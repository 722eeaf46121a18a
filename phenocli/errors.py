"""The error hierarchy. The CLI turns each into one ``error: ...`` line and an exit code.

``InputError`` (and its subclasses) means the user gave something we cannot use: exit 2.
Any other ``PhenoError`` is a failure while running: exit 1.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "DependencyError",
    "InputError",
    "PhenoError",
    "RunError",
    "SchemaError",
    "TopicError",
]


class PhenoError(Exception):
    """Base of every error phenocli raises on purpose."""

    exit_code = 1


class InputError(PhenoError):
    """Bad usage or bad input: a missing or malformed file, an empty cloud, NaNs, ..."""

    exit_code = 2

    def __init__(self, message: str, path: str | Path | None = None) -> None:
        self.path = None if path is None else Path(path)
        super().__init__(f"{path}: {message}" if path is not None else message)


class SchemaError(InputError):
    """An artefact whose ``schema`` is missing, of another kind, or of an unknown version."""


class TopicError(InputError):
    """A bag lacks the topic asked for; the message lists the topics that exist."""


class DependencyError(PhenoError):
    """An optional dependency is missing; raised on first use, not at import."""


class RunError(PhenoError):
    """A step failed while running on valid input (no surface found, solver diverged, ...)."""
