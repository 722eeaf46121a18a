"""Plant instances from a point-cloud map (paper III-A-1): pick a method and run it.

1. A local origin is subtracted (maps in UTM keep millimetres) and the ground is found
   (``ground.detection_ground``): CSF and a terrain model, or, for a cloud without a ground
   surface, its own z when it is height-normalised (z from 0) or its lowest point, with a
   warning.
2. The method: ``stems`` (``perception/stems.py``, the classical BEV detector: stems seen in
   the height band where the vegetation's footprint is narrowest, crowns split at their necks)
   or ``canopy`` (``perception/canopy.py``: a canopy height model, tree tops by a local-maximum
   filter whose window grows with height, crowns by marker-controlled watershed). ``auto``
   looks at the data: where most of the canopy's tree tops stand on a column of returns that
   runs up from the ground (a trunk), stems are seen and the stem path runs; where they do not
   (airborne and drone scans, a ground scan that misses the stems), the canopy path.
3. Zero instances is never silent: a warning says what was seen and what to try.

Both methods take the same inputs and return the same instances (``instances.json``, with the
``detector`` that made them).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.instances import Instance, InstanceSet
from phenocli.log import get_logger
from phenocli.perception.bev import Grid, dominant_direction
from phenocli.perception.ground import CSFParams, GroundResult, Terrain, detection_ground, raised_floors, to_local
from phenocli.perception.learned.infer import LearnedParams
from phenocli.perception.wires import hanging_wires

__all__ = ["DetectParams", "Detection", "MethodResult", "Scene", "choose_mode", "detect",
           "dominant_direction"]

F64 = npt.NDArray[np.float64]
log = get_logger("detect")

Mode = Literal["auto", "stems", "canopy"]
Method = Literal["classical", "learned", "fused"]


@dataclass
class DetectParams:
    """Settings of ``pheno detect`` (the ``[detect]`` table of ``--config``; ``[detect.csf]``
    for the ground filter)."""

    method: Method = "classical"
    """``classical`` (the ``mode`` below), ``learned`` (the BEV network of
    ``perception/learned``, settings in ``learned``) or ``fused`` (learned centres placed on
    the classical stems that confirm them)."""
    learned: LearnedParams = field(default_factory=LearnedParams)
    """The learned detector's settings (``[detect.learned]``: model, score_threshold, ...)."""
    mode: Mode = "auto"
    """Method: ``stems`` (trunks or pots seen, the classical BEV detector), ``canopy`` (tree
    tops and crowns of a canopy height model: airborne and drone scans) or ``auto`` (chosen
    from the data: are stems seen under the canopy's tree tops?)."""
    csf: CSFParams = field(default_factory=lambda: CSFParams(slope_smooth=True))
    """Ground filter settings: CSF's flat-farm defaults plus its slope post-processing, which
    pulls the cloth back onto ground it hangs above (field edges next to empty parts of the
    map's bounding box, ditch and terrace edges)."""
    slope: bool = False
    """Sloped terrain: CSF's slope preset over ``csf`` (rigidness 1, slope smoothing, time
    step 1.0; ``CSFParams.sloped``)."""
    terrain_resolution: float = 0.25
    """Cell of the terrain model (m)."""
    resolution: float = 0.05
    """Cell of the bird's-eye-view rasters of the stem path (m)."""
    min_height: float = 0.2
    """Points lower than this above the terrain are ground or grass (m)."""
    raised_floor: float = 1.0
    """Flat surfaces above the ground of at least this area (m²), a bench top or a platform,
    are the ground of what stands on them (``ground.raised_floors``): a potted plant's
    height is measured from its bench, the bench's legs and the platform's edges are no
    plants; 0: off."""
    stem_band: tuple[float, float] | None = None
    """Heights above ground (m) where stems are looked for; None: found from the data."""
    stem_floor: float = 0.03
    """Points above this height (m) feed the stem-column search: the foot of a trunk, above
    the scatter of ground returns about the terrain."""
    min_plant_height: float = 0.3
    """Lowest plant kept by the stem path (m)."""
    min_crown: float = 0.2
    """Narrowest crown width of a plant (m); posts and poles are thinner."""
    bush_neck: float = 0.7
    """Where the stems are hidden (``stem_isolation``), two peaks of the footprint are two
    bushes when its width between them drops under this share of the smaller one's: touching
    bushes meet at a neck, and no stem tells them apart (where stems are seen, a crown with
    no stem needs the deeper neck of ``stems.FOOTPRINT_SADDLE``, 0.6)."""
    leaf_span: float = 0.6
    """A plant narrower than ``min_crown`` across (a crop's stalk with a few leaves) still
    spreads at least ``min_crown`` and at most this far (m) along its longest side; a post
    does not spread, a piece of fence, wall or rail spreads further."""
    post_concentration: float = 2.0
    """A stem is a bare post, not a plant, where from the stem zone's top to the top of what
    stands around it its thin section (within ``min_crown``/2 of its axis) holds at least this
    many times the returns per m² of the ring out to ``min_spacing``, at most heights: a pole
    with no crown on it (a crown spreads over the ring, a trunk ends under its crown); 0: off."""
    post_brightness: float = 1.5
    """A bare pole is a post only where its returns are at least this many times as bright
    (median intensity) as those of everything above the stem zone: posts are metal, concrete
    or treated wood, a maize stalk or a vine trunk returns as its leaves do. Without an
    intensity no stem is taken for a post; 0: geometry alone."""
    stem_isolation: float = 5.0
    """A stem candidate stands free (a seen trunk, stalk or pot) where, in the stem core, the
    returns per m² within ``min_spacing``/2 of its axis are at least this many times those of
    the ring out to ``min_spacing``: a column of a bush's foliage has foliage beside it. Where
    few candidates stand free (``stems.STEMS_SEEN_SHARE``) the stems are hidden and the
    crowns seed the plants; 0: off."""
    solid_clutter: bool = True
    """Drop solid objects with a flat top over straight walls, crates, boxes and the edges of
    platforms and walls (``stems.box_like``), and those whose returns lie on one or two
    vertical walls filled to a level rim or on one vertical band a metre long, a fence's panel
    (``stems.walled``); False: keep them (a crop trimmed to a flat block, an espalier)."""
    wires: bool = True
    """Leave out wires and cables hanging over the plants (a trellis's top wire, overhead
    cables: ``wires.hanging_wires``); they would raise the plants' tops and be taken for thin
    plants between them."""
    min_points: int = 20
    """Fewer points than this are stray returns, not a plant (stem path)."""
    min_spacing: float = 0.3
    """Stems closer than this are one plant (m)."""
    yaw_deg: float | None = None
    """Box direction (degrees, map frame, from x towards y); None: the row direction from the
    plant layout."""
    stem_fit: bool = True
    """Place each stem at the centre of a robust circle fit of its stem-core points where the
    fit holds (trunks wider than the placement window); False: the window's middle only."""
    chm_resolution: float | None = None
    """Cell of the canopy height model of the canopy path (m); None: the cloud's point spacing
    (``canopy.cell_size``)."""
    min_tree_height: float | None = None
    """Tree tops lower than this above ground are not trees (canopy path, m); None: from the
    canopy's height (``canopy.canopy_scale``: 0.3 of it, at most 2 m)."""
    window: tuple[float, float] | None = None
    """Local-maximum window of the canopy path: diameter a + b * h (m) at canopy height h (m),
    e.g. (3, 0.1), lidR's example for conifers; None: from the spacing of the canopy's tree
    tops (``canopy.top_spacing``)."""
    crown_ratio: float = 0.45
    """A canopy cell belongs to a crown only if it is at least this share of the crown's top
    height (Dalponte and Coomes 2016's seed threshold): gaps and understory stay out."""
    stem_visibility: float = 0.5
    """``auto``: stems are seen when at least this share of the canopy's tree tops stand over
    a column of returns that runs up from the ground (ground scans show nearly all trunks,
    airborne scans under a tenth)."""

    def __post_init__(self) -> None:
        if self.method not in ("classical", "learned", "fused"):
            raise InputError(f"method must be classical, learned or fused, got {self.method!r}")
        if self.mode not in ("auto", "stems", "canopy"):
            raise InputError(f"mode must be auto, stems or canopy, got {self.mode!r}")
        for name in ("terrain_resolution", "resolution", "min_spacing", "chm_resolution"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0) and not (v is None and name == "chm_resolution"):
                raise InputError(f"{name} must be positive, got {v!r}")
        for name in ("min_height", "min_plant_height", "min_crown", "min_tree_height", "stem_floor"):
            if getattr(self, name) is None and name == "min_tree_height":
                continue
            if not getattr(self, name) >= 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.raised_floor >= 0:
            raise InputError(f"raised_floor must be >= 0, got {self.raised_floor!r}")
        if not 0 < self.bush_neck <= 1:
            raise InputError(f"bush_neck must be in (0, 1], got {self.bush_neck!r}")
        if not self.leaf_span >= 0:
            raise InputError(f"leaf_span must be >= 0, got {self.leaf_span!r}")
        if not self.stem_isolation >= 0:
            raise InputError(f"stem_isolation must be >= 0, got {self.stem_isolation!r}")
        if not self.post_brightness >= 0:
            raise InputError(f"post_brightness must be >= 0, got {self.post_brightness!r}")
        if not self.post_concentration >= 0:
            raise InputError(f"post_concentration must be >= 0, got {self.post_concentration!r}")
        if self.min_points < 1:
            raise InputError(f"min_points must be >= 1, got {self.min_points}")
        if self.stem_band is not None:
            if len(self.stem_band) != 2 or not 0 <= self.stem_band[0] < self.stem_band[1]:
                raise InputError(f"stem_band needs two heights 0 <= LO < HI (m), got {self.stem_band!r}")
            self.stem_band = (float(self.stem_band[0]), float(self.stem_band[1]))
        if self.window is not None:
            if len(self.window) != 2 or not (self.window[0] > 0 and self.window[1] >= 0):
                raise InputError(f"window needs a > 0 and b >= 0 (diameter a + b * h), got {self.window!r}")
            self.window = (float(self.window[0]), float(self.window[1]))
        if not 0 <= self.crown_ratio < 1:
            raise InputError(f"crown_ratio must be in [0, 1), got {self.crown_ratio}")
        for name in ("slope", "stem_fit", "solid_clutter", "wires"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if not 0 <= self.stem_visibility <= 1:
            raise InputError(f"stem_visibility must be in [0, 1], got {self.stem_visibility}")
        if self.csf.rigidness not in (1, 2, 3):
            raise InputError(f"csf.rigidness must be 1, 2 or 3, got {self.csf.rigidness}")
        if not (self.csf.cloth_resolution > 0 and self.csf.class_threshold > 0):
            raise InputError("csf.cloth_resolution and csf.class_threshold must be positive")
        if self.slope:
            self.csf = self.csf.sloped()

    @property
    def yaw(self) -> float | None:
        """Box direction in radians (None: from the plant layout)."""
        return None if self.yaw_deg is None else math.radians(self.yaw_deg)


class Scene(NamedTuple):
    """What both methods start from, in the local frame."""

    xyz: F64
    """(n, 3) points, map frame minus ``origin``."""
    h: F64
    """(n,) height above ground."""
    terrain: Terrain
    origin: F64
    """(3,) local origin subtracted from the map (map frame)."""
    ground: str
    """How the ground was found: ``csf``, ``normalised`` (z is the height) or ``lowest``."""
    intensity: F64 | None = None
    """(n,) return intensity (sensor units), or None where the cloud has none."""


class MethodResult(NamedTuple):
    """What a method returns: instances in the map frame and its label raster."""

    instances: list[Instance]
    grid: Grid
    labels: npt.NDArray[np.int32]
    """(ny, nx) instance id + 1 of each cell of ``grid`` (0: none), local frame."""
    meta: dict[str, Any]
    raster: F64 | None = None
    """(ny, nx) the method's height raster on ``grid`` (the canopy height model), if any."""
    stems: F64 | None = None
    """(k, 2) the stems the stem path found (local frame, before plants are kept), if any."""


@dataclass
class Detection:
    instances: InstanceSet
    origin: F64
    """(3,) local origin subtracted from the map (map frame)."""
    terrain: Terrain
    grid: Grid
    labels: npt.NDArray[np.int32]
    """(ny, nx) instance region of each cell of ``grid`` (0: none), local frame grid."""
    stats: dict[str, Any]
    raster: F64 | None = None
    """(ny, nx) the method's height raster on ``grid`` (canopy: the CHM), if any."""


def timed(stats: dict[str, Any], name: str, t0: float) -> float:
    """Record the seconds since ``t0`` under ``stats['seconds'][name]``; return now."""
    t = time.perf_counter()
    stats.setdefault("seconds", {})[name] = round(t - t0, 3)
    return t


def choose_mode(scene: Scene, p: DetectParams, stats: dict[str, Any]) -> tuple[Literal["stems", "canopy"], Any]:
    """``stems`` or ``canopy`` for ``p.mode`` ``auto``, and the stem path's result when it ran.

    First the cheap look (``canopy.stem_visibility``): the share of the canopy's tree tops
    with a trunk-like column of returns under them; under ``p.stem_visibility`` the stems are
    not seen (airborne scans): canopy. Else the stem path runs, and its answer stands if it
    placed a stem near that share of the tree tops too; where it did not (tall trees whose
    crowns fill the stem path's footprint, its stem band found in the crowns) the canopy path
    is the better answer.
    """
    from phenocli.perception.canopy import stem_visibility, tops_with_stems
    from phenocli.perception.stems import detect_stems

    t = time.perf_counter()
    vis = stem_visibility(scene, p)
    stats["auto"] = vis.stats
    timed(stats, "auto: trunks under the tops", t)
    if vis.tops == 0:
        why = f"no tree top of {vis.stats['min_tree_height']:g} m or more: stems"
        stats["auto"]["why"] = why
        log.info(f"mode auto: {why}")
        return "stems", None
    seen = (f"{vis.with_stem} of {vis.tops} tree tops ({100 * vis.share:.0f} %) stand over a "
            "trunk-like column of returns")
    if vis.share < p.stem_visibility:
        why = f"{seen} (stems are seen from {100 * p.stem_visibility:.0f} %): canopy"
        stats["auto"]["why"] = why
        log.info(f"mode auto: {why}")
        return "canopy", None
    res = detect_stems(scene, p, stats)
    placed = tops_with_stems(vis, res.stems)
    stats["auto"]["stem_path_share"] = round(placed, 3)
    mode: Literal["stems", "canopy"] = "stems" if placed >= p.stem_visibility else "canopy"
    why = (f"{seen}, and the stem path placed a stem under {100 * placed:.0f} % of them: {mode}")
    stats["auto"]["why"] = why
    log.info(f"mode auto: {why}")
    return mode, res if mode == "stems" else None


def _warn_empty(scene: Scene, mode: str, stats: dict[str, Any], p: DetectParams) -> None:
    """Zero instances: say what was seen and what to try."""
    xyz, h = scene.xyz, scene.h
    ext = np.ptp(xyz[:, :2], axis=0)
    hi = float(np.percentile(h, 99)) if len(h) else 0.0
    ground = {"csf": f"ground found by CSF ({stats.get('ground_points', 0)} points)",
              "normalised": "no ground surface; z taken as the height (a height-normalised cloud)",
              "lowest": "no ground found; heights from the cloud's lowest point"}[scene.ground]
    tries = []
    if mode == "stems":
        tries.append("--mode canopy (a cloud seen from above: tree tops and crowns)")
        tries.append(f"a lower min_plant_height / min_crown / min_points in [detect] of --config "
                     f"(now {p.min_plant_height:g} m, {p.min_crown:g} m, {p.min_points})")
    else:
        hmin = stats.get("canopy", {}).get("min_tree_height", p.min_tree_height)
        tries.append(f"a lower min_tree_height in [detect] of --config (now {hmin:g} m; "
                     f"99 % of the points are under {hi:.2f} m)")
        tries.append("--mode stems (a ground scan in which trunks or pots are seen)")
    if scene.ground != "csf":
        tries.append("a cloud that keeps its ground points, or --slope for steep ground")
    log.warning(f"no instances found: {len(xyz)} points over {ext[0]:.1f} x {ext[1]:.1f} m, "
                f"heights {float(h.min()) if len(h) else 0:.2f} to {float(h.max()) if len(h) else 0:.2f} m "
                f"above the ground (99 % under {hi:.2f} m), {stats.get('vegetation_points', 0)} "
                f"above {p.min_height:g} m; {ground}; mode {mode}. Try: " + "; ".join(tries))


def detect(xyz_map: F64, params: DetectParams | None = None, intensity: npt.ArrayLike | None = None,
           ground: GroundResult | None = None) -> Detection:
    """Detect plants in a map.

    xyz_map : (n, 3) float64, map frame (metres, z up); intensity : (n,) or None (the learned
    detector's intensity raster); ground: ``detection_ground`` of this map in its local frame
    (``to_local``) with ``params``' CSF settings and terrain resolution, when the caller has it
    already (``--method fused``: the learned path needs the same ground)
    """
    from phenocli.perception.canopy import detect_canopy
    from phenocli.perception.stems import detect_stems

    p = params or DetectParams()
    if p.method != "classical":
        from phenocli.perception.learned.infer import detect_method

        return detect_method(xyz_map, p.method, p, p.learned, intensity)  # type: ignore[no-any-return]
    stats: dict[str, Any] = {"points": len(xyz_map)}
    t = time.perf_counter()
    xyz, origin = to_local(xyz_map)
    t = timed(stats, "origin", t)

    g = ground if ground is not None else detection_ground(xyz, float(origin[2]), p.csf, p.terrain_resolution)
    stats.update(g.stats)
    if g.kind != "csf":
        log.warning(g.why)
    terrain = g.terrain
    if g.kind == "csf":
        terrain = raised_floors(xyz, terrain, p.min_height, p.raised_floor, stats)
    h = terrain.above(xyz)
    inten = None if intensity is None else np.asarray(intensity, dtype=np.float64).ravel()
    if inten is not None and (len(inten) != len(xyz) or not np.isfinite(inten).all()):
        log.warning("intensity ignored: not one finite value per point")
        inten = None
    t = timed(stats, "ground (CSF + terrain)", t)
    if p.wires:
        wire = hanging_wires(xyz, h, p.min_height, stats)
        if wire.any():
            log.info(f"{stats['wires']} wire(s) hanging over the plants: {int(wire.sum())} points left out")
            xyz, h = xyz[~wire], h[~wire]
            inten = None if inten is None else inten[~wire]
        t = timed(stats, "wires", t)
    stats["vegetation_points"] = int((h > p.min_height).sum())
    scene = Scene(xyz, h, terrain, origin, g.kind, inten)

    mode, res = choose_mode(scene, p, stats) if p.mode == "auto" else (p.mode, None)
    stats["mode"] = mode
    if res is None:
        res = (detect_stems if mode == "stems" else detect_canopy)(scene, p, stats)
    stats["instances"] = len(res.instances)
    if not res.instances:
        _warn_empty(scene, mode, stats, p)
    meta = {"origin": [float(v) for v in origin], "ground": g.kind, **res.meta}
    inst = InstanceSet(res.instances, "map", meta, detector=mode)
    return Detection(inst, origin, terrain, res.grid, res.labels, stats, res.raster)
