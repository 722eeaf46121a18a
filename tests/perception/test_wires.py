"""Wires hanging over the plants (``phenocli.perception.wires``): found whatever their direction
and the map's offset, and nothing of a canopy taken for one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from phenocli.perception.detect import DetectParams, detect
from phenocli.perception.wires import hanging_wires

OFFSET = np.array([512_345.0, 5_412_678.0, 311.0])  # UTM-sized


def _row(rng: np.random.Generator, yaw: float, wire_z: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Ground, five plants (a 0.8 m crown of leaves on a stem, 1.3 m tall) 1.5 m apart along
    ``yaw`` and, at ``wire_z``, a wire over them with a little sag; (points, is_wire)."""
    d = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    parts = []
    g = rng.uniform(-4, 4, (40_000, 2))
    parts.append(np.column_stack([g, 0.01 * rng.standard_normal(len(g))]))
    for k in range(-2, 3):
        c = k * 1.5 * d
        dirs = rng.standard_normal((3000, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        crown = c + np.array([0, 0, 0.9]) + dirs * np.array([0.4, 0.4, 0.4]) * rng.uniform(0.7, 1.0, (3000, 1))
        stem = c + np.column_stack([0.01 * rng.standard_normal((400, 2)), rng.uniform(0, 0.6, 400)])
        parts += [crown, stem]
    wire_pts = None
    if wire_z is not None:
        t = rng.uniform(-3.5, 3.5, 4000)
        wire_pts = t[:, None] * d + np.column_stack([np.zeros((4000, 2)), wire_z - 0.05 * (1 - (t / 3.5) ** 2)])
        wire_pts += 0.005 * rng.standard_normal(wire_pts.shape)
        parts.append(wire_pts)
    xyz = np.concatenate(parts)
    is_wire = np.zeros(len(xyz), bool)
    if wire_pts is not None:
        is_wire[-len(wire_pts):] = True
    return xyz, is_wire


@pytest.mark.parametrize("yaw", [0.0, 0.41, 2.2])
def test_a_wire_over_a_row_at_any_angle_is_found(yaw: float) -> None:
    rng = np.random.default_rng(3)
    xyz, is_wire = _row(rng, yaw, 1.75)
    st: dict[str, int] = {}
    found = hanging_wires(xyz + OFFSET, xyz[:, 2] - 0.0, 0.05, st)
    assert st["wires"] >= 1
    assert not (found & ~is_wire).any()  # nothing of the plants
    assert found[is_wire].mean() > 0.8


def test_no_wire_in_canopies_or_a_sparse_canopy() -> None:
    rng = np.random.default_rng(4)
    xyz, _ = _row(rng, 0.3, None)
    assert not hanging_wires(xyz + OFFSET, xyz[:, 2], 0.05).any()
    # an airborne-like canopy: a few returns per m² over crowns of random heights
    xy = rng.uniform(0, 40, (8000, 2))
    tops = rng.uniform(0, 40, (60, 2))
    near = np.linalg.norm(xy[:, None] - tops[None], axis=2).min(axis=1)
    z = np.clip(15 - 2.5 * near, 0, None) + 0.3 * rng.standard_normal(len(xy))
    cloud = np.column_stack([xy, np.abs(z)])
    assert not hanging_wires(cloud + OFFSET, cloud[:, 2], 0.5).any()


def test_detect_leaves_the_wire_out_of_the_plants() -> None:
    rng = np.random.default_rng(5)
    xyz, _ = _row(rng, 0.6, 1.75)
    inst = detect(xyz + OFFSET, DetectParams()).instances.instances
    assert len(inst) == 5
    assert max(i.height for i in inst) < 1.4  # 1.3 m plants under a wire at 1.75 m
    kept = detect(xyz + OFFSET, DetectParams(wires=False)).instances.instances
    assert max(i.height for i in kept) > 1.6  # what the wire did


def _fence(rng: np.random.Generator, yaw: float, off: float) -> np.ndarray:
    """A fence ``off`` m beside the row, along it: posts 1.1 m tall every 2.5 m and two wires
    (0.45 and 1.05 m) between them with a little sag, over bare ground."""
    d = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    n = np.array([-d[1], d[0], 0.0])
    parts = []
    for x in np.arange(-3.75, 3.76, 2.5):
        post = np.column_stack([0.03 * rng.standard_normal((300, 2)), rng.uniform(0, 1.1, 300)])
        parts.append(x * d + off * n + post)
    for z in (0.45, 1.05):
        t = rng.uniform(-3.75, 3.75, 1500)
        sag = 0.04 * (1 - ((t + 3.75) % 2.5 / 1.25 - 1) ** 2)
        parts.append(t[:, None] * d + off * n + np.column_stack([np.zeros((1500, 2)), z - sag])
                     + 0.01 * rng.standard_normal((1500, 3)))
    return np.concatenate(parts)


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_a_fence_beside_the_row_keeps_its_wires_and_is_no_plant(yaw: float) -> None:
    """A fence's wires hang over the ground only: they stay, and the fence stands apart whole (far
    longer than tall); its posts with stubs of wire left beside them would pass for thin plants."""
    rng = np.random.default_rng(6)
    xyz, _ = _row(rng, yaw, None)
    fence = _fence(rng, yaw, 1.5)
    st: dict[str, int] = {}
    assert not hanging_wires(fence + OFFSET, fence[:, 2], 0.05, st).any() and st["wires"] == 0
    inst = detect(np.concatenate([xyz, fence]) + OFFSET, DetectParams()).instances.instances
    assert len(inst) == 5
    centres = np.array([i.center[:2] for i in inst]) - OFFSET[:2]
    d = np.array([math.cos(yaw), math.sin(yaw)])
    assert np.abs(centres @ np.array([-d[1], d[0]])).max() < 0.1  # all on the row, none on the fence

