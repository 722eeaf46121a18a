"""Telling the plant from the ground by the mesh itself (``pheno mesh`` without a map or instances).

A NeRF of a plant photographed in a field holds the ground too (issue 14: the ground in the mesh
and a crown "2.6 m" wide for one of 0.93 m). Without a map or a plant box, the plant is what
stands on the ground in the middle of the cameras' view:

1. *up* comes from the cameras (:func:`up_vector`: cameras are held level, so their right axes
   are horizontal), or +z without cameras;
2. the ground is the lowest large plane of the mesh facing up: RANSAC planes (open3d) whose
   normal lies within ``GROUND_TILT_DEG`` of up, among the vertices below where the cameras look,
   the lowest of those whose layer (``GROUND_LAYER``: RANSAC cuts a rough ground's layer into thin
   slices) holds at least ``GROUND_MIN_SHARE`` of them, and the top of that layer;
3. faces within ``clearance`` of that plane (or below it) go; the plant's height is measured from
   the ground's surface, where the field's density has it (``settle_on_density``), not from the
   top of the layer where the mesh is cut;
4. the component that reaches down to the plane and that most cameras' optical axes meet first
   (else the one nearest to the point closest to those axes) is the plant, with every other
   component above the ground whose centre lies over the plant's footprint (its convex hull on
   the ground, grown by ``clean.GROW``): leaves that the surface level cut loose from the stem are the
   plant's too; a flat layer wider than that footprint (haze, a floor over it: ``SHEET``) is not,
   nor are small pieces floating over the plant's top (haze at a ring of cameras: ``FLOATING``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from phenocli.log import get_logger
from phenocli.meshing.clean import gather_loose, remove_unreferenced

__all__ = ["GroundPlane", "drop_floating", "fit_ground", "look_point", "separate_plant", "settle_on_density",
           "up_vector"]

log = get_logger(__name__)
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

RIGHT_PLANE_RATIO = 0.3
"""``up_vector``: the cameras' right axes span a plane where their second singular value is at
least this share of the first (right axes 35 degrees apart or more, about)."""
AGREE_SHARE = 0.9
"""``up_vector``: the cameras' up axes agree (the cameras are held upright) where their mean is at
least this long; shorter, they cancel (a heading that turns between lines of a top-down pass)."""


GROUND_TILT_DEG = 20.0
"""A ground plane faces up within this angle (fields slope a few degrees, SfM's up is rough)."""
GROUND_MIN_SHARE = 0.05
"""A plane must hold this share of the mesh's vertices below where the cameras look (of all of
them without cameras; of the up-facing ones where walls hid the ground) to be ground, not a leaf
or a bench top."""
GROUND_MIN_SPAN = 0.5
"""... and reach across this share of the candidates' horizontal extent (the ground runs under and past
the plant; the flat underside of a crown does not)."""
GROUND_MIN_SPAN_ALL = 0.25
"""... and this share of the whole mesh's (where haze at the cameras spreads it: see
``_fit_ground``)."""
FACING_UP = 0.2
"""The mean cosine between a ground plane's normal and its surface's outward normals: above 0, so
that an underside (of the ground, of the region closing a solid) is not ground. A thin ground
slab whose top and underside share the inlier band averages 0.25-0.45 (the pass scene's NeRF;
0.5 found no ground there); an underside -0.4 to -0.65 (the four NeRF scenes)."""
NADIR_COS = 0.7
"""A top-down pass: the cameras (their median) look within 45 degrees of straight down."""
UPWARD = 0.5
"""Where no ground is found among all vertices, it is looked for among those whose normal is
within 60 degrees of up (a rough ground's normals spread; a wall's are level)."""
GROUND_LAYER = 6.0
"""A rough ground's surface in a NeRF is a layer a few cm thick that RANSAC takes as several
planes: those within this many inlier tolerances above the lowest are the same ground, and the
ground is the layer's top (the infinity scene: planes at -0.022 and +0.005 m, a cut at the
lower one left the ground in the mesh)."""
SUPPORT = 2000
"""At most this many vertices of the ground's layer are kept to settle its level on the density."""
MIN_COLUMNS = 20
"""``settle_on_density`` moves the level only where this many columns hold a surface."""
RANSAC_TRIES = 6
"""Planes looked for, each after removing the last one's inliers."""
FOOTING = 3.0
"""A component stands on the ground when its lowest point is within this many clearances of it."""
FLOATING = 0.25
"""A kept piece no taller than this share of the plant's height, wholly above the top of the
plant's body, is haze floating over it (see ``separate_plant``)."""
SHEET = 0.1
"""A loose component whose height is under this share of its width is a flat layer: wider than the
plant's footprint, it is haze or a floor over the plant, not the plant's (the ground-plane scene's
NeRF: a sheet 2 m wide at the upper ring of cameras, its centre over a crown of 0.9 m); narrower
and floating over the plant, it is haze too (``FLOATING``)."""
LOOK_CAMERAS = 64
"""At most this many cameras (evenly spaced in order) vote for what stands in the middle of the
views: each vote passes over every face."""


@dataclass
class GroundPlane:
    normal: F64
    """(3,) unit normal, pointing up."""
    offset: float
    """The plane is ``x . normal = offset``."""
    share: float
    """Share of the vertices on it."""
    level: float | None = None
    """The ground's surface, ``x . normal = level`` (below ``offset``, the top of the ground's
    layer, where the mesh is cut): what the plant's height is measured from. None: ``offset``.
    From the mesh, the median of its layer's up-facing vertices; :func:`settle_on_density` puts
    it where the field's own density has the surface."""
    support: F64 | None = None
    """(k, 3) up-facing vertices of the ground's layer (at most ``SUPPORT`` of them)."""

    def height(self, x: F64) -> F64:
        """Signed height of points ``(n, 3)`` above the plane (m)."""
        return np.asarray(x @ self.normal - self.offset)

    def z_at(self, xy: F64, surface: bool = False) -> float:
        """World z of the plane at ``xy`` (2,); ``surface``: of the ground's surface (``level``)."""
        n = self.normal
        off = self.level if surface and self.level is not None else self.offset
        return float((off - n[0] * xy[0] - n[1] * xy[1]) / n[2]) if abs(n[2]) > 1e-9 else 0.0


def up_vector(c2w: F64 | None) -> F64:
    """World up from ``(n, 4, 4)`` OpenGL poses, or +z without cameras.

    A camera held level has its right axis (x) horizontal whichever way it looks (nerfstudio's
    "vertical" orientation). Where the right axes span a plane (rings around a plant) up is that
    plane's normal, the right axes' least singular vector; where they are nearly one axis (a pass
    along one side of a row, a top-down pass flown back and forth along lines) up is in the plane
    across it: the cameras' mean up axis (y) there, or, where those cancel (a drone's heading
    turning with each line), the way opposite to where the cameras look. The sign: that of the
    cameras' up axes, or where they do not agree, away from where the cameras look. A nadir
    pass flown all in one heading cannot be told from level cameras looking ahead by the
    rotations alone: it is taken for the latter."""
    if c2w is None or len(c2w) == 0:
        return np.array([0.0, 0.0, 1.0])
    u = c2w[:, :3, 1].mean(0)
    back = c2w[:, :3, 2].mean(0)  # OpenGL: the cameras look down -z
    sv, vt = np.linalg.svd(c2w[:, :3, 0], full_matrices=False)[1:]
    hint = u if np.linalg.norm(u) >= AGREE_SHARE else back
    if len(c2w) >= 3 and sv[1] > RIGHT_PLANE_RATIO * sv[0]:
        n = vt[2]
        return n if float(n @ hint) >= 0 else -n
    w = hint - vt[0] * float(vt[0] @ hint)
    if np.linalg.norm(w) < 1e-6:
        w = u
    norm = float(np.linalg.norm(w))
    return w / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])


