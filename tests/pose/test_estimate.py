"""pheno pose and pheno eval pose: odometry poses, SfM fallback, refinement, real bags."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from phenocli.io.transforms import read_transforms
from phenocli.io.truth import read_truth
from tests.conftest import ROOT, run_pheno


@pytest.fixture(scope="module")
def plant(orchard: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One sample plant's frames (60 at most), cut by the truth's sampling window."""
    bag = orchard / "phenotyping.bag"
    if not bag.exists():
        pytest.skip("the sample has no phenotyping bag (regenerate with make sample-data)")
    out = tmp_path_factory.mktemp("pose") / "plants"
    run_pheno("extract-frames", bag, "-o", out, "--instances", orchard / "truth" / "truth.json", "--max-frames",
              "60", "-q", check=True)
    pid = read_truth(orchard).meta["phenotyping"]["plants"][0]
    return out / f"plant_{pid:04d}"


def _eval(tf: Path, truth: Path, tmp: Path) -> dict:  # type: ignore[type-arg]
    m = tmp / "m.json"
    run_pheno("eval", "pose", tf, "--truth", truth, "-o", m, "-q", check=True)
    return json.loads(m.read_text())  # type: ignore[no-any-return]


def test_odometry_poses_match_truth(plant: Path, orchard: Path, tmp_path: Path) -> None:
    r = run_pheno("pose", plant, "-q")
    assert r.returncode == 0, r.stderr
    tf = plant / "transforms.json"
    raw = json.loads(tf.read_text())
    # nerfstudio's fields and conventions
    assert raw["camera_model"] == "OPENCV" and raw["pose_source"] == "odometry"
    for k in ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2"):
        assert k in raw
    assert (raw["w"], raw["h"], raw["cx"], raw["cy"]) == (320, 240, 160.0, 120.0)
    fr = raw["frames"][0]
    assert fr["file_path"].startswith("images/") and np.asarray(fr["transform_matrix"]).shape == (4, 4)
    t = read_transforms(tf)
    assert len(t.frames) == len(raw["frames"]) >= 30
    # OpenGL camera: looking down -z, y up; the plant is in front of every camera
    truth = read_truth(orchard)
    c = np.array(truth.plants.by_id()[int(raw["instance"])].center) + np.array([0.0, 0.0, 0.8])
    for f in t.frames:
        M = f.transform_matrix
        look = -M[:3, 2]
        d = c - M[:3, 3]
        assert look @ d / np.linalg.norm(d) > 0.5
        assert M[2, 1] > 0.7  # camera up roughly world up (z up)
    m = _eval(tf, orchard, tmp_path)
    assert m["frames_matched"] == len(t.frames)
    assert m["rotation_error_deg"]["max"] <= 0.1, m["rotation_error_deg"]
    assert m["translation_error_m"]["max"] <= 0.005, m["translation_error_m"]
    assert m["blurred_frames_used"] == 0


def test_sfm_fallback_without_odometry(plant: Path, orchard: Path, tmp_path: Path) -> None:
    out = tmp_path / "transforms.json"
    r = run_pheno("pose", plant, "--method", "colmap", "--no-align", "-o", out, "-q")
    assert r.returncode == 0, r.stderr
    raw = json.loads(out.read_text())
    assert raw["pose_source"] == "colmap" and (tmp_path / raw["ply_file_path"]).is_file()
    n_in = len(json.loads((plant / "frames.json").read_text())["frames"])
    assert len(raw["frames"]) >= 0.95 * n_in
    assert raw["frames"][0]["file_path"].endswith(".jpg") and (tmp_path / raw["frames"][0]["file_path"]).is_file()
    m = _eval(out, orchard, tmp_path)
    assert m["ate_relative"] <= 0.01, (m["ate_m"], m["path_extent_m"])


def test_sfm_fallback_greenhouse(greenhouse: Path, tmp_path: Path) -> None:
    """The greenhouse plant seen close up (crowns fill the frame, plain floor, posts in front):
    the SfM fallback still registers the whole sequence (about 25 s on two cores)."""
    bag = greenhouse / "phenotyping.bag"
    if not bag.exists():
        pytest.skip("the sample has no phenotyping bag (regenerate with make sample-data)")
    plants = tmp_path / "plants"
    run_pheno("extract-frames", bag, "-o", plants, "--instances", greenhouse / "truth" / "truth.json",
              "--max-frames", "60", "--config", ROOT / "recipes" / "greenhouse.toml", "-q", check=True)
    pid = read_truth(greenhouse).meta["phenotyping"]["plants"][0]
    plant = plants / f"plant_{pid:04d}"
    out = tmp_path / "transforms.json"
    r = run_pheno("pose", plant, "--method", "colmap", "--no-align", "-o", out, "-q")
    assert r.returncode == 0, r.stderr
    n_in = len(json.loads((plant / "frames.json").read_text())["frames"])
    assert len(json.loads(out.read_text())["frames"]) >= 0.95 * n_in
    m = _eval(out, greenhouse, tmp_path)
    assert m["ate_relative"] <= 0.01, (m["ate_m"], m["path_extent_m"])


