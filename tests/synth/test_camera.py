"""The camera in the synthetic farm: rendering, the phenotyping bag, its truth, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from phenocli.io.truth import read_truth
from phenocli.ros.bag import iter_messages, open_bag
from tests.conftest import run_pheno

TINY = ["--rows", "2", "--plants-per-row", "4", "--missing", "1", "--lidar-columns", "64", "--lidar-rate", "2",
        "--speed", "2", "--camera-size", "48x32", "--camera-rate", "2", "--sample-speed", "1.0", "-q"]


def test_renderer_texture_shading_blur() -> None:
    from phenocli.frames.extract import sharpness
    from phenocli.synth.camera import CameraModel, CameraRenderer
    from phenocli.synth.scene import SceneParams, build_scene

    scene = build_scene(SceneParams.defaults("orchard"), 3)
    r = CameraRenderer(scene)
    cam = CameraModel(width=160, height=120)
    pt = scene.plants[0]
    u, v = pt.stem_uv
    T = np.eye(4)  # optical frame looking +v at the plant from the aisle, level
    T[:3, 0], T[:3, 1], T[:3, 2] = [1, 0, 0], [0, 0, -1], [0, 1, 0]
    T[:3, 3] = [u, v - 1.8, pt.ground_z + 1.1]
    img = r.render(T, cam)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    top, mid = img[:5].reshape(-1, 3).mean(0), img[50:70, 70:90].reshape(-1, 3).mean(0)
    assert top[2] > top[0] + 20  # sky: blue above
    assert mid[1] > mid[0] and mid[1] > mid[2]  # the crown: green in the middle
    assert img[50:70, 70:90].std() > 5  # textured, not flat
    blurred = r.render(T, cam, r.shake_for(cam, np.random.default_rng(0)))
    assert sharpness(blurred.mean(2)) < 0.6 * sharpness(img.mean(2))


def test_phenotyping_bag_of_the_sample(orchard: Path) -> None:
    bag = orchard / "phenotyping.bag"
    if not bag.exists():
        pytest.skip("the sample has no phenotyping bag (regenerate with make sample-data)")
    truth = read_truth(orchard)
    ph = truth.meta["phenotyping"]
    assert len(ph["plants"]) >= 2 and len(ph["windows"]) == len(ph["plants"]) and ph["n_blurred"] > 0
    assert bag.stat().st_size < 8e6  # a few MB
    with open_bag(bag) as (reader, info):
        assert info.topics["/camera/image_raw/compressed"] == "sensor_msgs/msg/CompressedImage"
        n = info.counts["/camera/image_raw/compressed"]
        assert n == info.counts["/camera/camera_info"] == ph["n_images"]
        stamps = []
        for _t, _r, msg in iter_messages(reader, ["/camera/image_raw/compressed"], bag):
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            assert msg.format == "jpeg" and bytes(msg.data[:2]) == b"\xff\xd8"
        rate = 1e9 / np.median(np.diff(stamps))
        assert 9.5 < rate < 10.5
        for _t, _r, msg in iter_messages(reader, ["/camera/camera_info"], bag):
            K = np.asarray(msg.K).reshape(3, 3)
            assert (msg.width, msg.height) == (320, 240) and K[0, 2] == pytest.approx(159.5)
            break
        for _t, _r, msg in iter_messages(reader, ["/tf_static"], bag):
            edges = {(t.header.frame_id, t.child_frame_id): t.transform.rotation for t in msg.transforms}
        q = edges[("camera_link", "camera_optical_frame")]
        qv = np.array([q.x, q.y, q.z, q.w])
        assert np.allclose(qv * np.sign(qv[3]), [-0.5, 0.5, -0.5, 0.5])  # REP-103 optical rotation (q ~ -q)
        assert ("base_link", "camera_link") in edges


def test_survey_unchanged_by_the_camera_and_deterministic(tmp_path: Path) -> None:
    run_pheno("synth", tmp_path / "a", "--seed", "5", *TINY, check=True)
    run_pheno("synth", tmp_path / "b", "--seed", "5", *TINY, check=True)
    run_pheno("synth", tmp_path / "c", "--seed", "5", *TINY, "--no-phenotyping", check=True)
    a, b, c = (tmp_path / n for n in "abc")
    for f in ("survey.bag", "phenotyping.bag", "truth/truth.json", "truth/camera_poses.npz"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    for f in ("survey.bag", "truth/terrain.ply", "truth/survey_trajectory.npz"):
        assert (a / f).read_bytes() == (c / f).read_bytes(), f
    ta, tc = json.loads((a / "truth/truth.json").read_text()), json.loads((c / "truth/truth.json").read_text())
    assert "phenotyping" in ta and "phenotyping" not in tc
    ta.pop("phenotyping")
    assert ta == tc
    assert not (c / "phenotyping.bag").exists()


def test_drive_follows_a_plan(tmp_path: Path) -> None:
    run_pheno("synth", tmp_path / "f", "--seed", "5", *TINY, "--no-phenotyping", check=True)
    truth = read_truth(tmp_path / "f")
    row = truth.rows[0]
    a, b = np.array(row["start"]), np.array(row["end"])
    off = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a) * -1.5  # the aisle on the right
    t = np.linspace(0, 10, 21)
    xy = a + off + (b - a) * (t / 10)[:, None]
    yaw = np.full(len(t), np.arctan2(*(b - a)[::-1]))
    inst = [-1] * 5 + [row["plants"][1]] * 11 + [-1] * 5
    mode = ["sample" if i >= 0 else "transit" for i in inst]
    # written by the plan module's own writer, as pheno plan writes it (t in integer nanoseconds)
    from phenocli.io.plan import PlanRecord, write_plan

    write_plan(tmp_path / "plan.json", PlanRecord(
        targets=[row["plants"][1]], global_path=[], t_ns=(t * 1e9).round().astype(np.int64), x=xy[:, 0],
        y=xy[:, 1], yaw=yaw, v=np.full(len(t), 0.5), mode=mode, instance=np.array(inst, np.int64)))
    run_pheno("synth", tmp_path / "g", "--seed", "5", *TINY, "--plan", tmp_path / "plan.json", check=True)
    ph = read_truth(tmp_path / "g").meta["phenotyping"]
    assert ph["route"] == "plan" and ph["plants"] == [row["plants"][1]]
    (w,) = ph["windows"]
    assert w["instance"] == row["plants"][1] and abs((w["stop_ns"] - w["start_ns"]) * 1e-9 - 5.0) < 0.6
    from phenocli.io.npz import read_npz

    z = read_npz(tmp_path / "g" / "truth" / "camera_poses.npz")
    base = z["T_map_base"][:, :2, 3]
    assert np.abs(base[0] - xy[0]).max() < 0.05 and np.abs(base[-1] - xy[-1]).max() < 0.1
