"""``traverse.npz``: the traversability grid (SPEC.md).

float32 grids ``cost`` (the combined risk Υ), ``collision`` (θ), ``slope`` (radians), ``step``
(metres), boolean ``known``, plus ``origin`` (x0, y0), ``resolution``, the ``schema`` tag and
``bounds`` / ``n_points`` of the map it was made from (so a planner can tell a grid of another
map). Grids are indexed ``[iy, ix]``; cell ``[0, 0]`` spans x0..x0+res, y0..y0+res.

Optional float32 layers (written when present; files without them still read):
``surface``, the map-frame height (m) of the surface the wheels touch, NaN where none was
seen; ``vegetation``, the height (m) of the ground cover above it, 0 where none; ``rule``, which
rule of where a robot can be made a cell an obstacle beyond its risk (``RULES``: 0 none, 1 the rim
of an unseen void, 2 a patch too small to stand on, 3 ground narrower than a wheel track).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError, SchemaError
from phenocli.io.artefact import schema_tag
from phenocli.io.npz import read_npz, write_npz

__all__ = ["RULES", "SCHEMA", "TraverseGrid", "read_grid", "write_grid"]

KIND, VERSION = "traverse", 1
SCHEMA = schema_tag(KIND, VERSION)
LAYERS = ("cost", "collision", "slope", "step")
OPTIONAL_LAYERS = ("surface", "vegetation", "rule")
RULES = ("", "the rim of an unseen hole", "a patch too small to stand on", "ground narrower than a wheel track")
"""What the codes of the ``rule`` layer say, for the planner's reasons."""

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass
class TraverseGrid:
    """The risk layers of one map; every layer (ny, nx), indexed [iy, ix]."""

    cost: F32
    """Υ = θ + α_s s/s_crit + α_λ λ/λ_crit; unknown cells carry ``params['unknown_cost']``."""
    collision: F32
    """θ in [0, 1]."""
    slope: F32
    """radians"""
    step: F32
    """metres"""
    known: npt.NDArray[np.bool_]
    origin: tuple[float, float]
    resolution: float
    bounds: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """xmin, ymin, xmax, ymax of the map's points."""
    n_points: int = 0
    frame: str = "map"
    params: dict[str, Any] = field(default_factory=dict)
    """The settings that made it (thresholds the planner reuses: ``obstacle``, ...)."""
    surface: F32 | None = None
    """map-frame height (m) of the surface the wheels touch; NaN where none was seen"""
    vegetation: F32 | None = None
    """height (m) of the ground cover above the surface; 0 where none"""
    rule: F32 | None = None
    """the rule (index into ``RULES``) that made the cell an obstacle beyond its risk; 0 where none"""

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.cost.shape[0]), int(self.cost.shape[1]))

    def cell_of(self, xy: npt.ArrayLike) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """(iy, ix) of (n, 2) points; not clipped (may fall outside the grid)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        ix = np.floor((p[:, 0] - self.origin[0]) / self.resolution).astype(np.intp)
        iy = np.floor((p[:, 1] - self.origin[1]) / self.resolution).astype(np.intp)
        return iy, ix

    def inside(self, xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        iy, ix = self.cell_of(xy)
        ny, nx = self.shape
        return (iy >= 0) & (iy < ny) & (ix >= 0) & (ix < nx)

    def centers(self, iy: npt.ArrayLike, ix: npt.ArrayLike) -> F64:
        """(n, 2) map coordinates of cell centres."""
        r = self.resolution
        return np.column_stack([self.origin[0] + (np.asarray(ix) + 0.5) * r,
                                self.origin[1] + (np.asarray(iy) + 0.5) * r])

    @property
    def obstacle_threshold(self) -> float:
        return float(self.params.get("obstacle", 1.0))

    @property
    def s_crit_deg(self) -> float:
        """The critical slope (degrees) of the settings that made the grid; grids written
        before ``s_crit_deg`` carry ``s_crit`` in radians."""
        if "s_crit_deg" in self.params:
            return float(self.params["s_crit_deg"])
        return math.degrees(float(self.params.get("s_crit", math.radians(20.0))))

    def obstacles(self, threshold: float | None = None) -> npt.NDArray[np.bool_]:
        """(ny, nx) bool: cells at or above the obstacle threshold, unknown cells included."""
        t = self.obstacle_threshold if threshold is None else threshold
        return np.asarray((self.cost >= t) | ~self.known)


def write_grid(path: str | Path, g: TraverseGrid) -> None:
    ny, nx = g.shape
    for name in LAYERS:
        if getattr(g, name).shape != (ny, nx):
            raise ValueError(f"layer {name} has shape {getattr(g, name).shape}, expected {(ny, nx)}")
    extra = {name: np.asarray(getattr(g, name), dtype=np.float32) for name in OPTIONAL_LAYERS
             if getattr(g, name) is not None}
    for name, a in extra.items():
        if a.shape != (ny, nx):
            raise ValueError(f"layer {name} has shape {a.shape}, expected {(ny, nx)}")
    write_npz(path, {
        "schema": np.array(SCHEMA),
        "cost": g.cost.astype(np.float32), "collision": g.collision.astype(np.float32),
        "slope": g.slope.astype(np.float32), "step": g.step.astype(np.float32),
        "known": g.known.astype(bool),
        "origin": np.asarray(g.origin, dtype=np.float64), "resolution": np.float64(g.resolution),
        "bounds": np.asarray(g.bounds, dtype=np.float64), "n_points": np.int64(g.n_points),
        "frame": np.array(g.frame),
        "params": np.array(json.dumps(g.params, sort_keys=True, default=str)),
        **extra,
    })


def read_grid(path: str | Path) -> TraverseGrid:
    p = Path(path)
    z = read_npz(p)
    if "schema" not in z:
        raise SchemaError(f"no 'schema' array (expected {KIND} grid, phenocli.{KIND}/N)", p)
    tag = str(z["schema"])
    if not tag.startswith(f"phenocli.{KIND}/"):
        raise SchemaError(f"schema is {tag!r}, expected phenocli.{KIND}/N", p)
    if tag != SCHEMA:
        raise SchemaError(f"unknown schema version {tag!r} (this phenocli reads {SCHEMA})", p)
    missing = [k for k in (*LAYERS, "known", "origin", "resolution") if k not in z]
    if missing:
        raise InputError(f"missing arrays {', '.join(missing)}", p)
    cost = z["cost"]
    if cost.ndim != 2 or cost.size == 0:
        raise InputError(f"'cost' must be a non-empty 2-D grid, got shape {cost.shape}", p)
    for name in (*LAYERS, "known"):
        if z[name].shape != cost.shape:
            raise InputError(f"'{name}' has shape {z[name].shape}, 'cost' has {cost.shape}", p)
    for name in LAYERS:
        if not np.isfinite(z[name]).all():
            raise InputError(f"'{name}' has non-finite values", p)
    extra: dict[str, Any] = {}
    for name in OPTIONAL_LAYERS:
        if name in z:
            if z[name].shape != cost.shape:
                raise InputError(f"'{name}' has shape {z[name].shape}, 'cost' has {cost.shape}", p)
            extra[name] = z[name].astype(np.float32)
    origin = np.asarray(z["origin"], dtype=np.float64).reshape(-1)
    res = float(z["resolution"])
    if origin.shape != (2,) or not np.isfinite(origin).all():
        raise InputError("'origin' must be two finite numbers", p)
    if not (math.isfinite(res) and res > 0):
        raise InputError(f"'resolution' must be positive, got {res}", p)
    bounds = tuple(float(v) for v in np.asarray(z.get("bounds", np.zeros(4))).reshape(-1)[:4])
    try:
        params = json.loads(str(z["params"])) if "params" in z else {}
    except json.JSONDecodeError as exc:
        raise InputError(f"'params' is not JSON: {exc}", p) from exc
    return TraverseGrid(
        cost=cost.astype(np.float32), collision=z["collision"].astype(np.float32),
        slope=z["slope"].astype(np.float32), step=z["step"].astype(np.float32),
        known=z["known"].astype(bool), origin=(float(origin[0]), float(origin[1])), resolution=res,
        bounds=bounds,  # type: ignore[arg-type]
        n_points=int(z.get("n_points", 0)), frame=str(z.get("frame", "map")), params=params, **extra)
