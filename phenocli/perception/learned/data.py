"""The learned detector's data: bird's-eye-view rasters around the ground, training targets,
the farms it learns from (synthesised once, cached as npz) and the augmentations.

A *farm sample* (``FarmSample``) is a map reduced to what the network sees: its points in a
local frame, each with its height above the ground (``perception.ground.detection_ground``,
the classical path's ground), a normalised intensity, and the plants (box centre, stem, box
size along / across the box's yaw, yaw, height). Training tiles are cut from it at random
places, turned, mirrored, thinned and jittered at the point level, then rasterised, so the
rasters and their targets always agree.

Rasters (``rasterize``): float32 (C, ny, nx) on a ``Grid``: log(1 + max height), log(1 + mean
height), the spread of heights, log(1 + points), mean intensity, and log(1 + points) in each
height slice of ``RasterParams.slices``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.log import get_logger
from phenocli.perception.bev import Grid

__all__ = ["Augment", "Blocks", "FarmSample", "RasterParams", "Targets", "cut_tile", "farm_sample", "heights",
           "load_farm", "make_targets", "normalised_intensity", "rasterize", "synth_farm"]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
log = get_logger("learned")

INTENSITY_QUANTILE = 99.0
"""Intensity is divided by this percentile of the map's own: sensors and LAS files use
different units (0-255, 0-65535, reflectance)."""
N_REG = 9
"""Regression channels per centre: sub-cell offset (2), log box size along / across yaw (2),
sin 2 yaw, cos 2 yaw, log height, stem offset from the box centre (2, m)."""


@dataclass
class RasterParams:
    """How a map becomes the network's input (stored in the checkpoint: a model is used with
    the rasters it was trained on)."""

    res: float = 0.1
    """Cell side (m)."""
    ground_band: float = 0.05
    """Points lower than this above the ground are ground: counted in the density, not in the
    height statistics (m)."""
    slices: tuple[float, ...] = (0.05, 0.3, 0.8, 1.5, 3.0)
    """Lower edges of the height slices (m); the last runs up without limit."""
    terrain_resolution: float = 0.25
    """Cell of the terrain model (m), as the classical path."""

    def __post_init__(self) -> None:
        if not self.res > 0 or not self.terrain_resolution > 0:
            raise InputError("res and terrain_resolution must be positive")
        self.slices = tuple(float(s) for s in self.slices)
        if len(self.slices) < 1 or any(b <= a for a, b in zip(self.slices, self.slices[1:], strict=False)):
            raise InputError(f"slices must be increasing heights, got {self.slices!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RasterParams:
        """From a checkpoint's ``raster`` record (lists for tuples)."""
        kw: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)

    @property
    def channels(self) -> int:
        return 5 + len(self.slices)


def normalised_intensity(intensity: npt.ArrayLike | None, n: int) -> F32:
    """(n,) intensity over the map's ``INTENSITY_QUANTILE`` percentile, clipped to [0, 2]
    (zeros without intensity)."""
    if intensity is None:
        return np.zeros(n, np.float32)
    i = np.asarray(intensity, dtype=np.float64)
    q = float(np.percentile(i, INTENSITY_QUANTILE)) if len(i) else 0.0
    return np.clip(i / q, 0, 2).astype(np.float32) if q > 0 else np.zeros(n, np.float32)


