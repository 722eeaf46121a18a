"""Ray marching through the occupancy grid and volume rendering (the paper's equation (10)).

Rays are in the unit cube of the scene box: origins ``(R, 3)``, unit directions ``(R, 3)``; ``t`` is
in units of the cube's side. Two ways to cover space:

- ``box``: only the cube is modelled. Samples sit at a constant step ``dt = sqrt(3) / n_steps``
  from where the ray enters it; whatever lies outside is the background model's (a colour per
  direction). Right for a plant on a plain or an alpha background.
- ``contract`` (mip-NeRF 360's scene contraction, with nerfacto's L-infinity norm): the cube is the
  inner half of the field's domain and everything beyond is squeezed into the outer shell, so that
  neighbouring plants, posts and the ground around a plant are modelled with parallax rather than
  smeared into the background (a learned background per direction cannot show an object that
  moves against the sky from view to view; a NeRF that must explain one puts haze in the box).
  Samples step by ``dt`` from the camera to where the ray leaves the cube (or passes closest to its
  centre), then ``far_steps`` more, evenly spaced in disparity out to ``far`` times that distance.

Samples in empty cells of the occupancy grid (over the field's domain) are skipped, and with early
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

__all__ = ["SPACES", "RenderOptions", "RenderOut", "cell_scale", "contract", "distortion_loss", "intersect_unit_cube",
           "render_rays", "to_field"]

SPACES = ("box", "contract")
MARCH_ROUND = 8
"""Samples per ray per round of early-terminated marching: rays end after about 20 samples that
the grid keeps, so a few rounds; smaller rounds evaluate fewer samples behind the end but cost a
pass each."""
SAMPLE_CHUNK = 2**14
"""Samples per field evaluation when rendering: the hash encoding's (8, n, levels) index and
weight arrays stay in cache (2^14: 540 k samples/CPU-s on one thread; 2^19 at once: 300 k)."""


@dataclass
class RenderOptions:
    n_steps: int = 512
    """Marching steps across the cube's diagonal (the step is sqrt(3)/n_steps)."""
    early_stop: float = 1e-4
    """When rendering without gradients, drop samples once the transmittance is below this (0: off)."""
    near: float = 0.0
    """Start marching this far from the origin (units of the box side)."""
    occ_k: int = 0
    """Marching steps from the start of each ray whose density the occlusion term penalises."""
    space: str = "box"
    """box (the cube only) or contract (the cube plus everything beyond, contracted)."""
    far_steps: int = 48
    """contract: samples beyond the cube, evenly spaced in disparity."""
    far: float = 32.0
    """contract: the last of them lies this many times farther than where they start."""
    shell_density: bool = False
    """contract: the field's σ beyond the cube is per unit of contracted length (world density
    σ / r², ``cell_scale``): the far shell starts transparent, so the background model shows
    what lies at infinity instead of a haze laid over the shell."""
    distortion: bool = False
    """Compute mip-NeRF 360's distortion loss (``RenderOut.dist``; training only)."""
    march_round: int = MARCH_ROUND
    """Rendering: samples per ray evaluated in each round of early-terminated marching."""
    sample_chunk: int = SAMPLE_CHUNK
    """Rendering: the field is evaluated on at most this many samples at a time."""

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
    dist: Tensor | None = None
    """() mip-NeRF 360's distortion loss, mean over rays (when ``RenderOptions.distortion``)."""


def contract(x: Tensor) -> Tensor:
    """Box-unit points ``(n, 3)`` (the cube is [0, 1]^3; any value) → the field's domain [0, 1]^3.

    With ``y = 2x - 1`` and ``r = |y|_inf``: ``y`` stays where ``r <= 1`` and becomes
    ``(2 - 1/r) y / r`` beyond, so all of space fits in ``[-2, 2]^3``, mapped to ``[0, 1]^3``.
    """
    y = 2.0 * x - 1.0
    r = y.abs().amax(-1, keepdim=True).clamp_min(1e-9)
    y = torch.where(r <= 1.0, y, (2.0 - 1.0 / r) * (y / r))
    return (y + 2.0) / 4.0


def to_field(x: Tensor, space: str) -> Tensor:
    """Box-unit points → the field's input: contracted, or clamped to the cube."""
    return contract(x) if space == "contract" else x.clamp(0.0, 1.0)


