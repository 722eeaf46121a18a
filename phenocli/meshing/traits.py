"""Phenotypic traits of a plant mesh (metres, square metres, cubic metres).

The crown traits measure the crown, not every vertex of the mesh: a mesh made from a NeRF also
holds what stood around the plant (the ground or pot under it, haze, a neighbour's leaf, small
floaters), and the largest extent of every vertex measures those. :func:`crown_part` keeps the
crown and :func:`plant_traits` measures its spread robustly; truth meshes go through the same
functions (``phenocli.evaluation.mesh``, ``phenocli.synth.visits``), so a mesh and its truth are
compared by one definition.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["CrownPart", "crown_part", "plant_traits", "robust_widths"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

N_SAMPLES = 20000
"""Area-weighted surface samples a plant is measured on: 60 in each EXTENT_QUANTILE tail of the
spread, so the spread moves by a few millimetres at most from one seed to another."""
GROUND_CLEARANCE_M = 0.03
"""Surface this close above ``ground_z`` is ground, not plant: the ground the map gives is good to a
few centimetres, and marching cubes puts the NeRF's ground surface up to a cell above it."""
CROWN_SLICES = 40
"""Height slices of the surface profile that finds the crown's base: a bare stem or trunk as short as
a fortieth of the plant's height still shows as a slice of its own."""
NECK_FRACTION = 0.25
"""A slice with less surface than this share of the fullest slice above it is below the foliage: a
stem carries a small fraction of a crown's surface per height (a 2.5 cm stem under a 50 cm crown:
5 %), while the slices inside a crown, even one of loose leaves, hold over a third of the fullest
(the issue-14 plant of 700 leaves: 37 %)."""
MIN_CROWN_SHARE = 0.25
"""The crown holds at least this share of the plant's surface: a gap with less above it lies under a
stray leaf or floater over the crown, not under the crown itself."""
PIECE_GAP_REL = 0.1
"""Pieces of the crown farther than this share of the plant's height from each other are separate
(a twig or petiole is shorter): a neighbour's leaf or a floater, not the plant's foliage."""
MIN_PIECE_SHARE = 0.1
"""A separate piece with at least this share of the largest piece's surface is kept as crown (a
crown the mesh broke in two); smaller ones are a leaf or a floater that is not the plant."""
CLUSTER_POINTS = 2000
"""Samples the pieces are found on (the rest take their nearest one's piece): a leaf of 1 % of the
crown's surface still holds about 20, and the pairs within the gap stay few enough to join quickly."""
EXTENT_QUANTILE = 0.003
"""The crown's spread along a direction leaves out this share of its surface at each end: a stray
leaf tip or speck the mesh kept (:func:`crown_part`'s pieces leave out what stands apart) does not
set it, as LiDAR canopy heights take a high percentile rather than the highest return. A larger
share makes the spread depend on how the surface fills the crown: a leaf soup holds most of its
leaves inside the crown and a NeRF's mesh only the shell round them, and at 1 % the shell of the
same 700 leaves read +2.4..+6.8 % wider than the leaves (the issue-14 plant, seeds 0-3; now
+1.5..+3.0 %). Down to the extent (0), the mesh's surface a cell or two outside the crown's sets
it (the demo's plants: up to +5.0 %). Over the twelve NeRF meshes of ``bench_nerf --only mesh``
(four scenes, with and without a map) and ``make demo`` (four plants) the crown's error against
its truth is at most 2.9 % (mean 1.0 %) at this share, 4.6 % (2.7 %) at 1 % and 5.0 % (3.0 %) at
the extent."""
N_DIRECTIONS = 180
"""Directions (1 degree apart) the largest spread is searched over: the widest spread is then found
to within (1 - cos 0.5 deg), under 0.01 %."""


@dataclass
class CrownPart:
    """The crown of a plant mesh: its faces (``vertices`` (n, 3) float64, ``faces`` (m, 3) int64,
    the input's frame), ``samples`` (k, 3) float64 area-weighted points of its surface, and the
    height of its base above the ground (m)."""

    vertices: F64
    faces: I64
    samples: F64
    base_height: float


