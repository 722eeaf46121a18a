"""Ground truth of a synthetic farm (``truth/truth.json`` and the meshes beside it).

Plants are stored as instances (the same fields as ``instances.json``) plus their row, slot,
box centre and mesh file, so ``pheno eval`` compares like with like.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from phenocli.errors import InputError
from phenocli.io.artefact import check_schema, load_json, require, schema_tag
from phenocli.io.atomic import write_json
from phenocli.io.instances import Instance, InstanceSet

__all__ = ["SCHEMA", "Truth", "load_scene_meshes", "read_truth", "truth_json_path", "write_truth"]

KIND, VERSION = "truth", 1
SCHEMA = schema_tag(KIND, VERSION)


@dataclass
class Truth:
    scene: str
    seed: int
    plants: InstanceSet
    rows: list[dict[str, Any]]
    terrain: str
    meta: dict[str, Any] = field(default_factory=dict)
    root: Path = Path()

    def plant_rows(self) -> dict[int, int]:
        return {i.id: int(i.extra["row"]) for i in self.plants.instances}

    def mesh_path(self, plant_id: int) -> Path:
        return self.root / str(self.plants.by_id()[plant_id].extra["mesh"])

    def part_paths(self) -> list[Path]:
        """Every mesh of the scene: terrain, plants and the rest (posts, grass)."""
        files = [self.root / self.terrain]
        files += [self.root / str(i.extra["mesh"]) for i in self.plants.instances]
        files += [self.root / f for f in self.meta.get("other_meshes", [])]
        return files


def truth_json_path(path: str | Path) -> Path:
    """Accept the truth folder, the synth output folder or the JSON file itself."""
    p = Path(path)
    for cand in (p, p / "truth.json", p / "truth" / "truth.json"):
        if cand.is_file():
            return cand
    raise InputError("no truth.json here (expected a synth output, its truth/ folder or the file)", p)


def read_truth(path: str | Path) -> Truth:
    p = truth_json_path(path)
    data = load_json(p)
    check_schema(data, KIND, (VERSION,), p)
    plants = []
    for k, item in enumerate(require(data, "plants", list, p)):
        where = f"plants[{k}]"
        known = {"id", "center", "size", "yaw", "height"}
        plants.append(Instance(
            id=require(item, "id", int, p, where),
            center=tuple(float(x) for x in require(item, "center", list, p, where)),  # type: ignore[arg-type]
            size=tuple(float(x) for x in require(item, "size", list, p, where)),  # type: ignore[arg-type]
            yaw=require(item, "yaw", float, p, where),
            height=require(item, "height", float, p, where),
            extra={kk: v for kk, v in item.items() if kk not in known},
        ))
    meta = {k: v for k, v in data.items() if k not in ("schema", "scene", "seed", "plants", "rows", "terrain")}
    return Truth(
        scene=require(data, "scene", str, p), seed=require(data, "seed", int, p),
        plants=InstanceSet(plants, str(data.get("frame", "map"))),
        rows=require(data, "rows", list, p), terrain=require(data, "terrain", str, p),
        meta=meta, root=p.parent)


def write_truth(path: str | Path, truth: Truth) -> None:
    data: dict[str, Any] = {"schema": SCHEMA, "scene": truth.scene, "seed": truth.seed,
                            "frame": truth.plants.frame}
    data.update(truth.meta)
    data["terrain"] = truth.terrain
    data["rows"] = truth.rows
    data["plants"] = [{k: v for k, v in i.to_json().items() if k != "score"} for i in truth.plants.instances]
    write_json(path, data)


def load_scene_meshes(truth: Truth) -> tuple[np.ndarray, np.ndarray]:
    """All truth meshes merged: (vertices (n, 3) float64, faces (m, 3) int64), map frame."""
    import trimesh

    verts, faces, off = [], [], 0
    for f in truth.part_paths():
        m = trimesh.load(f, force="mesh", process=False)
        verts.append(np.asarray(m.vertices))
        faces.append(np.asarray(m.faces) + off)
        off += len(m.vertices)
    return np.vstack(verts), np.vstack(faces)
