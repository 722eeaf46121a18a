"""A trained NeRF folder as a :class:`~phenocli.meshing.field.RadianceField`, plus what the
folder knows of its cameras (for the surface threshold, closing unseen space, the visibility
clean-up and the texture's view directions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.log import get_logger
from phenocli.meshing.carve import Camera
from phenocli.meshing.extract import SURFACE_SIGMA

__all__ = ["NerfRadianceField", "cameras", "trained_views"]

log = get_logger(__name__)


class NerfRadianceField:
    """Density and colour of the NeRF in ``folder``; points are world (map-frame) metres."""

    def __init__(self, folder: str | Path, device: str = "cpu", chunk: int = 1 << 17) -> None:
        from phenocli.nerf.model import load_nerf

        self.folder = Path(folder)
        self.model: Any = load_nerf(self.folder, device=device)
        lo, hi = self.model.bound
        self.bounds = np.array([lo, hi], dtype=np.float64)
        self.chunk = chunk

    def density(self, xyz: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        return np.asarray(self.model.density(xyz, chunk=self.chunk), dtype=np.float32)

    def color(self, xyz: npt.NDArray[np.float64], view_dirs: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
        return np.asarray(self.model.color(xyz, view_dirs, chunk=self.chunk), dtype=np.float32)


def trained_views(folder: str | Path) -> tuple[str | None, Path | None]:
    """The ``transforms.json`` the NeRF in ``folder`` was trained on: the path its config.json
    records, and where it is found (None: nowhere). Looked for as recorded (absolute, or
    relative to the working directory), from the folder (``transforms_from_nerf``), and, for a
    relative path of an older config, from the folder's parents (the directory training ran in)."""
    from phenocli.io.checkpoint import read_nerf_config

    cfg = read_nerf_config(folder)
    tpath = cfg.get("transforms")
    if not tpath:
        return None, None
    root = Path(folder).resolve()
    tried = [Path(tpath)]
    if cfg.get("transforms_from_nerf"):
        tried.append(root / str(cfg["transforms_from_nerf"]))
    if not Path(tpath).is_absolute():
        tried += [parent / tpath for parent in root.parents]
    return str(tpath), next((p for p in tried if p.is_file()), None)


def cameras(folder: str | Path, views: str | Path | None = None) -> list[Camera]:
    """Poses and intrinsics of the views the NeRF in ``folder`` was trained on: ``views`` (a
    transforms.json; an error when it cannot be read), else :func:`trained_views`. Without them
    the mesh loses what the cameras tell it, so a warning says so when they are not found."""
    from phenocli.io.transforms import read_transforms

    if views is not None:
        t = read_transforms(views, require_images=False)
    else:
        recorded, found = trained_views(folder)
        if found is None:
            log.warning(f"the views {folder} was trained on ({recorded or 'not recorded'}) are not found: "
                        f"meshing without cameras (the surface at σ {SURFACE_SIGMA:g}, nothing dropped as "
                        "unseen, the plant not told from the ground by where they look); give them with --views")
            return []
        try:
            t = read_transforms(found, require_images=False)
        except (InputError, OSError) as e:
            log.warning(f"the views of {folder} cannot be read ({e}): meshing without cameras; give them with --views")
            return []
    out = []
    for f in t.frames:
        try:
            out.append(Camera(np.asarray(f.transform_matrix, np.float64), t.intrinsics_of(f)))
        except InputError:
            continue
    return out
