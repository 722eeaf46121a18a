"""Crown traits of a plant mesh (phenocli.meshing.traits) on synthetic plants whose crown is known:
an ellipsoid crown on a stem, with what a NeRF's mesh also holds around a plant (a ground slab wider
than the crown, a neighbour's leaf beside it)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
import trimesh

from phenocli.meshing.traits import plant_traits, robust_widths

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
CROWN = (0.30, 0.25, 0.20)  # the crown's semi-axes (m): 0.6 x 0.5 m wide
CROWN_Z = 0.8
OFFSET = np.array([500000.0, 4000000.0, 120.0])  # UTM-sized map coordinates


def _crown() -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=4)
    m.apply_scale(CROWN)
    m.apply_translation([0.0, 0.0, CROWN_Z])
    return m


def _stem() -> trimesh.Trimesh:
    s = trimesh.creation.cylinder(radius=0.015, height=0.66, sections=12)
    s.apply_translation([0.0, 0.0, 0.33])
    return s


def _slab() -> trimesh.Trimesh:
    """The ground and the haze on it that a mesh keeps: 1.4 m wide, 8 cm thick."""
    b = trimesh.creation.box(extents=[1.4, 1.4, 0.08])
    b.apply_translation([0.1, -0.05, 0.04])
    return b


def _leaf() -> trimesh.Trimesh:
    """A neighbour's leaf, 14 x 7 cm, 15 cm out from the crown's edge at the crown's height."""
    b = trimesh.creation.box(extents=[0.14, 0.07, 0.004])
    b.apply_translation([CROWN[0] + 0.15 + 0.07, 0.05, CROWN_Z])
    return b


def _mesh(*parts: trimesh.Trimesh, yaw_deg: float = 0.0, offset: F64 | None = None) -> tuple[F64, I64]:
    m = trimesh.util.concatenate(list(parts))
    m.apply_transform(trimesh.transformations.rotation_matrix(np.radians(yaw_deg), [0, 0, 1]))
    v = np.asarray(m.vertices, np.float64) + (np.zeros(3) if offset is None else offset)
    return v, np.asarray(m.faces, np.int64)


def _feret(xy: F64) -> float:
    """The largest extent of every vertex: what crown_diameter_m measured before."""
    from scipy.spatial import ConvexHull

    h = xy[ConvexHull(xy).vertices]
    return float(np.linalg.norm(h[:, None] - h[None], axis=2).max())


def test_the_crown_is_measured_not_the_ground_or_a_neighbour() -> None:
    v, f = _mesh(_crown(), _stem(), _slab(), _leaf())
    assert _feret(v[:, :2]) > 1.5 * 2 * CROWN[0]  # the whole mesh is far wider than the crown
    t = plant_traits(v, f, ground_z=0.0)
    assert t["crown_diameter_m"] == pytest.approx(2 * CROWN[0], rel=0.03)
    assert t["crown_diameter_perpendicular_m"] == pytest.approx(2 * CROWN[1], rel=0.03)
    assert t["crown_area_m2"] == pytest.approx(np.pi * CROWN[0] * CROWN[1], rel=0.03)
    # the crown's base lies between the stem's top half and the crown's lowest point
    assert 0.4 < t["crown_base_height_m"] < CROWN_Z - CROWN[2] + 0.05
    assert t["height_m"] == pytest.approx(CROWN_Z + CROWN[2], abs=1e-6)
    # the crown alone, as a truth mesh would be, gives the same crown
    alone = plant_traits(*_mesh(_crown(), _stem()), ground_z=0.0)
    for k in ("crown_diameter_m", "crown_diameter_perpendicular_m", "crown_area_m2"):
        assert t[k] == pytest.approx(alone[k], rel=0.01), k


def test_the_traits_hold_in_map_coordinates() -> None:
    """Rotated and at UTM-sized coordinates: the same traits."""
    base = plant_traits(*_mesh(_crown(), _stem(), _slab(), _leaf()), ground_z=0.0)
    t = plant_traits(*_mesh(_crown(), _stem(), _slab(), _leaf(), yaw_deg=37.0, offset=OFFSET),
                     ground_z=float(OFFSET[2]))
    for k in ("crown_diameter_m", "crown_diameter_perpendicular_m", "crown_area_m2", "height_m"):
        assert t[k] == pytest.approx(base[k], rel=0.01), k
    assert t["crown_base_height_m"] == pytest.approx(base["crown_base_height_m"], abs=0.03)


def test_a_crown_down_to_the_ground_is_kept_whole() -> None:
    """A bush without a stem: no crown base above the ground; the ground's own surface is left out."""
    bush = trimesh.creation.icosphere(subdivisions=4)
    bush.apply_scale([0.4, 0.35, 0.3])
    bush.apply_translation([0.0, 0.0, 0.28])
    ground = trimesh.creation.box(extents=[2.0, 2.0, 0.02])
    ground.apply_translation([0.0, 0.0, -0.01])
    t = plant_traits(*_mesh(bush, ground), ground_z=0.0)
    assert t["crown_base_height_m"] < 0.1
    assert t["crown_diameter_m"] == pytest.approx(0.8, rel=0.03)
    assert t["crown_diameter_perpendicular_m"] == pytest.approx(0.7, rel=0.03)