def cell_scale(u: Tensor, space: str) -> Tensor:
    """``(n,)`` factor by which a step in the field's domain at ``u`` is longer in box units than in
    the cube (1 inside; ``r^2`` in the contracted shell, at world radius ``r``), so that a density
    there can be judged by the opacity it gives over one step of the marching."""
    if space != "contract":
        return torch.ones(u.shape[0], device=u.device, dtype=u.dtype)
    rho = (4.0 * u - 2.0).abs().amax(-1)  # contracted radius in [0, 2]
    r = 1.0 / (2.0 - rho.clamp(1.0, 1.999))
    return r * r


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

    With ``grid=None`` every sample is evaluated (dense marching, the reference).
    """
    R, dev = o.shape[0], o.device
    if jitter is None:
        jitter = torch.full((R,), 0.5, device=dev)
    # Early termination needs the densities first. When rendering, rays are marched a few samples
    # at a time (_march): each round evaluates the density of the next samples of the rays still
    # seen, so nothing behind where a ray ends is evaluated, and colour only where it still sees.
    # When training (gradients wanted) every sample the grid keeps is marched: behind the grid's
    # culling early termination drops only about a tenth of them.
    inference = not torch.is_grad_enabled()
    marched = opts.early_stop > 0 and inference
    want_dist = opts.distortion and not inference
    t, delta, valid, s_mid, s_width = _sample_steps(o, d, opts, jitter, coords=want_dist)
    S = t.shape[1]
    n_candidates = int(valid.sum())
    if grid is not None:
        ray, step, x = _cull_samples(grid, o, d, t, valid, opts)
    else:
        ray, step = valid.nonzero(as_tuple=True)
        x = to_field(o[ray] + t[ray, step][:, None] * d[ray], opts.space)
    ts, ds = t[ray, step], delta[ray, step]
    if opts.shell_density and opts.space == "contract":
        ds = ds / cell_scale(x, opts.space)  # σ δ / r²: the opacity of a step of contracted length
    n_after_grid = int(ray.numel())
    if marched and ray.numel():
        sel, sigma, geo, before = _march(field, R, ray, ds, x, opts)
        ray, step, ts, ds = ray[sel], step[sel], ts[sel], ds[sel]
        c = opts.sample_chunk
        rgb = torch.cat([field.color(geo[i:i + c], d[ray[i:i + c]]) for i in range(0, len(ray), c)] or
                        [x.new_zeros(0, 3)])
        # the marching's optical depth before each sample is the transmittance's: no (R, S) pass
        w = torch.exp(-before) * (1.0 - torch.exp(-sigma * ds))  # equation (10)
    else:
        sigma, rgb = field(x, d[ray]) if ray.numel() else (x.new_zeros(0), x.new_zeros(0, 3))
        sd = torch.zeros(R, S, device=dev, dtype=sigma.dtype).index_put((ray, step), sigma * ds)
        trans = torch.exp(-(torch.cumsum(sd, 1) - sd))
        w = (trans * (1.0 - torch.exp(-sd)))[ray, step]  # equation (10): T_i (1 - exp(-σ_i δ_i))
    color = torch.zeros(R, 3, device=dev, dtype=rgb.dtype).index_add(0, ray, w[:, None] * rgb)
    acc = torch.zeros(R, device=dev, dtype=w.dtype).index_add(0, ray, w)
    depth = torch.zeros(R, device=dev, dtype=w.dtype).index_add(0, ray, w * ts)
    color = color + (1.0 - acc)[:, None] * (background(d) if bg is None else bg)
    if opts.occ_k > 0 and R:
        first = step < opts.occ_k  # m_k: the first K marching steps of each ray
        occ = (sigma[first] * ds[first]).sum() / (opts.occ_k * R)
    else:
        occ = sigma.new_zeros(())
    dist = None
    if want_dist and R:
        dist = distortion_loss(R, S, ray, step, w, s_mid[ray, step], s_width[ray, step])
    return RenderOut(color, acc, depth, occ, int(ray.numel()), n_candidates, n_after_grid, dist)


def _cull_samples(grid: OccupancyGrid, o: Tensor, d: Tensor, t: Tensor, valid: Tensor,
                  opts: RenderOptions) -> tuple[Tensor, Tensor, Tensor]:
    """The steps ``(ray, step)`` that are ``valid`` and in an occupied cell of ``grid``, sorted by
    ray then step, with their points in the field's domain ``(n, 3)``.

    The steps inside the cube are first looked at every ``stride``-th step in the grid dilated
    by one cell: the steps up to the next one lie within one cell of it, so a run of steps whose
    first lies outside every occupied cell's neighbourhood holds no step in an occupied cell,
    and only the others are looked up one by one (the same steps as looking up all of them;
    most of space is empty, so a few times fewer lookups). The far steps of contracted space,
    each longer than a cell, are looked up one by one."""
    R, S = t.shape
    n_near = S - (opts.far_steps if opts.space == "contract" and opts.far_steps >= 1 else 0)
    # a step in the field's domain is at most half a step in the box when contracted (the
    # contraction never stretches), a whole one otherwise
    field_step = opts.dt * (0.5 if opts.space == "contract" else 1.0)
    stride = 1 + math.floor((1.0 / grid.res) / field_step * (1.0 - 1e-6))
    need = valid
    if stride >= 2 and n_near > stride:
        need = valid.clone()
        tc = t[:, :n_near:stride]
        xc = to_field((o[:, None, :] + tc[..., None] * d[:, None, :]).reshape(-1, 3), opts.space)
        near = grid.query_dilated(xc).view(R, -1).repeat_interleave(stride, 1)[:, :n_near]
        need[:, :n_near] &= near
    ray, step = need.nonzero(as_tuple=True)
    x = to_field(o[ray] + t[ray, step][:, None] * d[ray], opts.space)
    keep = grid.query(x)
    return ray[keep], step[keep], x[keep]


def _march(field: NerfField, R: int, ray: Tensor, ds: Tensor, x: Tensor,
           opts: RenderOptions) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Early-terminated marching without gradients: the samples ``(ray, ds, x)`` (sorted by ray,
    then along it) are evaluated ``march_round`` per ray at a time, each round only on the rays
    whose transmittance is still above ``early_stop``. Returns the indices of the samples seen
    (transmittance before them above ``early_stop``), their σ, geometry features and the optical
    depth before each (Σ σδ of the samples before it on its ray): exactly the samples, and
    values, that evaluating every sample and dropping the rest would keep, since the
    transmittance only falls along a ray. The samples are put in round order once (a stable
    sort by rank // march_round), so each round is a slice: no pass over the pending ones."""
    n, dev = ray.numel(), ray.device
    counts = torch.bincount(ray, minlength=R)
    k = max(1, min(opts.march_round, int(counts.max()) if n else 1))
    rank = torch.arange(n, device=dev) - (torch.cumsum(counts, 0) - counts)[ray]  # index along its ray
    rnd = torch.div(rank, k, rounding_mode="floor")
    order = torch.argsort(rnd, stable=True)  # round by round, by ray within a round
    ends = torch.cumsum(torch.bincount(rnd), 0).tolist()
    depth = torch.zeros(R, device=dev, dtype=x.dtype)  # optical depth so far
    log_stop = -math.log(opts.early_stop)
    sel, sig_out, geo_out, before_out = [], [], [], []
    start = 0
    for j, end in enumerate(ends):
        now = order[start:end]
        start = end
        now = now[depth[ray[now]] < log_stop]
        if not now.numel():
            break  # a ray with samples in a later round has some in this one: all have ended
        sig, geo = _density(field, x[now], opts.sample_chunk)
        sd = sig * ds[now]
        r_now, c_now = ray[now], rank[now] - j * k
        m = torch.zeros(R, k, device=dev, dtype=sd.dtype).index_put((r_now, c_now), sd)
        before = depth[r_now] + (torch.cumsum(m, 1) - m)[r_now, c_now]
        keep = before < log_stop  # transmittance exp(-before) above early_stop
        sel.append(now[keep])
        sig_out.append(sig[keep])
        geo_out.append(geo[keep])
        before_out.append(before[keep])
        depth += m.sum(1)
    return torch.cat(sel), torch.cat(sig_out), torch.cat(geo_out), torch.cat(before_out)


