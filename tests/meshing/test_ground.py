"""``pheno mesh`` without a map or instances: the plant told from the ground by the mesh itself
(phenocli.meshing.ground), on an analytic field whose plant, ground and neighbour are known."""

from __future__ import annotations

import numpy as np
import pytest

from phenocli.meshing.field import AnalyticField
from phenocli.meshing.ground import fit_ground, separate_plant
from phenocli.meshing.pipeline import MeshResult, MeshSettings, extract_mesh

OFFSET = np.array([500000.0, 4000000.0, 120.0])  # UTM-sized coordinates


def _scene(offset: np.ndarray) -> AnalyticField:
    """A tree (trunk and a 1.2 x 0.9 m crown, 2 m tall) on a flat ground slab 6 m wide, a post
    1.8 m away, and a loose leaf over the crown's edge."""
    centers = np.array([[0, 0, 1.5], [0, 0, 0.5], [0, 0, 0.0], [1.8, 0.6, 0.6], [0.5, 0.1, 1.2]]) + offset
    radii = [[0.6, 0.45, 0.5], [0.08, 0.08, 0.5], [3.0, 3.0, 0.06], [0.08, 0.08, 0.6], [0.1, 0.1, 0.04]]
    colors = [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2], [0.5, 0.4, 0.3], [0.7, 0.7, 0.7], [0.2, 0.6, 0.2]]
    return AnalyticField(centers, radii, colors)


@pytest.mark.parametrize("offset", [np.zeros(3), OFFSET])
def test_plant_told_from_the_ground_by_the_mesh(offset: np.ndarray) -> None:
    f = _scene(offset)
    res = extract_mesh(f, MeshSettings(resolution=150, texture_size=256, fill_unseen=False))
    a, t = res.artefact, res.artefact.traits
    v = a.vertices - offset
    # the ground and the post are gone; the crown, trunk and the loose leaf stay
    assert np.ptp(v[:, 0]) < 1.4 and np.ptp(v[:, 1]) < 1.1 and v[:, 0].max() < 0.75
    assert v[:, 2].min() > 0.03 and v[:, 2].max() == pytest.approx(2.0, abs=0.06)
    assert ((v[:, 0] > 0.42) & (np.abs(v[:, 2] - 1.2) < 0.06)).any()  # the loose leaf
    # the ground found is the slab's top (z = 0.06): the traits stand on it
    assert t["ground_z"] - offset[2] == pytest.approx(0.06, abs=0.03)
    assert t["height_m"] == pytest.approx(1.97, rel=0.03)
    assert t["crown_diameter_m"] == pytest.approx(1.2, rel=0.05)


def test_no_ground_no_cut_and_roi_overrides() -> None:
    """A mesh without a ground keeps all of itself; an explicit region turns the separation off."""
    tree = AnalyticField([[0, 0, 1.5], [0, 0, 0.5]], [[0.6, 0.45, 0.5], [0.06, 0.06, 0.5]],
                         [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2]])
    res = extract_mesh(tree, MeshSettings(resolution=96, texture_size=256, ground_z=0.0))
    assert res.artefact.traits["height_m"] == pytest.approx(2.0, rel=0.03)
    v = np.random.default_rng(0).normal(size=(500, 3))
    assert fit_ground(v, np.array([0.0, 0.0, 1.0]), 0.01) is None
    sv, _, g = separate_plant(v, np.zeros((0, 3), np.int64), None, 0.01)
    assert g is None and len(sv) == len(v)
    f = _scene(np.zeros(3))
    res = extract_mesh(f, MeshSettings(resolution=96, texture_size=256, fill_unseen=False, separate_ground=False))
    assert np.ptp(res.artefact.vertices[:, 0]) > 5  # the whole ground is there


def test_a_sheet_above_where_the_cameras_look_is_not_the_ground() -> None:
    """A flat, up-facing sheet of haze at the height of a ring of cameras (above the plant they
    look at) is no ground; without the look point it would be taken for one."""
    g = np.linspace(-1.5, 1.5, 40)
    x, y = np.meshgrid(g, g)
    sheet = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 1.6)])
    rng = np.random.default_rng(0)
    out = rng.normal(size=(300, 3))
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    crown = np.array([0.0, 0.0, 1.0]) + 0.3 * out  # a crown's surface, its outward normals
    v = np.concatenate([sheet, crown])
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(sheet), 1)), out])
    up = np.array([0.0, 0.0, 1.0])
    taken = fit_ground(v, up, 0.01, normals=normals)
    assert taken is not None and float(taken.height(np.array([[0.0, 0.0, 1.6]]))[0]) == pytest.approx(0.0, abs=0.02)
    assert fit_ground(v, up, 0.01, normals=normals, above=np.array([0.0, 0.0, 0.77])) is None


