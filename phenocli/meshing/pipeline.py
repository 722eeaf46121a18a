"""``pheno mesh``: from a radiance field to a textured, cleaned mesh with its traits."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, get_args

import numpy as np
import numpy.typing as npt

from phenocli.errors import RunError
from phenocli.io.meshfolder import MeshArtefact
from phenocli.log import get_logger
from phenocli.meshing.bake import bake_texture, vertex_normals, view_directions
from phenocli.meshing.carve import Camera, fill_unseen
from phenocli.meshing.clean import clip_to_footprint, decimate, keep_large_components, keep_visible
from phenocli.meshing.extract import (
    check_level,
    marching_cubes,
    sample_grid,
    surface_threshold,
    visible_surface_threshold,
)
from phenocli.meshing.field import RadianceField
from phenocli.meshing.ground import drop_floating, separate_plant, settle_on_density
from phenocli.meshing.traits import plant_traits
from phenocli.meshing.uv import UvMethod, unwrap

__all__ = ["MeshSettings", "extract_mesh"]

log = get_logger(__name__)


@dataclass
class MeshSettings:
    resolution: int = 256
    """Grid nodes along the longest side of the region; a region (``roi``, a plant's box) smaller
    than the field's box gets as many as keep the box's cell (``region_resolution``)."""
    threshold: float | None = None
    """σ (per metre) of the surface; None: where the cameras see the surface (median-depth
    density), or without cameras the physical default ``SURFACE_SIGMA``."""
    roi: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """Region (lower, upper corner) in the map frame; default the field's bounds."""
    min_component: float = 0.02
    """Components with less area than this fraction of the largest are floaters."""
    visibility: bool = True
    """Drop faces that no training camera sees."""
    fill_unseen: bool = True
    """Close space that the cameras have in view but never see through (inside a crown, under one
    seen from above) as matter, where the cameras surround it: see :mod:`phenocli.meshing.carve`."""
    max_faces: int = 150_000
    """Decimate to at most this many faces."""
    uv: UvMethod = "lscm"
    """UV unwrapping: lscm (libigl, as the paper) or xatlas."""
    texture_size: int = 2048
    """Texture side in pixels."""
    ground_z: float | None = None
    """Ground height under the plant (m); the mesh is cut just above it."""
    footprint: tuple[tuple[float, float], ...] | None = None
    """The plant's box on the ground (polygon, map frame): the mesh is clipped to it and components
    centred outside it go (a neighbour's touching canopy, a post)."""
    margin: float = 0.15
    """``pheno mesh --instances``: the region is the plant's box grown by this fraction."""
    device: str = "auto"
    """cpu, cuda, cuda:N or auto: where the NeRF's density and colour are queried."""
    separate_ground: bool = True
    """Without --roi or --instances: tell the plant from the ground by the mesh itself (the ground
    plane fitted to its lowest large surface goes; the part standing on it nearest to where the
    cameras look stays: see :mod:`phenocli.meshing.ground`)."""
    ground_clearance: float = 2.0
    """separate_ground: the band above the fitted ground that goes with it, in grid cells."""

    def __post_init__(self) -> None:
        from phenocli.errors import InputError

        if self.resolution < 8:
            raise InputError(f"resolution must be at least 8 grid nodes, got {self.resolution}")
        if self.threshold is not None and not self.threshold > 0:
            raise InputError(f"threshold must be a positive density, got {self.threshold}")
        if not 0 <= self.min_component < 1:
            raise InputError(f"min_component must be a fraction in [0, 1), got {self.min_component}")
        if self.max_faces < 4:
            raise InputError(f"max_faces must be at least 4, got {self.max_faces}")
        if self.uv not in get_args(UvMethod):
            raise InputError(f"uv must be one of {', '.join(get_args(UvMethod))}, got {self.uv!r}")
        if self.texture_size < 16:
            raise InputError(f"texture_size must be at least 16 pixels, got {self.texture_size}")
        if self.margin < 0:
            raise InputError(f"margin must not be negative, got {self.margin}")
        if not self.ground_clearance > 0:
            raise InputError(f"ground_clearance must be positive (grid cells), got {self.ground_clearance}")


@dataclass
class MeshResult:
    artefact: MeshArtefact
    threshold: float
    timings: dict[str, float] = field(default_factory=dict)


MIN_REGION_RESOLUTION = 64
"""``region_resolution`` never gives fewer grid nodes than this."""


def region_resolution(lo: np.ndarray, hi: np.ndarray, bounds: np.ndarray, resolution: int) -> int:
    """Grid nodes across the region ``lo``..``hi`` for the cell that ``resolution`` nodes give
    across the field's box ``bounds`` (2, 3): a plant's box in a NeRF of the whole scene is
    meshed at the cell of the whole scene's mesh, so traits agree with and without a map. A
    finer cell resolves the density's peaks sharper, the visible level rises and the crown's
    thin edge thins out (the lit scene's NeRF in its plant's box: crown -8.3 % at 256 nodes
    across 1.6 m, -4.2 % at this cell, without a map -1.0 %; over the seven NeRF scenes with a
    map, the mean crown error 6.4 % -> 5.1 %, within 5 %: 2 -> 4 scenes; the crown's trimmed
    spread moves by a few % with the cell either way, rows' -5.6 % -> -9.0 %). Never more than
    ``resolution``, nor fewer than ``MIN_REGION_RESOLUTION``."""
    side = float(np.max(np.asarray(hi, float) - np.asarray(lo, float)))
    box = float(np.max(bounds[1] - bounds[0]))
    if not (box > 0 and side < box):
        return resolution
    return int(min(resolution, max(MIN_REGION_RESOLUTION, math.ceil((resolution - 1) * side / box) + 1)))


def extract_mesh(f: RadianceField, s: MeshSettings, cameras: list[Camera] | None = None) -> MeshResult:
    lo, hi = (np.asarray(s.roi[0], float), np.asarray(s.roi[1], float)) if s.roi else (f.bounds[0], f.bounds[1])
    res = region_resolution(lo, hi, f.bounds, s.resolution)
    if res != s.resolution:
        s = replace(s, resolution=res)
        log.info(f"the region is smaller than the field's box: {res} grid nodes across it keep the box's cell")
    grid = sample_grid(f, lo, hi, s.resolution)
    timings = dict(grid.timings)
    camera_centers = np.array([c.c2w[:3, 3] for c in cameras or []], dtype=np.float64).reshape(-1, 3)
    level = s.threshold
    if level is None and len(camera_centers):
        level = visible_surface_threshold(grid, camera_centers)
    if level is None:
        level = surface_threshold(grid)
    raw = grid.sigma
    if s.fill_unseen and cameras:
        if s.separate_ground:
            raw = grid.sigma.copy()  # the field's own density, for the ground's level under the fill
        check_level(grid, level)  # the NeRF's own density must reach the surface; the fill adds none where it does not
        filled = fill_unseen(grid, cameras, level)
        log.info(f"closed {100 * filled:.1f} % of the region as unseen matter")
    v, faces = marching_cubes(grid, level)
    timings.update(grid.timings)
    t0 = time.perf_counter()
    n0 = len(faces)
    ground_z = s.ground_z
    if s.separate_ground:
        cell = float(np.max(hi - lo)) / (s.resolution - 1)
        c2w = np.stack([c.c2w for c in cameras]) if cameras else None
        v, faces, plane = separate_plant(v, faces, c2w, s.ground_clearance * cell)
        if plane is not None and ground_z is None and len(v):
            plane = settle_on_density(plane, raw, grid.lo, grid.spacing, s.ground_clearance * cell, level)
            ground_z = plane.z_at(v[:, :2].mean(0), surface=True)
    elif ground_z is not None:  # a plant's box: what floats over the plant is haze
        cell = float(np.max(hi - lo)) / (s.resolution - 1)
        v, faces = drop_floating(v, faces, ground_z, s.ground_clearance * cell)
    if s.footprint is not None:
        v, faces = clip_to_footprint(v, faces, np.asarray(s.footprint, float))
    v, faces = keep_large_components(v, faces, s.min_component,
                                     None if s.footprint is None else np.asarray(s.footprint, float))
    if s.visibility and len(camera_centers):
        v, faces = keep_visible(v, faces, camera_centers)
    if len(faces) == 0:
        raise RunError("every face was removed as a floater: nothing of the surface is seen by the cameras")
    v, faces = decimate(v, faces, s.max_faces)
    timings["clean_decimate"] = time.perf_counter() - t0
    log.info(f"marching cubes at σ={level:.3g}: {n0} faces -> {len(faces)} after clean-up")
    t0 = time.perf_counter()
    vn = vertex_normals(v, faces)
    vcol = f.color(v + 0.002 * vn, view_directions(v, vn, camera_centers))
    timings["vertex_colors"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    v2, f2, uv = unwrap(v, faces, s.uv, s.texture_size)
    timings["uv"] = time.perf_counter() - t0
    tex = bake_texture(f, v2, f2, uv, s.texture_size, timings=timings, camera_centers=camera_centers)
    # vertex colours follow the seam-split vertices of the UV mesh
    from scipy.spatial import cKDTree

    vcol2 = vcol[cKDTree(v).query(v2)[1]]
    traits: dict[str, Any] = plant_traits(v, faces, ground_z)
    traits["sigma_threshold"] = level
    origin = np.array([v[:, 0].mean(), v[:, 1].mean(), traits["ground_z"]])
    art = MeshArtefact(v2, f2, uv, tex, (np.clip(vcol2, 0, 1) * 255 + 0.5).astype(np.uint8), traits, origin)
    return MeshResult(art, level, timings)


def _region(instances: Any, plant: int | None, roi: tuple[float, ...] | None, margin: float,
            ground_z: float | None) -> tuple[tuple[np.ndarray, np.ndarray] | None, float | None, Any]:
    """The region of interest, the ground under the plant and its footprint, from --roi or the
    plant's box."""
    from phenocli.errors import InputError

    if roi is not None:
        v = np.asarray(roi, dtype=np.float64)
        return (v[:3], v[3:]), ground_z, None
    if instances is None:
        return None, ground_z, None
    from phenocli.io.instances import read_instance

    if plant is None:
        raise InputError("--instances needs --plant ID")
    i = read_instance(instances, plant)
    corners = i.corners_xy(margin=margin * max(i.size[0], i.size[1]) / 2)
    g = float(i.center[2]) if ground_z is None else ground_z
    # start just above the ground so the ground plane the NeRF also learnt stays out
    lo = np.array([*corners.min(axis=0), g + 0.01])
    hi = np.array([*corners.max(axis=0), g + i.height * (1 + margin)])
    return (lo, hi), g, _footprint(instances, i)


def _footprint(instances: Any, own: Any, grow: float = 0.05) -> npt.NDArray[np.float64]:
    """The plant's share of the ground: its box a little larger (the box is the extent of the
    points), less what lies in a neighbour's box and not in its own (where crowns touch, a
    neighbour's leaves reach into the grown box)."""
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    from phenocli.io.instances import read_instances

    box = Polygon(own.corners_xy())
    fp = Polygon(own.corners_xy(margin=grow))
    others = [Polygon(o.corners_xy()) for o in read_instances(instances).instances if o.id != own.id]
    near = [o for o in others if o.intersects(fp)]
    if near:
        cut = fp.difference(unary_union(near).difference(box))
        if cut.geom_type == "MultiPolygon":  # keep the part on the plant
            cut = max(cut.geoms, key=lambda p: p.intersection(box).area)
        if cut.geom_type == "Polygon" and not cut.is_empty:
            fp = cut
    return np.asarray(fp.exterior.coords, dtype=np.float64)[:-1]


def _ground_from_map(map_path: Any, roi: tuple[np.ndarray, np.ndarray]) -> float:
    """Ground height from the map's CSF terrain at the region's centre.

    The terrain is made as ``pheno detect`` makes it (its CSF settings and 0.25 m cells): on finer
    cells the cell under a trunk holds more bark than soil and the ground comes out centimetres
    high (3-12 cm on the sample orchard at 0.1 m, under 2 mm at 0.25 m).
    """
    from phenocli.errors import InputError
    from phenocli.io.pointcloud import read_cloud
    from phenocli.perception.detect import DetectParams
    from phenocli.perception.ground import ground_and_terrain

    cloud = read_cloud(map_path)
    c = 0.5 * (roi[0][:2] + roi[1][:2])
    pad = 2.5 + 0.5 * float(np.max(roi[1][:2] - roi[0][:2]))
    near = np.all(np.abs(cloud.xyz[:, :2] - c) <= pad, axis=1)
    if near.sum() < 50:
        raise InputError("the map has too few points around the plant to find the ground", map_path)
    local = cloud.xyz[near] - np.array([*c, 0.0])
    params = DetectParams()
    _, terrain = ground_and_terrain(local, params.csf, res=params.terrain_resolution)
    return float(terrain.height(np.zeros((1, 2)))[0])


def mesh_nerf_folder(nerf: Any, out: Any, settings: MeshSettings | None = None, *, instances: Any = None,
                     plant: int | None = None, roi: tuple[float, ...] | None = None, map_path: Any = None,
                     ground_z: float | None = None, views: Any = None) -> MeshResult:
    """``pheno mesh``: load the NeRF, extract, write the mesh folder. The region, its ground and
    the plant's footprint come from ``instances``/``plant`` or ``roi`` (+ ``map_path``); the
    cameras from ``views`` (a transforms.json), else from what the NeRF's config records."""
    from phenocli.io.meshfolder import write_mesh_folder
    from phenocli.meshing.nerf_field import NerfRadianceField, cameras
    from phenocli.nerf.train import resolve_device

    settings = settings or MeshSettings()
    device, margin = settings.device, settings.margin
    ground_z = ground_z if ground_z is not None else settings.ground_z
    field = NerfRadianceField(nerf, device=str(resolve_device(device)))
    region, g, footprint = _region(instances, plant, roi, margin, ground_z)
    # with --instances the ground is the instance's (detect's whole-map terrain at the stem): better than a terrain
    # of the patch around the plant, whose cloth catches on pots (8 cm high in the sample greenhouse)
    if region is not None and roi is not None and map_path is not None and ground_z is None:
        g = _ground_from_map(map_path, region)
        region = (np.array([*region[0][:2], g + 0.01]), region[1])
    if region is None and not settings.separate_ground:
        log.warning("no --instances/--plant or --roi: meshing the NeRF's whole box, which may hold ground")
    s = replace(settings, roi=None if region is None else (tuple(region[0]), tuple(region[1])), ground_z=g,
                footprint=None if footprint is None else tuple(map(tuple, footprint)),
                separate_ground=settings.separate_ground and region is None)
    res = extract_mesh(field, s, cameras(nerf, views))
    res.artefact.traits["plant"] = plant
    res.artefact.traits["nerf"] = str(nerf)
    write_mesh_folder(out, res.artefact)
    return res