def _density(field: NerfField, x: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
    """The field's σ and geometry features at ``x``, ``chunk`` samples at a time."""
    parts = [field.density(x[i:i + chunk]) for i in range(0, len(x), chunk)]
    return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])


def distortion_loss(R: int, S: int, ray: Tensor, step: Tensor, w: Tensor, m: Tensor, width: Tensor) -> Tensor:
    """mip-NeRF 360's L_dist, mean over ``R`` rays: Σ_ij w_i w_j |m_i - m_j| + (1/3) Σ_i w_i² width_i,
    with ``m`` and ``width`` the samples' midpoints and widths in a normalised ray coordinate
    (``s`` in [0, 1]). It pulls each ray's weight together: haze spread along a ray, and
    floaters in front of a surface, cost; a single surface does not. Samples are sorted by step
    along each ray, so the double sum is 2 Σ_i w_i (m_i W_<i - (wm)_<i) with exclusive prefix sums."""
    dev = w.device
    W = torch.zeros(R, S, device=dev, dtype=w.dtype).index_put((ray, step), w)
    WM = torch.zeros(R, S, device=dev, dtype=w.dtype).index_put((ray, step), w * m)
    cw = (torch.cumsum(W, 1) - W)[ray, step]
    cwm = (torch.cumsum(WM, 1) - WM)[ray, step]
    inter = 2.0 * (w * (m * cw - cwm)).sum()
    intra = (w * w * width).sum() / 3.0
    return (inter + intra) / R


