"""A trained NeRF as a library object: render views, query density and colour at world points.

This is what ``pheno mesh`` uses::

    nerf = load_nerf("nerf/plant_0003")
    lo, hi = nerf.bound                       # world box of the field (nerf.bounds: (2, 3))
    sigma = nerf.density(points)              # (n,) per metre
    rgb = nerf.color(points, view_dirs)       # (n, 3) in [0, 1]
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from phenocli.errors import InputError
from phenocli.nerf.data import SceneBox, View, view_rays
from phenocli.nerf.field import Background, FieldConfig, NerfField
from phenocli.nerf.occupancy import OccupancyGrid
from phenocli.nerf.render import RenderOptions, cell_scale, render_rays, to_field

__all__ = ["CHECKPOINT_NAME", "NerfModel", "load_nerf"]

CHECKPOINT_NAME = "checkpoint.pt"


class NerfModel:
    """Field, background, occupancy grid and scene box together, on one device."""

    def __init__(self, cfg: FieldConfig, box: SceneBox, render: RenderOptions, grid_res: int = 64,
                 device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self.cfg, self.box, self.render_options = cfg, box, render
        self.field = NerfField(cfg).to(self.device)
        self.background = Background(cfg.background).to(self.device)
        # a cell counts as occupied above 0.01 opacity over one marching step (Instant-NGP)
        self.grid = OccupancyGrid(grid_res, threshold=-float(np.log(0.99)) / render.dt).to(self.device)

    # -- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"field": self.field.state_dict(), "background": self.background.state_dict(),
                "grid": self.grid.state_dict()}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.field.load_state_dict(d["field"])
        self.background.load_state_dict(d["background"])
        self.grid.load_state_dict(d["grid"])

    def parameters(self) -> list[torch.nn.Parameter]:
        return [*self.field.parameters(), *self.background.parameters()]

    @torch.no_grad()
    def update_grid(self, generator: torch.Generator, all_cells: bool, cull: bool, relative: bool = True) -> None:
        """Refresh the occupancy grid from the field (densities in the contracted shell are scaled
        by how much longer a marching step is there); ``relative``: ``OccupancyGrid.update``."""
        space = self.render_options.space
        if self.render_options.shell_density:  # σ is already per unit of contracted length
            self.grid.update(lambda u: self.field.density(u)[0], generator, all_cells=all_cells, cull=cull,
                             relative=relative)
            return
        self.grid.update(lambda u: self.field.density(u)[0] * cell_scale(u, space), generator,
                         all_cells=all_cells, cull=cull, relative=relative)

    # -- queries (world frame) -----------------------------------------------------------------
    @property
    def bound(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """World-frame corners ``(lo, hi)`` of the scene box (metres)."""
        return self.box.lo.copy(), self.box.hi.copy()

    @property
    def bounds(self) -> npt.NDArray[np.float64]:
        """(2, 3): ``bound`` as one array (what ``phenocli.meshing.field.RadianceField`` asks for)."""
        return np.stack(self.bound)

    def _points(self, points: npt.ArrayLike | Tensor) -> Tensor:
        if isinstance(points, Tensor):
            x = points.to(self.device, torch.float32)
            if x.ndim != 2 or x.shape[1] != 3:
                raise InputError(f"points must be (n, 3), got {tuple(x.shape)}")
            return self.box.to_unit(x)
        # world coordinates may be UTM-sized: go to the unit cube in float64 first
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"points must be (n, 3), got {p.shape}")
        return torch.from_numpy(((p - self.box.lo) / self.box.side).astype(np.float32)).to(self.device)

    @torch.no_grad()
    def density(self, points: npt.ArrayLike | Tensor, chunk: int = 2**18) -> npt.NDArray[np.float32]:
        """σ ``(n,)`` per metre at world points ``(n, 3)``.

        A contracted field models all of space (beyond the box at a resolution that falls with
        distance: just outside it nearly the box's own), so the top of a plant taller than the box
        is still there; a box-only field gives 0 outside the box.
        """
        x = self._points(points)
        if self.render_options.space == "contract":
            inside = torch.ones(len(x), dtype=torch.bool, device=x.device)
        else:
            inside = ((x >= 0) & (x <= 1)).all(1)
        out = torch.zeros(len(x), device=self.device)
        xi = to_field(x[inside], self.render_options.space)
        vals = [self.field.density(xi[i:i + chunk])[0] for i in range(0, len(xi), chunk)]
        if vals:
            sigma = torch.cat(vals)
            if self.render_options.shell_density and self.render_options.space == "contract":
                sigma = sigma / cell_scale(xi, "contract")  # world density beyond the box
            out[inside] = sigma / self.box.side
        return out.cpu().numpy()

    @torch.no_grad()
    def color(self, points: npt.ArrayLike | Tensor, dirs: npt.ArrayLike | Tensor,
              chunk: int = 2**18) -> npt.NDArray[np.float32]:
        """RGB ``(n, 3)`` in [0, 1] at world points ``(n, 3)`` seen along directions ``(n, 3)``
        (from the camera towards the point; normalised here)."""
        x = to_field(self._points(points), self.render_options.space)
        d = torch.as_tensor(dirs, dtype=torch.float32).to(self.device)
        if d.shape != x.shape:
            raise InputError(f"dirs must be (n, 3) like points, got {tuple(d.shape)}")
        d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
        out = [self.field.color(self.field.density(x[i:i + chunk])[1], d[i:i + chunk])
               for i in range(0, len(x), chunk)]
        return (torch.cat(out) if out else x.new_zeros(0, 3)).cpu().numpy()

    def render_view(self, view: View, chunk: int = 2**14, bg: float | None = None) -> dict[str, npt.NDArray]:
        """Render a view's camera: ``rgb`` (h, w, 3), ``acc`` and ``depth`` (h, w; metres)."""
        return self.render_views([view], chunk, bg)[0]

    def render_views(self, views: Sequence[View], chunk: int = 2**14, bg: float | Sequence[float | None] | None = None,
                     workers: int | None = None) -> list[dict[str, npt.NDArray]]:
        """Render several views (as ``render_view``); ``bg`` is one for all or one per view.

        On the CPU the rays of all the views are cut into chunks that ``workers`` threads (default:
        torch's thread count) render side by side, each with one torch thread: the marching's many
        small, mostly serial steps (sorts, bincounts, index puts) keep a second intra-op thread
        half idle, while two chunks at a time keep both cores busy (8 views of 320x240 on 2
        cores: 35.7 s with 2 intra-op threads, 27.3 s on 2 workers). Each chunk's pixels are the
        same either way. On CUDA the chunks run one after the other."""
        bgs = list(bg) if isinstance(bg, Sequence) else [bg] * len(views)
        if len(bgs) != len(views):
            raise ValueError(f"{len(bgs)} backgrounds for {len(views)} views")
        rays = [view_rays(v, self.box) for v in views]
        jobs = [(k, i) for k, (o, _) in enumerate(rays) for i in range(0, len(o), chunk)]
        parts = self.render_chunks(rays, bgs, jobs, chunk, workers)
        result = []
        for k, v in enumerate(views):
            mine = [p for (kk, _), p in zip(jobs, parts, strict=True) if kk == k]
            h, w = v.K.h, v.K.w
            result.append({"rgb": torch.cat([p[0] for p in mine]).clamp(0, 1).reshape(h, w, 3).cpu().numpy(),
                           "acc": torch.cat([p[1] for p in mine]).reshape(h, w).cpu().numpy(),
                           "depth": (torch.cat([p[2] for p in mine]) * self.box.side).reshape(h, w).cpu().numpy()})
        return result

    def default_workers(self) -> int:
        """Threads ``render_chunks`` renders on by default: torch's thread count on the CPU, one
        on CUDA."""
        return torch.get_num_threads() if self.device.type == "cpu" else 1

    def render_chunks(self, rays: Sequence[tuple[Tensor, Tensor]], bgs: Sequence[float | None],
                      jobs: Sequence[tuple[int, int]], chunk: int,
                      workers: int | None = None) -> list[tuple[Tensor, Tensor, Tensor]]:
        """Colour, opacity and depth (box units) of each job ``(k, i)``: rays ``i:i + chunk`` of the
        ray set ``rays[k]`` (origins, directions in the box) over the background ``bgs[k]`` (the
        model's when None); on ``workers`` threads of one torch thread each (``render_views``)."""

        def one(job: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
            k, i = job
            with torch.inference_mode():
                o = rays[k][0][i:i + chunk].to(self.device)
                d = rays[k][1][i:i + chunk].to(self.device)
                b = bgs[k]
                bgc = None if b is None else torch.full((len(o), 3), b, device=self.device)
                out = render_rays(self.field, self.background, self.grid, o, d, self.render_options, bg=bgc)
                return out.rgb, out.acc, out.depth

        workers = max(1, min(self.default_workers() if workers is None else workers, len(jobs)))
        if workers == 1:
            return [one(j) for j in jobs]
        threads = torch.get_num_threads()
        torch.set_num_threads(max(1, threads // workers))
        try:
            with ThreadPoolExecutor(workers) as pool:
                return list(pool.map(one, jobs))
        finally:
            torch.set_num_threads(threads)


def model_from_checkpoint(ck: dict[str, Any], device: str | torch.device = "cpu") -> NerfModel:
    box = SceneBox(np.asarray(ck["box"]["min"], np.float64), float(ck["box"]["side"]))
    s = ck["settings"]
    opts = RenderOptions(n_steps=int(s["march_steps"]), early_stop=float(s["early_stop"]),
                         space=str(s.get("space") or "box"), far_steps=int(s.get("far_steps") or 48),
                         far=float(s.get("far") or 32.0), shell_density=bool(s.get("shell_density", False)))
    model = NerfModel(FieldConfig.from_dict(ck["field_config"]), box, opts, int(s["grid_res"]), device)
    model.load_state_dict(ck["model"])
    return model


def load_nerf(folder: str | Path, device: str = "cpu") -> NerfModel:
    """Load the NeRF that ``pheno train-nerf`` wrote into ``folder`` (or a checkpoint file)."""
    from phenocli.io.checkpoint import read_checkpoint

    p = Path(folder)
    path = p / CHECKPOINT_NAME if p.is_dir() else p
    if p.is_dir() and not path.is_file():
        raise InputError(f"no {CHECKPOINT_NAME} here: not a NeRF folder written by pheno train-nerf", p)
    ck = read_checkpoint(path, map_location=device)
    model = model_from_checkpoint(ck, device)
    model.field.eval()
    return model
