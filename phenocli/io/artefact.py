"""Helpers shared by the JSON artefact modules: schema tags, loading and field checks."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from phenocli.errors import InputError, SchemaError

__all__ = ["check_schema", "load_json", "require", "schema_tag"]


def schema_tag(kind: str, version: int) -> str:
    return f"phenocli.{kind}/{version}"


def load_json(path: str | Path) -> Any:
    p = Path(path)
    if not p.exists():
        raise InputError("no such file", p)
    if p.is_dir():
        raise InputError("is a folder, expected a JSON file", p)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError("not a text file", p) from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"malformed JSON at line {exc.lineno} column {exc.colno}", p) from exc


def check_schema(data: Any, kind: str, versions: tuple[int, ...], path: str | Path) -> int:
    """Return the version of ``data``'s schema tag; refuse another kind or an unknown version."""
    if not isinstance(data, dict):
        raise SchemaError("expected a JSON object at the top level", path)
    tag = data.get("schema")
    if not isinstance(tag, str):
        raise SchemaError(f"no 'schema' field (expected phenocli.{kind}/N)", path)
    prefix = f"phenocli.{kind}/"
    if not tag.startswith(prefix):
        raise SchemaError(f"schema is {tag!r}, expected {prefix}N", path)
    try:
        version = int(tag[len(prefix):])
    except ValueError as exc:
        raise SchemaError(f"schema {tag!r} has no integer version", path) from exc
    if version not in versions:
        known = ", ".join(f"{prefix}{v}" for v in versions)
        raise SchemaError(f"unknown schema version {tag!r} (this phenocli reads {known})", path)
    return version


def require(obj: Any, key: str, typ: type | tuple[type, ...], path: str | Path, where: str = "") -> Any:
    """Fetch ``obj[key]`` and check its type, with an error that names the file and the field."""
    loc = f"{where}.{key}" if where else key
    if not isinstance(obj, dict) or key not in obj:
        raise InputError(f"missing field {loc!r}", path)
    value = obj[key]
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, bool) and bool not in (typ if isinstance(typ, tuple) else (typ,)):
        raise InputError(f"field {loc!r} has the wrong type", path)
    if not isinstance(value, typ):
        raise InputError(f"field {loc!r} has the wrong type", path)
    return value