def test_a_crown_in_two_large_pieces_keeps_both() -> None:
    """A crown the mesh broke in two (each half a large share): both halves are the crown."""
    a, b = _crown(), _crown()
    a.apply_translation([-0.4, 0.0, 0.0])
    b.apply_translation([0.4, 0.0, 0.0])
    t = plant_traits(*_mesh(a, b, _stem()), ground_z=0.0)
    assert t["crown_diameter_m"] == pytest.approx(0.8 + 2 * CROWN[0], rel=0.03)


def test_robust_widths_leave_out_the_tails() -> None:
    """On a disc's points the spread is the diameter less the quantile's share; q = 0 is the
    extent, whatever the direction of the disc's long axis."""
    rng = np.random.default_rng(0)
    r, th = np.sqrt(rng.uniform(size=20000)), rng.uniform(0, 2 * np.pi, 20000)
    yaw = np.radians(23.0)
    xy = np.stack([2.0 * r * np.cos(th), r * np.sin(th)], 1) @ np.array([[np.cos(yaw), np.sin(yaw)],
                                                                        [-np.sin(yaw), np.cos(yaw)]])
    d0, p0 = robust_widths(xy, 0.0)
    assert d0 == pytest.approx(4.0, rel=0.005) and p0 == pytest.approx(2.0, rel=0.01)
    d, p = robust_widths(np.vstack([xy, [[30.0, 0.0]]]))  # one far stray point does not count
    assert 0.9 * 4.0 < d < 4.0 and 0.9 * 2.0 < p < 2.0


def _shell(v: F64, f: I64, cell: float = 0.01) -> tuple[F64, I64]:
    """What a NeRF's mesh makes of a leaf crown: the leaves' occupancy at ``cell``, closed and filled,
    through marching cubes: a shell round the crown with nothing inside."""
    from scipy import ndimage
    from skimage.measure import marching_cubes

    p, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), 400000, seed=1)
    lo = p.min(axis=0) - 5 * cell
    idx = np.floor((p - lo) / cell).astype(int)
    g = np.zeros(idx.max(axis=0) + 6, bool)
    g[tuple(idx.T)] = True
    g = ndimage.binary_fill_holes(ndimage.binary_closing(g))
    sv, sf, _, _ = marching_cubes(g.astype(np.float32), 0.5)
    return sv * cell + lo, np.asarray(sf, np.int64)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_leaf_crown_and_its_shell_read_the_same_crown(seed: int) -> None:
    """A crown of 700 leaves (most of them inside it) and the shell round them that a NeRF's mesh
    holds read nearly the same diameters: the share of the surface left out at each end is small,
    since the shell has all its surface at the edge (at 1 % it read them 4.6 and 6.8 % apart)."""
    from phenocli.nerf.scenes import plant_mesh

    parts = plant_mesh(seed=seed)
    n = np.cumsum([0] + [len(p[0]) for p in parts])
    v = np.concatenate([p[0] for p in parts])
    f = np.concatenate([p[1] + k for p, k in zip(parts, n[:-1], strict=True)]).astype(np.int64)
    leaves = plant_traits(v, f, ground_z=0.0)
    shell = plant_traits(*_shell(v, f), ground_z=0.0)
    for k in ("crown_diameter_m", "crown_diameter_perpendicular_m"):
        assert shell[k] == pytest.approx(leaves[k], rel=0.035), k


def test_a_small_floater_beside_the_crown_is_not_the_crown() -> None:
    """Specks a NeRF's mesh keeps in the air beside the crown (8 mm, 25 cm out from its edge: too
    small to hold one of the samples the crown's pieces are found on) are not the crown: they
    neither widen its hull nor its spread."""
    specks = []
    for k, (dx, dy) in enumerate([(1, 0), (0, -1), (-0.7, 0.7)]):
        s = trimesh.creation.icosphere(subdivisions=1, radius=0.004)
        s.apply_translation([dx * (CROWN[0] + 0.25), dy * (CROWN[1] + 0.25), CROWN_Z + 0.05 * k])
        specks.append(s)
    t = plant_traits(*_mesh(_crown(), _stem(), *specks), ground_z=0.0)
    alone = plant_traits(*_mesh(_crown(), _stem()), ground_z=0.0)
    assert t["crown_hull_area_m2"] == pytest.approx(alone["crown_hull_area_m2"], rel=0.01)
    assert t["crown_diameter_m"] == pytest.approx(alone["crown_diameter_m"], rel=0.01)
