"""The hierarchy map of section III-D.

Structure level: the point-cloud map, the terrain as a mesh (CSF ground gridded), the instances.
Instance level: each plant's NeRF folder, mesh folder and traits. Written as ``scene.json``, a
``traits.csv`` of all plants, ``farm.glb`` (terrain plus the plant meshes at their positions)
and a USD stage ``farm.usda`` in which every plant is a reference to its own layer.

Everything is expressed relative to a scene origin (the map's lower corner, recorded in the
manifest), so float32 mesh formats keep millimetres for UTM-sized coordinates.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.io.atomic import atomic_dir, write_json
from phenocli.io.instances import InstanceSet
from phenocli.io.meshfolder import Z_UP_TO_Y_UP, read_mesh, read_traits
from phenocli.io.pointcloud import Cloud
from phenocli.log import get_logger

__all__ = ["SCENE_SCHEMA", "SceneInputs", "build_scene_folder", "terrain_mesh"]

log = get_logger(__name__)
SCENE_SCHEMA = "phenocli.scene/1"
TRAIT_COLUMNS = ["height_m", "crown_diameter_m", "crown_diameter_perpendicular_m", "crown_area_m2",
                 "hull_volume_m3", "volume_m3", "surface_area_m2"]


@dataclass
class SceneInputs:
    map_path: Path
    cloud: Cloud
    instances: InstanceSet
    instances_path: Path
    mesh_dirs: dict[int, Path] = field(default_factory=dict)
    nerf_dirs: dict[int, Path] = field(default_factory=dict)
    terrain_resolution: float = 0.25


def terrain_mesh(cloud: Cloud, origin: npt.NDArray[np.float64], res: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (relative to ``origin``) and faces of the terrain gridded from CSF ground."""
    from phenocli.perception.ground import ground_and_terrain

    local = cloud.xyz - origin
    _, terrain = ground_and_terrain(local, res=res)
    ny, nx = terrain.z.shape
    xs = terrain.x0 + (np.arange(nx) + 0.5) * terrain.res
    ys = terrain.y0 + (np.arange(ny) + 0.5) * terrain.res
    X, Y = np.meshgrid(xs, ys)
    v = np.column_stack([X.ravel(), Y.ravel(), terrain.z.ravel()])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return v, f


def build_scene_folder(inp: SceneInputs, out: Path) -> dict[str, Any]:
    """Write the scene folder atomically; return the manifest."""
    import trimesh

    origin = np.floor(inp.cloud.xyz.min(axis=0))
    tv, tf = terrain_mesh(inp.cloud, origin, inp.terrain_resolution)
    plants: list[dict[str, Any]] = []
    meshes: dict[int, Any] = {}
    for inst in inp.instances.instances:
        entry: dict[str, Any] = {"id": inst.id, "center": list(inst.center), "size": list(inst.size),
                                 "yaw": inst.yaw, "height": inst.height}
        if inst.id in inp.nerf_dirs:
            entry["nerf"] = str(inp.nerf_dirs[inst.id])
        if inst.id in inp.mesh_dirs:
            md = inp.mesh_dirs[inst.id]
            entry["mesh"] = str(md / "mesh.obj")
            entry["traits"] = read_traits(md)
            meshes[inst.id] = read_mesh(md)
        plants.append(entry)
    manifest: dict[str, Any] = {
        "schema": SCENE_SCHEMA, "frame": inp.instances.frame, "origin": origin.tolist(),
        "structure": {"map": str(inp.map_path), "instances": str(inp.instances_path),
                      "terrain": "terrain.ply", "points": len(inp.cloud)},
        "instances": plants, "glb": "farm.glb", "usd": "farm.usda",
    }
    with atomic_dir(out) as tmp:
        terrain = trimesh.Trimesh(tv, tf, process=False)
        (tmp / "terrain.ply").write_bytes(trimesh.exchange.ply.export_ply(terrain, encoding="binary"))
        # farm.glb: y-up; plant meshes moved into the scene's local frame
        scene = trimesh.Scene()
        root = Z_UP_TO_Y_UP
        scene.add_geometry(terrain, node_name="terrain", geom_name="terrain", transform=root)
        for pid, m in meshes.items():
            local = m.copy()
            local.vertices = np.asarray(m.vertices) - origin
            scene.add_geometry(local, node_name=f"plant_{pid}", geom_name=f"plant_{pid}", transform=root)
        (tmp / "farm.glb").write_bytes(scene.export(file_type="glb"))
        _write_usd(tmp, terrain, meshes, inp.mesh_dirs, origin, plants)
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["id", "x", "y", "z_ground", "height_detected_m", *TRAIT_COLUMNS])
        for p in plants:
            t = p.get("traits", {})
            w.writerow([p["id"], *(f"{c:.4f}" for c in p["center"]), f"{p['height']:.4f}",
                        *("" if t.get(c) is None else f"{t[c]:.5f}" for c in TRAIT_COLUMNS)])
        (tmp / "traits.csv").write_text(buf.getvalue())
        write_json(tmp / "scene.json", manifest)
    return manifest


