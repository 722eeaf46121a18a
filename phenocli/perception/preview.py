"""Preview pictures of instances and of the graph map (matplotlib, off-screen)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from phenocli.io.instances import Instance, InstanceSet
from phenocli.io.pointcloud import Cloud
from phenocli.viz import figure, render_cloud_top, save

if TYPE_CHECKING:
    from phenocli.perception.detect import Detection

__all__ = ["box_corners", "render_detection", "render_instances"]


def box_corners(inst: Instance, margin: float = 0.0) -> np.ndarray:
    """(4, 2) corners of the box around its own box centre (the stem may be off-centre)."""
    c = inst.corners_xy(margin)
    bc = inst.extra.get("box_center")
    if bc is not None:
        c = c - np.asarray(inst.center[:2]) + np.asarray(bc, dtype=float)
    return c


def draw_instances(ax: Any, inst: InstanceSet, color: str = "red") -> None:
    for i in inst.instances:
        ring = np.vstack([box_corners(i), box_corners(i)[:1]])
        ax.plot(ring[:, 0], ring[:, 1], "-", color=color, lw=0.9)
        ax.plot(i.center[0], i.center[1], "+", color=color, ms=5)
        ax.annotate(str(i.id), (ring[:, 0].max(), ring[:, 1].max()), fontsize=6, color=color)


def render_instances(cloud: Cloud, inst: InstanceSet, path: str | Path, title: str = "") -> None:
    fig, ax = figure()
    render_cloud_top(cloud, path, title=title, ax=ax)
    draw_instances(ax, inst)
    save(fig, path)


def render_detection(det: Detection, path: str | Path, cloud: Cloud | None = None, title: str = "") -> None:
    """The picture of a detection: with a height raster (the canopy path) the canopy height
    model with each crown's outline, its tree top (+) and id; else the cloud's top view with
    the boxes (``render_instances``; ``cloud`` needed)."""
    if det.raster is None:
        if cloud is None:
            raise ValueError("render_detection needs the cloud when the detection has no raster")
        render_instances(cloud, det.instances, path, title)
        return
    from scipy import ndimage as ndi
    from skimage.measure import find_contours

    g, o = det.grid, det.origin
    fig, ax = figure()
    ext = (g.x0 + o[0], g.x0 + o[0] + g.nx * g.res, g.y0 + o[1], g.y0 + o[1] + g.ny * g.res)
    im = ax.imshow(det.raster, origin="lower", extent=ext, cmap="Greens", interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.7, label="canopy height (m)")
    for k, sl in enumerate(ndi.find_objects(det.labels)):  # one outline per crown
        if sl is None:
            continue
        mask = np.pad(det.labels[sl] == k + 1, 1).astype(float)
        for line in find_contours(mask, 0.5):
            iy, ix = line[:, 0] + sl[0].start - 1, line[:, 1] + sl[1].start - 1
            ax.plot(ext[0] + (ix + 0.5) * g.res, ext[2] + (iy + 0.5) * g.res, "-", color="red", lw=0.6)
    c = det.instances.centers()
    ax.plot(c[:, 0], c[:, 1], "+", color="blue", ms=6)
    if len(c) <= 400:
        for i in det.instances.instances:
            ax.annotate(str(i.id), (i.center[0], i.center[1]), fontsize=5, color="navy")
    ax.set_title(title or f"{len(c)} trees: canopy height, crowns, tree tops")
    save(fig, path)
