"""The mesh folder of a plant: ``mesh.obj`` + ``mesh.mtl`` + ``texture.png``, ``mesh.glb``,
``mesh.ply`` (vertex colours) and ``traits.json`` (schema ``phenocli.traits/1``).

OBJ and PLY keep map-frame coordinates in double precision. The GLB follows glTF: y up, and
float32 vertices relative to the plant's origin, with the origin as the node's translation, so
UTM-sized coordinates keep their millimetres.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, schema_tag
from phenocli.io.atomic import atomic_dir

__all__ = ["TRAITS_SCHEMA", "Z_UP_TO_Y_UP", "MeshArtefact", "plant_folders", "read_mesh", "read_traits",
           "write_mesh_folder"]

TRAITS_SCHEMA = schema_tag("traits", 1)
# glTF is y-up: (x, y, z)_map -> (x, z, -y)
Z_UP_TO_Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


@dataclass
class MeshArtefact:
    vertices: npt.NDArray[np.float64]  # (n, 3) map frame
    faces: npt.NDArray[np.int64]
    uv: npt.NDArray[np.float64]  # (n, 2) per vertex
    texture: npt.NDArray[np.uint8]  # (h, w, 3)
    vertex_colors: npt.NDArray[np.uint8] | None = None
    traits: dict[str, Any] = field(default_factory=dict)
    origin: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))


def _textured(m: MeshArtefact, vertices: npt.NDArray[np.float64]) -> Any:
    import trimesh
    from PIL import Image

    img = Image.fromarray(m.texture)
    mat = trimesh.visual.material.SimpleMaterial(image=img, diffuse=[255, 255, 255, 255])
    visual = trimesh.visual.TextureVisuals(uv=m.uv, image=img, material=mat)
    return trimesh.Trimesh(vertices, m.faces, visual=visual, process=False)


def write_mesh_folder(out: str | Path, m: MeshArtefact, extra_files: dict[str, bytes] | None = None) -> None:
    """Write the folder atomically: all files appear together or not at all."""
    import trimesh

    from phenocli.io.atomic import write_json

    with atomic_dir(out) as tmp:
        obj, files = trimesh.exchange.obj.export_obj(_textured(m, m.vertices), include_texture=True,
                                                     return_texture=True, mtl_name="mesh.mtl",
                                                     digits=6)
        (png_name,) = [k for k in files if k.endswith(".png")]
        (tmp / "mesh.obj").write_text(obj)
        (tmp / "mesh.mtl").write_text(files["mesh.mtl"].decode().replace(png_name, "texture.png"))
        (tmp / "texture.png").write_bytes(files[png_name])
        local = _textured(m, m.vertices - m.origin)
        scene = trimesh.Scene()
        T = Z_UP_TO_Y_UP.copy()
        T[:3, 3] = (Z_UP_TO_Y_UP[:3, :3] @ m.origin)
        scene.add_geometry(local, node_name="plant", geom_name="plant", transform=T)
        (tmp / "mesh.glb").write_bytes(scene.export(file_type="glb"))
        if m.vertex_colors is not None:
            ply = trimesh.Trimesh(m.vertices, m.faces, vertex_colors=m.vertex_colors, process=False)
            (tmp / "mesh.ply").write_bytes(trimesh.exchange.ply.export_ply(ply, encoding="binary"))
        for name, data in (extra_files or {}).items():
            (tmp / name).write_bytes(data)
        write_json(tmp / "traits.json", {"schema": TRAITS_SCHEMA, "origin": m.origin.tolist(), **m.traits})


def read_traits(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if p.is_dir():
        p = p / "traits.json"
    data = load_json(p)
    check_schema(data, "traits", (1,), p)
    if "height_m" not in data:
        raise InputError("traits.json has no height_m", p)
    return dict(data)


def read_mesh(path: str | Path) -> Any:
    """The plant's mesh (a ``trimesh.Trimesh``, map frame) from its folder or its ``mesh.obj``."""
    import trimesh

    p = Path(path)
    obj = p / "mesh.obj" if p.is_dir() else p
    if not obj.is_file():
        raise InputError("no mesh.obj in the mesh folder" if p.is_dir() else "no such mesh", p)
    try:
        return trimesh.load(obj, force="mesh", process=False)
    except (ValueError, IndexError, KeyError) as exc:
        raise InputError(f"not a readable OBJ mesh: {exc}", obj) from exc


def plant_folders(root: str | Path | None) -> dict[int, Path]:
    """The ``plant_<id>/`` folders under ``root`` (mesh or NeRF folders) by plant id; {} for None."""
    if root is None:
        return {}
    r = Path(root)
    if not r.is_dir():
        raise InputError("no such folder", r)
    out: dict[int, Path] = {}
    for d in sorted(r.iterdir()):
        m = re.fullmatch(r"plant_(\d+)", d.name)
        if m and d.is_dir():
            out[int(m.group(1))] = d
    return out
