"""Align a visit to the farm's reference frame: coarse from the plant layout, fine by ICP on the maps.

Coarse: every heading in the search range is tried; for each, the translations that carry a visit
plant onto a registry plant vote in a grid of cells one gate wide (a Hough transform), so the
translation that carries many plants onto plants stands out. The best cells become hypotheses,
each refined by nearest-neighbour Procrustes and scored by its inliers, each inlier weighted by how
well its height and crown agree with the registry plant's once the season's common growth is taken
out. Rows are periodic, so a hypothesis one row or one plant spacing off matches nearly as many
plants: the edges of the layout, its gaps and the plants' own heights and crowns break the tie,
and with maps the ICP on the maps (posts, terrain, ditches are not periodic) decides among the
hypotheses that score within a margin of the best.

All work is done about the registry's centroid, so UTM-sized coordinates keep their millimetres.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from phenocli.errors import InputError
from phenocli.log import get_logger

__all__ = ["AlignParams", "Alignment", "align_layouts", "refine_with_maps"]

F64 = npt.NDArray[np.float64]
log = get_logger(__name__)

MIN_PLANTS = 3
"""Fewer plants than this on either side cannot fix a rotation and a translation with any check."""
ANGLE_CHUNK = 64
"""Headings voted at once (bounds the memory of the vote to ANGLE_CHUNK * n * m translations)."""
PERMUTATIONS = 200
"""Shuffles of the registry's traits that estimate the agreement of unrelated plants."""
PROCRUSTES_ITERATIONS = 8
"""Nearest-neighbour / Procrustes rounds per hypothesis; it settles in three or four."""