def _mesh_from_two_rings(f: AnalyticField, look: np.ndarray) -> MeshResult:
    """``pheno mesh`` without a map on ``f``, seen by 12 cameras on each of two rings (0.7 and
    1.6 m high, 2 m out) looking at ``look``."""
    from phenocli.io.transforms import Intrinsics
    from phenocli.meshing.carve import Camera
    from phenocli.nerf.testscene import look_at

    a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    eyes = [[2 * np.cos(t), 2 * np.sin(t), z] for z in (0.7, 1.6) for t in a]
    cams = [Camera(look_at(np.array(e), look), Intrinsics(80.0, 80.0, 64.0, 48.0, 128, 96)) for e in eyes]
    return extract_mesh(f, MeshSettings(resolution=128, texture_size=256, fill_unseen=False, visibility=False),
                        cams)


@pytest.mark.parametrize(("sheet", "thick"), [(1.5, 0.03), (0.25, 0.02)])
def test_haze_sheet_at_the_cameras_and_a_ground_patch(sheet: float, thick: float) -> None:
    """The ground-plane scene's NeRF (issue 14): a sheet of haze 3 m wide at the upper ring of
    cameras (1.6 m, over a tree 1.4 m tall; a third of the mesh) and only a patch of solid ground,
    touching the stem. The ground is the patch, found below where the cameras look; the sheet,
    whose centre lies over the crown but whose faces mostly do not, is not the plant's. Nor is a
    sheet narrower than the crown floating over it (another NeRF of that scene: 0.5 m wide)."""
    centers = [[0, 0, 1.1], [0, 0, 0.35], [-0.5, 0.4, 0.0], [0, 0, 1.6]]
    radii = [[0.45, 0.45, 0.3], [0.04, 0.04, 0.4], [0.8, 0.8, 0.04], [sheet, sheet, thick]]
    f = AnalyticField(centers, radii, [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2], [0.5, 0.4, 0.3], [0.6, 0.7, 0.9]])
    res = _mesh_from_two_rings(f, np.array([0.0, 0.0, 0.77]))
    v, t = res.artefact.vertices, res.artefact.traits
    assert v[:, 2].max() < 1.45  # no sheet
    assert v[:, 2].min() > 0.03 and np.ptp(v[:, 0]) < 1.0  # no ground
    assert t["ground_z"] == pytest.approx(0.04, abs=0.03)
    assert t["height_m"] == pytest.approx(1.36, rel=0.03)
    assert t["crown_diameter_m"] == pytest.approx(0.9, rel=0.05)


def test_a_ground_patch_in_the_shadow_under_a_ring_of_haze() -> None:
    """The lit scene's NeRF trained longer (3784 steps, issue 14): its ground is solid only in a
    patch of about 1 m where the plant's shadow falls, and haze at the upper ring of cameras
    spreads the mesh 2.85 m wide. The patch is the ground: its span is taken against what lies
    below where the cameras look, not against the haze over it (before: no ground found, the
    mesh kept whole, Chamfer 14 %, height +29 %)."""
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = [[1.25 * np.cos(t), 1.25 * np.sin(t), 1.6] for t in a]
    centers = [[0, 0, 1.1], [0, 0, 0.35], [-0.4, 0.35, 0.0], *ring]
    radii = [[0.45, 0.45, 0.3], [0.04, 0.04, 0.4], [0.55, 0.55, 0.04], *[[0.3, 0.3, 0.03]] * len(ring)]
    colors = [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2], [0.5, 0.4, 0.3], *[[0.6, 0.7, 0.9]] * len(ring)]
    res = _mesh_from_two_rings(AnalyticField(centers, radii, colors), np.array([0.0, 0.0, 0.77]))
    v, t = res.artefact.vertices, res.artefact.traits
    assert v[:, 2].max() < 1.45 and np.ptp(v[:, 0]) < 1.0  # no haze, no ground
    assert t["height_m"] == pytest.approx(1.36, rel=0.03)
    assert t["crown_diameter_m"] == pytest.approx(0.9, rel=0.05)


