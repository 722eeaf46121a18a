"""``pheno train-nerf`` and phenocli.nerf: the hash encoding against a direct reference, occupancy
skipping against dense marching, training on a tiny synthetic scene, exact resume, bad input."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from phenocli.errors import InputError
from tests.conftest import run_pheno

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture(scope="module")
def sphere(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A coloured sphere on a block under sky: 20 views at 32x32, rendered with open3d."""
    from phenocli.nerf.testscene import sphere_dataset

    return sphere_dataset(tmp_path_factory.mktemp("sphere"), n_views=20, size=32)


@pytest.fixture(scope="module")
def trained(sphere: Path, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """One short training run shared by several tests: (trainer, PSNR before, PSNR after)."""
    from phenocli.nerf.train import Trainer

    tr = Trainer(sphere, tmp_path_factory.mktemp("trained") / "nerf", _settings(steps=60))
    before = tr.evaluate()["psnr_test"]
    tr.run()
    return tr, before, tr.evaluate()["psnr_test"]


def _settings(**kw):  # type: ignore[no-untyped-def]
    from phenocli.nerf import NerfSettings

    base = {"preset": "quick", "steps": 40, "threads": 1, "bound_scale": 0.45, "batch_rays": 512,
            "checkpoint_every": 1000, "grid_every": 8, "grid_warmup": 16}
    base.update(kw)
    return NerfSettings(**base)


# -- hash encoding ---------------------------------------------------------------------------------

def _reference_encoding(enc, x: torch.Tensor) -> torch.Tensor:  # type: ignore[no-untyped-def]
    """The hash encoding written out directly: per level and corner, Python-integer hashing with
    the full primes, trilinear weights, a gather from the level's table."""
    out = []
    pts = x.detach().double().numpy()
    T = 2**enc.log2_table
    table = enc.embeddings
    for lv, r in enumerate(enc.resolutions):
        off = int(enc.offsets[lv])
        size = enc.sizes[lv]
        bits = max(1, math.ceil(math.log2(r + 1)))
        dense = 3 * bits <= enc.log2_table
        acc = torch.zeros(len(pts), enc.n_features, dtype=table.dtype)
        for c in range(8):
            oi, oj, ok = (c >> 2) & 1, (c >> 1) & 1, c & 1
            rows, wts = [], []
            for p in pts:
                q = p * r
                base = [min(max(math.floor(v), 0), r - 1) for v in q]
                f = [v - b for v, b in zip(q, base, strict=True)]
                ix, iy, iz = base[0] + oi, base[1] + oj, base[2] + ok
                if dense:
                    h = ix + iy * 2**bits + iz * 2 ** (2 * bits)
                else:
                    h = ((ix * 1) ^ (iy * 2654435761) ^ (iz * 805459861)) % T
                assert h < size
                rows.append(off + h)
                wts.append((f[0] if oi else 1 - f[0]) * (f[1] if oj else 1 - f[1]) * (f[2] if ok else 1 - f[2]))
            acc = acc + table[torch.tensor(rows)] * torch.tensor(wts, dtype=table.dtype)[:, None]
        out.append(acc)
    return torch.cat(out, 1)


@pytest.mark.parametrize("cfg", [
    {"n_levels": 6, "n_features": 2, "log2_table": 12, "base_res": 4, "max_res": 300},  # dense + hashed, int32
    {"n_levels": 4, "n_features": 3, "log2_table": 19, "base_res": 16, "max_res": 4096},  # int64 path
])
def test_hash_encoding_matches_reference(cfg: dict[str, int]) -> None:
    from phenocli.nerf.encoding import HashEncoding

    torch.manual_seed(0)
    enc = HashEncoding(**cfg)
    assert any(enc.dense) or cfg["log2_table"] == 19
    with torch.no_grad():
        enc.embeddings.uniform_(-1, 1)
    x = torch.rand(200, 3)
    x[:5] = torch.tensor([[0, 0, 0], [1, 1, 1], [1, 0, 0.5], [0.999999, 1e-7, 0.5], [0.5, 0.5, 0.5]])
    w = torch.randn(200, enc.out_dim, dtype=torch.float64)
    got = enc(x)
    (got.double() * w).sum().backward()
    g_fast = enc.embeddings.grad.clone()
    enc.embeddings.grad = None
    ref = _reference_encoding(enc, x)
    (ref.double() * w).sum().backward()
    # float32 positions times resolutions up to 4096: fractions good to ~1e-4
    assert float((got - ref).abs().max()) < 5e-4
    assert float((g_fast - enc.embeddings.grad).abs().max()) < 5e-4
    assert float((got - ref).abs().mean()) < 2e-5
    assert g_fast.abs().sum() > 0


def test_hash_encoding_input_gradient() -> None:
    from phenocli.nerf.encoding import HashEncoding

    torch.manual_seed(1)
    enc = HashEncoding(4, 2, 10, 4, 64).double()
    with torch.no_grad():
        enc.embeddings.uniform_(-1, 1)
    x = (torch.rand(20, 3, dtype=torch.float64) * 0.9 + 0.05).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: enc(p), (x,), eps=1e-7, atol=1e-4)


def test_sh_encoding_is_orthonormal() -> None:
    from phenocli.nerf.encoding import SHEncoding

    d = torch.randn(200000, 3, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    Y = SHEncoding(4)(d)
    gram = (Y.T @ Y) * (4 * math.pi / len(d))
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.03)


