"""The generic parameter loader: dataclass defaults, then --config, then the command line."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from phenocli.cli.common import build_params
from phenocli.errors import InputError


@dataclass
class _P:
    voxel: float = 0.1
    steps: int = 10
    name: str = "a"
    box: tuple[float, float] = (1.0, 2.0)

    def __post_init__(self) -> None:
        if self.voxel <= 0:
            raise InputError(f"voxel must be > 0, got {self.voxel}")


def _run(config: Path | None, **cli: object) -> _P:
    app = typer.Typer()
    out: list[_P] = []

    @app.command("detect")
    def cmd(ctx: typer.Context, other: int = 0) -> None:
        out.append(build_params(_P, ctx, config, **cli))

    @app.command("noop")
    def noop() -> None:  # two commands, so typer keeps the subcommand name
        pass

    res = CliRunner().invoke(app, ["detect"])
    if res.exception is not None:
        raise res.exception
    return out[0]


def test_defaults_config_then_cli(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('voxel = 0.5\nunrelated = 3\n[detect]\nsteps = 4\nbox = [3, 4]\nother = 2\n')
    assert _run(None) == _P()
    p = _run(cfg)
    assert (p.voxel, p.steps, p.box) == (0.5, 4, (3, 4))
    assert _run(cfg, steps=7, voxel=None).steps == 7


def test_config_errors(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('[detect]\nstepz = 4\n')
    with pytest.raises(InputError, match=r"unknown setting.*stepz.*settings of this command: box, name, steps, voxel"):
        _run(cfg)
    cfg.write_text('[detect]\nsteps = "x"\n')
    with pytest.raises(InputError, match="steps must be int"):
        _run(cfg)
    cfg.write_text('[detect]\nvoxel = -1.0\n')
    with pytest.raises(InputError, match="voxel must be > 0"):
        _run(cfg)


def test_a_switch_in_the_config_must_be_true_or_false() -> None:
    from phenocli.cli.common import _coerce

    assert _coerce(True, False, "appearance", "c.toml [train-nerf]") is True
    with pytest.raises(InputError, match="appearance must be true or false, got 'maybe'"):
        _coerce("maybe", False, "appearance", "c.toml [train-nerf]")
    with pytest.raises(InputError, match="must be true or false"):
        _coerce(1, False, "appearance", "c.toml [train-nerf]")
