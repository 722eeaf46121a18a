"""``pheno mesh``: from a radiance field to a textured, cleaned mesh with its traits."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import RunError
from phenocli.io.meshfolder import MeshArtefact
from phenocli.log import get_logger
from phenocli.meshing.bake import bake_texture, vertex_normals
from phenocli.meshing.clean import decimate, keep_large_components, keep_visible
from phenocli.meshing.extract import auto_threshold, marching_cubes, sample_grid
from phenocli.meshing.field import RadianceField
from phenocli.meshing.traits import plant_traits
from phenocli.meshing.uv import UvMethod, unwrap

__all__ = ["MeshSettings", "extract_mesh"]

log = get_logger(__name__)


@dataclass
class MeshSettings:
    resolution: int = 256
    """Grid nodes along the longest side of the region."""
    threshold: float | None = None
    """σ of the surface; None chooses it from the density histogram."""
    roi: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """Region (lower, upper corner) in the map frame; default the field's bounds."""
    min_component: float = 0.02
    """Components with less area than this fraction of the largest are floaters."""
    visibility: bool = True
    """Drop faces that no training camera sees."""
    max_faces: int = 150_000
    uv: UvMethod = "xatlas"
    texture_size: int = 2048
    ground_z: float | None = None


@dataclass
class MeshResult:
    artefact: MeshArtefact
    threshold: float
    timings: dict[str, float] = field(default_factory=dict)


def extract_mesh(f: RadianceField, s: MeshSettings,
                 camera_centers: npt.NDArray[np.float64] | None = None) -> MeshResult:
    lo, hi = (np.asarray(s.roi[0], float), np.asarray(s.roi[1], float)) if s.roi else (f.bounds[0], f.bounds[1])
    grid = sample_grid(f, lo, hi, s.resolution)
    timings = dict(grid.timings)
    level = s.threshold if s.threshold is not None else auto_threshold(grid)
    v, faces = marching_cubes(grid, level)
    timings.update(grid.timings)
    t0 = time.perf_counter()
    n0 = len(faces)
    v, faces = keep_large_components(v, faces, s.min_component)
    if s.visibility and camera_centers is not None and len(camera_centers):
        v, faces = keep_visible(v, faces, camera_centers)
    if len(faces) == 0:
        raise RunError("every face was removed as a floater: nothing of the surface is seen by the cameras")
    v, faces = decimate(v, faces, s.max_faces)
    timings["clean_decimate"] = time.perf_counter() - t0
    log.info(f"marching cubes at σ={level:.3g}: {n0} faces -> {len(faces)} after clean-up")
    t0 = time.perf_counter()
    vn = vertex_normals(v, faces)
    vcol = f.color(v + 0.002 * vn, -vn)
    timings["vertex_colors"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    v2, f2, uv = unwrap(v, faces, s.uv, s.texture_size)
    timings["uv"] = time.perf_counter() - t0
    tex = bake_texture(f, v2, f2, uv, s.texture_size, timings=timings)
    # vertex colours follow the seam-split vertices of the UV mesh
    from scipy.spatial import cKDTree

    vcol2 = vcol[cKDTree(v).query(v2)[1]]
    traits: dict[str, Any] = plant_traits(v, faces, s.ground_z)
    traits["sigma_threshold"] = level
    origin = np.array([v[:, 0].mean(), v[:, 1].mean(), traits["ground_z"]])
    art = MeshArtefact(v2, f2, uv, tex, (np.clip(vcol2, 0, 1) * 255 + 0.5).astype(np.uint8), traits, origin)
    return MeshResult(art, level, timings)