def rasterize(xy: F64, h: F64, inten: F32, grid: Grid, p: RasterParams) -> F32:
    """(C, ny, nx) float32 rasters of points (xy in the grid's frame, h above ground);
    points outside the grid are left out."""
    ix = np.floor((xy[:, 0] - grid.x0) / grid.res).astype(np.int64)
    iy = np.floor((xy[:, 1] - grid.y0) / grid.res).astype(np.int64)
    ok = (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)
    cell = (iy * grid.nx + ix)[ok]
    hh, ii = h[ok], inten[ok].astype(np.float64)
    n = grid.nx * grid.ny
    out = np.zeros((p.channels, n), np.float32)
    count = np.bincount(cell, minlength=n).astype(np.float64)
    veg = hh > p.ground_band
    hv = np.where(veg, hh, 0.0)
    nv = np.bincount(cell, weights=veg, minlength=n)
    s1 = np.bincount(cell, weights=hv, minlength=n)
    s2 = np.bincount(cell, weights=hv * hv, minlength=n)
    mx = np.zeros(n)
    np.maximum.at(mx, cell, np.maximum(hh, 0.0))
    mean = np.divide(s1, nv, out=np.zeros(n), where=nv > 0)
    var = np.divide(s2, nv, out=np.zeros(n), where=nv > 0) - mean * mean
    out[0] = np.log1p(mx)
    out[1] = np.log1p(mean)
    out[2] = np.sqrt(np.maximum(var, 0.0))
    out[3] = np.log1p(count)
    out[4] = np.divide(np.bincount(cell, weights=ii, minlength=n), count, out=np.zeros(n), where=count > 0)
    edges = np.asarray(p.slices)
    band = np.searchsorted(edges, hh, side="right") - 1  # -1: under the first slice
    inb = band >= 0
    counts = np.bincount(band[inb] * n + cell[inb], minlength=len(edges) * n).reshape(len(edges), n)
    out[5:] = np.log1p(counts)
    return out.reshape(p.channels, grid.ny, grid.nx)


class FarmSample(NamedTuple):
    """A map reduced to what the network learns from (local frame, float32)."""

    xy: F64
    """(n, 2) points, local frame (map minus ``origin``)."""
    h: F64
    """(n,) height above ground."""
    inten: F32
    """(n,) normalised intensity."""
    box: F64
    """(k, 2) box centres of the plants (local)."""
    stem: F64
    """(k, 2) stems of the plants (local): the instances' centres."""
    size: F64
    """(k, 2) box size along and across the yaw (m)."""
    yaw: F64
    """(k,) box yaw (radians)."""
    height: F64
    """(k,) plant height (m)."""
    origin: F64
    """(3,) the local origin (map frame)."""
    labelled: npt.NDArray[np.bool_] | None = None
    """(ny, nx) cells that count on ``label_grid`` (fine-tuning on a user's labels); None: all."""
    label_grid: Grid | None = None


class LocalHeights(NamedTuple):
    xyz: F64
    """(n, 3) points in the local frame (``origin`` subtracted)."""
    h: F64
    """(n,) height above the ground."""
    ground: Any
    """The classical path's ``GroundResult``."""
    origin: F64
    """(3,) the local frame's origin in the map frame."""


def heights(xyz_map: F64, p: RasterParams, ground: Any = None) -> LocalHeights:
    """Local points, their height above ground and the ``GroundResult`` of the classical path's
    ground (``detection_ground`` with ``DetectParams``' CSF settings), in detect's local frame;
    ``ground``: that result when the caller has it already."""
    from phenocli.perception.detect import DetectParams
    from phenocli.perception.ground import detection_ground, to_local

    xyz, origin = to_local(xyz_map)
    g = ground if ground is not None else detection_ground(xyz, float(origin[2]), DetectParams().csf,
                                                           p.terrain_resolution)
    if g.kind != "csf":
        log.warning(g.why)
    return LocalHeights(xyz, g.terrain.above(xyz), g, origin)


def farm_sample(xyz_map: F64, intensity: npt.ArrayLike | None, plants: Any, p: RasterParams) -> FarmSample:
    """A map and its plants (``InstanceSet``; truth instances may carry ``box_center``) as a
    ``FarmSample``."""
    xyz, h, _, origin = heights(xyz_map, p)
    inst = plants.instances
    stem = np.array([i.center[:2] for i in inst], np.float64).reshape(-1, 2) - origin[:2]
    box = np.array([i.extra.get("box_center", i.center[:2]) for i in inst], np.float64).reshape(-1, 2) - origin[:2]
    size = np.array([i.size[:2] for i in inst], np.float64).reshape(-1, 2)
    yaw = np.array([i.yaw for i in inst], np.float64)
    height = np.array([i.height for i in inst], np.float64)
    return FarmSample(xyz[:, :2], h, normalised_intensity(intensity, len(xyz)), box, stem, size, yaw, height,
                      origin)


