"""Bags cut short: read as far as the format allows, with a warning naming the last time recorded."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest

from phenocli.errors import InputError
from phenocli.io.pointcloud import read_cloud
from phenocli.ros.bag import mcap_whole_records_end, open_bag
from tests.conftest import run_pheno


def _to_mcap(bag: Path, out: Path) -> Path:
    """The sample's ROS1 bag as a ROS2 mcap bag, by rosbags' own converter."""
    from rosbags.convert import convert
    from rosbags.typesys import Stores, get_typestore

    convert([bag], out, "mcap", 9, None, "file", get_typestore(Stores.ROS1_NOETIC), None, [], [], [], [])
    return out


@pytest.fixture(scope="module")
def survey_mcap(orchard: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _to_mcap(orchard / "survey.bag", tmp_path_factory.mktemp("mcap") / "survey")


def _cut(src: Path, dst: Path, fraction: float) -> Path:
    data = src.read_bytes()
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst


def test_cut_mcap_is_read_up_to_its_last_whole_record(survey_mcap: Path, tmp_path: Path) -> None:
    (storage,) = survey_mcap.glob("*.mcap")
    assert mcap_whole_records_end(storage) is None  # a closed file: nothing to recover
    with open_bag(survey_mcap) as (reader, _):
        full_n = sum(c.msgcount for c in reader.connections)
        start, full_end = reader.start_time, reader.end_time
    cuts = {"folder": tmp_path / "with_meta", "no-metadata": tmp_path / "no_meta", "file": tmp_path / "alone"}
    _cut(storage, cuts["folder"] / storage.name, 0.5)
    shutil.copy(survey_mcap / "metadata.yaml", cuts["folder"])
    _cut(storage, cuts["no-metadata"] / storage.name, 0.5)
    cuts["file"] = _cut(storage, tmp_path / "alone" / "cut.mcap", 0.5)
    full = run_pheno("map", survey_mcap, "-o", tmp_path / "full.ply", "-q")
    assert full.returncode == 0, full.stderr
    n_full = len(read_cloud(tmp_path / "full.ply").xyz)
    for what, bag in cuts.items():
        with open_bag(bag) as (reader, _):
            n = sum(c.msgcount for c in reader.connections)
            assert 0.3 * full_n < n < 0.7 * full_n, what  # about half the messages, and every one readable
            assert sum(1 for _ in reader.messages()) == n
            assert start <= reader.end_time < full_end
        r = run_pheno("map", bag, "-o", tmp_path / f"{what}.ply")
        assert r.returncode == 0, (what, r.stderr)
        m = re.search(r"cut short.*using the (\d+) messages recorded, up to ([\d.]+) s after its start", r.stderr)
        assert m, (what, r.stderr)
        assert int(m.group(1)) == n and 0 < float(m.group(2)) < (full_end - start) / 1e9
        assert 0.2 * n_full < len(read_cloud(tmp_path / f"{what}.ply").xyz) < n_full


def test_cut_sqlite3_without_metadata_is_read_and_a_cut_page_is_refused(orchard: Path, tmp_path: Path) -> None:
    from rosbags.convert import convert
    from rosbags.typesys import Stores, get_typestore

    bag = tmp_path / "s"
    convert([orchard / "survey.bag"], bag, "sqlite3", 9, None, "file", get_typestore(Stores.ROS1_NOETIC),
            None, [], [], [], [])
    (bag / "metadata.yaml").unlink()  # the recorder never closed
    r = run_pheno("map", bag, "-o", tmp_path / "m.ply")
    assert r.returncode == 0 and "no metadata.yaml" in r.stderr, r.stderr
    (db,) = bag.glob("*.db3")
    cut = _cut(db, tmp_path / "cut" / db.name, 0.5)
    with pytest.raises(InputError, match="cannot be opened"), open_bag(cut.parent):
        pass


def test_cut_ros1_bag_is_refused_with_the_repair(orchard: Path, tmp_path: Path) -> None:
    bag = _cut(orchard / "survey.bag", tmp_path / "cut.bag", 0.5)
    r = run_pheno("map", bag, "-o", tmp_path / "m.ply")
    assert r.returncode == 2
    assert f"rosbag reindex {bag}" in r.stderr and r.stderr.startswith(f"error: {bag}")
    assert not (tmp_path / "m.ply").exists()


def test_cut_phenotyping_mcap_gives_frames(orchard: Path, tmp_path: Path) -> None:
    bag = orchard / "phenotyping.bag"
    if not bag.exists():
        pytest.skip("the sample has no phenotyping bag")
    (storage,) = _to_mcap(bag, tmp_path / "p").glob("*.mcap")
    cut = _cut(storage, tmp_path / "cut" / "p.mcap", 0.6)
    r = run_pheno("extract-frames", cut, "-o", tmp_path / "frames", "--start", "0", "--stop", "2")
    assert r.returncode == 0, r.stderr
    assert "cut short" in r.stderr
    assert any((tmp_path / "frames").rglob("*.jpg")) or any((tmp_path / "frames").rglob("*.png"))


@pytest.mark.parametrize("where", ["file-as-folder", "pseudo-fs"])
def test_unwritable_output_is_a_plain_error(orchard: Path, tmp_path: Path, where: str) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    out = blocker / "m.ply" if where == "file-as-folder" else Path("/proc/phenocli-test/m.ply")
    r = run_pheno("map", orchard / "survey.bag", "-o", out)
    assert r.returncode == 2
    assert r.stderr.startswith(f"error: {out}: cannot write the output") and "internal error" not in r.stderr