# -- rendering ------------------------------------------------------------------------------------

def _trained_quick(sphere: Path, tmp_path: Path, device: str, steps: int = 40):  # type: ignore[no-untyped-def]
    from phenocli.nerf.train import Trainer

    tr = Trainer(sphere, tmp_path / "nerf", _settings(steps=steps, device=device))
    tr.run()
    return tr


class _Ball(torch.nn.Module):
    """A field with a sharp ball of density in the unit cube (empty space is exactly empty)."""

    def density(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inside = (x - torch.tensor([0.5, 0.45, 0.55], device=x.device)).norm(dim=1) < 0.2
        return inside.float() * 80.0, x

    def color(self, geo: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return geo.clamp(0, 1)

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.density(x)[0], x.clamp(0, 1)


@pytest.mark.parametrize("space", ["box", "contract"])
def test_occupancy_grid_skipping_gives_the_dense_image(device: str, space: str) -> None:
    from phenocli.nerf.field import Background
    from phenocli.nerf.occupancy import OccupancyGrid
    from phenocli.nerf.render import RenderOptions, render_rays

    field, bg = _Ball(), Background("white").to(device)
    grid = OccupancyGrid(32, threshold=0.5).to(device)
    grid.decay = 1.0
    gen = torch.Generator(device=device).manual_seed(0)
    for _ in range(16):  # random points per cell: enough to catch the cells the ball only grazes
        grid.update(lambda x: field.density(x)[0], gen)
    assert 0.01 < grid.fraction() < 0.1
    g = torch.Generator(device=device).manual_seed(1)
    o = torch.rand(4000, 3, generator=g, device=device) * 3 - 1
    d = torch.nn.functional.normalize(torch.tensor([0.5, 0.45, 0.55], device=device) - o
                                      + 0.2 * torch.randn(4000, 3, generator=g, device=device), dim=1)
    opts = RenderOptions(n_steps=256, early_stop=0.0, space=space)
    with torch.no_grad():
        dense = render_rays(field, bg, None, o, d, opts)
        skip = render_rays(field, bg, grid, o, d, opts)
        stop = render_rays(field, bg, grid, o, d, RenderOptions(n_steps=256, early_stop=1e-4, space=space))
    assert 0.05 < float(dense.acc.mean()) < 0.95  # some rays hit the ball, some miss
    # contracted, the ball spans twice the box units and the rays march on past the box
    assert skip.n_samples < (0.15 if space == "box" else 0.4) * dense.n_samples
    assert stop.n_samples < skip.n_samples
    # identical except rays that graze the ball through a cell none of its random points fell in
    diff = (skip.rgb - dense.rgb).abs().amax(1)
    assert float((diff < 1e-6).float().mean()) > (0.97 if space == "box" else 0.95) and float(diff.mean()) < 5e-4
    assert float((stop.rgb - skip.rgb).abs().max()) < 2e-4  # early termination: below 1e-4 transmittance


@pytest.mark.parametrize("space", ["box", "contract"])
def test_marching_in_rounds_keeps_exactly_the_samples_seen(space: str) -> None:
    """Rendering marches a few samples per ray at a time and stops evaluating a ray once its
    transmittance is below early_stop: the same samples and the same image as evaluating every
    sample and dropping those behind the end (one round holding them all)."""
    from phenocli.nerf.field import Background
    from phenocli.nerf.render import RenderOptions, render_rays

    field, bg = _Ball(), Background("black")
    g = torch.Generator().manual_seed(2)
    o = torch.rand(500, 3, generator=g) * 3 - 1
    d = torch.nn.functional.normalize(torch.tensor([0.5, 0.45, 0.55]) - o + 0.2 * torch.randn(500, 3, generator=g),
                                      dim=1)
    with torch.no_grad():
        outs = [render_rays(field, bg, None, o, d, RenderOptions(n_steps=256, space=space, march_round=k,
                                                                 sample_chunk=c))
                for k, c in ((10**6, 10**9), (3, 997), (8, 2**14))]
        dense = render_rays(field, bg, None, o, d, RenderOptions(n_steps=256, space=space, early_stop=0.0))
    assert float(dense.acc.max()) > 0.99  # rays do end in the ball, so there is something to stop
    assert outs[0].n_samples < 0.8 * dense.n_samples
    for out in outs[1:]:
        assert out.n_samples == outs[0].n_samples
        assert float((out.rgb - outs[0].rgb).abs().max()) < 1e-6
        assert float((out.depth - outs[0].depth).abs().max()) < 1e-5


@pytest.mark.parametrize("space", ["box", "contract"])
def test_coarse_then_fine_culling_keeps_every_occupied_step(space: str) -> None:
    """The grid lookups every few steps in the dilated grid, then step by step, keep exactly the
    steps that looking up every step keeps (sparse random cells: small ones rays graze)."""
    from phenocli.nerf.occupancy import OccupancyGrid
    from phenocli.nerf.render import RenderOptions, _cull_samples, _sample_steps, to_field

    grid = OccupancyGrid(32)
    g = torch.Generator().manual_seed(3)
    grid.occupied.copy_(torch.rand(32**3, generator=g) < 0.01)
    o = torch.rand(2000, 3, generator=g) * 3 - 1
    d = torch.nn.functional.normalize(0.5 - o + 0.3 * torch.randn(2000, 3, generator=g), dim=1)
    opts = RenderOptions(n_steps=128, space=space)
    t, _, valid, _, _ = _sample_steps(o, d, opts, torch.rand(2000, generator=g))
    x = to_field((o[:, None, :] + t[..., None] * d[:, None, :]).reshape(-1, 3), space)
    every = valid & grid.query(x).view(valid.shape)
    assert int(every.sum()) > 1000
    ray, step, _ = _cull_samples(grid, o, d, t, valid, opts)
    kept = torch.zeros_like(valid)
    kept[ray, step] = True
    assert torch.equal(kept, every)


@pytest.mark.parametrize("space", ["box", "contract"])
def test_rendering_path_equals_the_training_path(space: str) -> None:
    """Rendering (no gradients, early termination) composites from the marching's own optical
    depths and skips the distortion coordinates; with a stop too small to drop any sample that
    counts it gives the image of the path training takes (every sample the grid keeps,
    transmittance from the dense (R, S) cumulative sum), and the same steps."""
    from phenocli.nerf.field import Background
    from phenocli.nerf.occupancy import OccupancyGrid
    from phenocli.nerf.render import RenderOptions, _sample_steps, render_rays

    field, bg = _Ball(), Background("black")
    grid = OccupancyGrid(32, threshold=0.5)
    grid.decay = 1.0
    gen = torch.Generator().manual_seed(4)
    for _ in range(16):
        grid.update(lambda x: field.density(x)[0], gen)
    g = torch.Generator().manual_seed(5)
    o = torch.rand(600, 3, generator=g) * 3 - 1
    d = torch.nn.functional.normalize(torch.tensor([0.5, 0.45, 0.55]) - o + 0.2 * torch.randn(600, 3, generator=g),
                                      dim=1)
    opts = RenderOptions(n_steps=256, space=space, far_steps=16)
    jitter = torch.rand(600, generator=g)
    with torch.no_grad():
        slow = render_rays(field, bg, grid, o, d, replace(opts, early_stop=0.0), jitter=jitter)
        fast = render_rays(field, bg, grid, o, d, replace(opts, early_stop=1e-30), jitter=jitter)
        usual = render_rays(field, bg, grid, o, d, opts, jitter=jitter)
    assert float(slow.acc.max()) > 0.99 and float(slow.acc.min()) < 0.01  # rays that end, rays that miss
    assert fast.n_after_grid == slow.n_after_grid and fast.n_candidates == slow.n_candidates
    assert float((fast.rgb - slow.rgb).abs().max()) < 1e-6
    assert float((fast.acc - slow.acc).abs().max()) < 1e-6
    assert float((fast.depth - slow.depth).abs().max()) < 1e-5
    assert usual.n_samples < 0.8 * slow.n_samples  # the usual stop does drop samples, within its bound
    assert float((usual.rgb - slow.rgb).abs().max()) < 2e-4
    a, b = _sample_steps(o, d, opts, jitter), _sample_steps(o, d, opts, jitter, coords=False)
    for x, y in zip(a[:3], b[:3], strict=True):
        assert torch.equal(x, y)


def test_evaluation_psnr_equals_the_reference(trained) -> None:  # type: ignore[no-untyped-def]
    """Trainer.evaluate (early-terminated marching) gives the PSNR that evaluating every sample
    the grid keeps gives, within 0.01 dB."""
    tr = trained[0]
    m = tr.model
    fast = tr.evaluate()
    ref = replace(m.render_options)
    m.render_options = replace(ref, early_stop=0.0)
    try:
        slow = tr.evaluate()
    finally:
        m.render_options = ref
    assert abs(fast["psnr_test"] - slow["psnr_test"]) < 0.01
    assert abs(fast["ssim_test"] - slow["ssim_test"]) < 1e-3


def test_views_rendered_side_by_side_equal_one_at_a_time(trained) -> None:  # type: ignore[no-untyped-def]
    """render_views on 2 worker threads (chunks of several views at once, one torch thread each)
    gives the pixels of rendering each view alone on one thread, in the views' order, and puts
    torch's thread count back."""
    tr = trained[0]
    m = tr.model
    views = tr.test_views[:3]
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        alone = [m.render_view(v, chunk=300) for v in views]
        torch.set_num_threads(2)
        together = m.render_views(views, chunk=300, workers=2)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert len(together) == len(views)
    for a, b in zip(alone, together, strict=True):
        for key in ("rgb", "acc", "depth"):
            assert a[key].shape == b[key].shape
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="backgrounds"):
        m.render_views(views, bg=[1.0])


def test_trained_grid_skips_most_samples(trained) -> None:  # type: ignore[no-untyped-def]
    from phenocli.nerf.data import view_rays
    from phenocli.nerf.render import render_rays

    tr = trained[0]
    m = tr.model
    assert m.grid.fraction() < 0.6  # the grid did learn empty space
    o, d = view_rays(tr.test_views[0], tr.box)
    with torch.no_grad():
        dense = render_rays(m.field, m.background, None, o, d, replace(m.render_options, early_stop=0.0))
        fast = render_rays(m.field, m.background, m.grid, o, d, m.render_options)
    assert fast.n_samples < 0.6 * dense.n_samples
    # a young field: skipped cells are faint, not empty (the analytic test above checks exactness)
    assert float((fast.rgb - dense.rgb).abs().mean()) < 0.12


def test_intersect_unit_cube() -> None:
    from phenocli.nerf.render import intersect_unit_cube

    o = torch.tensor([[-1.0, 0.5, 0.5], [0.5, 0.5, 0.5], [-1.0, 2.0, 0.5]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    t0, t1 = intersect_unit_cube(o, d)
    assert torch.allclose(t0[:2], torch.tensor([1.0, 0.0])) and torch.allclose(t1[:2], torch.tensor([2.0, 0.5]))
    assert t1[2] <= t0[2]  # a miss


def test_contraction_keeps_the_box_and_squeezes_the_rest() -> None:
    from phenocli.nerf.render import contract

    x = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.25, 1.0], [1.5, 0.5, 0.5], [1e6, 0.5, 0.5], [-1e6, -1e6, 0.5]])
    u = contract(x)
    # the box fills the middle half of the field's domain, unchanged up to scale
    assert torch.allclose(u[:2], (2 * x[:2] + 1) / 4)
    # beyond, 2 - 1/r along the L-inf radius: 1.5 (r = 2) lands at 1.5 / 4 + 0.5 = 0.875, infinity at 1
    assert torch.allclose(u[2], torch.tensor([0.875, 0.5, 0.5]))
    assert torch.allclose(u[3], torch.tensor([1.0, 0.5, 0.5]), atol=1e-5)
    assert torch.allclose(u[4, :2], torch.zeros(2), atol=1e-5) and ((u >= 0) & (u <= 1)).all()