def test_sift_threshold_follows_image_size() -> None:
    from phenocli.pose.sfm import SIFT_PEAK_THRESHOLD_1MP, sift_peak_threshold

    assert sift_peak_threshold(1920, 1080) == pytest.approx(SIFT_PEAK_THRESHOLD_1MP)
    assert sift_peak_threshold(320, 240) == pytest.approx(SIFT_PEAK_THRESHOLD_1MP / 3)
    assert SIFT_PEAK_THRESHOLD_1MP / 3 < sift_peak_threshold(640, 480) < SIFT_PEAK_THRESHOLD_1MP


def test_sfm_aligned_to_odometry_and_refine(plant: Path, orchard: Path, tmp_path: Path) -> None:
    small = tmp_path / "p"
    shutil.copytree(plant, small)
    fj = json.loads((small / "frames.json").read_text())
    fj["frames"] = fj["frames"][::3]  # 20 frames keep the test fast
    fj["bag"] = str((plant / fj["bag"]).resolve()) if not Path(fj["bag"]).is_absolute() else fj["bag"]
    (small / "frames.json").write_text(json.dumps(fj))
    out = tmp_path / "aligned.json"
    run_pheno("pose", small, "--method", "colmap", "-o", out, "-q", check=True)
    m = _eval(out, orchard, tmp_path)
    assert m["translation_error_m"]["median"] < 0.05 and abs(m["aligned"]["scale"] - 1) < 0.05
    out = tmp_path / "refined.json"
    r = run_pheno("pose", small, "--refine", "-o", out, "-q")
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["pose_source"] == "odometry+colmap"
    m = _eval(out, orchard, tmp_path)
    # the sample odometry is exact, so refinement can only stay close to it
    assert m["rotation_error_deg"]["max"] < 1.0 and m["translation_error_m"]["max"] < 0.03


def test_plain_image_folder(plant: Path, tmp_path: Path) -> None:
    d = tmp_path / "imgs"
    d.mkdir()
    for p in sorted((plant / "images").glob("*.jpg"))[:24:2]:
        shutil.copy(p, d / p.name)
    r = run_pheno("pose", d, "-q")
    assert r.returncode == 0, r.stderr
    t = read_transforms(d / "transforms.json")
    assert t.pose_source == "colmap" and len(t.frames) >= 10 and t.intrinsics is not None


def test_pose_errors(tmp_path: Path, orchard: Path) -> None:
    r = run_pheno("pose", tmp_path / "none")
    assert r.returncode == 2 and "no such folder" in r.stderr
    (tmp_path / "empty").mkdir()
    r = run_pheno("pose", tmp_path / "empty")
    assert r.returncode == 2 and "no frames.json and no images" in r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"frames": [{"file_path": "a.jpg", "transform_matrix": np.eye(4).tolist()}],
                               "fl_x": 100, "w": 10, "h": 10}))
    (tmp_path / "a.jpg").write_bytes(b"")
    r = run_pheno("eval", "pose", bad, "--truth", orchard)
    assert r.returncode == 2 and "stamp_ns" in r.stderr


@pytest.mark.shared
def test_real_bags(shared_data: Path, tmp_path: Path) -> None:
    from phenocli.pose.tfposes import camera_poses, load_tf
    from phenocli.ros.bag import open_bag

    bags = shared_data / "bags"
    # nav2 turtlebot: odom -> base_link, then tf_static down to the OAK-D's optical frame
    with open_bag(bags / "evo" / "nav2_turtlebot.mcap") as (reader, info):
        buf, _src = load_tf(reader, info)
    span = buf.timed(buf.timed_children()[0])[1].span_ns
    stamps = np.linspace(span[0], span[1], 5).astype(np.int64)
    cp = camera_poses(buf, "oakd_rgb_camera_optical_frame", stamps, "odometry", map_frame="odom")
    T_base = buf.lookup(cp.map_frame, "base_link", stamps)
    assert cp.alias is None and cp.valid.all()
    assert np.all(np.einsum("ni,ni->n", cp.T_map_cam[:, :3, 2], T_base[:, :3, 0]) > 0.95)  # looks forward
    assert np.all(np.einsum("ni,ni->n", cp.T_map_cam[:, :3, 1], T_base[:, :3, 2]) < -0.95)  # y down
    # kapture T265: mono8 fisheye Image, Odometry of the pose frame, no CameraInfo: --intrinsics
    k = tmp_path / "k"
    run_pheno("extract-frames", bags / "kapture" / "trimmed_locoffice.bag", "-o", k, "--topic",
              "/camera/fisheye1/image_raw", "-q", check=True)
    r = run_pheno("pose", k / "all")
    assert r.returncode == 2 and "--intrinsics" in r.stderr
    r = run_pheno("pose", k / "all", "--intrinsics", "285.7,286.1,416.4,403.5,-0.0077,0.0431,-0.0407,0.0076",
                  "--fisheye")
    assert r.returncode == 0, r.stderr
    assert "not in the transform tree" in r.stderr
    t = json.loads((k / "all" / "transforms.json").read_text())
    assert t["camera_model"] == "OPENCV_FISHEYE" and len(t["frames"]) == 3 and t["k3"] == pytest.approx(-0.0407)
    assert t["frame"] == "camera_odom_frame" and t["cx"] == pytest.approx(416.9)
