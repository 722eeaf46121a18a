"""Visits of one synthetic farm: visit K of the farm that ``pheno synth --seed N`` makes (visit 0).

Each visit after the first changes the farm and the survey as a season does: every plant grows by
a drawn share in height and in crown, one or two plants are removed and one is planted in an empty
slot (a young plant, with the next farm-wide id), the robot starts from another pose (its map frame
is off by up to ``start_offset_m`` and ``start_offset_deg``), the odometry drifts differently and
the sun stands elsewhere. Visit K is built from visit K-1, so growth compounds and a removed plant
stays removed. The truth records each plant's farm-wide id (its truth ``id`` and ``farm_id``) and
its traits on that visit, and the visit: its index, date, the 4x4 from its map frame to visit 0's
(the reference frame), the plants removed and planted, and each plant's growth.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.ros.writer import BagFormat
from phenocli.synth.lidar import LidarModel
from phenocli.synth.phenotyping import PhenoParams
from phenocli.synth.scene import Part, PlantTruth, Scene, SceneParams, build_scene
from phenocli.synth.survey import DriveParams

if TYPE_CHECKING:
    from phenocli.synth import SynthResult

__all__ = ["VisitParams", "make_visit", "synthesize_visit", "visit_record"]

F64 = npt.NDArray[np.float64]
SEED_STRIDE = 7919
"""Visit k's draws come from seed * SEED_STRIDE + k (a prime, so visits of nearby seeds do not share draws)."""
SUN_BASE = (0.45, -0.35, 0.82)
"""The camera's sun on visit 0 (synth/camera.py's default)."""


@dataclass
class VisitParams:
    """What changes from one visit to the next (``[synth.visit]`` of a recipe)."""

    visit: int = 0
    """Which visit: 0 is the farm as ``pheno synth`` makes it; K >= 1 changes it K times."""
    growth: tuple[float, float] = (0.05, 0.30)
    """Each plant's growth per visit, a share of its height and (drawn apart) of its crown width."""
    removed: tuple[int, int] = (1, 2)
    """Plants removed per visit, fewest and most."""
    planted: int = 1
    """Plants planted per visit, in empty slots."""
    young_scale: float = 0.5
    """A planted plant's size against a grown one."""
    start_offset_m: float = 2.0
    """The robot's start (its map frame) is at most this far from visit 0's."""
    start_offset_deg: float = 15.0
    """... and turned at most this much."""
    drift: tuple[float, float] = (0.0, 0.004)
    """Odometry drift drawn per visit (rad per sqrt(m), as DriveParams.drift)."""
    sun_jitter_deg: float = 25.0
    """The sun's direction moves at most this much from visit 0's."""
    first_date: str = "2026-05-04"
    days_between: int = 7

    def __post_init__(self) -> None:
        if self.visit < 0:
            raise InputError(f"visit must be >= 0, got {self.visit}")
        lo, hi = self.growth
        if not 0 <= lo <= hi < 2:
            raise InputError(f"growth must be 0 <= low <= high < 2, got {self.growth}")
        if not 0 <= self.removed[0] <= self.removed[1] or self.planted < 0:
            raise InputError("removed must be 0 <= fewest <= most, planted >= 0")
        if not 0 < self.young_scale <= 1 or self.start_offset_m < 0 or not 0 <= self.start_offset_deg < 180:
            raise InputError("young_scale in (0, 1], start_offset_m >= 0, start_offset_deg in [0, 180)")
        try:
            dt.date.fromisoformat(self.first_date)
        except ValueError as exc:
            raise InputError(f"first_date must be YYYY-MM-DD, got {self.first_date!r}") from exc

    def date(self, k: int) -> str:
        return (dt.date.fromisoformat(self.first_date) + dt.timedelta(days=self.days_between * k)).isoformat()


@dataclass
class VisitChange:
    """What visit k changed (the truth's ``visit`` record)."""

    index: int
    date: str
    T_reference_visit: F64
    removed: list[int] = field(default_factory=list)
    planted: list[int] = field(default_factory=list)
    growth: dict[int, tuple[float, float]] = field(default_factory=dict)
    """farm_id -> (height factor, crown factor) since the visit before."""
    drift: float = 0.0
    sun_dir: tuple[float, float, float] = SUN_BASE


