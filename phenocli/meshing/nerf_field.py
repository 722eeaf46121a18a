"""A trained NeRF folder as a :class:`~phenocli.meshing.field.RadianceField`, plus what the
folder knows of its cameras (for the surface threshold, closing unseen space, the visibility
clean-up and the texture's view directions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.meshing.carve import Camera

__all__ = ["NerfRadianceField", "cameras"]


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


def cameras(folder: str | Path) -> list[Camera]:
    """Poses and intrinsics of the views the NeRF in ``folder`` was trained on (empty when unknown)."""
    from phenocli.io.checkpoint import read_nerf_config
    from phenocli.io.transforms import read_transforms

    try:
        tpath = read_nerf_config(folder).get("transforms")
        if not tpath:
            return []
        t = read_transforms(tpath, require_images=False)
    except (InputError, OSError):
        return []
    out = []
    for f in t.frames:
        try:
            out.append(Camera(np.asarray(f.transform_matrix, np.float64), t.intrinsics_of(f)))
        except InputError:
            continue
    return out