def _save(path: Path, s: FarmSample, meta: dict[str, Any]) -> None:
    from phenocli.io.npz import write_npz

    write_npz(path, {"xy": s.xy.astype(np.float32), "h": s.h.astype(np.float32), "inten": s.inten.astype(np.float16),
                     "box": s.box, "stem": s.stem, "size": s.size, "yaw": s.yaw, "height": s.height,
                     "origin": s.origin, "kind": np.array(meta["kind"]), "view": np.array(meta["view"])})


def load_farm(path: Path) -> tuple[FarmSample, dict[str, str]]:
    with np.load(path) as z:
        s = FarmSample(z["xy"].astype(np.float32), z["h"].astype(np.float32), z["inten"].astype(np.float32),
                       z["box"], z["stem"], z["size"], z["yaw"], z["height"], z["origin"])
        return s, {"kind": str(z["kind"]), "view": str(z["view"])}


def synth_farm(seed: int, kind: str | None, cache: Path, p: RasterParams,
               view: str | None = None) -> tuple[FarmSample, dict[str, str]]:
    """The farm ``pheno synth --vary --seed SEED [--kind KIND] [--view VIEW]`` draws, mapped as
    ``pheno map`` maps it (or its airborne ``map.ply``), as a ``FarmSample``; cached in ``cache``
    (npz)."""
    import shutil
    import tempfile

    from phenocli.io.pointcloud import read_cloud
    from phenocli.io.truth import read_truth
    from phenocli.mapping import map_from_bag
    from phenocli.synth import synthesize
    from phenocli.synth.variety import draw_farm, sensor_models

    name = f"farm_{seed}_{kind or 'any'}{'_' + view if view else ''}_r{p.res:g}.npz"
    path = cache / name
    if path.is_file():
        return load_farm(path)
    spec = draw_farm(seed, kind, view)  # type: ignore[arg-type]
    lidar, drive = sensor_models(spec)
    tmp = Path(tempfile.mkdtemp(prefix="farm_", dir=cache if cache.exists() else None))
    try:
        res = synthesize(tmp, spec.scene_params(), seed, lidar, drive, "rosbag1", None)
        if res.map_file is not None:
            cloud = read_cloud(res.map_file)
        else:
            assert res.survey_bag is not None
            cloud, _ = map_from_bag(res.survey_bag)
        truth = read_truth(tmp)
        s = farm_sample(cloud.xyz, cloud.intensity, truth.plants, p)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    meta: dict[str, str] = {"kind": str(spec.kind), "view": str(spec.sensor.view)}
    cache.mkdir(parents=True, exist_ok=True)
    _save(path, s, meta)
    return s, meta


@dataclass
class Augment:
    """The BEV augmentations of a training tile (each drawn per tile)."""

    rotate: bool = True
    """Turn by any angle about the tile's centre."""
    flip: float = 0.5
    """Chance of mirroring."""
    dropout: tuple[float, float] = (0.4, 1.0)
    """Share of the points kept (point dropout and density change)."""
    noise: tuple[float, float] = (0.0, 0.02)
    """Gaussian noise on x, y and height (m), its standard deviation drawn in this range."""
    height_scale: tuple[float, float] = (0.8, 1.25)
    """Heights (points and plants) scaled by a factor drawn in this range."""
    height_shift: float = 0.03
    """Standard deviation of a shift of every height of the tile (m): the ground's error."""
    intensity_scale: tuple[float, float] = (0.7, 1.4)
    near_plant: float = 0.8
    """Chance a tile is centred near a plant (else anywhere on the farm)."""
    enabled: bool = True

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Targets(NamedTuple):
    heat: F32
    """(ny, nx) Gaussian peaks at the box centres."""
    reg: F32
    """(N_REG, ny, nx) regression targets (valid where ``reg_mask``)."""
    reg_mask: F32
    """(ny, nx) 1 at the cells round each centre."""
    stem_mask: F32
    """(ny, nx) 1 where the stem offset is known."""


SIGMA_SHARE = 0.15
"""Peak width: this share of the box's smaller side (CenterNet's size-adaptive radius)."""
SIGMA_CELLS = (0.8, 4.0)
"""Peak width bounds (cells): at least a cell, at most a few, so big crowns keep a sharp peak."""