def _scale_plant(scene: Scene, pt: PlantTruth, fh: float, fc: float) -> None:
    """Grow a plant: its height (ground to top) by ``fh``, its width by ``fc`` about its stem.

    A pot does not grow: the plant grows out of it, so the stem and crown are stretched up from
    the pot's rim (by as much as makes the whole plant ``fh`` times as tall) and widened about
    the stem; the pot keeps its size and stays where it stands."""
    u, v = pt.stem_uv
    mine = [p for p in scene.parts if p.plant == pt.id]
    pots = [p for p in mine if p.material == "pot"]
    rim = max((float(p.vertices[:, 2].max()) for p in pots), default=pt.ground_z)
    tall = pt.top_z - pt.ground_z
    above = pt.top_z - rim
    fz = (fh * tall - (rim - pt.ground_z)) / above if above > 0 else fh
    for p in mine:
        if p.material == "pot":
            continue
        d = p.vertices - [u, v, rim]
        p.vertices = np.column_stack([u + fc * d[:, 0], v + fc * d[:, 1], rim + fz * d[:, 2]])
    pt.top_z = pt.ground_z + fh * tall
    umin, umax, vmin, vmax = pt.extent_uv
    pt.extent_uv = (u + fc * (umin - u), u + fc * (umax - u), v + fc * (vmin - v), v + fc * (vmax - v))
    pt.crown_uv = (u + fc * (pt.crown_uv[0] - u), v + fc * (pt.crown_uv[1] - v))


def _plant(scene: Scene, rng: np.random.Generator, pid: int, row: int, slot: int, scale: float) -> None:
    from phenocli.synth import scene as sc

    u0 = scene.row_u[0] + slot * scene.params.spacing
    orchard = scene.params.kind == "orchard"
    jitter = rng.normal(0, 0.04 if orchard else 0.015, 2)
    u, v = float(u0 + jitter[0]), float(scene.row_v[row] + jitter[1])
    g = float(scene.terrain.height(u, v))
    parts = sc._tree(rng, u, v, g, pid) if orchard else sc._potted(rng, u, v, g, pid, scene.params.spacing)
    for p in parts:
        p.vertices = np.column_stack([u + scale * (p.vertices[:, 0] - u), v + scale * (p.vertices[:, 1] - v),
                                      g + scale * (p.vertices[:, 2] - g)])
    allv = np.vstack([p.vertices for p in parts])
    above = allv[allv[:, 2] >= g - 0.02]
    crown = parts[-1].vertices
    scene.plants.append(PlantTruth(pid, row, slot, (u, v), g, float(allv[:, 2].max()),
                                   (float(above[:, 0].min()), float(above[:, 0].max()),
                                    float(above[:, 1].min()), float(above[:, 1].max())),
                                   (float(crown[:, 0].mean()), float(crown[:, 1].mean()))))
    scene.parts.extend(parts)


