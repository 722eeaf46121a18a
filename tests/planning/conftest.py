"""The sample scenes' graph and grid, made once per session for the planning tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import run_pheno


def scene_files(map_ply: Path, out: Path) -> Path:
    """detect -> graph -> traverse on a map, into ``out`` (instances.json, graph.json, traverse.npz)."""
    run_pheno("detect", map_ply, "-o", out / "instances.json", "-q", check=True)
    run_pheno("graph", out / "instances.json", "-o", out / "graph.json", "--clearance", "0.3", "-q", check=True)
    run_pheno("traverse", map_ply, "-o", out / "traverse.npz", "-q", check=True)
    return out


@pytest.fixture(scope="session")
def orchard_files(orchard_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return scene_files(orchard_map, tmp_path_factory.mktemp("orchard-plan"))


@pytest.fixture(scope="session")
def greenhouse_files(greenhouse_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return scene_files(greenhouse_map, tmp_path_factory.mktemp("greenhouse-plan"))
