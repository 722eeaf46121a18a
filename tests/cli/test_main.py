"""The command line as a user meets it: exit codes, the error line, no partial output, settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from phenocli.io.pointcloud import Cloud, write_cloud
from phenocli.ros.writer import BagWriter
from tests.conftest import run_pheno


def _assert_input_error(proc, *needles: str) -> None:  # type: ignore[no-untyped-def]
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def _no_leftovers(folder: Path, name: str) -> None:
    assert not (folder / name).exists()
    assert not [p for p in folder.iterdir() if p.name.startswith(f".{name}")], list(folder.iterdir())


@pytest.mark.parametrize("cmd", ["map", "synth"])
def test_help_has_an_example(cmd: str) -> None:
    proc = run_pheno(cmd, "--help")
    assert proc.returncode == 0 and "Example:" in proc.stdout


def test_version_and_unknown_option() -> None:
    # one real process: the entry point, the error line and the exit code as a shell sees them
    assert run_pheno("--version", subprocess_=True).stdout.startswith("pheno ")
    _assert_input_error(run_pheno("map", "x.bag", "-o", "y.ply", "--bogus", subprocess_=True), "--bogus")
    _assert_input_error(run_pheno("map", "x.bag", "-o", "y.ply", "--bogus"), "--bogus")


def test_missing_input(tmp_path: Path) -> None:
    _assert_input_error(run_pheno("map", tmp_path / "none.bag", "-o", tmp_path / "m.ply"), "no such bag")
    _no_leftovers(tmp_path, "m.ply")


def test_bag_without_clouds_lists_topics(tmp_path: Path) -> None:
    bag = tmp_path / "odom_only.bag"
    with BagWriter(bag) as bw:
        for k in range(5):
            bw.write("/odom", "nav_msgs/msg/Odometry",
                     bw.odometry(k * 10**8, "map", "base_link", [0, 0, 0, 1], [k, 0, 0]), k * 10**8 + 1)
    proc = run_pheno("map", bag, "-o", tmp_path / "m.ply")
    _assert_input_error(proc, "no PointCloud2 topic", "/odom (nav_msgs/msg/Odometry, 5)")
    _no_leftovers(tmp_path, "m.ply")


def test_empty_bag(tmp_path: Path) -> None:
    bag = tmp_path / "empty.bag"
    with BagWriter(bag):
        pass
    _assert_input_error(run_pheno("map", bag, "-o", tmp_path / "m.ply"), "no messages")


def test_truncated_bag_keeps_previous_output(orchard: Path, tmp_path: Path) -> None:
    data = (orchard / "survey.bag").read_bytes()
    bag = tmp_path / "truncated.bag"
    bag.write_bytes(data[: len(data) // 2])
    out = tmp_path / "m.ply"
    write_cloud(out, Cloud(np.zeros((3, 3))))
    before = out.read_bytes()
    proc = run_pheno("map", bag, "-o", out)
    _assert_input_error(proc, str(bag))
    assert out.read_bytes() == before  # the previous output is intact
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_cloud_with_nans_is_refused_then_dropped_on_request(tmp_path: Path) -> None:
    xyz = np.random.default_rng(0).uniform(0, 5, (500, 3))
    xyz[::50] = np.nan
    src = tmp_path / "nan.ply"
    write_cloud(src, Cloud(xyz))
    _assert_input_error(run_pheno("map", src, "-o", tmp_path / "m.ply"), "NaN", "--drop-nan")
    _no_leftovers(tmp_path, "m.ply")
    proc = run_pheno("map", src, "-o", tmp_path / "m.ply", "--drop-nan", "--voxel", "0")
    assert proc.returncode == 0, proc.stderr


def test_bad_output_suffix_and_bad_crop(tmp_path: Path, orchard: Path) -> None:
    _assert_input_error(run_pheno("map", orchard / "survey.bag", "-o", tmp_path / "m.txt"), "output must end")
    _assert_input_error(run_pheno("map", orchard / "survey.bag", "-o", tmp_path / "m.ply", "--crop", "1,2"),
                        "--crop")


def test_config_sets_options_and_settings_are_written(tmp_path: Path) -> None:
    xyz = np.random.default_rng(1).uniform(0, 10, (5000, 3))
    src = tmp_path / "in.pcd"
    write_cloud(src, Cloud(xyz))
    cfg = tmp_path / "site.toml"
    cfg.write_text("seed = 3\n[map]\nvoxel = 1.0\n")
    out = tmp_path / "out.ply"
    proc = run_pheno("map", src, "-o", out, "--config", cfg, "-q")
    assert proc.returncode == 0, proc.stderr
    settings = json.loads((tmp_path / "out.settings.json").read_text())
    assert settings["settings"]["voxel"] == 1.0 and settings["settings"]["seed"] == 3
    n_coarse = int(out.read_bytes().split(b"element vertex ")[1].split(b"\n")[0])
    assert n_coarse <= 11 * 11 * 11
    # the command line wins over the file
    run_pheno("map", src, "-o", out, "--config", cfg, "--voxel", "0.5", "-q", check=True)
    assert json.loads((tmp_path / "out.settings.json").read_text())["settings"]["voxel"] == 0.5
    bad = tmp_path / "bad.toml"
    bad.write_text("voxel = [")
    _assert_input_error(run_pheno("map", src, "-o", out, "--config", bad), "malformed TOML")
    _assert_input_error(run_pheno("map", src, "-o", out, "--config", tmp_path / "none.toml"), "no such config file")
    _assert_input_error(run_pheno("map", src, "-o", out, "--config", tmp_path), "a folder, not a TOML file")
    # any readable file is a config: /dev/null is an empty one (the defaults)
    assert run_pheno("map", src, "-o", out, "--config", "/dev/null", "-q").returncode == 0


def test_help_names_every_config_table() -> None:
    """A ``[table]`` of --config named in a command's doc reaches its --help (rich markup ate the
    unescaped ones: "set in  of --config")."""
    import re

    from phenocli.cli.main import app

    checked = 0
    for info in app.registered_commands:
        doc = info.callback.__doc__ or "" if info.callback else ""
        tables = set(re.findall(r"\[([a-z][a-z0-9_.\-]*)\]", doc.replace("\\", "")))
        if not tables:
            continue
        name = info.name or (info.callback.__name__ if info.callback else "")
        out = " ".join(run_pheno(name.replace("_", "-"), "--help").stdout.split())
        for t in tables:
            assert f"[{t}]" in out, (name, t)
        checked += 1
    assert checked >= 8
