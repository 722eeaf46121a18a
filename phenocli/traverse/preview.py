"""Preview of the traversability layers: Υ, θ, slope, step, the wheel surface, ground cover,
known cells, obstacles."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from phenocli.io.grid import TraverseGrid

__all__ = ["render_traverse"]


def render_traverse(grid: TraverseGrid, path: str | Path, polygons: list[Any] | None = None,
                    title: str = "", overlay: list[tuple[Any, str]] | None = None) -> None:
    """Eight panels (six for grids without the surface layers); ``overlay`` adds (shapely
    polygon, colour) outlines (e.g. a truth ditch)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from phenocli.viz import save

    ny, nx = grid.shape
    x0, y0 = grid.origin
    ext = (x0, x0 + nx * grid.resolution, y0, y0 + ny * grid.resolution)
    unk = np.where(grid.known, np.nan, 1.0)
    thr = grid.obstacle_threshold
    panels: list[tuple[str, Any, str, float, float]] = [
        ("Υ cost (grey: unknown)", np.where(grid.known, grid.cost, np.nan), "magma", 0.0, max(thr * 1.5, 1e-3)),
        ("θ collision", np.where(grid.known, grid.collision, np.nan), "Reds", 0.0, 1.0),
        ("slope (deg)", np.where(grid.known, np.degrees(grid.slope), np.nan), "viridis", 0.0, grid.s_crit_deg),
        ("step (m)", np.where(grid.known, grid.step, np.nan), "cividis", 0.0,
         float(grid.params.get("step_crit", 0.15))),
    ]
    if grid.surface is not None and np.isfinite(grid.surface).any():
        zs = grid.surface[np.isfinite(grid.surface)]
        lo, hi = (float(v) for v in np.percentile(zs, [1, 99]))
        panels.append(("wheel surface height (m)", grid.surface, "terrain", lo, max(hi, lo + 1e-3)))
    if grid.vegetation is not None:
        veg_top = float(grid.params.get("max_vegetation_height", 0.3))
        panels.append(("ground cover above the surface (m)", np.where(grid.known, grid.vegetation, np.nan),
                       "Greens", 0.0, veg_top))
    panels += [
        ("known (white) / unknown (black)", grid.known.astype(float), "gray", 0.0, 1.0),
        (f"obstacles (Υ ≥ {thr:g} or unknown)", grid.obstacles().astype(float), "Greys", 0.0, 1.0),
    ]
    cols = (len(panels) + 1) // 2
    fig, axes = plt.subplots(2, cols, figsize=(5.4 * cols, 10), dpi=100)
    for ax in axes.ravel()[len(panels):]:
        ax.set_axis_off()
    for ax, (name, img, cmap, vmin, vmax) in zip(axes.ravel(), panels, strict=False):
        im = ax.imshow(img, origin="lower", extent=ext, cmap=cmap, vmin=vmin, vmax=vmax,
                       interpolation="nearest")
        if cmap not in ("gray", "Greys"):
            ax.imshow(unk, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=2.5, alpha=0.6,
                      interpolation="nearest")
            fig.colorbar(im, ax=ax, shrink=0.7)
        ax.set_title(name)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    if polygons:
        ax = axes.ravel()[len(panels) - 1]
        for g in polygons:
            for ring in [g.exterior, *g.interiors]:
                xs, ys = ring.xy
                ax.plot(xs, ys, color="tab:blue", lw=0.6)
    for geom, colour in overlay or []:
        for ax in axes.ravel()[:len(panels)]:
            xs, ys = geom.exterior.xy
            ax.plot(xs, ys, color=colour, lw=1.0, ls="--")
    if title:
        fig.suptitle(title)
    save(fig, path)
