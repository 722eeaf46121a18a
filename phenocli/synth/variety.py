"""The space of farms ``pheno synth --vary`` draws from, and the builder of a drawn farm.

Usage::

    pheno synth farm/ --vary --seed 7 --no-phenotyping          # a farm drawn from seed 7
    pheno synth farm/ --vary --seed 7 --kind vineyard            # force the kind, draw the rest
    pheno synth farm/ --vary --seed 7 --view airborne            # canopy-only: writes farm/map.ply

    from phenocli.synth.variety import draw_farm
    spec = draw_farm(7, kind="orchard", view="ground")            # a FarmSpec (frozen dataclasses)

The space is this module (typed records, ``draw_farm``); ``synth/farms/build.py`` makes a drawn
farm's scene and ``synth/farms/truth.py`` its hazard grid, features and airborne view.

A ground view writes ``survey.bag`` as the sample scenes do; the airborne view writes ``map.ply``
(first returns of rays cast from above at ``sensor.airborne_density`` points per m², no survey
bag), ready for ``pheno detect`` / ``pheno traverse``. The truth (``truth/truth.json``) holds the
drawn ``farm`` record (every choice, ``dataclasses.asdict`` of the FarmSpec), the placed
``features`` (kind, map-frame polygon, height, slope of ramps, hazard or not) and
``truth/terrain.npz``: a map-frame 0.1 m grid of ``hazard`` (the robot must not enter), ``safe``
(open, drivable ground: grass, mulch and residue included, ramps up to 20°), ``slope_deg`` of the
true surface and ``origin`` / ``resolution`` (cell [0, 0] spans origin .. origin + res, indexed
[iy, ix] as ``traverse.npz``). Cells that are neither (under canopies, wires and pipes, within
``SAFE_MARGIN`` of a hazard, off the terrain) are left out of the scoring.

The space (issue 12): terrain slope 0-12° in any direction, bumps, furrows, raised beds, terrace
steps, a raised platform with a 10-20° ramp, ditches, holes without returns, boulders; ground
cover none, grass and weeds up to 0.3 m, crop residue, mulch; posts, trellis wires, walls,
fences, irrigation pipes, crates; trees with visible trunks, bushes that hide their stems, vines
on a trellis, potted plants (on benches), row crops, touching canopies, missing plants, curved
rows, uneven spacing, 2-15 rows at any angle; 16-128 beams, range noise, odometry drift, sparse
or dense scans, or an airborne view; local or UTM-sized coordinates. The hazards sit in a yard
beside the last row (the outer aisle's LiDAR sees it) and terrace steps run beside the rows.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np

from phenocli.synth.scene import SceneKind, SceneParams

__all__ = ["FARM_KINDS", "ClutterSpec", "CoverSpec", "FarmKind", "FarmSpec", "LayoutSpec", "PlantSpec",
           "SensorSpec", "StepSpec", "TerrainSpec", "View", "YardItem", "draw_farm", "farm_record", "sensor_models"]

if TYPE_CHECKING:
    from phenocli.synth.lidar import LidarModel
    from phenocli.synth.survey import DriveParams

FarmKind = SceneKind
View = Literal["ground", "airborne"]
PlantForm = Literal["tree", "vine", "bush", "potted", "crop"]
CoverKind = Literal["none", "grass", "residue", "mulch"]
YardKind = Literal["platform", "ditch", "boulder", "hole", "wall", "crate", "fence"]
FARM_KINDS: tuple[str, ...] = get_args(SceneKind)
SPARSE_RATE_HZ = 2.0
"""LiDAR revolutions a second of most farms: as the sample scenes, a bag of a few MB a farm."""
MIN_COLUMNS = 64
"""Fewest azimuth steps a revolution (a 128-beam sensor at its sparsest)."""
RAY_BUDGET = 6e6
"""At most this many LiDAR rays a survey (columns are cut to fit): the bag stays near 100 MB."""
DENSE_SHARE = 0.3
"""Share of ground-view farms scanned densely: ``DENSE_RATE_HZ`` revolutions a second, not 2."""
DENSE_RATE_HZ = 5.0
MAX_PLANTS = 160
"""At most this many plant slots (field crops: 1.5 times), so a farm synthesises in seconds."""
MAX_ROW_LENGTH = 30.0
"""Rows are at most this long (m)."""

# -- the space ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LayoutSpec:
    rows: int
    plants_per_row: int
    spacing: float
    """Mean plant spacing along a row (m)."""
    row_spacing: float
    spacing_jitter: float
    """Standard deviation of each gap along a row, as a fraction of ``spacing`` (uneven spacing)."""
    position_jitter: float
    """Standard deviation of each plant's position about its slot (m)."""
    missing_fraction: float
    """Share of inner slots left empty."""
    curve_amplitude: float
    """Curved rows: amplitude of their offset across (m); 0 for straight rows."""
    curve_period: float
    curve_phase: float
    yaw_deg: float
    """Direction of the rows in the map frame."""


