"""Preview pictures of instances and of the graph map (matplotlib, off-screen)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from phenocli.io.instances import Instance, InstanceSet
from phenocli.io.pointcloud import Cloud
from phenocli.viz import figure, render_cloud_top, save

__all__ = ["box_corners", "render_instances"]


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