def test_the_plant_is_what_the_cameras_centre_on() -> None:
    """A robot's pass along one side: the optical axes do not cross at the plant, and the point
    nearest to them lies in front of it, where a stub (a weed, a stone) stands. The plant is the
    component that the axes meet first, not the one nearest to that point."""
    from phenocli.io.transforms import Intrinsics
    from phenocli.meshing.carve import Camera
    from phenocli.meshing.ground import look_point
    from phenocli.nerf.testscene import look_at

    eyes = [np.array([x, 2.0, 1.0]) for x in np.linspace(-1.2, 1.2, 9)]
    cams = [Camera(look_at(e, np.array([0.15 * e[0], 0.0, 0.9])), Intrinsics(80.0, 80.0, 64.0, 48.0, 128, 96))
            for e in eyes]
    look = look_point(np.stack([c.c2w for c in cams]))
    assert 0.3 < float(np.hypot(*look[:2])) < 1.2  # in front of the plant
    stub = [look[0], look[1], 0.12]
    f = AnalyticField([[0, 0, 1.1], [0, 0, 0.35], [0, 0, 0.0], stub],
                      [[0.45, 0.45, 0.3], [0.04, 0.04, 0.4], [3.0, 3.0, 0.04], [0.06, 0.06, 0.1]],
                      [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2], [0.5, 0.4, 0.3], [0.4, 0.4, 0.4]])
    res = extract_mesh(f, MeshSettings(resolution=128, texture_size=256, fill_unseen=False, visibility=False),
                       cams)
    t = res.artefact.traits
    assert t["height_m"] == pytest.approx(1.36, rel=0.03)
    assert t["crown_diameter_m"] == pytest.approx(0.9, rel=0.05)


@pytest.mark.parametrize("kind", ["ground", "pass", "rows", "topdown"])
def test_up_is_found_from_the_cameras_in_any_frame(kind: str) -> None:
    """World up from the poses alone, whichever way the world frame is turned: rings (the right
    axes span a plane), passes along a row (they do not: the cameras' own up axis), and a
    top-down pass flown back and forth (the cameras' up axes cancel: they look down)."""
    from scipy.spatial.transform import Rotation

    from phenocli.meshing.ground import up_vector
    from phenocli.nerf.scenes import _poses

    poses = np.stack(_poses(kind, 48, np.array([0.0, 0.0, 0.77])))
    rng = np.random.default_rng(3)
    for _ in range(4):
        M = np.eye(4)
        M[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1.0, 3)).as_matrix()
        M[:3, 3] = rng.uniform(-5e5, 5e5, 3)
        up = up_vector(M @ poses)
        assert float(up @ M[:3, 2]) > np.cos(np.radians(2.0)), (kind, up)
    # a camera's own up axis would have said "along the first line" for the top-down pass
    if kind == "topdown":
        mean_y = poses[:, :3, 1].mean(0)
        assert abs(float(mean_y[2])) < 0.2


def test_the_ground_level_is_where_the_density_is_not_where_the_mesh_cuts() -> None:
    """A NeRF's ground is a soft layer: the iso-surface lies on its upper tail, above where the
    density peaks. The plant's height is measured from the peak (from where a solid ground turns
    opaque: its top), not from the mesh's ground."""
    from phenocli.meshing.ground import GroundPlane, settle_on_density

    step = 0.005
    lo = np.array([-1.0, -1.0, -0.3]) + OFFSET
    z = lo[2] + step * np.arange(121) - OFFSET[2]
    rng = np.random.default_rng(3)
    support = np.column_stack([rng.uniform(-0.8, 0.8, (300, 2)), np.full(300, 0.04)]) + OFFSET
    up = np.array([0.0, 0.0, 1.0])
    spacing = np.array([0.01, 0.01, step])
    for profile, want in [(2.0 * np.exp(-0.5 * ((z - 0.01) / 0.02) ** 2), 0.01),  # soft, never opaque
                          (np.where(z < 0.0, 400.0, 0.0), 0.0)]:  # a solid ground, top at 0
        sigma = np.broadcast_to(profile.astype(np.float32), (201, 201, len(z))).copy()
        g = GroundPlane(up, 0.04 + OFFSET[2], 0.3, support=support)
        level = settle_on_density(g, sigma, lo, spacing, 0.04, 0.5).level
        assert level is not None and level - OFFSET[2] == pytest.approx(want, abs=0.004)
    # no column holds a surface: the mesh's own level stays
    g = GroundPlane(up, 0.04 + OFFSET[2], 0.3, level=0.03 + OFFSET[2], support=support)
    empty = np.zeros((201, 201, len(z)), np.float32)
    assert settle_on_density(g, empty, lo, spacing, 0.04, 0.5).level == pytest.approx(0.03 + OFFSET[2])


