"""pheno detect on the sample farms, against their ground truth; bad input; far-away maps;
clouds without ground; the parameters and the command line."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError
from phenocli.evaluation.detect import evaluate_detection
from phenocli.io.instances import read_instances
from phenocli.io.pointcloud import Cloud, read_cloud, write_cloud
from phenocli.io.truth import read_truth
from phenocli.perception.detect import DetectParams, detect, dominant_direction
from phenocli.perception.ground import CSFParams, csf_ground, ground_and_terrain
from tests.conftest import run_pheno


@pytest.fixture(scope="module")
def orchard_det(orchard_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("det-orchard") / "instances.json"
    run_pheno("detect", orchard_map, "-o", out, "--preview", out.with_suffix(".png"), "-q", check=True)
    return out


@pytest.fixture(scope="module")
def greenhouse_det(greenhouse_map: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("det-greenhouse") / "instances.json"
    run_pheno("detect", greenhouse_map, "-o", out, "-q", check=True)
    return out


@pytest.mark.parametrize("scene", ["orchard", "greenhouse"])
def test_detect_meets_targets(scene: str, request: pytest.FixtureRequest) -> None:
    det = read_instances(request.getfixturevalue(f"{scene}_det"))
    truth = read_truth(request.getfixturevalue(scene) / "truth")
    m = evaluate_detection(det, truth.plants)
    assert m["recall"] >= 0.97 and m["precision"] >= 0.97, m
    assert m["mean_position_error"] <= 0.05
    assert m["mean_box_size_error"] <= 0.05
    assert m["mean_height_error"] <= 0.05
    # box direction is the row direction (modulo π)
    d = np.remainder(det.instances[0].yaw - truth.plants.instances[0].yaw + np.pi / 2, np.pi) - np.pi / 2
    assert abs(d) < np.radians(3)


def test_detect_outputs(orchard_det: Path) -> None:
    data = json.loads(orchard_det.read_text())
    assert data["schema"] == "phenocli.instances/1"
    assert data["detector"] == "stems" and read_instances(orchard_det).detector == "stems"
    gj = json.loads(orchard_det.with_suffix(".geojson").read_text())
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == len(data["instances"])
    assert orchard_det.with_suffix(".png").stat().st_size > 10_000
    assert (orchard_det.parent / "instances.settings.json").is_file()
    for i in data["instances"]:
        assert 0 < i["score"] <= 1 and i["height"] > 1.0  # orchard trees are 1.6-2.7 m


def test_posts_and_grass_ignored(orchard_det: Path, orchard: Path) -> None:
    """No instance stands on a post; none is grass-low."""
    truth = read_truth(orchard / "truth")
    posts = np.asarray(truth.meta["posts"], dtype=float)
    c = read_instances(orchard_det).centers()[:, :2]
    d = np.linalg.norm(c[:, None] - posts[None], axis=2)
    assert d.min() > 0.3


def test_far_from_origin_and_rotated(orchard_map: Path, orchard: Path) -> None:
    """The same map shifted to UTM-sized coordinates and turned gives the same plants."""
    cloud = read_cloud(orchard_map)
    a = np.radians(40)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    off = np.array([512_345.678, 5_403_210.123, 312.5])
    xyz = cloud.xyz.copy()
    xyz[:, :2] = xyz[:, :2] @ R.T
    det = detect(xyz + off)
    truth = read_truth(orchard / "truth").plants
    for i in truth.instances:
        x, y = np.array(i.center[:2]) @ R.T
        i.center = (float(x + off[0]), float(y + off[1]), i.center[2] + off[2])
        i.yaw += a
    m = evaluate_detection(det.instances, truth)
    assert m["recall"] >= 0.97 and m["precision"] >= 0.97
    assert m["mean_position_error"] <= 0.05 and m["mean_ground_z_error"] <= 0.05


def test_ground_is_the_terrain(orchard_map: Path) -> None:
    xyz = read_cloud(orchard_map).xyz
    xyz = xyz - xyz.min(axis=0)
    ground, terrain = ground_and_terrain(xyz, CSFParams.for_slopes())
    h = terrain.above(xyz)
    assert np.median(np.abs(h[ground])) < 0.03
    # the large-cloud path (CSF on the lowest points) agrees with the full one
    g2, t2 = ground_and_terrain(xyz, CSFParams(max_points=10_000))
    assert np.mean(g2 == csf_ground(xyz)) > 0.97
    assert np.median(np.abs(t2.above(xyz[ground]))) < 0.03


def test_dominant_direction() -> None:
    u, v = np.meshgrid(np.arange(6) * 2.0, np.arange(3) * 3.0)
    a = 0.6
    xy = np.column_stack([u.ravel(), v.ravel()]) @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    assert abs(dominant_direction(xy) - a) < 1e-6


def test_bad_inputs(tmp_path: Path, orchard_map: Path) -> None:
    out = tmp_path / "instances.json"
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                     "property float y\nproperty float z\nend_header\n")
    nan = tmp_path / "nan.ply"
    xyz = np.random.default_rng(0).uniform(0, 5, (500, 3))
    xyz[7] = np.nan
    write_cloud(nan, Cloud(xyz))
    sky = tmp_path / "crowns.ply"  # the orchard with everything below 1 m cropped off
    xyz = read_cloud(orchard_map).xyz
    _, terrain = ground_and_terrain(xyz - xyz.min(axis=0))
    write_cloud(sky, Cloud(xyz[terrain.above(xyz - xyz.min(axis=0)) > 1.0]))
    bad_json = tmp_path / "x.json"
    bad_json.write_text('{"schema": "phenocli.instances/9", "instances": []}')
    for src, needle in ((empty, "empty"), (nan, "NaN"), (tmp_path / "missing.ply", "no such file")):
        proc = run_pheno("detect", src, "-o", out)
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("error: ") and needle in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
        assert not out.exists() and not out.with_suffix(".geojson").exists()
    assert list(tmp_path.glob(".*tmp*")) == []
    # crowns without their ground: a warning that says so, and what was found from there
    proc = run_pheno("detect", sky, "-o", out)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert "warning: no ground found" in proc.stderr and "lowest points" in proc.stderr, proc.stderr
    assert read_instances(out).meta["ground"] == "lowest"


def test_without_ground_never_a_traceback(caplog: pytest.LogCaptureFixture) -> None:
    """A cloud with no ground at all (a plantation's trunks and crowns, its ground points
    removed, far from z = 0), one that is only ground, and one of a few points: instances, or a
    warning that says what was seen."""
    rng = np.random.default_rng(0)
    xyz, stems = _forest(rng, bushes=False)
    z0 = 0.15 * xyz[:, 0] + 0.05 * xyz[:, 1]
    trees = xyz[xyz[:, 2] - z0 > 0.05] + np.array([0.0, 0.0, 100.0])
    caplog.set_level("WARNING")
    det = detect(trees, DetectParams(slope=True))
    c = det.instances.centers()[:, :2]
    assert len(c) == len(stems), det.stats  # the trunks' feet are the ground
    assert np.linalg.norm(c[:, None] - stems[None], axis=2).min(axis=0).max() < 0.1
    line = np.column_stack([np.zeros(50), np.zeros(50), np.linspace(100, 105, 50)])
    detect(line)  # one post: whatever it finds, it says so without a traceback
    flat = np.column_stack([rng.uniform(0, 20, (20_000, 2)), rng.normal(0, 0.01, 20_000)])
    caplog.clear()
    det = detect(flat + np.array([500_000.0, 4_000_000.0, 100.0]))
    assert det.instances.instances == [] and det.instances.meta["ground"] == "csf"
    assert "no instances found: 20000 points over 20.0 x 20.0 m" in caplog.text
    assert "Try:" in caplog.text and "mode stems" in caplog.text
    caplog.clear()
    det = detect(rng.uniform(0, 5, (40, 3)))
    assert det.instances.instances or "no instances found" in caplog.text


def test_ground_removed_orchard(orchard_map: Path, orchard: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The orchard with its ground removed and z the height above it (z from 0, as a
    ground-removed or height-normalised scan): used as it is, with the same plants."""
    xyz = read_cloud(orchard_map).xyz
    _, terrain = ground_and_terrain(xyz - xyz.min(axis=0))
    h = terrain.above(xyz - xyz.min(axis=0))
    keep = h > 0.25
    caplog.set_level("WARNING")
    det = detect(np.column_stack([xyz[keep, :2], h[keep]]))
    assert det.instances.meta["ground"] == "normalised" and "height-normalised" in caplog.text
    assert det.stats["mode"] == "stems"
    truth = read_truth(orchard / "truth").plants
    m = evaluate_detection(det.instances, truth)
    assert m["recall"] >= 0.97 and m["precision"] >= 0.97, m
    assert m["mean_position_error"] <= 0.05