def _footprint_area(v: F64, f: I64, cell: float) -> float:
    """Area within the outline of the faces projected on the ground: vertical rays cast down on a
    grid of ``cell`` metres (open3d), each ray that hits the mesh counts one cell, and so does each
    cell the hit cells enclose (a crown's projection area is all that lies within its outline, the
    gaps between its leaves too)."""
    import open3d as o3d
    from scipy import ndimage

    lo = v.min(axis=0)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor((v - lo).astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    ext = v.max(axis=0) - lo
    nx, ny = (np.ceil(ext[:2] / cell).astype(int) + 1).tolist()
    X, Y = np.meshgrid((np.arange(nx) + 0.5) * cell, (np.arange(ny) + 0.5) * cell)
    rays = np.zeros((nx * ny, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = X.ravel(), Y.ravel(), ext[2] + 1.0, -1.0
    hit = np.isfinite(rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).reshape(ny, nx)
    hit = ndimage.binary_fill_holes(hit)  # gaps the foliage encloses are inside the crown's outline
    return float(hit.sum()) * cell * cell


def robust_widths(xy: F64, q: float | None = None) -> tuple[float, float]:
    """The largest spread of points ``xy`` (n, 2) over all horizontal directions, and the spread
    across that direction; a spread is the distance between the ``q`` and ``1 - q`` quantiles of
    the points' projections (``q = 0``: the extent, the largest of which is the Feret diameter;
    None: EXTENT_QUANTILE)."""
    q = EXTENT_QUANTILE if q is None else q
    th = np.linspace(0.0, np.pi, N_DIRECTIONS, endpoint=False)
    proj = np.sort(np.stack([np.cos(th), np.sin(th)], axis=1) @ (xy - xy.mean(axis=0)).T, axis=1)
    k = round(q * (proj.shape[1] - 1))  # the quantiles' ranks (a full sort is faster than two partitions)
    w = proj[:, -1 - k] - proj[:, k]
    i = int(np.argmax(w))
    return float(w[i]), float(w[(i + N_DIRECTIONS // 2) % N_DIRECTIONS])


def _crown_base(h: F64, top: float, floor: float) -> float:
    """Height of the crown's base from the samples' heights ``h`` above the ground: going down from
    the top, the highest slice whose surface falls under NECK_FRACTION of the fullest slice above it,
    with at least MIN_CROWN_SHARE of the surface above; ``floor`` where there is none (a crown down to
    the ground: a bush, a crop)."""
    edges = np.linspace(floor, top, CROWN_SLICES + 1)
    a = np.histogram(h, bins=edges)[0].astype(np.float64)
    fullest_above = np.maximum.accumulate(a[::-1])[::-1]
    share_above = np.r_[np.cumsum(a[::-1])[::-1][1:], 0.0] / max(a.sum(), 1.0)
    neck = np.nonzero((a < NECK_FRACTION * fullest_above) & (share_above >= MIN_CROWN_SHARE))[0]
    return float(edges[neck.max() + 1]) if len(neck) else floor


def _main_pieces(p: F64, gap: float, seed: int) -> npt.NDArray[np.bool_]:
    """Which samples ``p`` (n, 3) lie on the crown's main pieces: the samples are joined where they
    are closer than ``gap``; the largest piece and those with MIN_PIECE_SHARE of its samples stay."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    k = min(CLUSTER_POINTS, len(p))
    sub = p[np.random.default_rng(seed).choice(len(p), k, replace=False)]
    tree = cKDTree(sub)
    pairs = tree.query_pairs(gap, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(k, k))
    _, lab = connected_components(graph, directed=False)
    dist, near = tree.query(p)
    lab = lab[near]
    size = np.bincount(lab)
    keep = size >= MIN_PIECE_SHARE * size.max()
    # a sample farther than the gap from every one the pieces were found on lies on a piece too
    # small to hold one of them (a floater), not on the piece of its nearest
    return np.asarray(keep[lab] & (dist <= gap), dtype=bool)


def crown_part(v: F64, f: I64, ground_z: float, seed: int = 0) -> CrownPart:
    """The crown of a plant mesh (``v`` (n, 3) float64, ``f`` (m, 3) int64, z up, ``ground_z`` the
    ground under the plant): the surface above the crown's base and GROUND_CLEARANCE_M above the
    ground, less the separate small pieces (see the module's constants).

    The crown's base is where the surface per height, going down from the top, falls to a stem's:
    what is under it (a stem or trunk, a pot, the ground and the haze the NeRF kept on it) is not
    the foliage. The whole mesh is returned where nothing would be left."""
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    p, _ = trimesh.sample.sample_surface(m, N_SAMPLES, seed=seed)
    p = np.asarray(p, np.float64)
    h = p[:, 2] - ground_z
    top = float(max(v[:, 2].max() - ground_z, GROUND_CLEARANCE_M))
    above = h >= GROUND_CLEARANCE_M
    if above.sum() < CROWN_SLICES:  # nothing stands on the ground: measure what there is
        return CrownPart(v, f, p, 0.0)
    base = max(_crown_base(h[above], top, GROUND_CLEARANCE_M), GROUND_CLEARANCE_M)
    cv, cf = v, f
    if base > float(v[:, 2].min() - ground_z):
        cut = trimesh.intersections.slice_mesh_plane(m, [0.0, 0.0, 1.0], [0.0, 0.0, ground_z + base])
        cv, cf = np.asarray(cut.vertices, np.float64), np.asarray(cut.faces, np.int64)
    cp = p[h >= base]
    if len(cf) == 0 or len(cp) < CROWN_SLICES:
        return CrownPart(v, f, p, 0.0)
    gap = PIECE_GAP_REL * top
    on = _main_pieces(cp, gap, seed)
    if not on.all():
        from scipy.spatial import cKDTree

        # a face stays with the piece of the sample nearest its centre, and goes where that is
        # farther than the gap (a floater too small to hold a sample)
        dist, near = cKDTree(cp).query(cv[cf].mean(axis=1))
        cf = cf[on[near] & (dist <= gap)]
        used = np.unique(cf)
        remap = np.full(len(cv), -1, np.int64)
        remap[used] = np.arange(len(used))
        cv, cf, cp = cv[used], remap[cf], cp[on]
    return CrownPart(cv, cf, cp, base)


def plant_traits(v: F64, f: I64, ground_z: float | None = None, cell: float = 0.005) -> dict[str, Any]:
    """Height above the ground, crown diameters, projected crown area, volumes, surface area.

    ``ground_z`` is the ground under the plant (from the map or the instance); without it the
    lowest vertex is taken. ``v`` (n, 3) float64 with z up, ``f`` (m, 3) int64.

    - ``height_m``: the highest vertex above the ground.
    - ``crown_diameter_m``: the crown's largest horizontal spread, leaving out EXTENT_QUANTILE of
      its surface at each end (:func:`robust_widths` on :func:`crown_part`'s samples, whose
      pieces leave out the stem, the ground, a neighbour's leaf and floaters);
      ``crown_diameter_perpendicular_m`` the spread across that direction.
    - ``crown_base_height_m``: the crown's base above the ground (0 for a crown down to it).
    - ``crown_area_m2``: the crown's projection area, all within the outline of its faces projected
      on the ground (``cell`` metres a cell); ``crown_hull_area_m2`` the convex hull of it.
    - ``hull_volume_m3``, ``surface_area_m2``, ``volume_m3`` (where watertight), ``faces``: of the
      whole mesh."""
    import trimesh
    from scipy.spatial import ConvexHull

    m = trimesh.Trimesh(v, f, process=False)
    g = float(v[:, 2].min()) if ground_z is None else float(ground_z)
    # measured about the plant's own middle: map coordinates of UTM size keep their precision
    o = np.array([*v[:, :2].mean(axis=0), 0.0])
    crown = crown_part(v - o, f, g)
    dmax, dperp = robust_widths(crown.samples[:, :2])
    out: dict[str, Any] = {
        "height_m": float(v[:, 2].max() - g),
        "ground_z": g,
        "crown_diameter_m": dmax,
        "crown_diameter_perpendicular_m": dperp,
        "crown_base_height_m": crown.base_height,
        "crown_area_m2": _footprint_area(crown.vertices, crown.faces, cell),
        "crown_hull_area_m2": float(ConvexHull(crown.vertices[:, :2]).volume),
        "hull_volume_m3": float(ConvexHull(v).volume),
        "surface_area_m2": float(m.area),
        "watertight": bool(m.is_watertight),
        "volume_m3": float(abs(m.volume)) if m.is_watertight else None,
        "faces": len(f),
    }
    return out