def _rot_z(deg: float) -> F64:
    T = np.eye(4)
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def make_visit(params: SceneParams, seed: int, visit: VisitParams) -> tuple[Scene, list[VisitChange]]:
    """Visit ``visit.visit`` of the farm (``params``, ``seed``): the scene, placed in that visit's map
    frame, and the changes of visits 1..K. Visit 0 is ``build_scene`` as ``synthesize`` calls it."""
    if params.farm is not None:
        raise InputError("visits are made of the sample scenes (orchard, greenhouse), not of --vary farms")
    rng = np.random.default_rng(seed)
    scene = build_scene(params, int(rng.integers(2**31)))
    T_map_local0 = scene.T_map_local()
    changes: list[VisitChange] = []
    n_slots = round((scene.row_u[1] - scene.row_u[0]) / params.spacing) + 1
    next_id = max(p.id for p in scene.plants) + 1
    sun = np.asarray(SUN_BASE)
    yaw, origin = params.yaw_deg, np.asarray(params.origin, dtype=np.float64)
    for k in range(1, visit.visit + 1):
        r = np.random.default_rng(seed * SEED_STRIDE + k)
        ch = VisitChange(k, visit.date(k), np.eye(4))
        for pt in scene.plants:
            fh, fc = 1 + r.uniform(*visit.growth), 1 + r.uniform(*visit.growth)
            _scale_plant(scene, pt, fh, fc)
            ch.growth[pt.id] = (fh, fc)
        n_rm = int(r.integers(visit.removed[0], visit.removed[1] + 1))
        gone = r.choice([p.id for p in scene.plants], size=min(n_rm, len(scene.plants) - 1), replace=False)
        ch.removed = sorted(int(g) for g in gone)
        scene.plants = [p for p in scene.plants if p.id not in ch.removed]
        scene.parts = [p for p in scene.parts if p.plant not in ch.removed]
        taken = {(p.row, p.slot) for p in scene.plants}
        empty = [(rw, s) for rw in range(len(scene.row_v)) for s in range(n_slots) if (rw, s) not in taken]
        for j in r.permutation(len(empty))[:visit.planted]:
            rw, s = empty[int(j)]
            _plant(scene, r, next_id, rw, s, visit.young_scale)
            ch.planted.append(next_id)
            next_id += 1
        ch.drift = float(r.uniform(*visit.drift))
        # the robot's start: the visit's map frame off visit 0's by a turn and a shift
        ang = math.radians(r.uniform(-1, 1) * visit.start_offset_deg)
        d = visit.start_offset_m * math.sqrt(r.uniform()) * np.array([math.cos(a := r.uniform(0, 2 * math.pi)),
                                                                       math.sin(a)])
        yaw = params.yaw_deg + math.degrees(ang)
        origin = np.asarray(params.origin, dtype=np.float64) + np.array([d[0], d[1], 0.0])
        tilt = math.radians(visit.sun_jitter_deg) * math.sqrt(r.uniform())
        axis = r.normal(size=3)
        axis -= axis.dot(SUN_BASE) * np.asarray(SUN_BASE) / np.dot(SUN_BASE, SUN_BASE)
        axis /= np.linalg.norm(axis)
        base = np.asarray(SUN_BASE) / np.linalg.norm(SUN_BASE)
        sun = base * math.cos(tilt) + axis * math.sin(tilt)
        sun[2] = abs(sun[2])
        ch.sun_dir = (float(sun[0]), float(sun[1]), float(sun[2]))
        changes.append(ch)
    scene.params = replace(params, yaw_deg=float(yaw), origin=(float(origin[0]), float(origin[1]), float(origin[2])))
    scene.plants.sort(key=lambda p: p.id)
    scene.extra["sun_dir"] = tuple(float(x) for x in sun / np.linalg.norm(sun))
    T_ref_vis = T_map_local0 @ np.linalg.inv(scene.T_map_local())
    for ch in changes:
        ch.T_reference_visit = T_ref_vis if ch.index == visit.visit else ch.T_reference_visit
    return scene, changes


def _plant_traits(scene: Scene) -> dict[int, dict[str, Any]]:
    from phenocli.meshing.traits import plant_traits

    out: dict[int, dict[str, Any]] = {}
    for pt in scene.plants:
        parts = [p for p in scene.parts if p.plant == pt.id]
        v = scene.to_map(np.vstack([p.vertices for p in parts]))
        off = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        f = np.vstack([p.faces + o for p, o in zip(parts, off, strict=True)]).astype(np.int64)
        t = plant_traits(v, f, ground_z=float(pt.ground_z + scene.params.origin[2]))
        # the parts are separate closed meshes: their volumes add up
        t["volume_m3"] = float(sum(abs(_mesh_volume(p)) for p in parts))
        out[pt.id] = {k: t[k] for k in ("height_m", "crown_diameter_m", "crown_area_m2", "volume_m3")}
    return out