def _sample_steps(o: Tensor, d: Tensor, opts: RenderOptions, jitter: Tensor,
                  coords: bool = True) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Sample distances ``t``, their step lengths, which are used, and a normalised coordinate
    ``s`` in [0, 1] with its step widths (for the distortion loss), each ``(R, S)``; without
    ``coords`` the last two are ``t`` itself (not computed: rendering does not need them).

    ``s`` runs linearly from where marching starts to ``t1`` (to 0.5 when space is contracted),
    then evenly in disparity to 1 (the far samples are evenly spaced in ``s``)."""
    dt = opts.dt
    t0, t1 = intersect_unit_cube(o, d)
    if opts.space == "contract":
        # uniform steps from the camera to where the ray leaves the cube (or passes closest to its
        # centre, for rays that miss it), then steps even in disparity out to `far` times that
        hit = t1 > t0
        closest = ((0.5 - o) * d).sum(-1)
        t0 = torch.full_like(t0, opts.near)
        t1 = torch.maximum(torch.where(hit, t1, closest), t0 + dt)
    else:
        t0 = torch.maximum(t0, torch.full_like(t0, opts.near))
    span = (t1 - t0).clamp_min(0.0)
    S = max(1, math.ceil(float(span.max()) / dt)) if o.shape[0] else 1
    steps = torch.arange(S, device=o.device, dtype=o.dtype)
    t = t0[:, None] + (steps[None, :] + jitter[:, None]) * dt  # (R, S)
    valid = t < t1[:, None]
    delta = torch.full_like(t, dt)
    far = opts.space == "contract" and opts.far_steps >= 1
    t_all, delta_all, valid_all = t, delta, valid
    if far:
        tf, dtf = _far_steps(t1, opts, jitter)
        t_all, delta_all = torch.cat([t, tf], 1), torch.cat([delta, dtf], 1)
        valid_all = torch.cat([valid, torch.ones_like(tf, dtype=torch.bool)], 1)
    if not coords:
        return t_all, delta_all, valid_all, t_all, t_all
    near_end = 0.5 if far else 1.0
    span1 = span.clamp_min(1e-9)[:, None]
    s_near = ((t - t0[:, None]) / span1).clamp(0.0, 1.0) * near_end
    w_near = (dt / span1).clamp(max=1.0).expand_as(t) * near_end
    if not far:
        return t_all, delta_all, valid_all, s_near, w_near
    s_far = 0.5 + 0.5 * _far_mid(opts, jitter)
    w_far = torch.full_like(s_far, 0.5 / opts.far_steps)
    return t_all, delta_all, valid_all, torch.cat([s_near, s_far], 1), torch.cat([w_near, w_far], 1)


def _far_mid(opts: RenderOptions, jitter: Tensor) -> Tensor:
    """``(R, far_steps)``: the far samples' ``s`` beyond the cube, even in [0, s_max), over s_max."""
    n = opts.far_steps
    return (torch.arange(n, device=jitter.device, dtype=jitter.dtype)[None, :] + jitter[:, None]) / n


def _far_steps(t1: Tensor, opts: RenderOptions, jitter: Tensor) -> tuple[Tensor, Tensor]:
    """Contracted space beyond ``t1``: the far samples' distances and step lengths ``(R, far_steps)``,
    evenly spaced in ``s`` in [0, s_max) with ``t = t1 / (1 - s)``; the last edge at ``far * t1``."""
    n = opts.far_steps
    s_max = 1.0 - 1.0 / max(opts.far, 1.0 + 1e-6)
    edges = torch.arange(n + 1, device=t1.device, dtype=t1.dtype) * (s_max / n)
    mid = (torch.arange(n, device=t1.device, dtype=t1.dtype)[None, :] + jitter[:, None]) * (s_max / n)
    te = t1[:, None] / (1.0 - edges[None, :])
    return t1[:, None] / (1.0 - mid), te[:, 1:] - te[:, :-1]
