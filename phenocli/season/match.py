"""Plant identity across visits: a visit's instances get the farm-wide ids of the registry.

The visit is aligned to the registry (``season.register``), its plants are carried into the
registry's frame and assigned to the registry's plants by the Hungarian method on their distances,
pairs farther apart than the gate left unassigned. A visit plant left over is new (a fresh
``farm_id``), a registry plant left over is missing this visit. The registry is extended: each
matched plant's position becomes the mean over the visits that saw it, new plants are added, and
the visit's transform is recorded. Without a registry the visit starts one, in its own frame.

Whether a visit plant is the registry plant in its slot, or a new plant put where a removed one
stood, is told by its traits: plants only grow, each visit by a share the season has in common
(a registry plant last seen n visits ago has grown n times), so a plant measured far shorter, or
far taller, or with a crown far from the registry plant's after that growth is another plant. The
fall is gated tighter than the rise: overhang only adds height. The assignment cost holds the
distance and the trait residual together, so where two registry plants share a slot the visit
plant takes the one it resembles; and a registry plant whose slot a plant first seen after it has
taken (it was removed and the slot replanted) is not matched again.

With the visit's map, a registry plant not seen is told apart: missed by the detector (its stem,
trunk or pot still stands in the map) or taken out (``bare_spots``: the map shows ground there and
nothing standing on it up to half its height). A plant taken out is marked ``removed`` in the
registry and is not matched again, so a young plant put in its slot later is new even where the
grown neighbours' crowns close over it and make it read as tall as the plant taken out would be;
a plant only missed keeps its id for when it is seen again.

A young plant between grown neighbours is measured by its box as tall as the neighbours' crowns
that overhang it; with the map (``--map``) a plant's height is the top of its points that lie
less than ``own_reach`` of the way toward every neighbouring plant, where the neighbours' crowns
do not reach (``own_heights``). Matched instances carry it as ``height_own``; the registry keeps
it as the plant's height, and the alignment's trait check uses it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from phenocli.errors import InputError
from phenocli.io.instances import InstanceSet
from phenocli.io.registry import Matched, MatchedInstance, RegisteredPlant, Registry, VisitRecord
from phenocli.log import get_logger
from phenocli.season.register import Alignment, AlignParams, align_layouts, refine_with_maps

__all__ = ["MatchParams", "match_files", "match_visit", "own_heights"]

F64 = npt.NDArray[np.float64]
log = get_logger(__name__)
UNASSIGNABLE = 1e9
"""Cost of a pair beyond the gate in the assignment (never chosen over a pair within it)."""
NEIGHBOURS = 8
"""Nearest plants that can overhang a plant: in a planting grid the two along its row, the three
across each neighbouring row and spares for gaps and staggered rows."""
SPLIT_FRACTION = 0.5
"""Two instances nearer than this share of the median plant spacing are one plant the detector
split (plants stand a spacing apart): the other's points are this plant's, not a neighbour's."""
ROW_ANGLE_DEG = 30.0
"""Neighbours within this angle of the line through a plant and its nearest one stand in its row
(rows bend far less from plant to plant; the next row's plants lie 45 degrees off or more)."""
GROUND_CLEARANCE = 0.02
"""Map points this close above a plant's ground (m) are the ground itself, not the plant."""
BARE_REACH = 0.35
"""A missing plant's spot is the disc of this share of its crown width about its stem: its stem,
trunk or pot and the base of its crown stand there."""
BARE_BAND = 0.5
"""... up to this share of its height above its ground (a grown neighbour's crown overhangs a
young plant's spot higher up, from about two thirds of its own height)."""
BARE_FLOOR = 0.05
"""Returns less than this above the spot's ground (m) are the ground (and short cover), and at
least ``BARE_MIN_GROUND`` of them show that the scan saw the spot."""
BARE_MIN_GROUND = 5
"""Ground returns a spot needs to count as seen (``BARE_FLOOR``)."""
OWN_HEIGHT_KEY = "height_own"
"""The instance field (matched.json) with the height measured where neighbours do not reach."""