@dataclass(frozen=True)
class StepSpec:
    after_row: int
    """The terrace step runs beside this row, a quarter of the row spacing towards the next."""
    height: float


@dataclass(frozen=True)
class TerrainSpec:
    slope_deg: float
    slope_dir_deg: float
    """Direction of steepest ascent in the farm frame (0: along the rows)."""
    bump_amplitude: float
    furrow_amplitude: float
    furrow_period: float
    bed_height: float
    """Raised beds under the rows (m); 0 for none."""
    bed_top_width: float
    bed_side: float
    steps: tuple[StepSpec, ...]


@dataclass(frozen=True)
class CoverSpec:
    kind: CoverKind
    density: float
    """Grass tufts or residue pieces per m²."""
    height_max: float
    """Tallest grass (m)."""


@dataclass(frozen=True)
class YardItem:
    kind: YardKind
    length: float
    width: float
    height: float
    """Platform or crate height, boulder height, ditch or hole depth (m)."""
    angle_deg: float
    ramp_deg: float = 0.0
    """Platform only: the ramp's slope."""


@dataclass(frozen=True)
class ClutterSpec:
    row_end_posts: bool
    trellis: bool
    trellis_every: int
    """A trellis post after every this many plants."""
    wire_heights: tuple[float, ...]
    pipes: bool
    benches: bool
    bench_height: float
    yard: tuple[YardItem, ...]
    yard_width: float


@dataclass(frozen=True)
class PlantSpec:
    form: PlantForm
    height: tuple[float, float]
    crown_radius: tuple[float, float]
    crown_base: tuple[float, float]
    """Height of the crown's bottom above the ground (m)."""
    stem_radius: tuple[float, float]
    touching: bool
    """Canopies touch or interleave along the row (crown half-length from the spacing)."""
    overlap: float
    """Crown half-length along the row over half the spacing, when touching."""


@dataclass(frozen=True)
class SensorSpec:
    view: View
    beams: int
    fov_deg: tuple[float, float]
    columns: int
    rate_hz: float
    range_noise: float
    max_range: float
    drift: float
    """Odometry drift (``DriveParams.drift``, rad per sqrt(m)); 1e-4 .. 5e-4 where drawn. ``pheno map``
    maps with the odometry's poses, so its error, up to decimetres at the far end of a long survey,
    counts against the positions of everything mapped."""
    speed: float
    airborne_density: float
    """Points per m² of the airborne view."""
    airborne_off_nadir_deg: float


@dataclass(frozen=True)
class FarmSpec:
    seed: int
    kind: FarmKind
    layout: LayoutSpec
    terrain: TerrainSpec
    cover: CoverSpec
    clutter: ClutterSpec
    plants: PlantSpec
    sensor: SensorSpec
    origin: tuple[float, float, float]
    utm: bool

    def scene_params(self) -> SceneParams:
        lay = self.layout
        return SceneParams(kind=self.kind, rows=lay.rows, plants_per_row=lay.plants_per_row, spacing=lay.spacing,
                           row_spacing=lay.row_spacing, missing=0, yaw_deg=lay.yaw_deg, origin=self.origin,
                           slope_deg=self.terrain.slope_deg, grass_density=self.cover.density
                           if self.cover.kind == "grass" else 0.0, farm=self)


