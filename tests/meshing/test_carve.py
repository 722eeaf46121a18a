"""Closing unseen space (space carving against the NeRF's depth maps) and the plant's share of
the ground where boxes touch.

The field is a hollow cap: a spherical shell 2 cm thick, open below a latitude, as a NeRF of a
crown seen only from above leaves it (no density inside, none on the underside). Cameras circle
it above its equator and look down, as the robot's camera passes a greenhouse plant.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from phenocli.evaluation.mesh import chamfer_fscore, sample_surface
from phenocli.io.transforms import Intrinsics
from phenocli.meshing.carve import Camera, fill_unseen, unseen_mask
from phenocli.meshing.extract import marching_cubes, sample_grid
from phenocli.meshing.pipeline import MeshSettings, _footprint, extract_mesh
from phenocli.nerf.testscene import look_at

C = np.array([3.0, -2.0, 1.0])  # off the origin on purpose
R = 0.4
K = Intrinsics(80.0, 80.0, 64.0, 48.0, 128, 96)


class HollowCap:
    """σ = 200 in a shell of radius ``R`` and thickness 2 cm (plus ``grow`` outwards) above
    ``open_below`` (height relative to the centre), nothing elsewhere."""

    def __init__(self, open_below: float = -0.5 * R, grow: float = 0.0) -> None:
        self.open_below, self.grow = open_below, grow
        self.bounds = np.array([C - [1.3 * R, 1.3 * R, 2.0 * R], C + 1.3 * R])

    def density(self, xyz: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        d = np.linalg.norm(xyz - C, axis=1)
        shell = (d > R - 0.01) & (d < R + 0.01 + self.grow) & (xyz[:, 2] - C[2] > self.open_below)
        return np.where(shell, 200.0, 0.0).astype(np.float32)

    def color(self, xyz: npt.NDArray[np.float64], view_dirs: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        return np.full((len(xyz), 3), 0.4, np.float32)


def _ring(n: int, azimuths: tuple[float, float] = (0.0, 2 * np.pi), radius: float = 1.2,
          height: float = 0.6) -> list[Camera]:
    az = np.linspace(*azimuths, n, endpoint=azimuths[1] - azimuths[0] < 2 * np.pi - 1e-9)
    eyes = C + np.stack([radius * np.cos(az), radius * np.sin(az), np.full(n, height)], -1)
    return [Camera(look_at(e, C), K) for e in eyes]


def _level_grid(field: HollowCap, res: int = 72):  # type: ignore[no-untyped-def]
    return sample_grid(field, *field.bounds, res)


def _blocked(field: HollowCap, cams: list[Camera], P: npt.NDArray[np.float64], skip: float) -> npt.NDArray[np.bool_]:
    """For each point: is every camera that has it in view hidden from it by the shell (ignoring
    the first ``skip`` metres from the point)? Checked on the analytic field, 2 mm steps."""
    out = np.ones(len(P), bool)
    for cam in cams:
        c = cam.c2w[:3, 3]
        q = (P - c) @ cam.c2w[:3, :3]
        z = -q[:, 2]
        u, v = K.fl_x * q[:, 0] / z + K.cx, -K.fl_y * q[:, 1] / z + K.cy
        in_view = (z > 0) & (u >= 0) & (u < K.w) & (v >= 0) & (v < K.h)
        d = c - P
        L = np.linalg.norm(d, axis=1, keepdims=True)
        t = np.arange(skip, float(L.max()), 0.002)
        pts = P[:, None] + (d / L)[:, None] * t[None, :, None]
        hit = (field.density(pts.reshape(-1, 3)).reshape(len(P), -1) > 0) & (t[None] < L)
        out &= ~in_view | hit.any(axis=1)
    return out


def test_cameras_all_round_close_the_inside_and_the_unseen_underside() -> None:
    field = HollowCap()
    grid = _level_grid(field)
    cams = _ring(24)
    mask, _ = unseen_mask(grid, cams)
    frac = fill_unseen(grid, cams, level=50.0)
    assert frac == pytest.approx(mask.mean()) and frac > 0.05
    v, f = marching_cubes(grid, 50.0)
    # the centre is matter now
    centre = np.round((C - grid.lo) / grid.spacing).astype(int)
    assert grid.sigma[tuple(centre)] > 50.0
    pts = sample_surface(v, f, 20000)
    r = np.linalg.norm(pts - C, axis=1)
    # above the equator only the shell's outer face is left (the inner one, r = R - 1 cm, is inside
    # matter now), within the carving margin of 2.2 voxels
    above = pts[:, 2] - C[2] > 0.0
    assert r[above].min() > R and r[above].max() < R + 0.01 + 2.2 * grid.spacing[0]
    # the open underside is closed: there is surface under the centre, below the opening
    below = pts[np.linalg.norm(pts[:, :2] - C[:2], axis=1) < 0.1]
    assert (below[:, 2] < C[2] - 0.5 * R).any()


def test_only_space_hidden_from_every_camera_is_filled() -> None:
    """A closed sphere: its inside is filled, and whatever is filled outside it (the shadow
    under it) is hidden from every camera that has it in view, past the carving margin."""
    field = HollowCap(open_below=-2 * R)
    grid = _level_grid(field)
    cams = _ring(24)
    mask, step = unseen_mask(grid, cams)
    n = mask.shape
    axes = [grid.lo[a] + step * np.arange(n[a]) for a in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    r = np.linalg.norm(P - C, axis=-1)
    assert mask[r < R - 2.5 * step].all()
    # past the carving margin (1.5 nodes) outside the shell, what is filled is the shadow under the
    # sphere, which the cameras above cannot see into
    outside = mask & (r > R + 0.01 + 1.5 * step)
    assert outside.any()
    # hidden by the sphere grown by a depth-map pixel (1/80 rad at 1.7 m): a shadow's edge is a
    # silhouette in the depth maps
    assert _blocked(HollowCap(open_below=-2 * R, grow=0.022), cams, P[outside], skip=0.01).all()
    # and the shadow is only under the sphere
    assert (P[outside][:, 2] < C[2] - 0.5 * R).all()


def test_cameras_on_one_side_fill_nothing() -> None:
    field = HollowCap()
    grid = _level_grid(field)
    # one aisle: cameras over 120 degrees only, a gap of 240 degrees
    mask, _ = unseen_mask(grid, _ring(12, azimuths=(0.0, 2 * np.pi / 3)))
    assert not mask.any()
    before = grid.sigma.copy()
    assert fill_unseen(grid, _ring(12, azimuths=(0.0, 2 * np.pi / 3)), level=50.0) == 0.0
    np.testing.assert_array_equal(grid.sigma, before)


def test_extract_mesh_with_cameras_closes_the_crown() -> None:
    field = HollowCap()
    s = MeshSettings(resolution=72, texture_size=128, uv="lscm", threshold=50.0, visibility=False)
    open_ = extract_mesh(field, MeshSettings(**{**vars(s), "fill_unseen": False}), _ring(24))
    closed = extract_mesh(field, s, _ring(24))
    # the truth: the sphere
    d = np.random.default_rng(1).normal(size=(20000, 3))
    truth = C + R * d / np.linalg.norm(d, axis=1, keepdims=True)
    cf = {k: chamfer_fscore(sample_surface(m.artefact.vertices, m.artefact.faces, 20000), truth, 0.02)
          for k, m in (("open", open_), ("closed", closed))}
    # the open cap misses the underside; the closed one has a surface there (not the sphere's,
    # which no camera saw, but near it)
    assert cf["closed"]["completeness_m"] < 0.6 * cf["open"]["completeness_m"]
    assert "fill_unseen" in closed.timings


def _instances(path: Path, boxes: list[tuple[int, float, float]]) -> Path:
    path.write_text(json.dumps({"schema": "phenocli.instances/1", "frame": "map", "instances": [
        {"id": i, "center": [x, y, 0.0], "size": [0.5, 0.5, 0.8], "yaw": 0.3, "height": 0.8} for i, x, y in boxes]}))
    return path


def test_footprint_gives_a_touching_neighbours_box_to_the_neighbour(tmp_path: Path) -> None:
    from shapely.geometry import Point, Polygon

    from phenocli.io.instances import read_instance

    c, s = np.cos(0.3), np.sin(0.3)
    # the neighbour 0.52 m along the row: the grown boxes overlap, the boxes themselves do not
    path = _instances(tmp_path / "i.json", [(1, 10.0, 5.0), (2, 10.0 + 0.52 * c, 5.0 + 0.52 * s),
                                            (3, 20.0, 5.0)])
    own = read_instance(path, 1)
    fp = Polygon(_footprint(path, own))
    grown = Polygon(own.corners_xy(margin=0.05))
    assert fp.area < grown.area - 0.01
    assert fp.contains(Polygon(own.corners_xy()).buffer(-1e-6))
    # towards the neighbour the share stops at its box; on the far side the margin stays
    towards = np.array([10.0, 5.0]) + 0.27 * np.array([c, s])
    away = np.array([10.0, 5.0]) - 0.27 * np.array([c, s])
    assert not fp.contains(Point(*towards)) and fp.contains(Point(*away))
    # a plant with no neighbour near keeps the grown box
    lone = Polygon(_footprint(path, read_instance(path, 3)))
    assert lone.area == pytest.approx(Polygon(read_instance(path, 3).corners_xy(margin=0.05)).area)


def test_texture_is_asked_from_the_camera_that_faces_the_surface() -> None:
    from phenocli.meshing.bake import view_directions

    pts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    normals = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # a crown's top, its side
    cams = np.array([[3.0, 0.0, 1.0], [0.0, 0.5, 3.0], [-3.0, 0.0, 0.5]])
    d = view_directions(pts, normals, cams)
    # the top from the camera nearly above it, not straight down (no camera stood there)
    np.testing.assert_allclose(d[0], (pts[0] - cams[1]) / np.linalg.norm(pts[0] - cams[1]))
    np.testing.assert_allclose(d[1], (pts[1] - cams[0]) / np.linalg.norm(pts[1] - cams[0]))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    # without cameras: along the inward normal
    np.testing.assert_allclose(view_directions(pts, normals, None), -normals)
