"""The issue-14 NeRF scenes: deterministic renders in the transforms.json layout, with a truth mesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from phenocli.errors import InputError


def test_scene_is_deterministic_and_loads(tmp_path: Path) -> None:
    import trimesh

    from phenocli.nerf.data import load_views, split
    from phenocli.nerf.scenes import build_nerf_scene

    a = build_nerf_scene("ground", tmp_path / "a", n_views=2, size=24)
    b = build_nerf_scene("ground", tmp_path / "b", n_views=2, size=24)
    va, vb = load_views(a.transforms), load_views(b.transforms)
    assert len(va) == 2 and va[0].image.shape == (24, 24, 3)
    assert all(np.array_equal(x.image, y.image) for x, y in zip(va, vb, strict=True))
    m = trimesh.load(a.truth_mesh, force="mesh")
    assert np.ptp(m.vertices[:, 2]) == pytest.approx(1.4, abs=1e-6) == pytest.approx(a.height)
    assert 0.8 < a.crown_diameter[0] < 1.1 and 0.8 < a.crown_diameter[1] < 1.1
    # the plant is in view: its crown's middle projects inside the image of the first camera
    v = va[0]
    p = np.linalg.inv(v.c2w) @ np.array([*a.center, 1.0])
    assert p[2] < 0  # in front (OpenGL: looking down -z)
    u = v.K.fl_x * p[0] / -p[2] + v.K.cx
    assert 0 < u < v.K.w
    # the horizon: sky above (blue over red), ground below in every view
    top, bottom = v.image[1].mean(0), v.image[-2].mean(0)
    assert top[2] > top[0] and bottom[0] > bottom[2]
    assert split(48, 8)[1] == [0, 8, 16, 24, 32, 40]  # the held-out views: every 8th
    with pytest.raises(InputError):
        build_nerf_scene("moon", tmp_path / "c")


def test_more_scenes_rows_topdown_and_changing_light(tmp_path: Path) -> None:
    """rows: both sides of the row, with posts; topdown: cameras above the plant looking down;
    lit: each view with its own light and camera settings, recorded in scene.json."""
    import json

    from phenocli.nerf.data import load_views
    from phenocli.nerf.scenes import build_nerf_scene

    rows = build_nerf_scene("rows", tmp_path / "rows", n_views=8, size=24)
    ys = [v.c2w[1, 3] for v in load_views(rows.transforms)]
    assert min(ys) < -1 and max(ys) > 1  # both sides
    top = build_nerf_scene("topdown", tmp_path / "top", n_views=6, size=24)
    vt = load_views(top.transforms)
    assert all(v.c2w[2, 3] > 2.0 and v.c2w[2, 2] > 0.8 for v in vt)  # high up, looking down (OpenGL -z)
    lit = build_nerf_scene("lit", tmp_path / "lit", n_views=6, size=24)
    same = build_nerf_scene("ground", tmp_path / "ground", n_views=6, size=24)
    light = json.loads((tmp_path / "lit" / "scene.json").read_text())["lighting"]
    assert light == lit.lighting and len(light) == 6
    gains = np.array([x["gain"] for x in light])
    assert gains.min() > 0.6 and gains.max() < 1.6 and np.ptp(gains) > 0.1
    assert all(0.5 <= x["sun"] <= 1.0 for x in light)
    # same poses as the ground scene, other light: the sky (which no cloud shades here) is as
    # much brighter as the exposure's gain (up to where it clips); the sunlit ground is dimmer
    # where a cloud passes
    a, b = load_views(lit.transforms), load_views(same.transforms)
    ratio = np.array([x.image[:2].mean() / y.image[:2].mean() for x, y in zip(a, b, strict=True)])
    assert np.corrcoef(ratio, gains)[0, 1] > 0.95
    assert same.lighting is None