def test_a_few_thousand_points(orchard_map: Path) -> None:
    """3000 of the orchard's points: trees found (the mode is the data's choice), no traceback."""
    xyz = read_cloud(orchard_map).xyz
    few = xyz[np.random.default_rng(1).choice(len(xyz), 3000, replace=False)]
    det = detect(few)
    assert 1 <= len(det.instances.instances) <= 20, det.stats


def test_a_cloud_one_metre_across() -> None:
    """3000 points on a 1 m square of ground with a plant's worth of returns over it (a scan cut
    to one pot, say): the terrain is under two coarse cells across, whose slope cannot be
    measured; detection goes on (before: a traceback from numpy's gradient)."""
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(0, 1, 3000), rng.uniform(0, 1, 3000), rng.uniform(0, 0.02, 3000)])
    xyz[:40, 2] = rng.uniform(0.3, 1.2, 40)
    det = detect(xyz)
    assert det.stats["mode"] in ("stems", "canopy")


def test_params_are_checked() -> None:
    for kw, needle in (({"mode": "trees"}, "mode"), ({"resolution": 0.0}, "resolution"),
                       ({"stem_band": (1.0, 0.5)}, "stem_band"), ({"window": (0.0, 0.1)}, "window"),
                       ({"crown_ratio": 1.5}, "crown_ratio"), ({"min_points": 0}, "min_points"),
                       ({"csf": CSFParams(rigidness=4)}, "rigidness"),
                       ({"solid_clutter": "maybe"}, "solid_clutter")):
        with pytest.raises(InputError, match=needle):
            DetectParams(**kw)  # type: ignore[arg-type]
    p = DetectParams(slope=True)
    assert p.csf == CSFParams(slope_smooth=True).sloped() and p.csf.rigidness == 1
    assert DetectParams(yaw_deg=90.0).yaw == pytest.approx(np.pi / 2)


def test_cli_mode_and_config(orchard_map: Path, tmp_path: Path) -> None:
    """--mode canopy forces the canopy path (its picture is the CHM with crowns); [detect] of
    --config sets the rest, and a key that is no setting is refused naming the settings."""
    out = tmp_path / "instances.json"
    cfg = tmp_path / "site.toml"
    cfg.write_text("[detect]\nmin_tree_height = 1.2\nwindow = [2.0, 0.1]\n[detect.csf]\ncloth_resolution = 0.4\n")
    proc = run_pheno("detect", orchard_map, "-o", out, "--mode", "canopy", "--config", cfg,
                     "--preview", tmp_path / "crowns.png")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert data["detector"] == "canopy" and len(data["instances"]) >= 10
    settings = json.loads((tmp_path / "instances.settings.json").read_text())
    assert settings["params"]["min_tree_height"] == 1.2 and settings["params"]["window"] == [2.0, 0.1]
    assert settings["params"]["csf"]["cloth_resolution"] == 0.4 and settings["stats"]["mode"] == "canopy"
    assert (tmp_path / "crowns.png").stat().st_size > 10_000
    cfg.write_text("[detect]\nmin_tree_hieght = 1.2\n")
    proc = run_pheno("detect", orchard_map, "-o", tmp_path / "b.json", "--config", cfg)
    assert proc.returncode == 2 and "min_tree_hieght" in proc.stderr and "min_tree_height" in proc.stderr
    proc = run_pheno("detect", orchard_map, "-o", tmp_path / "b.json", "--mode", "trees")
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "mode" in proc.stderr