@dataclass
class MatchParams:
    """Settings of ``pheno match`` (``[match]`` and ``[match.align]`` of --config)."""

    align: AlignParams = field(default_factory=AlignParams)
    assign_gate: float | None = None
    """Farthest a visit plant may be from a registry plant, after alignment, to take its id (m);
    default the alignment's gate."""
    max_trait_change: float = 0.6
    """A visit plant whose crown differs from the registry plant's by more than this (log units,
    after the season's growth; 0.6 is a factor 1.8) is not that plant: a plant removed and another
    planted in its slot."""
    max_height_fall: float = 0.35
    """A visit plant measured shorter than the registry plant after the season's growth by more
    than this (log units, a factor 1.4) is not that plant: plants do not shrink, and a young plant
    put in a removed plant's slot is planted at about half a grown plant's size (log 0.7, as the
    synthetic seasons' young_scale); this is halfway."""
    max_height_rise: float = 1.2
    """A visit plant measured taller than the registry plant after the season's growth by more than
    this (log units, a factor 3.3) is not that plant. Looser than the fall on purpose: a measured
    height rises beyond growth when a young plant's grown neighbours close their crowns over it
    (young plants start a third to a half as tall), but overhang never makes a plant shorter."""
    own_reach: float = 0.3
    """With the map, a plant's height is the top of its points less than this share of the way
    toward every neighbouring plant: a neighbour's crown must reach past the rest (70 %) of the
    spacing to set it (crowns planted to touch reach half of it), while a plant's own top stands
    over its stem (0: use the box height)."""

    def __post_init__(self) -> None:
        if self.assign_gate is not None and self.assign_gate <= 0:
            raise InputError(f"assign_gate must be > 0, got {self.assign_gate}")
        for name in ("max_trait_change", "max_height_fall", "max_height_rise"):
            if getattr(self, name) <= 0:
                raise InputError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.own_reach < 0.5:
            raise InputError(f"own_reach must be in [0, 0.5), got {self.own_reach}")


def _apply(T: F64, xyz: F64) -> F64:
    return np.asarray(xyz @ T[:3, :3].T + T[:3, 3], dtype=np.float64)


def _crowns(inst: InstanceSet) -> F64:
    return np.array([(i.size[0] + i.size[1]) / 2 for i in inst.instances], dtype=np.float64)


def _heights(inst: InstanceSet) -> F64:
    """(n,) the plants' heights: measured where neighbours do not reach when ``own_heights`` put it
    on the instances, else their box heights (NaN where the map had no points for it)."""
    h = [i.extra.get(OWN_HEIGHT_KEY, i.height) for i in inst.instances]
    return np.array([np.nan if v is None else v for v in h], dtype=np.float64)


def own_heights(inst: InstanceSet, xyz: F64, reach: float) -> F64:
    """(n,) each plant's height from the map ``xyz`` (k, 3), in the instances' frame: the top above
    its ground of the map points in its box that lie less than ``reach`` of the way toward each of
    its NEIGHBOURS nearest plants (along the line to it), NaN where none. A neighbour's crown that
    overhangs the plant does not reach there; the plant's own crown, standing over its stem, does.
    Instances nearer than SPLIT_FRACTION of the median spacing are one plant detected twice, not
    neighbours."""
    C = inst.centers()
    n = len(C)
    out = np.full(n, np.nan)
    if n < 2 or not len(xyz):
        return np.array([i.height for i in inst.instances], dtype=np.float64)
    k = min(NEIGHBOURS, n - 1)
    dist, nb = cKDTree(C[:, :2]).query(C[:, :2], k=k + 1)
    split = SPLIT_FRACTION * float(np.median(dist[:, 1]))
    tree = cKDTree(xyz[:, :2])
    for a, i in enumerate(inst.instances):  # one query per plant; the points are handled as arrays
        corners = i.corners_xy()
        idx = np.asarray(tree.query_ball_point(C[a, :2], float(np.linalg.norm(corners - C[a, :2], axis=1).max())),
                         dtype=np.intp)
        p = xyz[idx]
        d = p[:, :2] - C[a, :2]
        c, s = np.cos(i.yaw), np.sin(i.yaw)
        in_box = ((np.abs(d[:, 0] * c + d[:, 1] * s) <= i.size[0] / 2)
                  & (np.abs(-d[:, 0] * s + d[:, 1] * c) <= i.size[1] / 2)
                  & (p[:, 2] > C[a, 2] + GROUND_CLEARANCE))
        V = C[nb[a, 1:][dist[a, 1:] >= split], :2] - C[a, :2]
        V = _along_row(V)
        toward = (d @ V.T) / (V**2).sum(axis=1)[None, :]  # (m, k) share of the way toward each neighbour
        z = p[in_box & (toward < reach).all(axis=1), 2] - C[a, 2]
        if len(z):
            out[a] = min(float(z.max()), i.height)
    return out


