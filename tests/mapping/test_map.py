"""``pheno map`` against the truth surfaces, and on real bags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from phenocli.io.pointcloud import read_cloud
from phenocli.io.truth import load_scene_meshes, read_truth
from tests.conftest import run_pheno


def _distance_to_truth(cloud_xyz: np.ndarray, truth_dir: Path) -> np.ndarray:
    import open3d as o3d

    t = read_truth(truth_dir)
    v, f = load_scene_meshes(t)
    origin = v.min(axis=0)  # float32 raycasting: work near the origin
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor((v - origin).astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return rc.compute_distance(o3d.core.Tensor((cloud_xyz - origin).astype(np.float32))).numpy()


@pytest.mark.parametrize("scene", ["orchard", "greenhouse"])
def test_sample_map_lies_on_the_truth_surfaces(scene: str, request: pytest.FixtureRequest) -> None:
    folder = request.getfixturevalue(scene)
    cloud = read_cloud(request.getfixturevalue(f"{scene}_map"))
    d = _distance_to_truth(cloud.xyz, folder / "truth")
    assert np.median(d) <= 0.02, np.median(d)
    assert np.percentile(d, 95) <= 0.06
    assert cloud.intensity is not None and cloud.intensity.max() > 0
    assert len(cloud) > 30_000


def test_map_settings_and_report_written(orchard_map: Path) -> None:
    import json

    rep = json.loads(orchard_map.with_name("map.settings.json").read_text())["report"]
    assert rep["scans_used"] == rep["scans_read"] > 0 and rep["pose_source"].startswith("odometry")


def test_drift_moves_the_map_off_the_truth(tmp_path: Path) -> None:
    args = ["--rows", "2", "--plants-per-row", "4", "--lidar-columns", "90", "--lidar-rate", "2",
            "--no-phenotyping", "-q"]
    run_pheno("synth", tmp_path / "d", "--drift", "0.02", *args, check=True)
    run_pheno("map", tmp_path / "d" / "survey.bag", "-o", tmp_path / "d.ply", "-q", check=True)
    d = _distance_to_truth(read_cloud(tmp_path / "d.ply").xyz, tmp_path / "d" / "truth")
    assert np.percentile(d, 90) > 0.05


def test_real_luminar_bag_becomes_a_map(shared_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "embag.ply"
    proc = run_pheno("map", shared_data / "bags/embag/test.bag", "-o", out)
    assert proc.returncode == 0, proc.stderr
    cloud = read_cloud(out)
    assert len(cloud) > 50_000 and np.isfinite(cloud.xyz).all()
    assert cloud.intensity is not None
    assert "different clocks" in proc.stderr  # its odometry runs on sim time


@pytest.mark.parametrize(("bag", "needle"), [
    ("rosbag.js/no-messages.bag", "no messages"),
    ("ros2bag_tools/images.bag", "no PointCloud2 topic"),
    ("evo/nav2_turtlebot.mcap", "/odom (nav_msgs/msg/Odometry"),
    ("rosbag.js/example-lz4.bag", "no PointCloud2 topic"),
])
def test_real_bags_without_clouds_are_clear_errors(shared_data: Path, tmp_path: Path, bag: str, needle: str) -> None:
    proc = run_pheno("map", shared_data / "bags" / bag, "-o", tmp_path / "m.ply")
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and needle in proc.stderr, proc.stderr
    assert not (tmp_path / "m.ply").exists()
