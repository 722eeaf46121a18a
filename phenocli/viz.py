"""Preview pictures (PNG) of maps and other artefacts, drawn with matplotlib off-screen."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from phenocli.io.atomic import atomic_path
from phenocli.io.pointcloud import Cloud

__all__ = ["figure", "render_cloud_top", "save"]


def figure(width_in: float = 10.0, height_in: float = 8.0) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(width_in, height_in), dpi=110)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return fig, ax


def save(fig: Any, path: str | Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def render_cloud_top(cloud: Cloud, path: str | Path, title: str = "", max_points: int = 400_000,
                     ax: Any = None) -> Any:
    """Top view coloured by height (z); points drawn lowest first so canopies stay on top."""
    own = ax is None
    if own:
        fig, ax = figure()
    xyz = cloud.xyz
    if len(xyz) > max_points:
        xyz = xyz[np.random.default_rng(0).choice(len(xyz), max_points, replace=False)]
    order = np.argsort(xyz[:, 2])
    xyz = xyz[order]
    lo, hi = np.percentile(xyz[:, 2], [1, 99.5]) if len(xyz) else (0.0, 1.0)
    sc = ax.scatter(xyz[:, 0], xyz[:, 1], c=xyz[:, 2], s=0.3, cmap="viridis", vmin=lo, vmax=hi,
                    linewidths=0, rasterized=True)
    ax.figure.colorbar(sc, ax=ax, label="z (m)", shrink=0.7)
    if title:
        ax.set_title(title)
    if own:
        save(fig, path)
    return ax