def _along_row(V: F64) -> F64:
    """The vectors ``V`` (k, 2) to a plant's neighbours, nearest first, with those along its row
    (within ROW_ANGLE of the axis through the nearest) put on the row's axis, their length kept:
    the axis is the principal direction of those neighbours (either side), so one neighbour's
    centre found off its stem does not tilt the plant's slab toward it."""
    if len(V) < 2:
        return V
    L = np.linalg.norm(V, axis=1)
    u = V / L[:, None]
    on_row = np.abs(u @ u[0]) > np.cos(np.radians(ROW_ANGLE_DEG))
    signed = u[on_row] * np.sign(u[on_row] @ u[0])[:, None]
    axis = np.linalg.svd(signed, full_matrices=False)[2][0]
    out = V.copy()
    out[on_row] = (np.sign(u[on_row] @ axis) * L[on_row])[:, None] * axis[None, :]
    return out


def bare_spots(xyz: F64, spots: F64, heights: F64, crowns: F64) -> npt.NDArray[np.bool_]:
    """(m,) which plants' ``spots`` (m, 3: stem xy and ground z, in the frame of the map ``xyz``)
    the map shows bare: at least ``BARE_MIN_GROUND`` returns of the ground within ``BARE_REACH``
    of the plant's crown width (``crowns``) and none from ``BARE_FLOOR`` above it to
    ``BARE_BAND`` of its height (``heights``; NaN: the crown width). A plant the detector missed
    still has its stem, trunk or pot and the base of its crown there; a plant taken out leaves
    ground (and ground cover, which keeps the spot from counting as bare: the plant is then only
    missing)."""
    m = len(spots)
    out = np.zeros(m, dtype=bool)
    if m == 0 or not len(xyz):
        return out
    r = BARE_REACH * np.where(np.isfinite(crowns) & (crowns > 0), crowns, 0.0)
    top = BARE_BAND * np.where(np.isfinite(heights) & (heights > 0), heights, crowns)
    tree = cKDTree(xyz[:, :2])
    for j in np.flatnonzero(r > 0):  # one query per missing plant (a few a visit)
        z = xyz[np.asarray(tree.query_ball_point(spots[j, :2], float(r[j])), dtype=np.intp), 2] - spots[j, 2]
        ground = int(((z > -2 * BARE_FLOOR) & (z < BARE_FLOOR)).sum())
        standing = int(((z >= BARE_FLOOR) & (z <= max(float(top[j]), 2 * BARE_FLOOR))).sum())
        out[j] = ground >= BARE_MIN_GROUND and standing == 0
    return out


def _with_own_heights(visit: InstanceSet, xyz: F64 | None, reach: float) -> InstanceSet:
    if xyz is None or reach <= 0:
        return visit
    h = own_heights(visit, xyz, reach)
    return replace(visit, instances=[replace(i, extra={**i.extra, OWN_HEIGHT_KEY: _opt(v)})
                                     for i, v in zip(visit.instances, h, strict=True)])