def _mesh_volume(p: Part) -> float:
    a, b, c = (p.vertices[p.faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def visit_record(scene: Scene, visit: VisitParams, changes: list[VisitChange]) -> dict[str, Any]:
    """The truth's ``visit`` record: index, date, transform to the reference frame, changes, traits."""
    last = changes[-1] if changes else None
    return {
        "index": visit.visit, "date": visit.date(visit.visit),
        "T_reference_visit": (last.T_reference_visit if last else np.eye(4)).tolist(),
        "removed": [i for c in changes for i in c.removed], "planted": [i for c in changes for i in c.planted],
        "removed_this_visit": last.removed if last else [], "planted_this_visit": last.planted if last else [],
        "growth_this_visit": ({str(k): {"height": v[0], "crown": v[1]} for k, v in last.growth.items()}
                              if last else {}),
        "drift": last.drift if last else 0.0, "sun_dir": [float(x) for x in scene.extra.get("sun_dir", SUN_BASE)],  # type: ignore[attr-defined]
        "traits": {str(k): v for k, v in _plant_traits(scene).items()},
    }


def synthesize_visit(out: Path, params: SceneParams, seed: int, visit: VisitParams, lidar: LidarModel,
                     drive: DriveParams, fmt: BagFormat = "rosbag1", pheno: PhenoParams | None = None) -> SynthResult:
    """Write visit ``visit.visit`` of the farm as ``synthesize`` writes the farm: ``out/survey.bag``,
    ``out/truth/`` (with the ``visit`` record and each plant's ``farm_id`` and traits) and, unless
    ``pheno`` is None, ``out/phenotyping.bag`` lit by the visit's sun. The seeds are drawn in
    ``synthesize``'s order, so visit 0 is byte for byte the farm ``pheno synth --seed`` writes."""
    from phenocli import synth as sy
    from phenocli.io.npz import write_npz
    from phenocli.io.truth import write_truth
    from phenocli.ros.writer import bag_path_for
    from phenocli.synth.survey import plan_survey, write_survey_bag

    scene, changes = make_visit(params, seed, visit)
    if changes:
        drive = replace(drive, drift=changes[-1].drift)
    rng = np.random.default_rng(seed)
    rng.integers(2**31)  # the scene's seed, drawn in make_visit
    tdir = out / "truth"
    truth = sy._truth(scene, seed, tdir)
    rec = visit_record(scene, visit, changes)
    truth.meta["visit"] = rec
    for inst in truth.plants.instances:
        inst.extra["farm_id"] = inst.id
        inst.extra["traits"] = rec["traits"][str(inst.id)]
    tv, tf = sy._merge(scene, [scene.parts[0]])
    sy._write_mesh(tdir / "terrain.ply", tv, tf)
    for pt in scene.plants:
        v, f = sy._merge(scene, [p for p in scene.parts if p.plant == pt.id])
        sy._write_mesh(tdir / "plants" / f"plant_{pt.id:04d}.ply", v, f)
    posts = [p for p in scene.parts[1:] if p.plant < 0 and p.material == "post"]
    grass = [p for p in scene.parts[1:] if p.plant < 0 and p.material == "grass"]
    if posts:
        sy._write_mesh(tdir / "structures.ply", *sy._merge(scene, posts))
    if grass:
        sy._write_mesh(tdir / "grass.ply", *sy._merge(scene, grass))
    traj = plan_survey(scene, drive, np.random.default_rng(int(rng.integers(2**31))))
    write_npz(tdir / "survey_trajectory.npz", {"stamps_ns": traj.stamps_ns, "T_map_base": traj.T_map_base,
                                                "T_odom_base": traj.T_odom_base})
    truth.meta["survey_trajectory"] = "survey_trajectory.npz"
    truth_json = tdir / "truth.json"
    write_truth(truth_json, truth)
    bag = bag_path_for(out / "survey", fmt)
    n = write_survey_bag(bag, fmt, scene, traj, lidar, drive, np.random.default_rng(int(rng.integers(2**31))))
    res = sy.SynthResult(scene, bag, truth_json, n, [bag, truth_json])
    if pheno is not None:
        sy._phenotyping(out, fmt, scene, truth, pheno, np.random.default_rng(int(rng.integers(2**31))), res)
    return res