def make_targets(grid: Grid, box: F64, stem: F64, size: F64, yaw: F64, height: F64,
                 stem_known: bool = True) -> Targets:
    """Targets on ``grid`` for plants with box centres ``box`` (k, 2) in the grid's frame."""
    ny, nx = grid.shape
    heat = np.zeros((ny, nx), np.float32)
    reg = np.zeros((N_REG, ny, nx), np.float32)
    mask = np.zeros((ny, nx), np.float32)
    if len(box) == 0:
        return Targets(heat, reg, mask, mask.copy())
    fx = (box[:, 0] - grid.x0) / grid.res
    fy = (box[:, 1] - grid.y0) / grid.res
    sig = np.clip(SIGMA_SHARE * np.minimum(size[:, 0], size[:, 1]) / grid.res, *SIGMA_CELLS)
    r = np.ceil(3 * sig).astype(np.int64)
    R = int(r.max())
    d = np.arange(-R, R + 1)
    cx, cy = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    # every plant's (2R+1)^2 window at once
    gx = cx[:, None, None] + d[None, None, :]
    gy = cy[:, None, None] + d[None, :, None]
    gx, gy = np.broadcast_arrays(gx, gy)
    # centred on the centre's cell (CenterNet): its peak is exactly 1, the sub-cell offset regressed
    g = np.exp(-(((gx - cx[:, None, None]) ** 2 + (gy - cy[:, None, None]) ** 2) / (2 * sig[:, None, None] ** 2)))
    ok = (gx >= 0) & (gx < nx) & (gy >= 0) & (gy < ny)
    flat = np.zeros(nx * ny, np.float64)
    np.maximum.at(flat, (gy * nx + gx)[ok], g[ok])
    heat = flat.reshape(ny, nx).astype(np.float32)
    # regression on the 3 x 3 cells round each centre, the nearest centre winning
    e = np.arange(-1, 2)
    qx, qy = np.broadcast_arrays(cx[:, None, None] + e[None, None, :], cy[:, None, None] + e[None, :, None])
    dist = (qx + 0.5 - fx[:, None, None]) ** 2 + (qy + 0.5 - fy[:, None, None]) ** 2
    ok = (qx >= 0) & (qx < nx) & (qy >= 0) & (qy < ny)
    k = np.broadcast_to(np.arange(len(box))[:, None, None], qx.shape)
    qx, qy, dist, k = qx[ok], qy[ok], dist[ok], k[ok]
    order = np.argsort(-dist)  # nearest last: its write stands
    qx, qy, k = qx[order], qy[order], k[order]
    vals = np.stack([fx[k] - (qx + 0.5), fy[k] - (qy + 0.5),
                     np.log(np.maximum(size[k, 0], 0.02)), np.log(np.maximum(size[k, 1], 0.02)),
                     np.sin(2 * yaw[k]), np.cos(2 * yaw[k]), np.log(np.maximum(height[k], 0.02)),
                     stem[k, 0] - box[k, 0], stem[k, 1] - box[k, 1]]).astype(np.float32)
    reg[:, qy, qx] = vals
    mask[qy, qx] = 1.0
    return Targets(heat, reg, mask, mask.copy() if stem_known else np.zeros_like(mask))


BLOCK = 2.0
"""Side of the blocks a farm's points are sorted into (m), so a tile gathers its points
without looking at every point of the farm."""


class Blocks:
    """A farm's points sorted into ``BLOCK`` squares: the points near a place in a few slices."""

    def __init__(self, xy: F64) -> None:
        self.lo = xy.min(axis=0) if len(xy) else np.zeros(2)
        b = np.floor((xy - self.lo) / BLOCK).astype(np.int64)
        self.n = (b.max(axis=0) + 1) if len(xy) else np.ones(2, np.int64)
        key = b[:, 1] * self.n[0] + b[:, 0]
        self.order = np.argsort(key, kind="stable")
        self.starts = np.searchsorted(key[self.order], np.arange(int(self.n[0] * self.n[1]) + 1))

    def near(self, c: F64, reach: float) -> npt.NDArray[np.int64]:
        """Indices of the points in the blocks within ``reach`` of ``c`` (a superset)."""
        lo = np.clip(np.floor((c - reach - self.lo) / BLOCK).astype(np.int64), 0, self.n - 1)
        hi = np.clip(np.floor((c + reach - self.lo) / BLOCK).astype(np.int64), 0, self.n - 1)
        rows = np.arange(lo[1], hi[1] + 1) * self.n[0]
        a, b = self.starts[rows + lo[0]], self.starts[rows + hi[0] + 1]
        if len(a) == 0:
            return np.zeros(0, np.int64)
        return self.order[np.concatenate([np.arange(x, y) for x, y in zip(a, b, strict=True)])]