def _opt(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _start(visit: InstanceSet, name: str, date: str | None, map_path: str | None) -> tuple[Matched, Registry]:
    hs = dict(zip([i.id for i in visit.instances], _heights(visit).tolist(), strict=True))
    inst = sorted(visit.instances, key=lambda i: i.id)
    plants = [RegisteredPlant(k, i.center, name, name, 1, _opt(hs[i.id]), (i.size[0] + i.size[1]) / 2)
              for k, i in enumerate(inst)]
    T = np.eye(4)
    reg = Registry(plants, [VisitRecord(name, date, T, None, map_path)], visit.frame, map_path)
    matched = Matched(name, date, [MatchedInstance(i, k, "new") for k, i in enumerate(inst)], [], T, visit.frame,
                      alignment={"method": "reference", "note": "the first visit: it defines the registry's frame"})
    return matched, reg


def match_visit(visit: InstanceSet, registry: Registry | None, name: str, params: MatchParams,
                date: str | None = None, visit_map: F64 | None = None, ref_map: F64 | None = None,
                map_path: str | None = None) -> tuple[Matched, Registry]:
    """Match a visit's instances to ``registry`` (None: the visit starts it).

    ``visit_map`` / ``ref_map``: (k, 3) map points of the visit and of the registry's reference, in
    their own frames, for the fine alignment (ICP); both or neither. Returns the visit's matched
    instances and the extended registry (a new object; ``registry`` is not changed). With
    ``visit_map`` the plants' heights are measured where their neighbours do not reach
    (``own_heights``), also on the visit that starts the registry.
    """
    if not visit.instances:
        raise InputError("the visit has no instances to match")
    visit = _with_own_heights(visit, visit_map, params.own_reach)
    if registry is None or not registry.plants:
        return _start(visit, name, date, map_path)
    if name in registry.visit_names():
        raise InputError(f"visit {name!r} is already in the registry (visits: {', '.join(registry.visit_names())}); "
                         "give the visit another name, or match it against the registry from before it")
    P = visit.centers()
    Q = registry.positions()
    al, hyps, p_shift, origin = align_layouts(P, Q, params.align, _heights(visit), registry.heights(),
                                              _crowns(visit), registry.crowns())
    if visit_map is not None and ref_map is not None:
        al = refine_with_maps(al, hyps, p_shift, origin, visit_map, ref_map, P, params.align)
    elif al.runner_up > al.score * (1 - params.align.ambiguity):
        log.warning("the plant layout alone barely tells two alignments apart (scores %.1f and %.1f): "
                    "give the maps (--map, --registry-map) to decide by ICP", al.score, al.runner_up)
    return _assign(visit, registry, name, date, al, params, map_path, visit_map)


def _visit_index(registry: Registry) -> dict[str, int]:
    return {v: k for k, v in enumerate(registry.visit_names())}


def _visits_since_seen(registry: Registry) -> F64:
    """(m,) how many visits ago each registry plant was last seen (1: the visit before this one)."""
    idx = _visit_index(registry)
    n = len(registry.visits)
    return np.array([n - idx.get(p.last_visit, n - 1) for p in registry.plants], dtype=np.float64)


def _superseded(registry: Registry, gate: float) -> npt.NDArray[np.bool_]:
    """(m,) registry plants whose slot a plant first seen after them has taken (within ``gate``):
    one slot holds one plant, so the older one was removed and cannot be matched again."""
    idx = _visit_index(registry)
    first = np.array([idx.get(p.first_visit, 0) for p in registry.plants])
    last = np.array([idx.get(p.last_visit, 0) for p in registry.plants])
    Q = registry.positions()
    near = cdist(Q[:, :2], Q[:, :2]) < gate
    return np.asarray((near & (first[None, :] > last[:, None])).any(axis=1))


def _assign(visit: InstanceSet, registry: Registry, name: str, date: str | None, al: Alignment,
            params: MatchParams, map_path: str | None, visit_map: F64 | None = None) -> tuple[Matched, Registry]:
    gate = params.assign_gate or al.gate
    X = _apply(al.T, visit.centers())
    Q = registry.positions()
    D = cdist(X[:, :2], Q[:, :2])
    gone = np.array([p.removed is not None for p in registry.plants], dtype=bool)
    cost = np.where((gate >= D) & ~(_superseded(registry, gate) | gone)[None, :], (D / gate) ** 2, UNASSIGNABLE)
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] < UNASSIGNABLE
    # the season's growth per visit from the first assignment (a registry plant last seen n visits
    # ago has grown n times); a pair whose traits differ far more is a replanted slot, not one plant.
    # Within the gates the cost weighs the distance and the traits' residual together, each in its
    # own spread (the gate, the alignment's trait_sigma).
    with np.errstate(divide="ignore", invalid="ignore"):
        fv = np.log(np.column_stack([_heights(visit), _crowns(visit)]))
        fr = np.log(np.column_stack([registry.heights(), registry.crowns()]))
    fv[~np.isfinite(fv)], fr[~np.isfinite(fr)] = np.nan, np.nan
    since = _visits_since_seen(registry)
    if ok.any():
        diff = (fv[rows[ok]] - fr[cols[ok]]) / since[cols[ok], None]
        growth = (np.nan_to_num(np.nanmedian(diff, axis=0)) if np.isfinite(diff).any(axis=0).all()
                  else np.zeros(2))
        expected = fr + since[:, None] * growth
        resid = np.nan_to_num(fv[:, None, :] - expected[None, :, :], nan=0.0)  # unknown: no evidence
        differ = ((resid[..., 0] < -params.max_height_fall) | (resid[..., 0] > params.max_height_rise)
                  | (np.abs(resid[..., 1]) > params.max_trait_change))
        trait_cost = ((resid / params.align.trait_sigma) ** 2).sum(axis=2)
        cost = np.where(differ | (cost >= UNASSIGNABLE), UNASSIGNABLE, cost + trait_cost)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] < UNASSIGNABLE
    pair = dict(zip(rows[ok].tolist(), cols[ok].tolist(), strict=True))
    next_id = registry.next_id()
    out: list[MatchedInstance] = []
    plants = {p.farm_id: RegisteredPlant(p.farm_id, p.position, p.first_visit, p.last_visit, p.n_seen, p.height,
                                         p.crown, p.removed) for p in registry.plants}
    order = np.argsort([i.id for i in visit.instances], kind="stable")
    heights = _heights(visit)
    for k in order.tolist():
        inst = visit.instances[k]
        crown = (inst.size[0] + inst.size[1]) / 2
        if k in pair:
            rp = plants[registry.plants[pair[k]].farm_id]
            w = 1.0 / (rp.n_seen + 1)
            rp.position = tuple((np.asarray(rp.position) * (1 - w) + X[k] * w).tolist())  # type: ignore[assignment]
            rp.n_seen += 1
            rp.last_visit, rp.height, rp.crown = name, _opt(heights[k]), crown
            out.append(MatchedInstance(inst, rp.farm_id, "matched", float(D[k, pair[k]])))
        else:
            plants[next_id] = RegisteredPlant(next_id, tuple(X[k].tolist()), name, name, 1,  # type: ignore[arg-type]
                                              _opt(heights[k]), crown)
            out.append(MatchedInstance(inst, next_id, "new"))
            next_id += 1
    seen = set(pair.values())
    lost = [j for j in range(len(registry.plants)) if j not in seen and not gone[j]]
    if visit_map is not None and lost:  # missed, or taken out: the map tells where it shows the spot bare
        reg_h = registry.heights()
        back = np.asarray(np.linalg.inv(al.T), dtype=np.float64)  # registry -> visit frame
        bare = bare_spots(visit_map, _apply(back, Q[lost]), reg_h[lost], registry.crowns()[lost])
        for j in np.asarray(lost)[bare].tolist():
            plants[registry.plants[j].farm_id].removed = name
        if bare.any():
            log.info(f"the spots of {int(bare.sum())} plants not seen this visit are bare ground in its map: "
                     "marked removed")
    missing = [plants[registry.plants[j].farm_id] for j in range(len(registry.plants)) if j not in seen]
    reg = Registry(sorted(plants.values(), key=lambda p: p.farm_id),
                   [*registry.visits, VisitRecord(name, date, al.T, None, map_path)], registry.frame,
                   registry.reference_map)
    align = al.to_json()
    align["assign_gate_m"] = gate
    matched = Matched(name, date, out, missing, al.T, visit.frame, alignment=align)
    return matched, reg