def farm_record(spec: FarmSpec, placed: list[str] | None = None) -> dict[str, Any]:
    """Every choice of the farm, JSON-ready, plus a short list of its key features (``placed``:
    the kinds of the yard items the builder found room for; all drawn ones when None)."""
    rec = dataclasses.asdict(spec)
    keys = [spec.kind, f"{spec.layout.rows} rows", spec.sensor.view]
    t, c = spec.terrain, spec.clutter
    keys += [k for k, on in (("slope", t.slope_deg > 0), ("bumps", t.bump_amplitude > 0),
                             ("furrows", t.furrow_amplitude > 0), ("beds", t.bed_height > 0),
                             ("terrace", bool(t.steps)), ("curved", spec.layout.curve_amplitude > 0),
                             ("touching", spec.plants.touching), ("trellis", c.trellis), ("pipes", c.pipes),
                             ("benches", c.benches), ("utm", spec.utm), ("drift", spec.sensor.drift > 0)) if on]
    if spec.cover.kind != "none":
        keys.append(spec.cover.kind)
    keys += sorted(set(placed) if placed is not None else {y.kind for y in c.yard})
    rec["key_features"] = keys
    return rec


# (rows, plants per row, spacing, row spacing, plant form) per kind
_Range = tuple[float, float]
_KIND_LAYOUT: dict[str, tuple[tuple[int, int], tuple[int, int], _Range, _Range, PlantForm]] = {
    "orchard": ((2, 10), (5, 12), (1.6, 3.0), (3.5, 5.0), "tree"),
    "vineyard": ((3, 15), (8, 16), (0.9, 1.5), (2.2, 3.0), "vine"),
    "nursery": ((3, 10), (6, 14), (0.9, 1.5), (2.0, 2.8), "bush"),
    "greenhouse": ((2, 8), (8, 16), (0.4, 0.6), (1.3, 1.8), "potted"),
    "forest": ((3, 8), (4, 8), (3.0, 5.0), (4.0, 6.0), "tree"),
    "field": ((2, 6), (15, 40), (0.2, 0.4), (0.6, 0.9), "crop"),
}


def _u(rng: np.random.Generator, lo: float, hi: float, nd: int = 3) -> float:
    return round(float(rng.uniform(lo, hi)), nd)


def _draw_plants(rng: np.random.Generator, form: PlantForm, kind: str) -> PlantSpec:
    touching = bool(rng.random() < (0.8 if form in ("vine", "potted") else 0.3))
    overlap = _u(rng, 0.9, 1.15)
    if form == "tree" and kind == "forest":
        return PlantSpec(form, (4.0, 9.0), (1.0, 1.8), (1.5, 3.0), (0.08, 0.16), touching, overlap)
    table: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float], tuple[float, float]]] = {
        "tree": ((1.8, 3.5), (0.45, 0.9), (0.5, 0.9), (0.04, 0.09)),
        "vine": ((1.5, 2.0), (0.2, 0.35), (0.7, 1.0), (0.03, 0.05)),
        "bush": ((0.5, 1.5), (0.3, 0.6), (0.02, 0.08), (0.015, 0.03)),
        "potted": ((0.35, 0.6), (0.2, 0.3), (0.1, 0.25), (0.09, 0.125)),
        "crop": ((0.4, 1.8), (0.1, 0.25), (0.1, 0.3), (0.008, 0.015)),
    }
    h, r, cb, sr = table[form]
    return PlantSpec(form, h, r, cb, sr, touching, overlap)