def test_params_change_the_result(orchard_map: Path) -> None:
    xyz = read_cloud(orchard_map).xyz
    det = detect(xyz, DetectParams(min_crown=5.0))
    assert det.instances.instances == []


def _forest(rng: np.random.Generator, bushes: bool = True, radius: float = 0.1,
            arc: float = 2 * np.pi) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic plantation: 3 x 4 trunks (``radius`` 0.1 m: 0.2 m wide, crown from 6.75 to
    12 m) on a slope, with dead branches on the trunks and understory bushes (1 m wide, 1.5 m
    high) under the crowns; ``arc``: the part of each trunk's circumference the scanner saw
    (radians, centred on the -x side). Returns the cloud and the (12, 2) trunk positions."""
    u, v = np.meshgrid(np.arange(4) * 2.5, np.arange(3) * 3.0)
    stems = np.column_stack([u.ravel(), v.ravel()]) + rng.normal(0, 0.1, (12, 2))

    def z0(xy: np.ndarray) -> np.ndarray:
        return 0.15 * xy[:, 0] + 0.05 * xy[:, 1]

    parts = [np.column_stack([g := rng.uniform([-2, -2], [10, 9], (60_000, 2)), z0(g)])]
    for s in stems:
        a = np.pi + (rng.uniform(0, 2 * np.pi, 6000) - np.pi) * arc / (2 * np.pi)
        z = rng.uniform(0, 6.75, 6000)
        xy = s + rng.normal(radius, 0.01, (6000, 1)) * np.column_stack([np.cos(a), np.sin(a)])
        parts.append(np.column_stack([xy, z0(xy) + z]))
        for zb in rng.uniform(1.0, 6.5, 6):  # dead branches: short twigs out of the trunk
            t = rng.uniform(0.15, 0.7, 150)
            ab = rng.uniform(0, 2 * np.pi)
            xy = s + t[:, None] * [np.cos(ab), np.sin(ab)]
            parts.append(np.column_stack([xy, z0(xy) + zb + 0.3 * t]))
        c = rng.uniform(-1, 1, (9000, 3))
        c = c[(np.linalg.norm(c, axis=1) <= 1) & (c[:, 2] > -0.5)][:3000] * [1.1, 1.1, 3.5]
        xy = s + c[:, :2]
        parts.append(np.column_stack([xy, z0(s[None])[0] + 8.5 + c[:, 2]]))
    if bushes:
        for b in stems[:8] + np.array([0.7, 0.6]):
            c = rng.normal(0, 1, (800, 3)) * [0.25, 0.25, 0.35]
            xy = b + c[:, :2]
            parts.append(np.column_stack([xy, z0(xy) + np.clip(0.75 + c[:, 2], 0.05, 1.5)]))
    return np.vstack(parts), stems


def test_understory_is_not_a_stem() -> None:
    """Bushes that fill the lowest metre and a half between the trunks are not trees: a stem
    runs up through the stem zone (where the footprint stays near its narrowest), a bush
    stops below its top."""
    rng = np.random.default_rng(3)
    xyz, stems = _forest(rng)
    off = np.array([500_000.0, 4_000_000.0, 200.0])  # far from the origin, as UTM maps are
    det = detect(xyz + off, DetectParams(csf=CSFParams.for_slopes()))
    c = det.instances.centers()[:, :2] - off[:2]
    assert len(c) == len(stems), det.stats
    d = np.linalg.norm(c[:, None] - stems[None], axis=2)
    assert d.min(axis=0).max() < 0.1  # every trunk found, near its axis
    assert det.stats["stem_band"][1] > 1.6, det.stats  # the zone reaches above the bushes


@pytest.mark.parametrize("arc", [2 * np.pi, np.pi])
def test_thick_trunks_centred(arc: float) -> None:
    """Trunks 0.4 m wide (wider than the stem search window, half of min_spacing), seen all
    round or from one side only: each stem at the centre of its trunk (a circle fit of the
    stem band), with the trunk's diameter; the window's middle alone is off-centre."""
    rng = np.random.default_rng(5)
    xyz, stems = _forest(rng, radius=0.2, arc=arc)
    det = detect(xyz, DetectParams(csf=CSFParams.for_slopes()))
    c = det.instances.centers()[:, :2]
    assert len(c) == len(stems), det.stats
    d = np.linalg.norm(c[:, None] - stems[None], axis=2).min(axis=0)
    assert d.max() < 0.03, d
    diam = [i.extra["stem_diameter"] for i in det.instances.instances]
    assert all(x is not None and abs(x - 0.4) < 0.03 for x in diam), diam
    det0 = detect(xyz, DetectParams(csf=CSFParams.for_slopes(), stem_fit=False))
    d0 = np.linalg.norm(det0.instances.centers()[:, None, :2] - stems[None], axis=2).min(axis=0)
    assert d0.mean() > 2 * d.mean()


def test_fit_circles() -> None:
    """Many circles at once: partial arcs, noise and stray points (branches)."""
    from phenocli.perception.stems import fit_circles

    rng = np.random.default_rng(1)
    pts, owner, truth = [], [], []
    for k in range(40):
        r = rng.uniform(0.03, 0.3)
        c = rng.normal(0, 1, 2)
        c *= 0.5 * r / np.hypot(*c)  # the rough centre is inside the trunk
        a = rng.uniform(0, 2 * np.pi) + rng.uniform(0, rng.uniform(np.pi, 2 * np.pi), 200)
        ring = c + (r + rng.normal(0, 0.003, 200))[:, None] * np.column_stack([np.cos(a), np.sin(a)])
        stray = rng.uniform(-0.3, 0.3, (20, 2))
        pts.append(np.vstack([ring, stray]))
        owner.append(np.full(220, k))
        truth.append((*c, r))
    t = np.asarray(truth)
    centre, radius, scale, ok = fit_circles(np.vstack(pts), np.concatenate(owner), len(t))
    assert ok.all()
    assert np.abs(centre - t[:, :2]).max() < 0.01 and np.abs(radius - t[:, 2]).max() < 0.01
    assert (scale < 0.01).all()


def test_csf_ground_is_csf_classification() -> None:
    """Points are classified against the exported cloth exactly as CSF's own do_filtering
    does (bilinear cloth height, |dz| < class_threshold); a low outlier, kept out of the
    simulation, is classified too: non-ground far under the ground."""
    import CSF

    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 30, (20_000, 2))
    z = 0.2 * xy[:, 0] + 0.5 * np.sin(xy[:, 1] / 3) + rng.normal(0, 0.03, len(xy))
    box = (np.abs(xy - 15) < 4).all(axis=1)
    z[box] += 3.0  # a building
    xyz = np.column_stack([xy, z])
    p = CSFParams.for_slopes(low_outlier=None)
    ours = csf_ground(xyz, p)
    c = CSF.CSF()
    c.params.cloth_resolution, c.params.rigidness = p.cloth_resolution, p.rigidness
    c.params.time_step, c.params.class_threshold = p.time_step, p.class_threshold
    c.params.interations, c.params.bSloopSmooth = p.iterations, p.slope_smooth
    c.setPointCloud(xyz)
    g, rest = CSF.VecInt(), CSF.VecInt()
    c.do_filtering(g, rest, exportCloth=False)
    theirs = np.zeros(len(xyz), dtype=bool)
    theirs[np.asarray(g, dtype=np.int64)] = True
    assert np.mean(ours == theirs) > 0.999
    assert not ours[box].any() and ours[~box].mean() > 0.99
    deep = np.vstack([xyz, [[10.0, 10.0, -20.0]]])
    assert not csf_ground(deep, CSFParams.for_slopes())[-1]


def test_instances_record_the_detector(tmp_path: Path) -> None:
    """instances.json says which detector made it; files written before say bev-classical,
    read as the stem path's, and files without the field still read."""
    from phenocli.io.instances import Instance, InstanceSet, write_instances

    path = tmp_path / "i.json"
    one = [Instance(0, (1.0, 2.0, 0.0), (1.0, 1.0, 2.0), 0.0, 2.0)]
    write_instances(path, InstanceSet(one, "map", {"origin": [0, 0, 0]}, detector="canopy"))
    back = read_instances(path)
    assert back.detector == "canopy" and "detector" not in back.meta and back.meta["origin"] == [0, 0, 0]
    data = json.loads(path.read_text())
    data["detector"] = "bev-classical"
    path.write_text(json.dumps(data))
    assert read_instances(path).detector == "stems"
    del data["detector"]
    path.write_text(json.dumps(data))
    assert read_instances(path).detector is None