def match_files(instances: Path, registry: Path, output: Path, params: MatchParams, *,
                registry_out: Path | None = None, visit_map: Path | None = None, registry_map: Path | None = None,
                name: str | None = None, date: str | None = None) -> tuple[Matched, Registry]:
    """``pheno match``: read the visit's instances (and maps) and the registry when it exists, match,
    and write ``output`` (matched instances) and the extended registry (``registry_out``, default
    ``registry`` itself). The registry's reference map is the one recorded in it unless
    ``registry_map`` is given. The visit's name defaults to the instances' folder name."""
    from phenocli.io.instances import read_instances
    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.registry import read_registry, write_matched, write_registry

    inst = read_instances(instances)
    reg = read_registry(registry) if registry.exists() else None
    vname = name or instances.resolve().parent.name
    if reg is not None and reg.plants and visit_map is not None and registry_map is None and reg.reference_map:
        cand = Path(reg.reference_map)
        registry_map = cand if cand.is_absolute() else (registry.parent / cand)
        if not registry_map.exists():
            raise InputError(f"the registry's reference map {reg.reference_map} is not there; give --registry-map",
                             registry)
    if (visit_map is None) != (registry_map is None) and reg is not None and reg.plants:
        raise InputError("--map and --registry-map go together (the registry records no reference map)")
    vm = read_cloud(visit_map).xyz if visit_map is not None else None
    rm = read_cloud(registry_map).xyz if registry_map is not None and vm is not None else None
    map_rel = None
    if visit_map is not None:
        out_reg = registry_out or registry
        try:
            map_rel = str(visit_map.resolve().relative_to(out_reg.resolve().parent))
        except ValueError:
            map_rel = str(visit_map.resolve())
    matched, new_reg = match_visit(inst, reg, vname, params, date, vm, rm, map_rel)
    matched.registry = str(registry_out or registry)
    matched.meta["instances"] = str(instances)
    new_reg.visits[-1].matched = str(output)
    write_matched(output, matched)
    write_registry(registry_out or registry, new_reg)
    return matched, new_reg