def _draw_yard(rng: np.random.Generator, kind: str) -> tuple[tuple[YardItem, ...], float]:
    items: list[YardItem] = []
    indoor = kind == "greenhouse"
    if not indoor and rng.random() < 0.55:
        items.append(YardItem("platform", _u(rng, 2.0, 3.5), _u(rng, 1.8, 3.0), _u(rng, 0.3, 0.7),
                              _u(rng, 0, 360, 1), _u(rng, 10.0, 20.0, 2)))
    if not indoor and rng.random() < 0.4:
        items.append(YardItem("ditch", _u(rng, 3.0, 6.0), _u(rng, 0.6, 1.2), _u(rng, 0.2, 0.5), _u(rng, 0, 180, 1)))
    for _ in range(int(rng.integers(0, 5)) if not indoor else 0):
        items.append(YardItem("boulder", _u(rng, 0.4, 1.0), _u(rng, 0.35, 0.9), _u(rng, 0.2, 0.5), _u(rng, 0, 180, 1)))
    for _ in range(int(rng.integers(0, 3)) if not indoor else 0):
        d = _u(rng, 0.6, 1.2)
        items.append(YardItem("hole", d, d, 0.0, 0.0))
    if rng.random() < 0.35:
        items.append(YardItem("wall", _u(rng, 3.0, 6.0), 0.2, _u(rng, 1.0, 2.0), _u(rng, 0, 180, 1)))
    for _ in range(int(rng.integers(0, 3))):
        items.append(YardItem("crate", _u(rng, 0.5, 0.7), _u(rng, 0.35, 0.5), _u(rng, 0.25, 0.4), _u(rng, 0, 180, 1)))
    if not indoor and rng.random() < 0.3:
        items.append(YardItem("fence", 0.0, 0.1, _u(rng, 0.9, 1.3), 0.0))
    width = _u(rng, 5.0, 8.0) if items else 0.0
    return tuple(items), width


