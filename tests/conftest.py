"""Shared fixtures: the sample farm (regenerated when absent), tiny bags, the real data folder."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data"
SHARED_DATA = ROOT.parent / "shared" / "data"


def run_pheno(*args: str | Path, check: bool = False,
              subprocess_: bool = False) -> subprocess.CompletedProcess[str]:
    """Run the CLI as a user would: in-process through ``phenocli.cli.main.main`` (the same
    argument parsing, error lines and exit codes, without a Python start-up per call), or in a
    subprocess with ``subprocess_=True`` (or ``PHENO_TEST_SUBPROCESS=1``) for the end-to-end
    smoke tests that must see the real process."""
    argv = [str(a) for a in args]
    if subprocess_ or os.environ.get("PHENO_TEST_SUBPROCESS") == "1":
        proc = subprocess.run([sys.executable, "-m", "phenocli.cli.main", *argv],
                              capture_output=True, text=True, cwd=ROOT)
    else:
        from phenocli.cli.main import main

        out, err = io.StringIO(), io.StringIO()
        cwd = Path.cwd()
        os.chdir(ROOT)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                rc = main(argv)
        finally:
            os.chdir(cwd)
            # back to a library logger: no handler of the CLI's, records reach the root (caplog)
            lib = logging.getLogger("phenocli")
            lib.handlers.clear()
            lib.propagate = True
            lib.setLevel(logging.NOTSET)  # -q set ERROR: later tests' caplog would see nothing
        proc = subprocess.CompletedProcess([sys.executable, "-m", "phenocli.cli.main", *argv], rc,
                                           out.getvalue(), err.getvalue())
    if check and proc.returncode != 0:
        raise AssertionError(f"pheno {' '.join(argv)} failed:\n{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent (a user's clone has none)")
    return SHARED_DATA


def _sample(scene: str, tmp_factory: pytest.TempPathFactory) -> Path:
    d = SAMPLE / scene
    if (d / "survey.bag").is_file() and (d / "truth" / "truth.json").is_file():
        return d
    out = tmp_factory.mktemp(f"sample-{scene}")
    run_pheno("synth", out, "--config", ROOT / "recipes" / f"sample-{scene}.toml", "-q", check=True)
    return out


@pytest.fixture(scope="session")
def orchard(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Folder with survey.bag and truth/ of the sample orchard."""
    return _sample("orchard", tmp_path_factory)


@pytest.fixture(scope="session")
def greenhouse(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _sample("greenhouse", tmp_path_factory)


@pytest.fixture(scope="session")
def orchard_map(orchard: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("orchard-map") / "map.ply"
    run_pheno("map", orchard / "survey.bag", "-o", out, "-q", check=True)
    return out


@pytest.fixture(scope="session")
def greenhouse_map(greenhouse: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("greenhouse-map") / "map.ply"
    run_pheno("map", greenhouse / "survey.bag", "-o", out, "-q", check=True)
    return out


@pytest.fixture()
def copy_of(tmp_path: Path):  # type: ignore[no-untyped-def]
    def _copy(src: Path) -> Path:
        dst = tmp_path / src.name
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copy(src, dst)
        return dst

    return _copy


@pytest.fixture()
def caplog(caplog: pytest.LogCaptureFixture):  # type: ignore[no-untyped-def]
    """pytest's caplog, also when the CLI ran in this process before (phenocli's logger then
    stops propagating to the root logger that caplog listens on)."""
    import logging

    log = logging.getLogger("phenocli")
    log.addHandler(caplog.handler)
    try:
        yield caplog
    finally:
        log.removeHandler(caplog.handler)
