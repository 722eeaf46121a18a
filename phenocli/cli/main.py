"""Entry point of ``pheno``. Errors become one ``error: ...`` line and an exit code
(2 bad input or usage, 1 failure); tracebacks only with ``-vv``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import typer

from phenocli import __version__

app = typer.Typer(
    name="pheno",
    help="phenocli: from robot bags to plant maps, routes, NeRFs, meshes and traits.\n\n"
    "Example: pheno map survey.bag -o map.ply",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
eval_app = typer.Typer(help="Measure outputs against ground truth.", no_args_is_help=True)
app.add_typer(eval_app, name="eval")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"pheno {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """phenocli: from robot bags to plant maps, routes, NeRFs, meshes and traits."""


# One module per subcommand; each imports only typer at module level (heavy work is imported
# inside the command), so `pheno --help` stays fast.
COMMAND_MODULES = (
    "synth_cmd", "map_cmd",  # foundation
    "detect_cmd", "eval_detect_cmd", "graph_cmd",  # perception
    "train_detector_cmd",  # the learned detector
    "traverse_cmd", "plan_cmd",  # traversability and planning
    "extract_frames_cmd", "pose_cmd", "eval_pose_cmd",  # frames and poses
    "train_nerf_cmd",  # in-situ modelling
    "mesh_cmd", "eval_mesh_cmd", "scene_cmd",  # meshes, traits, hierarchy map
    "match_cmd", "season_cmd",  # a season: identity across visits, trait series
)


def _register() -> None:
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(f"phenocli.cli.{name}").register(app, eval_app)


_register()


def _config_default_map(argv: list[str]) -> dict[str, Any] | None:
    """Load ``--config FILE.toml`` into click's default_map so that any option can be set."""
    path: str | None = None
    for k, a in enumerate(argv):
        if a == "--config" and k + 1 < len(argv):
            path = argv[k + 1]
        elif a.startswith("--config="):
            path = a.split("=", 1)[1]
    if path is None:
        return None
    from phenocli.cli.common import read_config

    data = read_config(Path(path))

    def norm(d: dict[str, Any]) -> dict[str, Any]:
        return {k.replace("-", "_"): v for k, v in d.items() if not isinstance(v, dict)}

    common = norm(data)
    out: dict[str, Any] = {}
    root: Any = typer.main.get_command(app)
    for name, cmd in root.commands.items():
        section = data.get(name, {})
        if hasattr(cmd, "commands"):
            out[name] = {
                sub: {**common, **norm(section), **norm(section.get(sub, {}))}
                for sub in cmd.commands
            }
        else:
            out[name] = {**common, **norm(section)}
    return out


def main(argv: list[str] | None = None) -> int:
    from typer._click import exceptions as cx  # typer vendors click: catch its own classes

    from phenocli.errors import PhenoError

    args = list(sys.argv[1:] if argv is None else argv)
    verbose = sum(a.count("v") for a in args if a.startswith("-") and not a.startswith("--")
                  and set(a[1:]) <= {"v", "q"}) + args.count("--verbose")
    try:
        default_map = _config_default_map(args)
        rv = typer.main.get_command(app).main(
            args=args, prog_name="pheno", standalone_mode=False, default_map=default_map
        )
        return int(rv) if isinstance(rv, int) else 0
    except PhenoError as exc:
        if verbose >= 2:
            import traceback

            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except cx.NoArgsIsHelpError as exc:
        print(exc.ctx.get_help() if exc.ctx else str(exc))
        return 0
    except cx.UsageError as exc:
        hint = f" (see '{exc.ctx.command_path} --help')" if exc.ctx else ""
        print(f"error: {exc.format_message()}{hint}", file=sys.stderr)
        return 2
    except typer.Exit as exc:
        return int(exc.exit_code)
    except typer.Abort:
        print("error: interrupted", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except MemoryError:
        print("error: out of memory", file=sys.stderr)
        return 1
    except Exception as exc:
        if verbose >= 1:
            import traceback

            traceback.print_exc()
        print(f"error: internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
