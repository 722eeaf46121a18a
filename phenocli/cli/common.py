"""Options every subcommand accepts after its name, and the settings written beside outputs."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from phenocli import __version__
from phenocli.io.atomic import check_writable, write_json
from phenocli.log import configure

__all__ = ["Config", "Quiet", "Seed", "Verbose", "build_params", "config_table", "read_config", "start",
           "write_settings"]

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


OUTPUT_PARAMS = ("output", "out")
"""The parameter names that every command uses for what it writes."""


def start(ctx: typer.Context, verbose: int, quiet: bool, seed: int) -> dict[str, Any]:
    """Configure logging and seeds for a subcommand, and refuse an output that cannot be written
    before any work is done; return its resolved settings."""
    configure(verbose, quiet)
    for name in OUTPUT_PARAMS:
        if isinstance(ctx.params.get(name), Path):
            check_writable(ctx.params[name])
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


def read_config(config: Path) -> dict[str, Any]:
    """The parsed ``--config`` TOML file (any readable file: /dev/null is an empty config)."""
    import tomllib

    from phenocli.errors import InputError

    if config.is_dir():
        raise InputError("the config is a folder, not a TOML file", config)
    try:
        return tomllib.loads(config.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise InputError("no such config file", config) from exc
    except OSError as exc:
        raise InputError(f"cannot read the config: {exc.strerror or exc}", config) from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"malformed TOML: {exc}", config) from exc


def _config_tables(config: Path, path: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(top-level scalar keys, the command's own table) of a ``--config`` TOML file."""
    data = read_config(config)
    top = {k.replace("-", "_"): v for k, v in data.items() if not isinstance(v, dict)}
    table: Any = data
    for name in path:
        table = table.get(name, {}) if isinstance(table, dict) else {}
    own = {k.replace("-", "_"): v for k, v in table.items()} if table is not data else {}
    return top, own


def config_table(ctx: typer.Context, config: Path | None) -> dict[str, Any]:
    """The command's own table of ``--config`` (``[detect]``, ``[eval.detect]``), keys with ``_``."""
    if config is None:
        return {}
    return _config_tables(config, [c.info_name for c in _ctx_chain(ctx)])[1]


def _coerce(value: Any, default: Any, name: str, where: str) -> Any:
    from phenocli.errors import InputError

    if isinstance(default, bool):  # before int: a bool is an int to isinstance
        if not isinstance(value, bool):
            raise InputError(f"{where}: {name} must be true or false, got {value!r}")
        return value
    if default is None:
        return value
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(default, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(default, (int, float, str)) and not isinstance(value, type(default)):
        raise InputError(f"{where}: {name} must be {type(default).__name__}, got {value!r}")
    return value


def build_params(cls: type[Any], ctx: typer.Context, config: Path | None, **cli: Any) -> Any:
    """The command's parameter dataclass: its defaults, then the fields named in ``--config``
    (top-level keys, then the table named after the command, e.g. ``[detect]``), then the
    command-line values in ``cli`` that were given (None means not given).

    The dataclass is the one home of each default, its check (``__post_init__``) and its help;
    the command line carries only the options users change every day. A key of the command's
    table that is neither a field nor an option of the command is refused, naming the fields.
    """
    import dataclasses

    from phenocli.errors import InputError

    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    base = cls()
    values: dict[str, Any] = {}
    if config is not None:
        path = [c.info_name for c in _ctx_chain(ctx)]
        top, own = _config_tables(config, path)
        where = f"{config} [{'.'.join(path)}]"
        unknown = sorted(k for k in own if k not in fields and k not in ctx.params)
        if unknown:
            raise InputError(f"{where}: unknown setting(s) {', '.join(unknown)}; "
                             f"settings of this command: {', '.join(sorted(fields))}")
        for src in (top, own):
            for k, v in src.items():
                if k not in fields:
                    continue
                default = getattr(base, k)
                if dataclasses.is_dataclass(default) and isinstance(v, dict):  # a nested table: [cmd.model]
                    sub = {f.name for f in dataclasses.fields(default)}
                    wrong = sorted({kk.replace("-", "_") for kk in v} - sub)
                    if wrong:
                        raise InputError(f"{where}: unknown setting(s) {', '.join(f'{k}.{w}' for w in wrong)}; "
                                         f"settings of {k}: {', '.join(sorted(sub))}")
                    values[k] = dataclasses.replace(default, **{  # type: ignore[type-var]
                        kk.replace("-", "_"): _coerce(vv, getattr(default, kk.replace("-", "_")), f"{k}.{kk}", where)
                        for kk, vv in v.items()})
                elif isinstance(v, dict):
                    raise InputError(f"{where}: {k} is a setting, not a table")
                else:
                    values[k] = _coerce(v, default, k, where)
    values.update({k: v for k, v in cli.items() if v is not None})
    bad = sorted(set(values) - set(fields))
    if bad:  # pragma: no cover - a programming error in a command module
        raise TypeError(f"{cls.__name__} has no field(s) {bad}")
    return dataclasses.replace(base, **values)


def _ctx_chain(ctx: typer.Context) -> list[Any]:
    """The subcommand contexts from below the root down to ``ctx`` (e.g. eval, detect)."""
    chain = []
    c: Any = ctx
    while c is not None and c.parent is not None:
        chain.append(c)
        c = c.parent
    return chain[::-1]