def _write_usd(tmp: Path, terrain: Any, meshes: dict[int, Any], mesh_dirs: dict[int, Path],
               origin: npt.NDArray[np.float64], plants: list[dict[str, Any]]) -> None:
    """farm.usda (Z up, metres) referencing plants/plant_<id>.usda, each with its mesh and texture."""
    import shutil

    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

    def add_mesh(stage: Any, path: str, v: np.ndarray, f: np.ndarray, uv: np.ndarray | None,
                 texture: str | None) -> None:
        mesh = UsdGeom.Mesh.Define(stage, path)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(f), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(f.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr("none")
        if uv is not None and texture is not None:
            st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                          UsdGeom.Tokens.vertex)
            st.Set(Vt.Vec2fArray.FromNumpy(uv.astype(np.float32)))
            mat = UsdShade.Material.Define(stage, path + "_material")
            shader = UsdShade.Shader.Define(stage, path + "_material/surface")
            shader.CreateIdAttr("UsdPreviewSurface")
            reader = UsdShade.Shader.Define(stage, path + "_material/st_reader")
            reader.CreateIdAttr("UsdPrimvarReader_float2")
            reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("st")
            tex = UsdShade.Shader.Define(stage, path + "_material/texture")
            tex.CreateIdAttr("UsdUVTexture")
            tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(texture)
            tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
            shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(tex.ConnectableAPI(), "rgb")
            mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)

    (tmp / "plants").mkdir(exist_ok=True)
    stage = Usd.Stage.CreateNew(str(tmp / "farm.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    stage.GetRootLayer().customLayerData = {"phenocli_origin": Gf.Vec3d(*origin.tolist())}
    add_mesh(stage, "/World/terrain", np.asarray(terrain.vertices), np.asarray(terrain.faces), None, None)
    for pid, m in meshes.items():
        v = np.asarray(m.vertices)
        p_origin = v.mean(axis=0)
        layer_path = tmp / "plants" / f"plant_{pid}.usda"
        pstage = Usd.Stage.CreateNew(str(layer_path))
        UsdGeom.SetStageUpAxis(pstage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(pstage, 1.0)
        root = UsdGeom.Xform.Define(pstage, "/plant")
        pstage.SetDefaultPrim(root.GetPrim())
        uv = getattr(m.visual, "uv", None)
        tex_name = None
        src_tex = mesh_dirs[pid] / "texture.png"
        if uv is not None and src_tex.is_file():
            tex_name = f"plant_{pid}_texture.png"
            shutil.copy(src_tex, tmp / "plants" / tex_name)
        add_mesh(pstage, "/plant/mesh", v - p_origin, np.asarray(m.faces), None if uv is None else np.asarray(uv),
                 f"./{tex_name}" if tex_name else None)
        pstage.GetRootLayer().Save()
        xf = UsdGeom.Xform.Define(stage, f"/World/plants/plant_{pid}")
        xf.GetPrim().GetReferences().AddReference(f"./plants/plant_{pid}.usda")
        xf.AddTranslateOp().Set(Gf.Vec3d(*(p_origin - origin).tolist()))
    stage.GetRootLayer().Save()