def look_point(c2w: F64) -> F64:
    """The point nearest to every camera's optical axis (least squares)."""
    o, f = c2w[:, :3, 3], -c2w[:, :3, 2]
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    P = np.eye(3)[None] - f[:, :, None] * f[:, None, :]
    A, b = P.sum(0), np.einsum("nij,nj->i", P, o)
    return np.linalg.solve(A, b) if len(o) >= 2 and np.linalg.cond(A) < 1e6 else o.mean(0) + f.mean(0)


def _horizontal(up: F64) -> tuple[F64, F64]:
    """Two unit vectors perpendicular to ``up`` and to each other."""
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def fit_ground(v: F64, up: F64, tol: float, seed: int = 0, normals: F64 | None = None,
               above: F64 | None = None, from_above: bool = False) -> GroundPlane | None:
    """The lowest large up-facing plane of the vertices ``v`` (inliers within ``tol`` m), or None.

    With ``normals`` (the vertices' outward normals) a plane counts only where its surface faces
    up: the top of the ground, not its underside or the bottom of the region closing a solid.
    With ``above`` (where the cameras look: the plant stands there) a plane counts only below that
    point: a sheet of haze at the height of a ring of cameras is not the ground the plant stands
    on (the ground-plane scene's NeRF with a transparent far shell: a "ground" at 1.61 m over a
    plant 1.40 m tall). ``from_above``: the cameras look down on the plant from above it (a
    top-down pass); where no ground is found among all vertices, it is looked for among the
    up-facing ones."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    # the ground passes below where the cameras look: what lies above is never a candidate (a
    # sheet there, top and underside, can hold a third of the vertices and every RANSAC try)
    below = np.ones(len(v), bool) if above is None else (v - above) @ up < 0
    g = _fit_ground(v, up, tol, normals, above, below)
    if g is None and normals is not None and from_above:
        # walls (the sides of a region closed as unseen matter, a box's faces) can take every
        # RANSAC try first (a top-down pass, whose ground is rough: six vertical planes, no
        # ground): then only surface that faces up, the ground's top, is looked at
        g = _fit_ground(v, up, tol, normals, above, below & (normals @ up > UPWARD))
    return g


def _fit_ground(v: F64, up: F64, tol: float, normals: F64 | None, above: F64 | None,
                cand: npt.NDArray[np.bool_]) -> GroundPlane | None:
    """``fit_ground`` among the vertices ``cand``."""
    import open3d as o3d

    rest = np.flatnonzero(cand)
    every = rest.copy()
    n_cand = max(len(rest), 1)
    found: list[GroundPlane] = []
    cos_tilt = np.cos(np.radians(GROUND_TILT_DEG))
    origin = v.mean(0)
    e1, e2 = _horizontal(up)
    flat = np.column_stack([v @ e1, v @ e2])
    # the span is taken against the candidates' extent: haze at a ring of cameras above where
    # they look spreads the mesh far wider than the ground under the plant (the lit scene's NeRF
    # at 3784 steps: a ring 2.85 m across at 1.6 m, the ground a patch of 1.05 m in the plant's
    # shadow); and against the whole mesh's, by GROUND_MIN_SPAN_ALL, so that a few bits of a
    # crown below that point are no ground
    extent = float(np.max(np.ptp(flat[every], axis=0))) if len(every) else 0.0
    extent_all = float(np.max(np.ptp(flat, axis=0)))
    for _ in range(RANSAC_TRIES):
        if len(rest) < 3 or len(rest) < GROUND_MIN_SHARE * n_cand:
            break
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v[rest] - origin))
        (a, b, c, d), inl = pc.segment_plane(tol, 3, 200)
        inl = np.asarray(inl, np.int64)
        n = np.array([a, b, c], float)
        norm = float(np.linalg.norm(n))
        n, d = n / norm, d / norm
        if n @ up < 0:
            n, d = -n, -d
        # a rough ground's surface is a layer that RANSAC cuts into slices, each holding a part
        # of it (the topdown scene's NeRF: a slice of 28 % spanning 0.43 of the mesh, the whole
        # layer 0.98; the lit scene's: seven slices of 2-6 %): share and span are the layer's
        off = float(-d + n @ origin)
        slab = every[np.abs(v[every] @ n - off) <= GROUND_LAYER * tol / 2]
        share = len(slab) / n_cand
        span = float(np.max(np.ptp(flat[slab], axis=0))) if len(slab) else 0.0
        faces_up = normals is None or float((normals[rest[inl]] @ n).mean()) > FACING_UP
        under = above is None or float(above @ n) > off
        if (n @ up >= cos_tilt and share >= GROUND_MIN_SHARE and span >= GROUND_MIN_SPAN * extent
                and span >= GROUND_MIN_SPAN_ALL * extent_all
                and faces_up and under):
            found.append(GroundPlane(n, off, share))
        rest = np.delete(rest, inl)
    if not found:
        return None
    # the lowest: the one the vertices' centre stands highest above; then the top of its layer
    above_of = {id(g): float(g.height(origin[None])[0]) for g in found}
    low = max(above_of.values())
    layer = [g for g in found if above_of[id(g)] >= low - GROUND_LAYER * tol]
    top = min(layer, key=lambda g: above_of[id(g)])
    # the mesh is cut at the layer's top; the plant stands on its middle: the median of the
    # surface facing up from the layer's lowest plane to its top (the NeRF scenes' flat ground
    # at 0: tops at 3.5-5 cm, heights 2.4-4.6 % short)
    h = top.height(v[every])
    sel = (h >= above_of[id(top)] - low - tol) & (h <= tol)
    if normals is not None:
        sel &= normals[every] @ top.normal > UPWARD
    if sel.any():
        top.level = top.offset + float(np.median(h[sel]))
        pick = np.flatnonzero(sel)
        top.support = v[every[pick[np.linspace(0, len(pick) - 1, min(len(pick), SUPPORT)).astype(int)]]]
    return top


def settle_on_density(g: GroundPlane, sigma: npt.NDArray[np.float32], lo: F64, spacing: F64,
                      reach: float, iso: float) -> GroundPlane:
    """``g`` with its ``level`` where the field puts the ground's surface under the mesh's ground.

    A NeRF's ground is a soft layer of density: the iso-surface at the level that suits the plant
    lies on its upper tail, a few cm above where the density peaks (the NeRF scenes' flat ground
    at z = 0: the mesh's ground at 3.5-5 cm, the density's peak at 0.3-1.3 cm, and seen from
    straight above the layer stays mostly transparent: optical depth 0.17), and the plant's
    height measured from it is short by that much. Along the normal through each ``support``
    vertex, from ``reach`` (m) above it to three ``reach`` below, through ``sigma`` (a grid from
    ``lo`` with ``spacing``): where the column turns opaque, the depth where its transmittance
    falls to 0.5 (a solid ground's top: the median depth of volume rendering); where it does not,
    the height of its peak density. Over columns whose peak reaches ``iso``, the median of those;
    ``g`` unchanged where there are fewer than ``MIN_COLUMNS``."""
    from scipy.ndimage import map_coordinates

    if g.support is None or len(g.support) == 0:
        return g
    step = float(spacing.min()) / 4
    t = np.arange(reach, -3 * reach - step / 2, -step)
    pts = g.support[:, None, :] + t[None, :, None] * g.normal
    idx = ((pts - lo) / spacing).reshape(-1, 3).T
    s = map_coordinates(sigma, idx, order=1, mode="constant", cval=0.0).reshape(pts.shape[:2])
    ok = s.max(1) >= iso
    if int(ok.sum()) < MIN_COLUMNS:
        return g
    s, pts = s[ok], pts[ok]
    trans = np.exp(-np.cumsum(s * step, axis=1))
    opaque = trans[:, -1] < 0.5
    k = np.where(opaque, np.argmax(trans < 0.5, axis=1), np.argmax(s, axis=1))
    g.level = g.offset + float(np.median(g.height(pts[np.arange(len(k)), k])))
    return g


def _looked_at(cent: F64, labels: I64, n_comp: int, c2w: F64, tol: float) -> F64:
    """Per component (of the faces whose centres are ``cent``), the cameras whose optical axis
    meets it first (within ``tol`` of the axis):
    what stands in the middle of the views. The point nearest to the axes is not enough where
    they do not cross at the plant (a robot's pass along one side: 0.6 m in front of it)."""
    votes = np.zeros(n_comp)
    for T in c2w[np.unique(np.linspace(0, len(c2w) - 1, min(len(c2w), LOOK_CAMERAS)).astype(int))]:
        o, d = T[:3, 3], -T[:3, 2] / np.linalg.norm(T[:3, 2])
        rel = cent - o
        t = rel @ d
        near = (t > 0) & (np.sum(rel * rel, axis=1) - t * t < tol * tol)
        if near.any():
            votes[labels[np.flatnonzero(near)[np.argmin(t[near])]]] += 1
    return votes


def _not_floating(low: F64, high: F64, over: npt.NDArray[np.bool_], main: int,
                  clearance: float) -> npt.NDArray[np.bool_]:
    """``over`` (components kept) less the small pieces floating over the top of the plant's
    body: its ``main`` component and the kept ones taller than ``FLOATING`` of the plant's
    height. The rest, from the lowest up, stay while each begins within ``clearance`` of what
    stands under it; from the first gap on they go. ``low``/``high``: each component's lowest
    and highest height over the ground."""
    over = over.copy()
    body = over & (high - low >= FLOATING * float(high[over].max()))
    body[main] = True
    rest = np.flatnonzero(over & ~body)
    rest = rest[np.argsort(low[rest])]
    reach = np.maximum.accumulate(np.concatenate([[float(high[body].max())], high[rest]]))[:-1]
    gap = low[rest] > reach + clearance
    over[rest[int(np.argmax(gap)):] if gap.any() else rest[:0]] = False
    return over


def drop_floating(v: F64, f: I64, ground: float, clearance: float) -> tuple[F64, I64]:
    """The mesh of a plant's box (``pheno mesh --instances``/``--roi`` with the ground known, z
    up) less the haze floating over the plant: as ``separate_plant`` does without a map, the
    pieces over a gap wider than ``clearance`` above the plant's body (its largest component
    standing within ``FOOTING`` clearances of the ground, and what is tall). The ground-plane
    scene's NeRF in the box of the plant its map's ``pheno detect`` found: haze at the upper
    ring of cameras, 0.2 m over the crown and inside the box's margin: height +14.8 %."""
    import trimesh

    if len(f) == 0:
        return v, f
    labels = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(f), node_count=len(f))
    n_comp = int(labels.max()) + 1
    h = v[:, 2] - ground
    low = np.full(n_comp, np.inf)
    high = np.full(n_comp, -np.inf)
    np.minimum.at(low, labels, h[f].min(1))
    np.maximum.at(high, labels, h[f].max(1))
    size = np.bincount(labels, minlength=n_comp).astype(float)
    standing = low <= FOOTING * clearance
    main = int(np.argmax(np.where(standing, size, -1.0) if standing.any() else size))
    keep = _not_floating(low, high, np.ones(n_comp, bool), main, clearance)
    if keep.all():
        return v, f
    log.info(f"dropped {int((~keep).sum())} pieces floating over the plant")
    return remove_unreferenced(v, f[keep[labels]])


def separate_plant(v: F64, f: I64, c2w: F64 | None, clearance: float,
                   seed: int = 0) -> tuple[F64, I64, GroundPlane | None]:
    """The plant standing on the ground: the mesh without the ground and what is not the plant's
    (see the module's doc); ``clearance`` (m) is the band above the ground that is cut with it.
    Returns the mesh unchanged (and None) where no ground plane is found."""
    import trimesh

    from phenocli.meshing.bake import vertex_normals

    up = up_vector(c2w)
    look = look_point(c2w) if c2w is not None and len(c2w) else None
    from_above = False
    if look is not None and c2w is not None:
        # cameras that look down on the plant from above (a top-down pass) aim at the ground
        # around it: the ground passes below them, not below that point
        lowest = float((c2w[:, :3, 3] @ up).min())
        down = float(np.median(c2w[:, :3, 2] @ up))  # OpenGL: +z points back, away from the view
        from_above = float(look @ up) < lowest - clearance and down > NADIR_COS
        if from_above:
            look = look + up * (lowest - float(look @ up))
    # RANSAC inliers within half the band: the band is cut above the plane, the plane is the surface
    g = fit_ground(v, up, clearance / 2, seed, vertex_normals(v, f) if len(f) else None, look, from_above)
    if g is None or len(f) == 0:
        log.warning("no ground plane found in the mesh: keeping it whole (give --roi)")
        return v, f, None
    h = g.height(v)
    keep = (h[f] > clearance).any(1)
    f = f[keep]
    if len(f) == 0:
        return v[:0], f, g
    labels = trimesh.graph.connected_component_labels(trimesh.graph.face_adjacency(f), node_count=len(f))
    n_comp = int(labels.max()) + 1
    fh = h[f].min(1)
    low = np.full(n_comp, np.inf)
    np.minimum.at(low, labels, fh)
    e1, e2 = _horizontal(g.normal)  # a frame on the ground
    cent = v[f].mean(1)
    xy = np.column_stack([cent @ e1, cent @ e2])
    cnt = np.bincount(labels, minlength=n_comp).astype(float)
    cxy = np.column_stack([np.bincount(labels, xy[:, k], n_comp) for k in range(2)]) / cnt[:, None]
    target = look if look is not None else v.mean(0)
    txy = np.array([target @ e1, target @ e2])
    high = np.full(n_comp, -np.inf)
    np.maximum.at(high, labels, h[f].max(1))
    lo_xy, hi_xy = np.full((n_comp, 2), np.inf), np.full((n_comp, 2), -np.inf)
    np.minimum.at(lo_xy, labels, xy)
    np.maximum.at(hi_xy, labels, xy)
    wide = (hi_xy - lo_xy).max(1)
    sheet = high - low < SHEET * wide
    standing = low <= FOOTING * clearance
    if not standing.any():
        standing[:] = True
    votes = _looked_at(cent, labels, n_comp, c2w, clearance) if c2w is not None else np.zeros(n_comp)
    loose = np.flatnonzero((votes > 0) & ~standing)
    if len(loose):  # a crown cut loose from its stem: its votes are the stem's under it
        st = np.flatnonzero(standing)
        under = st[np.argmin(np.linalg.norm(cxy[loose, None] - cxy[None, st], axis=2), axis=1)]
        np.add.at(votes, under, votes[loose])
        votes[loose] = 0
    if votes.any():
        main = int(np.argmax(votes))
    else:
        dist = np.linalg.norm(cxy - txy, axis=1)
        dist[~standing] = np.inf
        main = int(np.argmin(dist))
    over = np.zeros(n_comp, bool)
    over[main] = True
    corners = np.stack([v[f] @ e1, v[f] @ e2], axis=2)
    over = gather_loose(corners, labels, cxy, over, sheet, wide)
    # small pieces floating over the top of the plant's body (its main part and what is tall
    # among the rest: a crown cut loose from its stem) are haze, not leaves: nothing holds them
    # there (the ground scene's NeRF: haze at the upper ring of cameras broken into a hundred
    # pieces up to 7 cm tall, 0.15 m over the crown; the height +14.6 %). Pieces that stack up
    # from the body's top without a gap (a crown in many pieces over a stem) are the plant's.
    over = _not_floating(low, high, over, main, clearance)
    v2, f2 = remove_unreferenced(v, f[over[labels]])
    log.info(f"ground plane {g.share:.0%} of the mesh; the plant: {int(over.sum())} of {n_comp} components")
    return v2, f2, g