def cut_tile(s: FarmSample, tile: int, p: RasterParams, rng: np.random.Generator, aug: Augment,
             center: F64 | None = None, blocks: Blocks | None = None) -> tuple[F32, Targets, F32]:
    """A ``tile`` x ``tile`` training tile of a farm: (rasters, targets, loss mask of the
    heatmap: 1 where the cell counts)."""
    half = tile * p.res / 2
    if center is None:
        if len(s.box) and (not aug.enabled or rng.random() < aug.near_plant):
            center = s.box[rng.integers(len(s.box))] + rng.normal(0, half / 2, 2)
        else:
            lo, hi = s.xy.min(axis=0), s.xy.max(axis=0)
            center = rng.uniform(lo, hi)
    c = np.asarray(center, np.float64)
    reach = half * math.sqrt(2) + 0.5
    idx = blocks.near(c, reach) if blocks is not None else np.flatnonzero(np.all(np.abs(s.xy - c) <= reach, axis=1))
    xy, h, inten = s.xy[idx] - c, s.h[idx], s.inten[idx]
    M = np.eye(2)
    hs, shift = 1.0, 0.0
    if aug.enabled:
        a = rng.uniform(0, 2 * math.pi) if aug.rotate else 0.0
        M = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        if rng.random() < aug.flip:
            M = M @ np.diag([1.0, -1.0])
        keep = rng.random(len(xy)) < rng.uniform(*aug.dropout)
        xy, h, inten = xy[keep], h[keep], inten[keep]
        sd = rng.uniform(*aug.noise)
        hs = rng.uniform(*aug.height_scale)
        shift = rng.normal(0, aug.height_shift)
        xy = xy + rng.normal(0, sd, xy.shape)
        h = (h + rng.normal(0, sd, len(h))) * hs + shift
        inten = (inten * rng.uniform(*aug.intensity_scale)).astype(np.float32)
    xy = xy @ M.T
    grid = Grid(-half, -half, p.res, tile, tile)
    ras = rasterize(xy, h, inten, grid, p)
    box = (s.box - c) @ M.T
    stem = (s.stem - c) @ M.T
    d = np.column_stack([np.cos(s.yaw), np.sin(s.yaw)]) @ M.T
    yaw = np.arctan2(d[:, 1], d[:, 0])
    inside = np.all(np.abs(box) <= half + 2 * p.res, axis=1)
    t = make_targets(grid, box[inside], stem[inside], s.size[inside], yaw[inside], s.height[inside] * hs)
    valid = np.ones(grid.shape, np.float32)
    if s.labelled is not None and s.label_grid is not None:
        # the labelled cells, carried into the tile's frame (nearest cell)
        iy, ix = np.mgrid[0:tile, 0:tile]
        pts = grid.centers(iy.ravel(), ix.ravel()) @ M + c  # M is orthonormal: M.T^-1 = M
        lg = s.label_grid
        jx = np.floor((pts[:, 0] - lg.x0) / lg.res).astype(np.int64)
        jy = np.floor((pts[:, 1] - lg.y0) / lg.res).astype(np.int64)
        ok = (jx >= 0) & (jx < lg.nx) & (jy >= 0) & (jy < lg.ny)
        lab = np.zeros(len(pts), bool)
        lab[ok] = s.labelled[jy[ok], jx[ok]]
        valid = lab.reshape(tile, tile).astype(np.float32)
        t = t._replace(reg_mask=t.reg_mask * valid, stem_mask=np.zeros_like(t.stem_mask))
    return ras, t, valid