@dataclass
class AlignParams:
    """How a visit's plants are aligned to the registry's."""

    max_rotation_deg: float = 180.0
    """Headings searched either side of the registry's (180: all; lower it when visits start near a dock)."""
    gate: float | None = None
    """Inlier and assignment distance (m); default GATE_FRACTION of the registry's median plant spacing."""
    gate_fraction: float = 0.35
    """The default gate as a fraction of the nearest-plant spacing: well under half, so a plant is never
    within the gate of its neighbour's slot."""
    hypotheses: int = 60
    """Coarse vote peaks refined and compared (a periodic planting has a peak per row and plant shift)."""
    trait_sigma: float = 0.2
    """Spread (log units) of a plant's height and crown against the registry's once the season's common
    growth is removed: plants grow at different rates, and detection measures them within ~10 %."""
    min_overlap: float = 0.5
    """Share of the smaller side's plants that must align, else the visit is refused (another farm)."""
    min_agreement: float = 0.5
    """Mean trait agreement (0..1) of the aligned plants below which the visit is refused."""
    min_agreement_z: float = 5.0
    """How many standard deviations the aligned plants' trait agreement must stand above chance
    (the same pairs with the registry's traits shuffled) for them to be these plants: the same
    planting grid on another farm aligns as well, but its plants agree about as well as shuffled
    ones (1 to 3.6 standard deviations on the synthetic seasons), a visit of this farm 6 to 13 above."""
    ambiguity: float = 0.1
    """Hypotheses scoring within this share of the best are compared on the maps (ICP) when given."""
    icp_voxel: float = 0.1
    """Voxel (m) the maps are thinned to for ICP."""
    icp_max_correspondence: float | None = None
    """ICP's correspondence distance (m); default the gate."""
    icp_max_shift: float | None = None
    """ICP may move the coarse result by at most this (m) at the plants; default the gate."""

    def __post_init__(self) -> None:
        if not 0 < self.max_rotation_deg <= 180:
            raise InputError(f"max_rotation_deg must be in (0, 180], got {self.max_rotation_deg}")
        if self.gate is not None and self.gate <= 0:
            raise InputError(f"gate must be > 0, got {self.gate}")
        if not 0 < self.gate_fraction < 0.5:
            raise InputError(f"gate_fraction must be in (0, 0.5), got {self.gate_fraction}")
        for name in ("min_overlap", "min_agreement", "ambiguity"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise InputError(f"{name} must be in [0, 1], got {v}")
        if self.min_agreement_z < 0:
            raise InputError(f"min_agreement_z must be >= 0, got {self.min_agreement_z}")
        if self.hypotheses < 1 or self.trait_sigma <= 0 or self.icp_voxel <= 0:
            raise InputError("hypotheses must be >= 1, trait_sigma and icp_voxel > 0")


@dataclass
class Alignment:
    """The visit-to-registry transform and how it was found."""

    T: F64
    """(4, 4) from the visit's map frame to the registry's."""
    gate: float
    inliers: int
    overlap: float
    agreement: float
    score: float
    runner_up: float
    """Score of the best hypothesis that is not this one (0 when none)."""
    chance: float = 0.0
    """The trait agreement of the same pairs with the registry's traits shuffled."""
    chance_z: float = 0.0
    """How many standard deviations of the shuffles the agreement stands above chance."""
    method: str = "layout"
    icp: dict[str, Any] = field(default_factory=dict)
    n_min: int = 0
    """Plants on the smaller side (visit or registry)."""

    def to_json(self) -> dict[str, Any]:
        return {"method": self.method, "gate_m": self.gate, "inliers": self.inliers, "overlap": self.overlap,
                "trait_agreement": self.agreement, "trait_agreement_by_chance": self.chance,
                "trait_agreement_z": self.chance_z, "score": self.score, "runner_up_score": self.runner_up,
                "icp": self.icp}


def _rot2(theta: float) -> F64:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _kabsch2(a: F64, b: F64) -> tuple[F64, F64]:
    """R (2, 2), t (2,) minimising |R a + t - b|."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, d]) @ U.T
    return R, cb - R @ ca


def _traits(heights: F64, sizes: F64) -> F64:
    """(n, 2) log height and log mean crown width (NaN where unknown)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.column_stack([np.log(heights), np.log(sizes)])


@dataclass
class _Hyp:
    R: F64
    t: F64
    dz: float = 0.0
    """Registry ground minus visit ground at the inlier plants (m)."""
    inliers: int = 0
    agreement: float = 0.0
    score: float = 0.0
    pairs: npt.NDArray[np.intp] = field(default_factory=lambda: np.zeros((0, 2), np.intp))


def _evaluate(h: _Hyp, P: F64, tree: cKDTree, gate: float, fp: F64, fq: F64, sigma: float, pz: F64,
              qz: F64) -> _Hyp:
    """Refine by nearest-neighbour Procrustes, then score: each mutual inlier counts its closeness
    times its trait agreement (after the common growth, the median trait ratio, is removed)."""
    for _ in range(PROCRUSTES_ITERATIONS):
        X = P @ h.R.T + h.t
        d, j = tree.query(X, distance_upper_bound=gate)
        ok = np.isfinite(d)
        if ok.sum() < MIN_PLANTS:
            break
        R, t = _kabsch2(P[ok], tree.data[j[ok]])
        if np.allclose(R, h.R, atol=1e-9) and np.allclose(t, h.t, atol=1e-9):
            break
        h.R, h.t = R, t
    X = P @ h.R.T + h.t
    d, j = tree.query(X, distance_upper_bound=gate)
    ok = np.isfinite(d)
    i_ok = np.flatnonzero(ok)
    # one registry plant takes one visit plant: the nearest of those claiming it
    order = np.argsort(d[i_ok])
    _, first = np.unique(j[i_ok][order], return_index=True)
    keep = i_ok[order][first]
    pairs = np.column_stack([keep, j[keep]])
    h.pairs, h.inliers = pairs, len(pairs)
    if not len(pairs):
        h.score = h.agreement = 0.0
        return h
    h.dz = float(np.median(qz[pairs[:, 1]] - pz[pairs[:, 0]]))
    close = 1.0 - (d[keep] / gate) ** 2
    diff = fp[pairs[:, 0]] - fq[pairs[:, 1]]
    with np.errstate(invalid="ignore"):
        growth = np.nanmedian(diff, axis=0) if np.isfinite(diff).any() else np.zeros(diff.shape[1])
    growth = np.nan_to_num(growth)
    r = np.nan_to_num((diff - growth) / sigma)  # unknown traits neither help nor hurt
    agree = np.exp(-0.5 * (r**2).sum(axis=1))
    h.agreement = float(agree.mean())
    h.score = float((close * agree).sum())
    return h


def _chance_agreement(h: _Hyp, fp: F64, fq: F64, sigma: float) -> tuple[float, float]:
    """The trait agreement the same plant positions would show if the plants were others, as the
    mean and standard deviation over shuffles of the registry's traits among the inlier pairs
    (PERMUTATIONS of them, a fixed seed)."""
    i, j = h.pairs[:, 0], h.pairs[:, 1]
    if len(i) < 2 or not np.isfinite(fp[i]).any() or not np.isfinite(fq[j]).any():
        return 0.0, 0.0
    rng = np.random.default_rng(0)
    perm = np.argsort(rng.random((PERMUTATIONS, len(j))), axis=1)
    diff = fp[i][None] - fq[j][perm]  # (K, n, 2)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a trait unknown everywhere: all-NaN medians
        growth = np.nan_to_num(np.nanmedian(diff, axis=1, keepdims=True))
    r = np.nan_to_num((diff - growth) / sigma)
    agree = np.exp(-0.5 * (r**2).sum(axis=2)).mean(axis=1)
    return float(agree.mean()), float(agree.std())


def _vote(P: F64, Q: F64, angles: F64, cell: float, top: int) -> list[_Hyp]:
    """The ``top`` (heading, translation) cells with the most votes, as hypotheses; a cell's
    neighbours in heading and translation (the same alignment seen again) are suppressed.

    A cell's votes are those of the 2 x 2 block of cells it starts: where the true translation
    lies near a cell's corner, its votes fall into four cells (a quarter each, as on a visit that
    moved by a whole number of cells), and the aliases of a regular planting (the layout shifted by
    a spacing) would outvote every one of them; a block of two cells, under the spacing (``cell``
    is under half of it), still never holds two aliases."""
    votes: list[tuple[int, int, F64]] = []  # (count, heading index, translation)
    per_chunk = 4 * top  # enough that one peak's echoes at nearby headings cannot crowd the others out
    for a0 in range(0, len(angles), ANGLE_CHUNK):
        th = angles[a0:a0 + ANGLE_CHUNK]
        c, s = np.cos(th), np.sin(th)
        RP = np.stack([c[:, None] * P[None, :, 0] - s[:, None] * P[None, :, 1],
                       s[:, None] * P[None, :, 0] + c[:, None] * P[None, :, 1]], axis=-1)  # (A, n, 2)
        D = Q[None, None, :, :] - RP[:, :, None, :]  # (A, n, m, 2)
        k = np.floor(D / cell).astype(np.int64)
        lo = k.reshape(-1, 2).min(axis=0)
        span = k.reshape(-1, 2).max(axis=0) - lo + 2  # a spare cell each way: a block never wraps
        a_idx = np.broadcast_to(np.arange(len(th))[:, None, None], k.shape[:3])
        key = (a_idx * span[0] + (k[..., 0] - lo[0])) * span[1] + (k[..., 1] - lo[1])
        uniq, inv, counts = np.unique(key.ravel(), return_inverse=True, return_counts=True)
        sums = np.zeros((len(uniq), 2))
        np.add.at(sums, inv, D.reshape(-1, 2))
        block = counts.astype(np.int64)
        block_sums = sums.copy()
        for off in (1, int(span[1]), int(span[1]) + 1):  # the cells above, right of and diagonal to each
            at = np.searchsorted(uniq, uniq + off)
            hit = at < len(uniq)
            hit[hit] = uniq[at[hit]] == uniq[hit] + off
            block[hit] += counts[at[hit]]
            block_sums[hit] += sums[at[hit]]
        n_take = min(per_chunk, len(uniq))
        pick = np.argpartition(-block, n_take - 1)[:n_take]
        for u in pick:
            ai = int(uniq[u] // (span[0] * span[1]))
            votes.append((int(block[u]), a0 + ai, block_sums[u] / block[u]))
    votes.sort(key=lambda x: -x[0])
    kept: list[tuple[int, int, F64]] = []
    for v in votes:
        if all(abs(v[1] - w[1]) > 2 or np.abs(v[2] - w[2]).max() > cell for w in kept):
            kept.append(v)
            if len(kept) == top:
                break
    return [_Hyp(_rot2(float(angles[ai])), t) for _, ai, t in kept]


def align_layouts(P3: F64, Q3: F64, params: AlignParams, p_heights: F64 | None = None,
                  q_heights: F64 | None = None, p_sizes: F64 | None = None,
                  q_sizes: F64 | None = None) -> tuple[Alignment, list[_Hyp], F64, F64]:
    """Coarse alignment of a visit's plant centres ``P3`` (n, 3) [x, y, z_ground] to the registry's
    ``Q3`` (m, 3), with the plants' heights and mean crown widths (n,) / (m,) when known.

    Returns the alignment (a rotation about z, the translation, z from the inliers' ground), the
    ranked distinct hypotheses (for the map check), and the two centroids (2,) the hypotheses work
    about (the visit's shift from the origin, the origin). Raises InputError when no hypothesis is
    plausible (another farm, no plants in common).
    """
    P_xy, Q_xy = P3[:, :2], Q3[:, :2]
    n, m = len(P_xy), len(Q_xy)
    if n < MIN_PLANTS or m < MIN_PLANTS:
        raise InputError(f"cannot align: {n} plants in the visit and {m} in the registry "
                         f"(at least {MIN_PLANTS} each are needed)")
    origin = Q_xy.mean(axis=0)
    P = P_xy - P_xy.mean(axis=0)
    p_shift = P_xy.mean(axis=0) - origin
    Q = Q_xy - origin
    nn = cKDTree(Q).query(Q, k=2)[0][:, 1]
    gate = params.gate if params.gate is not None else params.gate_fraction * float(np.median(nn))
    radius = float(np.linalg.norm(P, axis=1).max())
    step = min(gate / max(radius, gate), math.radians(2.0))  # a heading step moves the farthest plant < gate
    lim = math.radians(params.max_rotation_deg)
    angles = np.arange(-lim, lim + 1e-12, step) if params.max_rotation_deg < 180 else np.arange(-math.pi, math.pi, step)
    hyps = _vote(P, Q, angles, gate, params.hypotheses)
    nanh = np.full(n, np.nan)
    fp = _traits(p_heights if p_heights is not None else nanh, p_sizes if p_sizes is not None else nanh)
    fq = _traits(q_heights if q_heights is not None else np.full(m, np.nan),
                 q_sizes if q_sizes is not None else np.full(m, np.nan))
    tree = cKDTree(Q)
    scored = [_evaluate(h, P, tree, gate, fp, fq, params.trait_sigma, P3[:, 2], Q3[:, 2]) for h in hyps]
    scored.sort(key=lambda h: -h.score)
    distinct: list[_Hyp] = []
    for h in scored:  # hypotheses that converged onto one another are one
        if all(np.abs(h.t - g.t).max() > gate / 2 or abs(math.atan2(h.R[1, 0], h.R[0, 0])
                                                         - math.atan2(g.R[1, 0], g.R[0, 0])) > step
               for g in distinct):
            distinct.append(h)
    best = distinct[0]
    overlap = best.inliers / min(n, m)
    T = _to_T(best, p_shift, origin)
    chance, chance_sd = _chance_agreement(best, fp, fq, params.trait_sigma)
    z = (best.agreement - chance) / max(chance_sd, 1e-9)
    al = Alignment(T, gate, best.inliers, overlap, best.agreement, best.score,
                   distinct[1].score if len(distinct) > 1 else 0.0, chance, z, n_min=min(n, m))
    traits_known = bool(np.isfinite(fp).any() and np.isfinite(fq).any())
    if (best.inliers < MIN_PLANTS or overlap < params.min_overlap or best.agreement < params.min_agreement
            or (traits_known and z < params.min_agreement_z)):
        raise InputError(
            f"no plausible alignment of this visit to the registry: the best aligns {best.inliers} of "
            f"{min(n, m)} plants (needs {params.min_overlap:.0%}) with trait agreement {best.agreement:.2f}, "
            f"{z:.1f} standard deviations above chance ({chance:.2f}; needs {params.min_agreement:.2f} and "
            f"{params.min_agreement_z:.1f}); is it a visit of another farm?")
    return al, distinct, p_shift, origin


def _to_T(h: _Hyp, p_shift: F64, origin: F64) -> F64:
    """4x4 (visit map -> registry) of a hypothesis found on centred sets: x_reg = R (x - c_p) + t + origin,
    with c_p = p_shift + origin the visit's centroid."""
    T = np.eye(4)
    T[:2, :2] = h.R
    c_p = p_shift + origin
    T[:2, 3] = h.t + origin - h.R @ c_p
    T[2, 3] = h.dz
    return T


def refine_with_maps(al: Alignment, hyps: list[_Hyp], p_shift: F64, origin: F64, visit_map: F64,
                     ref_map: F64, P3: F64, params: AlignParams) -> Alignment:
    """Pick among the hypotheses within ``ambiguity`` of the best by ICP on the maps and refine the
    winner's transform; ``visit_map`` / ``ref_map`` (k, 3) points in their own frames, ``P3`` (n, 3)
    the visit's plant centres (to bound how far ICP may move them)."""
    import open3d as o3d

    o3 = np.array([origin[0], origin[1], float(np.median(ref_map[:, 2]))])
    max_corr = params.icp_max_correspondence or al.gate
    max_shift = params.icp_max_shift or al.gate

    def cloud(xyz: F64) -> Any:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz - o3))
        pc = pc.voxel_down_sample(params.icp_voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * params.icp_voxel, max_nn=30))
        return pc

    tgt = cloud(ref_map)
    src = cloud(visit_map)  # visit points, centred by the registry's origin too (only a shift)
    shift = np.eye(4)
    shift[:3, 3] = -o3
    unshift = np.eye(4)
    unshift[:3, 3] = o3
    cands = [h for h in hyps if h.score >= al.score * (1 - params.ambiguity)]
    results = []
    for h in cands:
        T0 = _to_T(h, p_shift, origin)
        T_c = shift @ T0 @ unshift  # in the centred frames
        reg = o3d.pipelines.registration.registration_icp(
            src, tgt, max_corr, T_c, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=40))
        T_f = unshift @ np.asarray(reg.transformation) @ shift
        move = np.linalg.norm((P3 @ T_f[:3, :3].T + T_f[:3, 3])[:, :2] - (P3[:, :2] @ T0[:2, :2].T + T0[:2, 3]),
                              axis=1).max()
        results.append((float(reg.fitness), float(reg.inlier_rmse), T_f, T0, move, h))
    results.sort(key=lambda r: (-r[0], r[1]))
    fit, rmse, T_f, T0, move, h = results[0]
    runner = max((g.score for g in hyps if g is not h), default=0.0)
    out = Alignment(T_f, al.gate, h.inliers, h.inliers / al.n_min, h.agreement, h.score, runner, al.chance,
                    al.chance_z, "layout+icp",
                    {"fitness": fit, "inlier_rmse_m": rmse, "shift_at_plants_m": float(move),
                     "hypotheses_compared": len(results),
                     "fitness_of_others": [r[0] for r in results[1:]]}, al.n_min)
    if move > max_shift:
        log.warning("ICP on the maps moved the plants %.2f m from the layout's alignment (more than %.2f m); "
                    "keeping the layout's", move, max_shift)
        out.T, out.method = T0, "layout"
    return out
