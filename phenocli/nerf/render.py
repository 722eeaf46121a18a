"""Ray marching through the occupancy grid and volume rendering (the paper's equation (10)).

Rays are in the unit cube of the scene box: origins ``(R, 3)``, unit directions ``(R, 3)``; ``t`` is
in units of the cube's side. Samples sit at a constant step ``dt = sqrt(3) / n_steps`` from where
the ray enters the cube; those in empty cells of the occupancy grid are skipped, and with early
termination a density-only pass drops the samples behind the point where the transmittance falls
below ``early_stop``. Everything is batched over rays and samples: no Python loop over either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from phenocli.nerf.field import Background, NerfField
from phenocli.nerf.occupancy import OccupancyGrid

__all__ = ["RenderOptions", "RenderOut", "intersect_unit_cube", "render_rays"]


@dataclass
class RenderOptions:
    n_steps: int = 512
    """Marching steps across the cube's diagonal (the step is sqrt(3)/n_steps)."""
    early_stop: float = 1e-4
    """Drop samples once the transmittance is below this (0: off)."""
    near: float = 0.0
    """Start marching this far from the origin (units of the box side)."""
    occ_k: int = 0
    """Marching steps from the start of each ray whose density the occlusion term penalises."""

    @property
    def dt(self) -> float:
        return math.sqrt(3.0) / self.n_steps


@dataclass
class RenderOut:
    rgb: Tensor
    """(R, 3) colour."""
    acc: Tensor
    """(R,) opacity (sum of the weights)."""
    depth: Tensor
    """(R,) expected distance along the ray (units of the box side; 0 where nothing was hit)."""
    occ: Tensor
    """() FreeNeRF occlusion term: mean over rays of (1/K) Σ_{k<K} σ_k δ_k (0 when occ_k is 0)."""
    n_samples: int
    """Samples evaluated with the full model."""
    n_candidates: int
    """Samples inside the box before the occupancy grid and early termination."""
    n_after_grid: int
    """Samples left after the occupancy grid."""


def intersect_unit_cube(o: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
    """Entry and exit distances ``(R,)`` of rays with the cube ``[0, 1]^3`` (exit <= entry: miss)."""
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    a, b = (0.0 - o) * inv, (1.0 - o) * inv
    t0 = torch.minimum(a, b).amax(-1).clamp_min(0.0)
    t1 = torch.maximum(a, b).amin(-1)
    return t0, t1


def render_rays(field: NerfField, background: Background, grid: OccupancyGrid | None, o: Tensor, d: Tensor,
                opts: RenderOptions, jitter: Tensor | None = None, bg: Tensor | None = None) -> RenderOut:
    """Render ``R`` rays; ``jitter`` ``(R,)`` in [0, 1) offsets the samples (0.5 when None);
    ``bg`` ``(R, 3)`` is the background colour (the background model's when None).

    With ``grid=None`` every sample inside the box is evaluated (dense marching, the reference).
    """
    R, dev = o.shape[0], o.device
    dt = opts.dt
    t0, t1 = intersect_unit_cube(o, d)
    t0 = torch.maximum(t0, torch.full_like(t0, opts.near))
    span = (t1 - t0).clamp_min(0.0)
    S = max(1, math.ceil(float(span.max()) / dt)) if R else 1
    if jitter is None:
        jitter = torch.full((R,), 0.5, device=dev)
    steps = torch.arange(S, device=dev, dtype=o.dtype)
    t = t0[:, None] + (steps[None, :] + jitter[:, None]) * dt  # (R, S)
    inside = t < t1[:, None]
    ray, step = inside.nonzero(as_tuple=True)
    n_candidates = int(ray.numel())
    ts = t[ray, step]
    x = (o[ray] + ts[:, None] * d[ray]).clamp_(0.0, 1.0)
    if grid is not None:
        keep = grid.query(x)
        ray, step, ts, x = ray[keep], step[keep], ts[keep], x[keep]
    n_after_grid = int(ray.numel())
    inference = not torch.is_grad_enabled()
    sigma = rgb = None
    if opts.early_stop > 0 and ray.numel():
        with torch.no_grad():
            sig, geo = field.density(x)
            sd = torch.zeros(R, S, device=dev, dtype=sig.dtype)
            sd[ray, step] = sig * dt
            trans = torch.exp(-(torch.cumsum(sd, 1) - sd))  # transmittance before each sample
            keep = trans[ray, step] > opts.early_stop
        ray, step, ts, x = ray[keep], step[keep], ts[keep], x[keep]
        if inference:  # no gradients wanted: reuse the density pass, run only the colour MLP
            sigma, rgb = sig[keep], field.color(geo[keep], d[ray])
    if sigma is None or rgb is None:
        sigma, rgb = field(x, d[ray]) if ray.numel() else (x.new_zeros(0), x.new_zeros(0, 3))
    sd = torch.zeros(R, S, device=dev, dtype=sigma.dtype).index_put((ray, step), sigma * dt)
    trans = torch.exp(-(torch.cumsum(sd, 1) - sd))
    w = (trans * (1.0 - torch.exp(-sd)))[ray, step]  # equation (10): T_i (1 - exp(-σ_i δ_i))
    color = torch.zeros(R, 3, device=dev, dtype=rgb.dtype).index_add(0, ray, w[:, None] * rgb)
    acc = torch.zeros(R, device=dev, dtype=w.dtype).index_add(0, ray, w)
    depth = torch.zeros(R, device=dev, dtype=w.dtype).index_add(0, ray, w * ts)
    color = color + (1.0 - acc)[:, None] * (background(d) if bg is None else bg)
    if opts.occ_k > 0 and R:
        first = step < opts.occ_k  # m_k: the first K marching steps of each ray
        occ = (sigma[first] * dt).sum() / (opts.occ_k * R)
    else:
        occ = sigma.new_zeros(())
    return RenderOut(color, acc, depth, occ, int(ray.numel()), n_candidates, n_after_grid)