def draw_farm(seed: int, kind: FarmKind | None = None, view: View | None = None) -> FarmSpec:
    """A farm drawn from the space, the same for the same arguments."""
    rng = np.random.default_rng([seed, 12])
    k: str = kind if kind is not None else str(rng.choice(FARM_KINDS))
    (r_lo, r_hi), (p_lo, p_hi), sp, rsp, form = _KIND_LAYOUT[k]
    rows = int(rng.integers(r_lo, r_hi + 1))
    spacing, row_spacing = _u(rng, *sp), _u(rng, *rsp)
    cap = int(MAX_PLANTS * (1.5 if form == "crop" else 1.0))
    ppr = int(rng.integers(p_lo, p_hi + 1))
    ppr = max(4, min(ppr, cap // rows, int(MAX_ROW_LENGTH / spacing) + 1))
    benches = form == "potted" and bool(rng.random() < 0.6)
    curved = form != "potted" and bool(rng.random() < 0.3)
    amp = round(min(0.1 * row_spacing, 0.5) * _u(rng, 0.5, 1.0), 3) if curved else 0.0
    layout = LayoutSpec(
        rows=rows, plants_per_row=ppr, spacing=spacing, row_spacing=row_spacing,
        spacing_jitter=_u(rng, 0.05, 0.2) if rng.random() < 0.4 else 0.0,
        position_jitter=round(spacing * (_u(rng, 0.08, 0.15) if k == "forest" else _u(rng, 0.005, 0.02)), 4),
        missing_fraction=_u(rng, 0.0, 0.15), curve_amplitude=amp,
        curve_period=_u(rng, 15.0, 40.0), curve_phase=_u(rng, 0, 2 * math.pi),
        yaw_deg=_u(rng, -180.0, 180.0, 2))
    indoor = k == "greenhouse"
    furrow = not indoor and rng.random() < 0.25
    f_period = _u(rng, 0.6, 1.5)
    beds = form in ("tree", "bush", "crop", "vine") and k != "forest" and rng.random() < 0.2
    n_steps = int(rng.integers(1, 3)) if not indoor and rows >= 2 and rng.random() < 0.3 else 0
    after = sorted(rng.choice(rows - 1, size=min(n_steps, rows - 1), replace=False).tolist()) if n_steps else []
    terrain = TerrainSpec(
        slope_deg=_u(rng, 0.0, 12.0, 2) if not indoor and rng.random() < 0.75 else 0.0,
        slope_dir_deg=_u(rng, 0, 360, 1),
        bump_amplitude=_u(rng, 0.01, 0.05) if not indoor and rng.random() < 0.5 else 0.0,
        # furrows no steeper than 8°: a cosine's steepest slope is 2 pi A / period
        furrow_amplitude=min(_u(rng, 0.01, 0.04), round(f_period * math.tan(math.radians(8)) / (2 * math.pi), 3))
        if furrow else 0.0, furrow_period=f_period,
        bed_height=_u(rng, 0.1, 0.25) if beds else 0.0,
        bed_top_width=round(min(0.4 * row_spacing, _u(rng, 0.5, 1.2)), 3), bed_side=_u(rng, 0.15, 0.3),
        steps=tuple(StepSpec(int(a), _u(rng, 0.1, 0.4)) for a in after))
    if indoor:
        cover = CoverSpec("none", 0.0, 0.0)
    else:
        ck: CoverKind = rng.choice(np.array(["none", "grass", "grass", "residue", "mulch"])).item()
        density = _u(rng, 5.0, 60.0, 1) if ck == "grass" else _u(rng, 2.0, 8.0, 1) if ck == "residue" else 0.0
        cover = CoverSpec(ck, density, _u(rng, 0.05, 0.3) if ck == "grass" else 0.0)
    yard, yard_w = _draw_yard(rng, k)
    trellis = form == "vine" or (form == "tree" and k == "orchard" and rng.random() < 0.3)
    clutter = ClutterSpec(
        row_end_posts=trellis or bool(rng.random() < 0.6), trellis=trellis, trellis_every=int(rng.integers(3, 7)),
        wire_heights=(0.7, 1.1, 1.5) if form == "vine" else (0.9, 1.6), pipes=not indoor and bool(rng.random() < 0.3),
        benches=benches, bench_height=_u(rng, 0.6, 0.9) if benches else 0.0, yard=yard, yard_width=yard_w)
    plants = _draw_plants(rng, form, k)
    v: str = view if view is not None else ("airborne" if rng.random() < (0.5 if k == "forest" else 0.15)
                                             else "ground")
    beams = int(rng.choice([16, 32, 64, 128]))
    rays = _u(rng, 3000, 10000, 0)
    fov = (-15.0, 15.0) if beams <= 32 else (-22.5, 22.5)
    sensor = SensorSpec(
        view=v, beams=beams, fov_deg=fov, columns=max(MIN_COLUMNS, round(rays / beams)), rate_hz=SPARSE_RATE_HZ,  # type: ignore[arg-type]
        range_noise=_u(rng, 0.005, 0.03), max_range=_u(rng, 20.0, 40.0, 1),
        drift=_u(rng, 0.0001, 0.0005, 5) if rng.random() < 0.4 else 0.0, speed=_u(rng, 1.0, 2.0, 2),
        airborne_density=_u(rng, 5.0, 30.0, 1), airborne_off_nadir_deg=_u(rng, 5.0, 15.0, 1))
    utm = bool(rng.random() < 0.5)
    origin = ((_u(rng, 3e5, 7e5), _u(rng, 4e6, 5.5e6), _u(rng, 0.0, 800.0)) if utm
              else (_u(rng, -20.0, 20.0), _u(rng, -20.0, 20.0), 0.0))
    if rng.random() < DENSE_SHARE:  # drawn last, so the choices above stay as they were for a seed
        sensor = dataclasses.replace(sensor, rate_hz=DENSE_RATE_HZ)
    # the survey's rays within RAY_BUDGET: a serpentine through rows + 1 aisles and their turns
    drive_m = (rows + 1) * (ppr * spacing + 2 * 2.5 + math.pi * row_spacing / 2)
    scans = drive_m / sensor.speed * sensor.rate_hz
    if scans * sensor.beams * sensor.columns > RAY_BUDGET:
        sensor = dataclasses.replace(sensor, columns=max(MIN_COLUMNS, int(RAY_BUDGET / (scans * sensor.beams))))
    return FarmSpec(seed, k, layout, terrain, cover, clutter, plants, sensor, origin, utm)  # type: ignore[arg-type]


def sensor_models(spec: FarmSpec) -> tuple[LidarModel, DriveParams]:
    """The LiDAR and the survey drive of a drawn farm's ground view."""
    from phenocli.synth.lidar import LidarModel
    from phenocli.synth.survey import DriveParams

    s = spec.sensor
    lidar = LidarModel(beams=s.beams, fov_min_deg=s.fov_deg[0], fov_max_deg=s.fov_deg[1], columns=s.columns,
                       rate_hz=s.rate_hz, range_noise=s.range_noise, max_range=s.max_range)
    return lidar, DriveParams(speed=s.speed, drift=s.drift)

