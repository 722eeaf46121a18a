"""pheno extract-frames: cuts, sharpness, spread, encodings, bag formats, errors, real bags."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from phenocli.frames.extract import relative_sharpness, select_frames, sharpness
from phenocli.io.frames import read_frames
from phenocli.io.npz import read_npz
from phenocli.io.plan import PlanRecord, write_plan
from phenocli.io.truth import read_truth
from phenocli.ros.writer import BagWriter
from tests.conftest import run_pheno


def _pheno_bag(sample: Path) -> Path:
    bag = sample / "phenotyping.bag"
    if not bag.exists():
        pytest.skip("the sample has no phenotyping bag (regenerate with make sample-data)")
    return bag


@pytest.fixture(scope="module")
def orchard_frames(orchard: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("frames") / "plants"
    run_pheno("extract-frames", _pheno_bag(orchard), "-o", out, "--instances", orchard / "truth" / "truth.json",
              "--max-frames", "60", "-q", check=True)
    return out


def test_cut_by_instances_rejects_blurred_frames(orchard: Path, orchard_frames: Path) -> None:
    truth = read_truth(orchard)
    z = read_npz(truth.root / "camera_poses.npz")
    blurred = set(z["stamps_ns"][z["blurred"]].tolist())
    chosen = truth.meta["phenotyping"]["plants"]
    dirs = {d.name for d in orchard_frames.iterdir() if d.is_dir()}
    assert {f"plant_{p:04d}" for p in chosen} <= dirs
    for p in chosen:
        fs = read_frames(orchard_frames / f"plant_{p:04d}")
        assert fs.instance == p and 30 <= len(fs.frames) <= 60
        stamps = [f.stamp_ns for f in fs.frames]
        assert stamps == sorted(stamps)
        assert not blurred & set(stamps), "a motion-blurred frame was selected"
        # the window held blurred frames that the selection had to reject
        assert any(fs.window[0] <= b <= fs.window[1] for b in blurred)  # type: ignore[index]
        assert all(fs.image_path(f).is_file() for f in fs.frames)
        assert fs.bag_path() is not None and fs.bag_path().samefile(orchard / "phenotyping.bag")  # type: ignore[union-attr]
        img = cv2.imread(str(fs.image_path(fs.frames[0])))
        assert img is not None and img.shape == (240, 320, 3)


def test_cut_by_plan_and_by_window(orchard: Path, tmp_path: Path) -> None:
    bag = _pheno_bag(orchard)
    ph = read_truth(orchard).meta["phenotyping"]
    t0 = 1_700_003_600_000_000_000  # the bag's first message (the synth epoch)
    # a plan whose clock starts elsewhere (its own t[0]): only the time since t[0] counts
    t_plan0 = 5 * 10**18
    t, mode, inst = [t_plan0], ["transit"], [-1]
    for w in ph["windows"]:
        for s in (w["start_ns"], w["stop_ns"]):
            t.append(t_plan0 + s - t0)
            mode.append("sample")
            inst.append(w["instance"])
        t.append(t[-1] + 500_000_000)
        mode.append("transit")
        inst.append(-1)
    n = len(t)
    write_plan(tmp_path / "plan.json", PlanRecord(ph["plants"], [], np.array(t), np.zeros(n), np.zeros(n), np.zeros(n),
                                                 np.full(n, 0.5), mode, np.array(inst)))
    r = run_pheno("extract-frames", bag, "-o", tmp_path / "p", "--plan", tmp_path / "plan.json",
                  "--max-frames", "20", "-q")
    assert r.returncode == 0, r.stderr
    assert sorted(d.name for d in (tmp_path / "p").iterdir() if d.is_dir()) == [f"plant_{p:04d}" for p in
                                                                                  sorted(ph["plants"])]
    for w in ph["windows"]:
        fs = read_frames(tmp_path / "p" / f"plant_{w['instance']:04d}")
        assert len(fs.frames) == 20
        assert all(w["start_ns"] <= f.stamp_ns <= w["stop_ns"] for f in fs.frames)
    # a plan whose times are seconds (what the old readers took) is refused, not cut past the bag's end
    data = json.loads((tmp_path / "plan.json").read_text())
    data["trajectory"]["t"] = [(v - t_plan0) * 1e-9 for v in data["trajectory"]["t"]]
    (tmp_path / "plan_s.json").write_text(json.dumps(data))
    r = run_pheno("extract-frames", bag, "-o", tmp_path / "s", "--plan", tmp_path / "plan_s.json")
    assert r.returncode == 2 and "integer nanoseconds" in r.stderr and not (tmp_path / "s").exists()
    r = run_pheno("extract-frames", bag, "-o", tmp_path / "w", "--start", "2", "--stop", "4", "-q")
    assert r.returncode == 0, r.stderr
    fs = read_frames(tmp_path / "w" / "all")
    assert 10 <= len(fs.frames) <= 21 and all(t0 + 2e9 <= f.stamp_ns <= t0 + 4e9 for f in fs.frames)


def test_sharpness_and_spread() -> None:
    rng = np.random.default_rng(0)
    img = (rng.random((120, 160)) * 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (3, 3), 0)
    blurred = cv2.blur(img, (9, 1))
    assert sharpness(blurred) < 0.5 * sharpness(img)
    vals = np.array([10.0] * 20)
    vals[7] = 3.0
    rel = relative_sharpness(vals, 5)
    assert rel[7] < 0.5 and np.all(np.delete(rel, 7) >= 0.9)
    motion = np.concatenate([np.linspace(0, 1, 10), np.full(10, 1.0) + np.linspace(0, 0.01, 10)])
    chosen = select_frames(vals, rel, motion, 4, 0.7)
    assert 7 not in chosen and len(chosen) <= 4
    # spread by motion: the robot paused for the last ten frames, so most picks fall before
    assert sum(c < 10 for c in chosen) >= 3


def _image_bag(path: Path, fmt: str) -> None:
    """Frames in every encoding extract-frames reads: rgb8, bgr8, mono8, mono16, PNG, JPEG."""
    red = np.zeros((24, 32, 3), np.uint8)
    red[..., 0] = 200  # red in RGB order
    with BagWriter(path, fmt) as bw:  # type: ignore[arg-type]
        t = 1_000_000_000
        bw.write("/rgb", "sensor_msgs/msg/Image", bw.image(t, "cam", red, "rgb8"), t)
        bw.write("/bgr", "sensor_msgs/msg/Image", bw.image(t, "cam", red[..., ::-1], "bgr8"), t)
        bw.write("/mono", "sensor_msgs/msg/Image", bw.image(t, "cam", red[..., 0], "mono8"), t)
        m16 = red[..., 0].astype(np.uint16) * 256
        bw.write("/mono16", "sensor_msgs/msg/Image", bw.image(t, "cam", m16, "mono16"), t)
        _, png = cv2.imencode(".png", red[..., ::-1])
        bw.write("/png", "sensor_msgs/msg/CompressedImage", bw.compressed_image(t, "cam", png.tobytes(), "png"), t)
        _, jpg = cv2.imencode(".jpg", red[..., ::-1])
        bw.write("/jpg", "sensor_msgs/msg/CompressedImage", bw.compressed_image(t, "cam", jpg.tobytes()), t)


@pytest.mark.parametrize("fmt", ["rosbag1", "mcap", "sqlite3"])
def test_encodings_and_formats(tmp_path: Path, fmt: str) -> None:
    bag = tmp_path / ("b.bag" if fmt == "rosbag1" else "b")
    _image_bag(bag, fmt)
    expect = {"/rgb": (0, 0, 200), "/bgr": (0, 0, 200), "/mono": (200, 200, 200), "/mono16": (255, 255, 255),
              "/png": (0, 0, 200), "/jpg": (0, 0, 200)}
    for topic, bgr in expect.items():
        out = tmp_path / topic.strip("/")
        r = run_pheno("extract-frames", bag, "-o", out, "--topic", topic, "-q")
        assert r.returncode == 0, r.stderr
        fs = read_frames(out / "all")
        img = cv2.imread(str(fs.image_path(fs.frames[0])))
        assert img.shape == (24, 32, 3)
        assert np.abs(img.reshape(-1, 3).mean(0) - np.array(bgr)).max() < 8, (topic, img.reshape(-1, 3).mean(0))


def test_errors_list_topics_and_leave_nothing(tmp_path: Path, orchard: Path) -> None:
    bag = tmp_path / "b.bag"
    _image_bag(bag, "rosbag1")
    r = run_pheno("extract-frames", bag, "-o", tmp_path / "o")
    assert r.returncode == 2 and "several image topics" in r.stderr and "/mono16" in r.stderr
    r = run_pheno("extract-frames", bag, "-o", tmp_path / "o", "--topic", "/nope")
    assert r.returncode == 2 and "no topic '/nope'" in r.stderr and "/rgb" in r.stderr
    r = run_pheno("extract-frames", orchard / "survey.bag", "-o", tmp_path / "o")
    assert r.returncode == 2 and "no image topic" in r.stderr and "/lidar/points" in r.stderr
    r = run_pheno("extract-frames", bag, "-o", tmp_path / "o", "--topic", "/rgb", "--instances",
                  orchard / "truth" / "truth.json")
    assert r.returncode == 2 and "camera poses" in r.stderr
    assert not (tmp_path / "o").exists()
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    # a failed run leaves the previous output intact
    run_pheno("extract-frames", bag, "-o", tmp_path / "o", "--topic", "/rgb", "-q", check=True)
    r = run_pheno("extract-frames", bag, "-o", tmp_path / "o", "--topic", "/rgb", "--start", "5", "--stop", "1")
    assert r.returncode == 2 and read_frames(tmp_path / "o" / "all").frames
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.")]


@pytest.mark.shared
def test_real_bags(shared_data: Path, tmp_path: Path) -> None:
    bags = shared_data / "bags"
    r = run_pheno("extract-frames", bags / "kapture" / "trimmed_locoffice.bag", "-o", tmp_path / "k")
    assert r.returncode == 2 and "/camera/fisheye1/image_raw" in r.stderr and "/camera/fisheye2/image_raw" in r.stderr
    r = run_pheno("extract-frames", bags / "kapture" / "trimmed_locoffice.bag", "-o", tmp_path / "k",
                  "--topic", "/camera/fisheye1/image_raw", "-q")
    assert r.returncode == 0, r.stderr
    fs = read_frames(tmp_path / "k" / "all")
    assert len(fs.frames) == 3 and fs.camera_frame == "camera_fisheye1_optical_frame"
    assert cv2.imread(str(fs.image_path(fs.frames[0]))).shape == (800, 848, 3)
    # a ROS2 folder named *.bag, with zero stamps: record times are used
    r = run_pheno("extract-frames", bags / "ros2bag_tools" / "images.bag", "-o", tmp_path / "r2", "-q")
    assert r.returncode == 0, r.stderr
    assert len(read_frames(tmp_path / "r2" / "all").frames) == 3
    for bag, what in ((bags / "rosbag.js" / "no-messages.bag", "no messages"),
                      (bags / "evo" / "nav2_turtlebot.mcap", "no image topic")):
        r = run_pheno("extract-frames", bag, "-o", tmp_path / "x")
        assert r.returncode == 2 and what in r.stderr, r.stderr
    assert "/tf_static" in r.stderr and not (tmp_path / "x").exists()