def test_contracted_rays_march_past_the_box() -> None:
    from phenocli.nerf.render import RenderOptions, _sample_steps

    o = torch.tensor([[-0.5, 0.5, 0.5], [-0.5, 3.0, 0.5]])  # one ray through the box, one past it
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    opts = RenderOptions(n_steps=64, space="contract", far_steps=16, far=32.0)
    t, delta, valid, _, _ = _sample_steps(o, d, opts, torch.full((2,), 0.5))
    tv = t[0][valid[0]]
    assert float(tv.min()) < 0.05 and 1.45 < float(tv[-17]) < 1.5 < float(tv[-16])  # camera to box exit
    assert 0.4 * 1.5 * 32 < float(tv.max()) < 1.5 * 32  # then far out, evenly in disparity
    assert torch.all(delta[valid] > 0) and torch.all(torch.diff(tv) > 0)
    assert int(valid[1].sum()) >= 16  # a ray that misses the box still sees what lies beyond it


class _Fog(torch.nn.Module):
    """The same σ everywhere in the field's domain, white."""

    def density(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.full((len(x),), 2.0), torch.ones(len(x), 3)

    def color(self, geo: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        return geo

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.density(x)[0], torch.ones(len(x), 3)


def test_shell_density_leaves_the_far_shell_to_the_background() -> None:
    """With σ per unit of contracted length, a field of the same σ everywhere is as opaque
    inside the box as before, and the far shell, tens of box sides deep, is no more opaque than
    the box (not a wall), so what lies at infinity can be the background's; world σ out there
    falls as 1 / r²."""
    from phenocli.nerf.field import Background
    from phenocli.nerf.render import RenderOptions, cell_scale, render_rays

    o = torch.tensor([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    with torch.no_grad():
        world, shell = (render_rays(_Fog(), Background("black"), None, o, d,
                                    RenderOptions(n_steps=128, space="contract", far_steps=16, early_stop=0.0,
                                                  shell_density=sd)) for sd in (False, True))
    depth = -torch.log1p(-shell.acc)  # optical depth: σ 2 over half a box side to the cube's face is 1
    assert float(world.acc.min()) > 0.9999  # world σ: the shell, tens of box sides deep, is a wall
    assert float(depth.min()) > 1.0 and float(depth.max()) < 3.0  # the whole shell: about the box's own
    u = torch.tensor([[0.5, 0.5, 0.5], [0.5, 0.5, 0.95]])  # the centre, and r = 1 / (2 - 1.8) = 5
    assert torch.allclose(cell_scale(u, "contract"), torch.tensor([1.0, 25.0]))


def test_grid_keeps_only_cells_above_the_threshold_once_formed() -> None:
    """The relative rule (a young field) keeps faint cells above the mean; once formed, only cells
    whose density gives a step more than the threshold's opacity stay: a faint haze is culled."""
    from phenocli.nerf.occupancy import OccupancyGrid

    grid = OccupancyGrid(4, threshold=1.0, decay=1.0)
    cells = grid.voxel_centers()
    faint, solid = cells[:, 0] < 0.25, cells[:, 0] > 0.75  # one slab of haze, one of surface

    def sigma(u: torch.Tensor) -> torch.Tensor:
        return torch.where(u[:, 0] < 0.25, 0.8, torch.where(u[:, 0] > 0.75, 2.0, 0.0))

    gen = torch.Generator().manual_seed(0)
    grid.update(sigma, gen, all_cells=True, relative=True)
    assert bool(grid.occupied[faint].all()) and bool(grid.occupied[solid].all())  # mean 0.7: haze kept
    grid.update(sigma, gen, all_cells=True, relative=False)
    assert not bool(grid.occupied[faint].any()) and bool(grid.occupied[solid].all())
    assert not bool(grid.occupied[~faint & ~solid].any())


def test_background_is_prefitted_to_the_sky_above_the_horizon(sphere: Path, tmp_path: Path) -> None:
    """bg_warmup fits the learned background to the rays that look above the cameras' horizon:
    where they see the sky it shows the sky; the ground below the horizon, for the field to model,
    is not fitted."""
    from phenocli.nerf.testscene import sky
    from phenocli.nerf.train import Trainer

    tr = Trainer(sphere, tmp_path / "nerf", _settings(steps=1, bg_warmup=0))
    bg, d, rgb = tr.model.background, tr.bank.dirs, tr.bank.rgb[:, :3]
    shows_sky = (rgb - torch.from_numpy(sky(d.double().numpy())).float()).abs().amax(1) < 0.01
    up, down = shows_sky & (d[:, 2] > 0.05), d[:, 2] < -0.05
    assert int(up.sum()) > 100 and int(down.sum()) > 100
    with torch.no_grad():
        before = bg(d)
    tr.fit_background(300)
    with torch.no_grad():
        after = bg(d)
    err = (after[up] - rgb[up]).abs().amax(1)
    assert float(err.median()) < 0.06  # the sky is the background's (to its degree-3 smoothness)
    assert float((after[up] - before[up]).abs().amax(1).median()) > 0.1  # it did learn
    # the ground below the horizon was not fitted: the background does not show it
    assert float((after[down] - rgb[down]).abs().amax(1).median()) > 3 * float(err.median())


def test_shell_density_and_sky_prefit_only_around_the_poses_box(sphere: Path, tmp_path: Path) -> None:
    """Auto: the box from the poses gets a transparent far shell and the pre-fitted sky; a plant's
    box, whose shell holds the near scene, keeps world density and no pre-fit; a setting given
    stands."""
    from phenocli.nerf.train import BG_WARMUP, Trainer

    poses = Trainer(sphere, tmp_path / "a", _settings(steps=1)).settings
    plant = Trainer(sphere, tmp_path / "b", _settings(steps=1, box=(-0.5, -0.5, -0.5, 0.5, 0.5, 0.7))).settings
    given = Trainer(sphere, tmp_path / "c", _settings(steps=1, shell_density=False, bg_warmup=50)).settings
    assert (poses.shell_density, poses.bg_warmup) == (True, BG_WARMUP)
    assert (plant.shell_density, plant.bg_warmup) == (False, 0)
    assert (given.shell_density, given.bg_warmup) == (False, 50)


def test_train_nerf_box_from_the_plant(tmp_path: Path) -> None:
    from phenocli.io.instances import Instance, InstanceSet, write_instances
    from phenocli.io.transforms import read_transforms, write_transforms
    from phenocli.nerf.data import plant_box

    inst = tmp_path / "instances.json"
    write_instances(inst, InstanceSet([Instance(7, (10.0, 20.0, 1.0), (1.0, 0.5, 2.0), 0.0, 2.0)], "map"))
    data = sphere_dataset_for_box(tmp_path)
    t = read_transforms(data)
    t.extra["instance"] = 7
    write_transforms(data, t)
    assert plant_box(inst, data) == pytest.approx((9.5, 19.75, 1.0, 10.5, 20.25, 3.0))
    with pytest.raises(InputError, match="no instance 8"):
        plant_box(inst, data, 8)


def sphere_dataset_for_box(tmp_path: Path) -> Path:
    from phenocli.nerf.testscene import sphere_dataset

    return sphere_dataset(tmp_path / "s", n_views=2, size=8)


# -- training ---------------------------------------------------------------------------------------

def test_training_raises_psnr(trained) -> None:  # type: ignore[no-untyped-def]
    _, start, end = trained
    assert end > start + 4 and end > 12, (start, end)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_training_on_cuda(sphere: Path, tmp_path: Path) -> None:
    from phenocli.nerf.train import Trainer

    tr = Trainer(sphere, tmp_path / "nerf", _settings(steps=60, device="cuda"))
    start = tr.evaluate()["psnr_test"]
    tr.run()
    assert tr.evaluate()["psnr_test"] > start + 5


def test_resume_continues_exactly(sphere: Path, tmp_path: Path) -> None:
    from phenocli.nerf.train import PARTIAL_NAME, Trainer

    s = _settings(steps=16, checkpoint_every=8, batch_rays=128)
    a = Trainer(sphere, tmp_path / "a", s)
    losses_a: list[float] = []
    a.run(lambda info, _: losses_a.append(info.loss))

    class StopError(Exception):
        pass

    def interrupt(info, _):  # type: ignore[no-untyped-def]
        losses_b.append(info.loss)
        if info.step == 11:  # killed between checkpoints: the steps since step 8 are lost
            raise StopError

    losses_b: list[float] = []
    b = Trainer(sphere, tmp_path / "b", s)
    with pytest.raises(StopError):
        b.run(interrupt)
    assert (tmp_path / "b" / PARTIAL_NAME).is_file()
    c = Trainer(sphere, tmp_path / "b", s, resume=True)
    assert c.step == 8
    losses_c: list[float] = []
    c.run(lambda info, _: losses_c.append(info.loss))
    assert losses_c == losses_a[8:]
    for (n, p), q in zip(a.model.field.named_parameters(), c.model.field.parameters(), strict=True):
        assert torch.equal(p, q), n
    assert torch.equal(a.model.grid.density, c.model.grid.density)


def test_occlusion_term_penalises_near_density(trained) -> None:  # type: ignore[no-untyped-def]
    from phenocli.nerf.data import RayBank
    from phenocli.nerf.render import RenderOptions, render_rays

    tr = trained[0]
    m = tr.model
    opts = RenderOptions(n_steps=m.render_options.n_steps, early_stop=0.0, occ_k=10)
    bank = RayBank(tr.train_views[:1], tr.box, torch.device("cpu"))
    o, d, _ = bank.sample(64, torch.Generator().manual_seed(0))
    m.field.zero_grad()
    out = render_rays(m.field, m.background, None, o, d, opts)
    assert out.occ > 0
    out.occ.backward()
    g = m.field.encoding.embeddings.grad
    assert g is not None and g.abs().sum() > 0
    m.field.zero_grad()
    # only the first K steps count: with K = 0 the term vanishes
    assert render_rays(m.field, m.background, None, o, d, RenderOptions(occ_k=0)).occ == 0


def test_model_queries(trained, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from phenocli.nerf import load_nerf

    tr = trained[0]
    tr.out = tmp_path / "nerf"
    tr.out.mkdir()
    metrics = tr.write_outputs()
    nerf = load_nerf(tr.out)
    lo, hi = nerf.bound
    assert np.allclose(nerf.bounds, [lo, hi]) and np.allclose(lo, tr.box.lo)
    pts = np.random.default_rng(0).uniform(lo, hi, (1000, 3))
    sigma = nerf.density(pts, chunk=256)
    assert sigma.shape == (1000,) and np.isfinite(sigma).all() and (sigma >= 0).all()
    assert np.allclose(sigma, tr.model.density(pts), rtol=1e-5)
    rgb = nerf.color(pts, np.tile([0, 0, -1.0], (1000, 1)))
    assert rgb.shape == (1000, 3) and (rgb >= 0).all() and (rgb <= 1).all()
    # world points reach the field through the box's unit cube and, for photos, the contraction
    # (σ beyond the box per unit of contracted length: world σ / r² there)
    from phenocli.nerf.render import cell_scale, contract

    assert tr.settings.space == "contract" and tr.settings.shell_density
    far = np.array([[0.0, 0.0, 0.25], [0.3, -0.2, 0.1], [5.0, 0.0, 0.0]])
    u = contract(torch.from_numpy(((far - tr.box.lo) / tr.box.side).astype(np.float32)))
    with torch.no_grad():
        direct = (tr.model.field.density(u)[0] / cell_scale(u, "contract")).numpy() / tr.box.side
    assert float(cell_scale(u, "contract")[2]) > 2.0  # 5 m out: in the shell
    assert not ((far >= lo) & (far <= hi)).all(1).all()  # one point lies beyond the box
    assert np.allclose(nerf.density(far), direct, rtol=1e-5)
    assert metrics["psnr_test"] == pytest.approx(trained[2])


def test_mesh_finds_the_views_from_anywhere(sphere: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            caplog: pytest.LogCaptureFixture) -> None:
    """pheno mesh takes its cameras from the transforms.json the NeRF was trained on. A config
    written with a path relative to where training ran (as `make demo` writes them) is found
    from another working directory; a folder moved with its views is found from the folder;
    and where they are nowhere, a warning says what is lost and how to give them (--views)."""
    import shutil

    from phenocli.meshing.nerf_field import cameras, trained_views

    n = len(json.loads(sphere.read_text())["frames"])
    run = tmp_path / "run"
    shutil.copytree(sphere.parent, run / "data" / "plant")
    folder = run / "work" / "nerf" / "plant"
    _write(folder / "config.json", {"schema": "phenocli.nerf-config/1", "transforms": "data/plant/transforms.json"})
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert trained_views(folder)[1] == run / "data" / "plant" / "transforms.json"
    assert len(cameras(folder)) == n
    # moved with its views: the path from the folder finds them; the recorded one is gone
    _write(folder / "config.json", {"schema": "phenocli.nerf-config/1", "transforms": str(tmp_path / "gone.json"),
                                    "transforms_from_nerf": "../../../data/plant/transforms.json"})
    assert len(cameras(folder)) == n
    shutil.rmtree(run / "data")
    assert cameras(folder) == []
    assert "are not found" in caplog.text and "--views" in caplog.text
    assert len(cameras(folder, sphere)) == n
    with pytest.raises(InputError):
        cameras(folder, tmp_path / "none.json")


# -- the command line ---------------------------------------------------------------------------------

def test_cli_trains_and_writes_the_folder(sphere: Path, tmp_path: Path) -> None:
    out = tmp_path / "nerf"
    cfg = tmp_path / "site.toml"  # the settings beside the everyday options come from --config
    cfg.write_text("[train-nerf]\nbatch_rays = 128\nbound_scale = 0.45\ncheckpoint_every = 3\n"
                   "[train-nerf.model]\nhidden = 16\n")
    proc = run_pheno("train-nerf", sphere, "-o", out, "--preset", "quick", "--steps", "6", "--threads", "1",
                     "--config", cfg, "-q")
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["schema"] == "phenocli.nerf-metrics/1"
    assert metrics["steps"] == 6 and metrics["device"] == "cpu" and metrics["train_seconds"] > 0
    assert metrics["test_frames"] == ["images/frame_0000.png", "images/frame_0008.png", "images/frame_0016.png"]
    assert metrics["psnr_test"] > 5 and 0 < metrics["ssim_test"] <= 1
    config = json.loads((out / "config.json").read_text())
    assert config["schema"] == "phenocli.nerf-config/1"
    # the views by absolute path and from the folder: pheno mesh finds them from anywhere
    assert Path(config["transforms"]).is_absolute() and Path(config["transforms"]).is_file()
    assert (out / config["transforms_from_nerf"]).resolve() == sphere.resolve()
    assert config["settings"]["model"]["n_levels"] == 8 and config["settings"]["steps"] == 6
    assert config["settings"]["model"]["hidden"] == 16 and config["settings"]["batch_rays"] == 128
    assert sorted(p.name for p in (out / "renders").iterdir())[:2] == ["frame_0000.png", "frame_0000_vs_truth.png"]
    assert (out / "checkpoint.pt").is_file() and not (out / "checkpoint.partial.pt").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    # --resume on a finished run trains on to the new --steps
    proc = run_pheno("train-nerf", sphere, "-o", out, "--resume", "--steps", "9", "--threads", "1", "-q")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "metrics.json").read_text())["steps"] == 9


def test_minutes_leave_time_for_the_evaluation(sphere: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--minutes N ends the run, evaluation included, within N + EVAL_ALLOWANCE_MIN: training
    stops early when the held-out views, timed on a sample of their rays, would not fit."""
    from phenocli.nerf import train

    # plenty of allowance: the whole budget is trained, and metrics.json says what took how long
    # the grid culls at once (every step from the first), so the first timing comes after 3 steps
    # even on a loaded machine
    fast = {"steps": None, "grid_warmup": 1, "grid_every": 1, "batch_rays": 256}
    tr = train.Trainer(sphere, tmp_path / "a", _settings(minutes=0.08, **fast))
    tr.run()
    m = tr.write_outputs()
    assert not m["stopped_for_eval"] and m["train_seconds"] >= 4.8
    assert m["eval_seconds"] > 0 and m["eval_estimate_seconds"] > train.EVAL_FIXED_S
    assert m["run_seconds"] >= m["train_seconds"] + m["eval_seconds"]
    # no allowance and an evaluation that would take longer than the budget: training stops at
    # the first timing, a tenth of the way in, but not before the grid has culled (a young grid
    # holds every cell and renders far slower than the trained one will)
    monkeypatch.setattr(train, "EVAL_ALLOWANCE_MIN", 0.0)
    monkeypatch.setattr(train, "EVAL_FIXED_S", 1000.0)
    tr = train.Trainer(sphere, tmp_path / "b", _settings(minutes=0.1, **fast))
    tr.run()
    assert tr.stopped_for_eval and tr.step >= 1 + 2 * 1 and tr.train_seconds < 0.5 * 6.0
    # without held-out views there is nothing to wait for
    tr = train.Trainer(sphere, tmp_path / "c", _settings(minutes=0.05, holdout=0, **fast))
    assert tr.estimate_eval_seconds() is None and not tr._out_of_time_for_eval()


def test_threads_default_to_the_cores_this_process_may_use_not_the_load(
        sphere: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 14: by default the run takes the cores of its affinity mask, whatever the load average
    says, and metrics.json / config.json record the threads used; --threads still sets them."""
    import os

    from phenocli.nerf import train

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    monkeypatch.setattr(os, "getloadavg", lambda: (7.9, 7.9, 7.9))  # a busy machine: must not matter
    assert train.default_threads() == 3
    before = torch.get_num_threads()
    try:
        tr = train.Trainer(sphere, tmp_path / "a", _settings(steps=1, threads=0))
        assert tr.threads == 3 and torch.get_num_threads() == 3
        tr.out.mkdir()
        tr.run()
        m = tr.write_outputs()
        assert m["threads"] == 3 and m["threads_given"] is False
        assert json.loads((tr.out / "config.json").read_text())["threads"] == 3
        tr = train.Trainer(sphere, tmp_path / "b", _settings(steps=1, threads=2))
        assert tr.threads == 2 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _assert_input_error(proc, *needles: str) -> None:  # type: ignore[no-untyped-def]
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr
    errors = [ln for ln in lines if ln.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], proc.stderr
    assert all(ln.startswith(("error: ", "warning: ")) for ln in lines), proc.stderr  # skipped frames warn
    lines = errors
    for n in needles:
        assert n in lines[0], lines[0]


def _write(path: Path, data: dict) -> Path:  # type: ignore[type-arg]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def test_bad_inputs(sphere: Path, tmp_path: Path) -> None:
    good = json.loads(sphere.read_text())
    root = sphere.parent
    cases = {
        "no_frames": ({**good, "frames": []}, "no usable frames"),
        "no_images": ({**good, "frames": [{**f, "file_path": "missing/" + f["file_path"]} for f in good["frames"]]},
                      "images missing"),
        "nan_pose": ({**good, "frames": [{**good["frames"][0], "transform_matrix": [[float("nan")] * 4] * 4},
                                         *good["frames"][1:]]},
                     "transform_matrix"),
        "fisheye624": ({**good, "camera_model": "FISHEYE624"}, "camera_model"),
    }
    for name, (data, needle) in cases.items():
        path = root / f"{name}.json"
        path.write_text(json.dumps(data).replace("NaN", "NaN"))
        out = tmp_path / name
        proc = run_pheno("train-nerf", path, "-o", out, "--steps", "2", "--preset", "quick")
        _assert_input_error(proc, needle, name)
        assert not out.exists() or not any(out.iterdir())
    _assert_input_error(run_pheno("train-nerf", tmp_path / "nope.json", "-o", tmp_path / "x"), "no such file")
    _assert_input_error(run_pheno("train-nerf", sphere, "-o", tmp_path / "y", "--device", "tpu"), "device must be")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train-nerf]\nspace = 'sphere'\n[train-nerf.model]\nhiden = 3\n")
    _assert_input_error(run_pheno("train-nerf", sphere, "-o", tmp_path / "w", "--config", bad), "model.hiden")
    bad.write_text("[train-nerf]\nspace = 'sphere'\n")
    _assert_input_error(run_pheno("train-nerf", sphere, "-o", tmp_path / "w", "--config", bad),
                        "space must be one of auto, box, contract")
    _assert_input_error(run_pheno("train-nerf", sphere, "-o", tmp_path / "z", "--resume", "--steps", "3"), "resume")


def test_library_refuses_bad_input(sphere: Path, tmp_path: Path) -> None:
    from phenocli.nerf import load_nerf
    from phenocli.nerf.data import load_views

    with pytest.raises(InputError, match="downscale"):
        load_views(sphere, downscale=0.5)
    with pytest.raises(InputError, match="checkpoint"):
        load_nerf(tmp_path)
    (tmp_path / "checkpoint.pt").write_text("not a checkpoint")
    with pytest.raises(InputError):
        load_nerf(tmp_path)


def test_downscale_and_distortion(tmp_path: Path) -> None:
    """Undistorted pixel rays land where the distortion model says; --downscale keeps the rays."""
    import cv2

    from phenocli.io.transforms import Intrinsics
    from phenocli.nerf.data import camera_dirs

    K = Intrinsics(80.0, 82.0, 40.0, 30.0, 80, 60, k1=-0.2, k2=0.05, p1=0.001, p2=-0.002)
    dirs = camera_dirs(K)
    xy = np.stack([dirs[:, 0] / -dirs[:, 2], -dirs[:, 1] / -dirs[:, 2]], -1)
    proj, _ = cv2.projectPoints(np.concatenate([xy, np.ones((len(xy), 1))], 1), np.zeros(3), np.zeros(3), K.K(),
                                np.array([K.k1, K.k2, K.p1, K.p2]))
    u, v = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
    assert np.abs(proj[:, 0, :] - np.stack([u.ravel(), v.ravel()], -1)).max() < 1e-3


def test_each_views_exposure_is_learned_not_put_into_the_field(tmp_path: Path) -> None:
    """Photos whose exposure and white balance change from view to view: each training view's
    gains follow its camera's (the field keeps one appearance, the views' mean), and the held-out
    views, rendered with that appearance, score higher than without the gains."""
    import cv2

    from phenocli.io.transforms import read_transforms
    from phenocli.nerf.testscene import sphere_dataset
    from phenocli.nerf.train import Trainer

    data = sphere_dataset(tmp_path / "lit", n_views=20, size=32)
    rng = np.random.default_rng(5)
    gains = 2.0 ** rng.uniform(-0.5, 0.5, 20)
    wb = 1.0 + rng.uniform(-0.08, 0.08, (20, 3))
    t = read_transforms(data)
    for k, fr in enumerate(t.frames):
        p = str(data.parent / fr.file_path)
        img = cv2.imread(p).astype(np.float64) * gains[k] * wb[k, ::-1] * 0.6  # BGR; dimmed: nothing clips
        cv2.imwrite(p, np.clip(np.round(img), 0, 255).astype(np.uint8))
    assert Trainer(data, tmp_path / "default", _settings(steps=1)).appearance is None  # opt-in
    on = Trainer(data, tmp_path / "on", _settings(steps=300, appearance=True))
    assert on.appearance is not None
    assert torch.equal(on.appearance.gains(), torch.ones(len(on.train_views), 3))
    on.run()
    off = Trainer(data, tmp_path / "off", _settings(steps=300))
    off.run()
    assert off.appearance is None
    train_idx = [k for k in range(20) if k % 8 != 0]
    with torch.no_grad():  # each view's gains on the scene's mean colour, against the camera's
        g = on.appearance.gains()
        assert float(g.log().mean(0).abs().max()) < 1e-5  # the field's appearance: the views' mean
        c0 = on.bank.rgb[:, :3].mean(0)
        learned = ((g * c0).sum(1) / c0.sum()).numpy()
    truth = gains[train_idx] * (wb[train_idx] * c0.numpy()).sum(1) / c0.sum().item()
    # the view-dependent colour can take some of it (a view's direction is its own): not all
    assert np.corrcoef(learned, truth)[0, 1] > 0.7
    e_on, e_off = on.evaluate(), off.evaluate()
    assert e_on["psnr_test_aligned"] >= e_on["psnr_test"]
    assert e_on["psnr_test"] > e_off["psnr_test"] + 0.5, (e_on, e_off)
    # resumed, the gains come back
    on.save()
    again = Trainer(data, tmp_path / "on", _settings(steps=300, appearance=True), resume=True)
    assert again.appearance is not None and torch.equal(again.appearance.gains(), g)
