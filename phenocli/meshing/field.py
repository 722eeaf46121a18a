"""What meshing needs from a radiance field, and an analytic one for tests and benchmarks."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import numpy.typing as npt

__all__ = ["AnalyticField", "RadianceField"]

F32 = npt.NDArray[np.float32]


class RadianceField(Protocol):
    """Density and colour at world points (the map frame), batched.

    ``bounds`` is (2, 3): the lower and upper corner of the region the field models.
    """

    bounds: npt.NDArray[np.float64]

    def density(self, xyz: npt.NDArray[np.float64]) -> F32:
        """(n,) σ ≥ 0 at (n, 3) points."""
        ...

    def color(self, xyz: npt.NDArray[np.float64], view_dirs: npt.NDArray[np.float64]) -> F32:
        """(n, 3) RGB in [0, 1] seen from unit directions ``view_dirs`` (pointing from the camera)."""
        ...


class AnalyticField:
    """Union of ellipsoids with smooth density falloff and position-dependent colour.

    The surface at density ``level`` is known exactly, so extraction can be checked.
    """

    def __init__(self, centers: npt.ArrayLike, radii: npt.ArrayLike, colors: npt.ArrayLike,
                 sigma_max: float = 100.0, sharpness: float = 40.0) -> None:
        self.centers = np.asarray(centers, float).reshape(-1, 3)
        self.radii = np.asarray(radii, float).reshape(-1, 3)
        self.colors = np.asarray(colors, float).reshape(-1, 3)
        self.sigma_max, self.sharpness = sigma_max, sharpness
        lo = (self.centers - self.radii).min(axis=0)
        hi = (self.centers + self.radii).max(axis=0)
        pad = 0.1 * (hi - lo).max()
        self.bounds = np.array([lo - pad, hi + pad])

    def _sdf(self, xyz: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.intp]]:
        q = (xyz[:, None, :] - self.centers[None]) / self.radii[None]
        r = np.linalg.norm(q, axis=2)
        # approximate signed distance of each ellipsoid, in metres
        d = (r - 1.0) * self.radii.min(axis=1)[None]
        k = np.argmin(d, axis=1)
        return d[np.arange(len(xyz)), k], k

    def density(self, xyz: npt.NDArray[np.float64]) -> F32:
        d, _ = self._sdf(np.asarray(xyz, float))
        return (self.sigma_max / (1 + np.exp(np.clip(self.sharpness * d / 0.05, -50, 50)))).astype(np.float32)

    def color(self, xyz: npt.NDArray[np.float64], view_dirs: npt.NDArray[np.float64]) -> F32:
        p = np.asarray(xyz, float)
        _, k = self._sdf(p)
        stripes = 0.15 * np.sin(10 * p[:, 2:3])
        return np.clip(self.colors[k] + stripes, 0, 1).astype(np.float32)