def test_a_rough_ground_is_one_layer_not_many_thin_planes() -> None:
    """RANSAC cuts a rough ground's layer (here 8 cm of bumps, inliers within 5 mm) into slices
    that each hold too little of the mesh to be ground; the layer together holds a fifth of it."""
    rng = np.random.default_rng(5)
    ground = np.column_stack([rng.uniform(-1.5, 1.5, (4000, 2)), rng.uniform(0.0, 0.08, 4000)])
    plant = np.column_stack([rng.normal(0, 0.3, (16000, 2)), rng.uniform(0.2, 1.5, 16000)])
    v = np.vstack([ground, plant]) + OFFSET
    normals = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    normals[len(ground):] = np.column_stack([rng.normal(size=(16000, 2)), np.zeros(16000)])
    normals[len(ground):] /= np.linalg.norm(normals[len(ground):], axis=1, keepdims=True)
    g = fit_ground(v, np.array([0.0, 0.0, 1.0]), 0.005, normals=normals)
    assert g is not None and g.normal[2] > 0.99
    assert 0.0 <= g.offset - g.normal @ OFFSET <= 0.09  # within the layer, its top where the mesh is cut
    assert g.level is not None and g.level - g.normal @ OFFSET == pytest.approx(0.04, abs=0.015)


def test_a_crown_in_pieces_over_its_stem_is_the_plants() -> None:
    """Small pieces stacked over the stem with gaps under the cut (a sparse crown that the
    surface level breaks apart) are the plant's; only what floats over a gap is haze."""
    zs = [0.60, 0.77, 0.94, 1.11, 1.28]  # 3 cm gaps, one cell or more at this resolution
    centers = [[0, 0, 0.25], [0, 0, 0.0], *[[0, 0, z] for z in zs], [0.1, 0.0, 1.6]]
    radii = [[0.04, 0.04, 0.25], [1.5, 1.5, 0.04], *[[0.07, 0.07, 0.07]] * len(zs), [0.08, 0.08, 0.015]]
    f = AnalyticField(centers, radii, [[0.45, 0.3, 0.2], [0.5, 0.4, 0.3], *[[0.2, 0.6, 0.2]] * len(zs),
                                       [0.6, 0.7, 0.9]])
    res = _mesh_from_two_rings(f, np.array([0.0, 0.0, 0.7]))
    v = res.artefact.vertices
    assert v[:, 2].max() == pytest.approx(1.35, abs=0.04)  # the top piece, not the haze at 1.6
    for z in zs:
        assert (np.abs(v[:, 2] - z) < 0.02).any()


@pytest.mark.parametrize("offset", [np.zeros(3), OFFSET])
def test_haze_over_the_plant_in_its_box_goes(offset: np.ndarray) -> None:
    """``pheno mesh --instances``: the plant's box, its ground known, reaches a little over the
    crown, and the ground-plane scene's NeRF has haze there (pieces at the upper ring of cameras,
    0.2 m over a crown 1.4 m tall: height +14.8 %, crown +34.6 %). The haze goes; a leaf resting
    on the crown's top stays."""
    plant = [[0, 0, 1.1], [0, 0, 0.35], [0.1, 0.0, 1.42]]
    haze = [[x, y, 1.6] for x, y in ((-0.3, -0.3), (0.3, -0.25), (-0.25, 0.3), (0.3, 0.3))]
    f = AnalyticField(np.array(plant + haze) + offset,
                      [[0.45, 0.45, 0.3], [0.04, 0.04, 0.4], [0.08, 0.08, 0.025], *[[0.2, 0.2, 0.02]] * 4],
                      [[0.2, 0.6, 0.2], [0.45, 0.3, 0.2], [0.2, 0.6, 0.2], *[[0.6, 0.7, 0.9]] * 4])
    lo, hi = offset + np.array([-0.6, -0.6, 0.01]), offset + np.array([0.6, 0.6, 1.7])
    res = extract_mesh(f, MeshSettings(resolution=128, texture_size=256, fill_unseen=False, visibility=False,
                                       separate_ground=False, roi=(tuple(lo), tuple(hi)), ground_z=float(offset[2])))
    v, t = res.artefact.vertices - offset, res.artefact.traits
    assert v[:, 2].max() == pytest.approx(1.445, abs=0.02)  # the leaf on top, no haze
    assert t["height_m"] == pytest.approx(1.445, rel=0.02)
    assert t["crown_diameter_m"] == pytest.approx(0.9, rel=0.05)