def _vineyard_with_posts(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Three rows of vines (trunks 0.08 m wide up to 0.9 m, a continuous hedge of foliage
    0.6 m wide from 0.9 to 1.7 m) with a bare post (0.1 m wide, 1.8 m tall, through the hedge)
    between every third pair of vines and at each row's ends, rows at 30 degrees; the posts
    return about twice the intensity of the ground and the vines. Returns the cloud (local
    frame), its intensity, the vine and the post positions (k, 2)."""
    yaw = np.radians(30.0)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    along = np.arange(10) * 1.2
    vines = np.array([(u, 2.5 * r) for r in range(3) for u in along])
    posts = np.array([(u, 2.5 * r) for r in range(3) for u in [-0.6, *along[1:-1:3] + 0.6, along[-1] + 0.6]])
    ground = rng.uniform([-3, -3], [14, 8], (50_000, 2))
    parts = [np.column_stack([ground, np.zeros(len(ground))])]
    bright: list[np.ndarray] = [rng.normal(40, 8, len(ground))]

    def pole(c: np.ndarray, radius: float, top: float, n: int) -> np.ndarray:
        a = rng.uniform(0, 2 * np.pi, n)
        r = rng.normal(radius, 0.005, n)
        return np.column_stack([c + r[:, None] * np.column_stack([np.cos(a), np.sin(a)]),
                                rng.uniform(0, top, n)])

    for v in vines:
        parts.append(pole(v, 0.04, 0.9, 800))
        bright.append(rng.normal(70, 10, 800))
    for q in posts:
        parts.append(pole(q, 0.05, 1.8, 1500))
        bright.append(rng.normal(170, 15, 1500))
    for r in range(3):  # the hedge: foliage all along each row
        n = 30_000
        u = rng.uniform(-0.5, along[-1] + 0.5, n)
        parts.append(np.column_stack([u, 2.5 * r + rng.uniform(-0.3, 0.3, n), rng.uniform(0.9, 1.7, n)]))
        bright.append(rng.normal(70, 10, n))
    xyz = np.vstack(parts)
    xyz[:, :2] = xyz[:, :2] @ rot.T
    return xyz, np.concatenate(bright), vines @ rot.T, posts @ rot.T


def test_bare_posts_are_not_plants() -> None:
    """Posts standing in a hedge of vines (their watershed regions hold the foliage round
    them, so they are not too thin) are dropped: a thin section that goes on to the top with
    no crown above, brighter than the vegetation; every vine is found. By geometry alone
    (post_brightness 0) too. With the post test off, or without an intensity, they come back
    as plants, so the test can fail."""
    rng = np.random.default_rng(7)
    xyz, inten, vines, posts = _vineyard_with_posts(rng)
    off = np.array([500_000.0, 4_000_000.0, 120.0])  # far from the origin, as UTM maps are

    def found(p: DetectParams, bright: np.ndarray | None = inten) -> tuple[np.ndarray, np.ndarray]:
        # the stem path's post rule; auto picks canopy on this one continuous hedge (42 % of its
        # cloud-scale tops over a trunk, the spurious tops along the hedge), a known limit
        p = dataclasses.replace(p, mode="stems")
        c = detect(xyz + off, p, bright).instances.centers()[:, :2] - off[:2]
        to_vine = np.linalg.norm(vines[:, None] - c[None], axis=2).min(axis=1)
        to_post = np.linalg.norm(posts[:, None] - c[None], axis=2).min(axis=1)
        return to_vine, to_post

    to_vine, to_post = found(DetectParams())
    assert to_vine.max() < 0.1, to_vine  # every vine, at its trunk
    assert to_post.min() > 0.3, to_post  # no instance on a post
    to_vine, to_post = found(DetectParams(post_brightness=0.0), None)
    assert to_vine.max() < 0.1 and to_post.min() > 0.3, (to_vine, to_post)
    for p, bright in ((DetectParams(post_concentration=0.0), inten), (DetectParams(), None)):
        _, off_post = found(p, bright)
        assert (off_post < 0.1).sum() >= len(posts) // 2, off_post


def _bench_with_pots(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """A greenhouse bench (a 3 x 1 m top 0.7 m up on four legs) with five potted plants on it,
    on a flat floor; map points, the pots' centres and the bench top's height."""
    top = 0.7
    parts = [np.column_stack([rng.uniform(-1.0, 4.0, 40000), rng.uniform(-1.5, 2.5, 40000),
                              rng.normal(0, 0.005, 40000)])]
    t = np.column_stack([rng.uniform(0, 3, 20000), rng.uniform(0, 1, 20000)])
    pots = np.column_stack([0.3 + 0.6 * np.arange(5), np.full(5, 0.5)])
    t = t[np.hypot(*(t[:, None, :] - pots[None]).transpose(2, 0, 1)).min(axis=1) > 0.1]
    parts.append(np.column_stack([t, top + rng.normal(0, 0.005, len(t))]))
    for lx, ly in ((0.05, 0.05), (2.95, 0.05), (0.05, 0.95), (2.95, 0.95)):
        parts.append(np.column_stack([lx + rng.uniform(-0.025, 0.025, 500),
                                      ly + rng.uniform(-0.025, 0.025, 500), rng.uniform(0, top, 500)]))
    for c in pots:
        a = rng.uniform(0, 2 * np.pi, 800)
        parts.append(np.column_stack([c + 0.1 * np.column_stack([np.cos(a), np.sin(a)]),
                                      top + rng.uniform(0, 0.2, 800)]))
        d = rng.normal(size=(1500, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        parts.append(np.r_[c, top + 0.45] + d * [0.22, 0.22, 0.2])
    return np.vstack(parts), pots, top


def test_potted_plants_stand_on_their_bench() -> None:
    """Potted plants on a bench: the bench top is their ground (a raised floor), so each is
    found at its pot with its ground z on the bench and the legs are no plants (UTM offset);
    with raised_floor 0 the plants are measured from the floor."""
    rng = np.random.default_rng(11)
    xyz, pots, top = _bench_with_pots(rng)
    off = np.array([500_000.0, 4_000_000.0, 50.0])
    det = detect(xyz + off)
    c = det.instances.centers() - off
    assert len(c) == len(pots)
    d = np.hypot(*(pots[:, None, :] - c[None, :, :2]).transpose(2, 0, 1))
    assert np.all(d.min(axis=1) < 0.05)
    assert np.all(np.abs(c[:, 2] - top) < 0.03)  # ground z on the bench top
    assert det.stats["raised_floor_m2"] >= 2.5
    flat = detect(xyz + off, DetectParams(raised_floor=0.0)).instances.centers() - off
    assert len(flat) != len(pots) or np.all(np.abs(flat[:, 2] - top) > 0.3)


def _crop_rows(rng: np.random.Generator, stalk_r: float) -> tuple[np.ndarray, np.ndarray]:
    """Two rows of crops 0.35 m apart in the row (0.75 m between rows, at 35°): stalks of
    radius ``stalk_r`` up to 1.2 m, each with four leaves spreading 0.2 m in random directions
    (so the middle of a column's extent leans to its leaves), on a ground of noisy returns."""
    yaw = np.radians(35.0)
    along, across = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    stems = np.array([k * 0.35 * along + r * 0.75 * across for r in range(2) for k in range(12)])
    stems += rng.normal(0, 0.01, stems.shape)
    parts = [np.column_stack([rng.uniform(-1, 5, 40000), rng.uniform(-1, 3.5, 40000), rng.normal(0, 0.01, 40000)])]
    for s in stems:
        z = rng.uniform(0.0, 1.2, 300)
        a = rng.uniform(0, 2 * np.pi, 300)
        ring = s + (stalk_r + rng.normal(0, 0.004, 300))[:, None] * np.column_stack([np.cos(a), np.sin(a)])
        parts.append(np.column_stack([ring, z]))
        for k in range(4):
            d = rng.uniform(0, 2 * np.pi)
            t = rng.uniform(0.02, 0.2, 60)
            xy = s + t[:, None] * [np.cos(d), np.sin(d)] + rng.normal(0, 0.01, (60, 2))
            parts.append(np.column_stack([xy, 0.2 + 0.25 * k + 0.3 * t + rng.normal(0, 0.01, 60)]))
    return np.vstack(parts), stems


def test_stalks_placed_on_the_stalk(monkeypatch: pytest.MonkeyPatch) -> None:
    """Row crops with their leaves about them: each plant on its stalk (the densest spot of
    its column), not where the column's extent leans to the leaves."""
    import phenocli.perception.stems as stems_mod

    rng = np.random.default_rng(11)
    xyz, stems = _crop_rows(rng, 0.012)
    off = np.array([500_000.0, 4_000_000.0, 120.0])

    def errors() -> np.ndarray:
        det = detect(xyz + off, DetectParams())
        c = det.instances.centers()[:, :2] - off[:2]
        assert len(c) == len(stems), det.stats
        return np.asarray(np.linalg.norm(c[:, None] - stems[None], axis=2).min(axis=0))

    d = errors()
    assert d.mean() < 0.02 and np.median(d) < 0.01, d  # 0.08 m without the stalk placement
    monkeypatch.setattr(stems_mod, "_on_stalks", lambda pc, tree, s: (s.copy(), np.ones(len(s), dtype=bool)))
    assert errors().mean() > 3 * d.mean()


def test_box_like_tells_crates_from_crowns() -> None:
    """A crate seen from one side (its lid and one wall) is a solid object, and so is a low one
    whose wall barely shows above the floor; a crown with a flat top on a thin stem (a vase) and
    a domed bush are not."""
    from phenocli.perception.stems import box_like

    rng = np.random.default_rng(4)
    n = 400
    lid = np.column_stack([rng.uniform(-0.25, 0.25, n), rng.uniform(-0.2, 0.2, n), 0.45 + rng.normal(0, 0.008, n)])
    wall = np.column_stack([rng.uniform(-0.25, 0.25, n), np.full(n, -0.2), rng.uniform(0.2, 0.45, n)])
    crate = np.vstack([lid, wall])
    r = np.sqrt(rng.uniform(0, 1, n)) * 0.25
    a = rng.uniform(0, 2 * np.pi, n)
    top = np.column_stack([r * np.cos(a), r * np.sin(a), 0.62 + rng.normal(0, 0.008, n)])
    zc = rng.uniform(0.35, 0.6, n)  # the vase narrows to its stem
    rc = 0.03 + 0.22 * (zc - 0.35) / 0.25
    side = np.column_stack([rc * np.cos(a), rc * np.sin(a), zc])
    stem = np.column_stack([rng.normal(0, 0.01, (100, 2)), rng.uniform(0.2, 0.35, 100)])
    vase = np.vstack([top, side, stem])
    d = rng.normal(0, 1, (n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dome = d * [0.3, 0.3, 0.25] + [0, 0, 0.5]
    dome = dome[dome[:, 2] > 0.2]
    # a crate of 0.33 m: above the 0.2 m floor its lid and a few returns of half of one wall
    low_lid = np.column_stack([rng.uniform(-0.3, 0.3, 60), rng.uniform(-0.22, 0.22, 60),
                               0.33 + rng.normal(0, 0.01, 60)])
    low_wall = np.column_stack([rng.uniform(-0.1, 0.15, 15), np.full(15, -0.22), rng.uniform(0.2, 0.3, 15)])
    low_crate = np.vstack([low_lid, low_wall])
    regions = [crate, vase, dome, low_crate]
    pts = np.vstack(regions)
    counts = np.array([len(x) for x in regions])
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    lab = np.repeat(np.arange(len(regions)), counts)
    width = np.array([0.5 * np.ptp(r[:, 0]) + 0.5 * np.ptp(r[:, 1]) for r in regions])
    solid = box_like(pts[:, 2], pts[:, 2], lab, starts, counts, pts[:, 0], pts[:, 1], width, 0.2)
    assert solid.tolist() == [True, False, False, True]


def test_walls_seen_beside_a_lid_are_solid_but_crowns_and_stalks_are_not() -> None:
    """A crate seen round a corner (two walls of 0.5 and 0.4 m to a level rim, 2 cm range
    noise, a few returns of its lid), a platform's edge seen from one side and a fence's panel
    (two rails) are walls; a crop's stalk with its leaves at their own heights, a bush's near
    face (a shell with depth) and a crown from the side are not."""
    from phenocli.perception.stems import box_like, walled

    rng = np.random.default_rng(8)

    def noisy(p: np.ndarray, sd: float = 0.02) -> np.ndarray:
        return p + np.column_stack([rng.normal(0, sd, (len(p), 2)), np.zeros(len(p))])

    t = rng.uniform(0, 1, 300)
    crate = noisy(np.vstack([
        np.column_stack([0.5 * t[:160], np.zeros(160), rng.uniform(0.2, 0.48, 160)]),
        np.column_stack([np.zeros(140), 0.4 * t[160:], rng.uniform(0.2, 0.48, 140)]),
        np.column_stack([rng.uniform(0, 0.5, 12), rng.uniform(0, 0.4, 12), 0.5 + rng.normal(0, 0.005, 12)])]))
    edge = noisy(np.column_stack([rng.uniform(0, 1.2, 400), np.zeros(400), rng.uniform(0.2, 0.6, 400)]), 0.027)
    # a crop: its stalk, and six leaves 0.25 m long at their own heights and directions
    stalk = np.column_stack([rng.normal(0, 0.006, (120, 2)), rng.uniform(0.2, 1.1, 120)])
    leaves = []
    for k in range(6):
        d = rng.uniform(0, 2 * np.pi)
        s = rng.uniform(0.02, 0.25, 30)
        leaves.append(np.column_stack([s * np.cos(d), s * np.sin(d), 0.3 + 0.13 * k + 0.4 * s]))
    crop = noisy(np.vstack([stalk, *leaves]), 0.01)
    a = rng.uniform(-1.0, 1.0, 500)
    depth = rng.exponential(0.05, 500)
    zb = rng.uniform(0.2, 0.8, 500)
    rb = (0.4 - depth) * np.sqrt(np.clip(1 - ((zb - 0.5) / 0.35) ** 2, 0.05, 1))
    bush = np.column_stack([rb * np.sin(a), -rb * np.cos(a), zb])
    d3 = rng.normal(size=(600, 3))
    d3 /= np.linalg.norm(d3, axis=1, keepdims=True)
    crown = d3[d3[:, 1] < 0.2] * [0.5, 0.5, 0.6] + [0, 0, 1.2]
    # a fence's panel between two posts: two rails 2.5 m long at 0.3 and 0.9 m, returns from both
    # faces of each rail (4 cm apart) under 2 cm noise, and the post in the middle
    along = rng.uniform(-1.25, 1.25, 400)
    rails = np.column_stack([along, rng.choice([-0.02, 0.02], 400), rng.choice([0.3, 0.9], 400)
                             + rng.normal(0, 0.01, 400)])
    post = np.column_stack([rng.normal(0, 0.02, 80), rng.normal(0, 0.02, 80), rng.uniform(0.2, 1.0, 80)])
    panel = noisy(np.vstack([rails, post]))
    regions = [crate, edge, crop, bush, crown, panel]
    pts = np.vstack(regions)
    counts = np.array([len(x) for x in regions])
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    top = np.array([np.percentile(x[:, 2], 99) for x in regions])
    got = walled(pts[:, 0], pts[:, 1], pts[:, 2], starts, counts, top)
    assert got.tolist() == [True, True, False, False, False, True]
    lab = np.repeat(np.arange(len(regions)), counts)
    width = np.array([0.5 * np.ptp(r[:, 0]) + 0.5 * np.ptp(r[:, 1]) for r in regions])
    solid = box_like(pts[:, 2], pts[:, 2], lab, starts, counts, pts[:, 0], pts[:, 1], width, 0.2)
    assert solid.tolist() == got.tolist()
    # the same crate turned 30 degrees: the walls are found in any direction
    c, s_ = np.cos(0.52), np.sin(0.52)
    turned = crate @ np.array([[c, s_, 0], [-s_, c, 0], [0, 0, 1]])
    assert walled(turned[:, 0], turned[:, 1], turned[:, 2], np.array([0]), np.array([len(turned)]),
                  np.array([np.percentile(turned[:, 2], 99)])).tolist() == [True]


def test_a_post_brighter_than_the_farms_stems() -> None:
    """Among trunks of one bark, the stems that return twice as bright (trellis posts in the
    hedge) are posts; too few stems to tell what the farm's stems return: none is."""
    from phenocli.perception.stems import POST_PEERS, _brighter_than_the_stems

    rng = np.random.default_rng(2)
    stems = np.column_stack([np.arange(12) * 1.5, np.zeros(12)])
    bright = np.isin(np.arange(12), [3, 9])
    xy = np.repeat(stems, 50, axis=0) + rng.normal(0, 0.01, (600, 2))
    h = rng.uniform(0.1, 0.6, 600)
    inten = np.where(np.repeat(bright, 50), 140.0, 60.0) + rng.normal(0, 8, 600)
    got = _brighter_than_the_stems(xy, h, inten, stems, (0.2, 0.5), 0.05, 1.5)
    assert got.tolist() == bright.tolist()
    few = _brighter_than_the_stems(xy, h, inten, stems[:POST_PEERS - 1], (0.2, 0.5), 0.05, 1.5)
    assert not few.any()


def test_a_raised_floor_takes_in_what_holds_it_up_but_not_a_plant_beside_it() -> None:
    """A bench top 0.8 m up whose deck is seen only to x = 3.0; beyond, its edge (a side face)
    runs on to 3.4 over two legs at 3.35, nothing higher than the top (a ground scan's view of
    a bench's end); beside its other end a plant, a stem under a crown, rises to 1.5 m. The
    floor takes in the legs' cells, so they are no plant, but not the plant's."""
    from phenocli.perception.ground import flat_terrain, raised_floors

    rng = np.random.default_rng(5)
    top = 0.8
    deck = np.column_stack([rng.uniform(0.0, 3.0, 20000), rng.uniform(0.0, 1.0, 20000),
                            top + rng.normal(0, 0.004, 20000)])
    edge = np.column_stack([rng.uniform(3.0, 3.4, 800), rng.choice([0.0, 1.0], 800), rng.uniform(top - 0.04, top, 800)])
    legs = [np.column_stack([3.35 + rng.uniform(-0.025, 0.025, 400), y + rng.uniform(-0.025, 0.025, 400),
                             rng.uniform(0.0, top - 0.04, 400)]) for y in (0.15, 0.85)]
    a = rng.uniform(0, 2 * np.pi, 400)
    stem = np.column_stack([-0.4 + 0.01 * np.cos(a), 0.5 + 0.01 * np.sin(a), rng.uniform(0.0, 0.6, 400)])
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    crown = np.array([-0.4, 0.5, 1.05]) + d * [0.3, 0.3, 0.45]
    ground = np.column_stack([rng.uniform(-2, 5, 20000), rng.uniform(-1.5, 2.5, 20000), np.zeros(20000)])
    xyz = np.vstack([ground, deck, edge, *legs, stem, crown])
    terrain = flat_terrain(xyz[:, :2], 0.0, 0.25)
    raised = raised_floors(xyz, terrain, 0.05, 1.0)
    z = raised.height(np.array([[1.5, 0.5], [-0.4, 0.5]]))
    assert abs(z[0] - top) < 0.02 and abs(z[1]) < 0.02, z  # the deck; the plant keeps its ground
    # the legs stand under the floor: no more than a few centimetres of them above it (0.66 m
    # where the floor stops at its rim)
    above = raised.above(np.vstack(legs))
    assert np.percentile(above, 95) < 0.1, np.percentile(above, 95)


def _six_trees(rng: np.random.Generator, parts: list[np.ndarray]) -> np.ndarray:
    """Six trees 2.2 m apart along x, each a seen trunk (0.06 m, up to 1.6 m) under a crown of
    0.9 m round 2.6 m, appended to ``parts``; their stems."""
    trees = np.column_stack([np.arange(6) * 2.2, np.zeros(6)])
    for x, y in trees:
        a = rng.uniform(0, 2 * np.pi, 1500)
        parts.append(np.column_stack([x + 0.06 * np.cos(a), y + 0.06 * np.sin(a), rng.uniform(0, 1.6, 1500)]))
        d = rng.normal(size=(4000, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        parts.append(np.array([x, y, 2.6]) + d * [0.9, 0.9, 1.0])
    return trees


def _trees_with_clutter(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Six trees 2.2 m apart (trunks seen), a low fence 11 m long beside them (boards 0.9 m
    high between two posts) and a stray tuft of 30 returns up in the air with no stem under it
    (the tip of a neighbour's branch); map points and the trees' stems."""
    parts = [np.column_stack([rng.uniform(-2, 14, 60000), rng.uniform(-3, 4, 60000), rng.normal(0, 0.01, 60000)])]
    trees = _six_trees(rng, parts)
    parts.append(np.column_stack([rng.uniform(0, 11, 3000), 2.5 + rng.uniform(-0.25, 0.25, 3000),
                                  rng.uniform(0.05, 0.9, 3000)]))
    for px in (0.0, 11.0):
        a = rng.uniform(0, 2 * np.pi, 300)
        parts.append(np.column_stack([px + 0.04 * np.cos(a), 2.5 + 0.04 * np.sin(a), rng.uniform(0, 0.95, 300)]))
    parts.append(np.array([1.1, 1.3, 3.2]) + rng.normal(0, 0.08, (30, 3)))
    return np.vstack(parts), trees


@pytest.mark.parametrize("float_share", [None, 0.0])
def test_a_crown_piece_hanging_in_the_air_is_no_plant_but_a_bush_is(float_share: float | None,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Among six trees on seen trunks, a piece of crown with no stem under it (1200 returns from
    2 to 3.2 m up, more than a tenth of a tree's) is no plant, unless the rule is off; bushes
    with no stem seen, their foliage down to the ground, are plants."""
    import phenocli.perception.stems as stems

    if float_share is not None:
        monkeypatch.setattr(stems, "FLOAT_SHARE", float_share)
    rng = np.random.default_rng(6)
    parts = [np.column_stack([rng.uniform(-2, 14, 60000), rng.uniform(-4, 4, 60000), rng.normal(0, 0.01, 60000)])]
    trees = _six_trees(rng, parts)
    d = rng.normal(size=(1200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    parts.append(np.array([5.5, -2.4, 2.6]) + d * [0.5, 0.4, 0.6])  # the hanging piece
    # two bushes, 0.75 and 0.5 m tall: their skirts are where vegetation starts (min_height)
    bushes = np.array([[1.1, 2.6], [7.7, 2.6]])
    for (x, y), top in zip(bushes, (0.75, 0.5), strict=True):
        d = rng.normal(size=(2500, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        bush = np.array([x, y, top / 2]) + d * [0.45, 0.45, top / 2]
        parts.append(bush[bush[:, 2] > 0.0])
    off = np.array([300_000.0, 5_000_000.0, 100.0])
    det = detect(np.vstack(parts) + off)
    c = det.instances.centers()[:, :2] - off[:2]
    expect = np.vstack([trees, bushes])
    near = np.hypot(*(c[:, None, :] - expect[None]).transpose(2, 0, 1)).min(axis=0) < 0.25
    assert near.all(), (c, det.stats["dropped"])
    piece = np.hypot(*(c - [5.5, -2.4]).T) < 0.5
    assert piece.sum() == (1 if float_share == 0.0 else 0), (c, det.stats["dropped"])


@pytest.mark.parametrize("rule", ["none", "FENCE_ASPECT", "FRAGMENT_SHARE"])
def test_fences_and_stray_crown_pieces_are_no_plants(rule: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The six trees and nothing else; without the fence rule the fence's two halves (5.5 m long,
    0.9 m high) are plants, without the fragment rules (small, or hanging in the air) the stray
    tuft is."""
    import phenocli.perception.stems as stems

    if rule != "none":
        monkeypatch.setattr(stems, rule, 0.0)
    if rule == "FRAGMENT_SHARE":
        monkeypatch.setattr(stems, "FLOAT_SHARE", 0.0)
    xyz, trees = _trees_with_clutter(np.random.default_rng(2))
    off = np.array([300_000.0, 5_000_000.0, 100.0])
    det = detect(xyz + off)
    c = det.instances.centers()[:, :2] - off[:2]
    near = np.hypot(*(c[:, None, :] - trees[None]).transpose(2, 0, 1)).min(axis=1) < 0.1
    assert near.sum() == len(trees)
    extra = {"none": 0, "FENCE_ASPECT": 2, "FRAGMENT_SHARE": 1}[rule]
    assert (~near).sum() == extra, det.stats["dropped"]
