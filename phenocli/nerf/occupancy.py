"""Occupancy grid over the scene box: samples in cells known to be empty are never evaluated.

As in Instant-NGP: a cube of ``res^3`` cells keeps a decayed running maximum of the density seen
at a random point of each cell; a cell is occupied while that value exceeds
``min(mean, threshold)``. Updated every few steps during training.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

__all__ = ["OccupancyGrid"]


class OccupancyGrid(nn.Module):
    """``res^3`` cells over the unit cube.

    Parameters
    ----------
    res : cells per axis.
    threshold : density (per unit of the cube's side) above which a cell always counts as occupied
        once seen; Instant-NGP uses 0.01 opacity over one marching step.
    decay : factor applied to a cell's value at each of its updates.
    """

    density: Tensor
    occupied: Tensor

    def __init__(self, res: int = 64, threshold: float = 1.0, decay: float = 0.95) -> None:
        super().__init__()
        self.res, self.threshold, self.decay = res, threshold, decay
        # never seen: +inf density, so every cell is occupied until its first update
        self.register_buffer("density", torch.full((res**3,), float("inf")))
        self.register_buffer("occupied", torch.ones(res**3, dtype=torch.bool))

    def cell_of(self, x: Tensor) -> Tensor:
        """Flat cell index ``(n,)`` of unit-cube points ``(n, 3)`` (clamped to the grid)."""
        r = self.res
        ijk = (x * r).long().clamp_(0, r - 1)
        return (ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2]

    def query(self, x: Tensor) -> Tensor:
        """``(n,)`` bool: is the cell of each point occupied."""
        return self.occupied[self.cell_of(x)]

    def query_dilated(self, x: Tensor) -> Tensor:
        """``(n,)`` bool: is any cell within one cell (the 26 neighbours) of each point occupied."""
        r = self.res
        occ = self.occupied.view(1, 1, r, r, r).float()
        dil = torch.nn.functional.max_pool3d(occ, 3, stride=1, padding=1).view(-1) > 0
        return dil[self.cell_of(x)]

    def fraction(self) -> float:
        """Share of cells occupied."""
        return float(self.occupied.float().mean())

    @torch.no_grad()
    def update(self, density_fn: Callable[[Tensor], Tensor], generator: torch.Generator,
               all_cells: bool = True, cull: bool = True, relative: bool = True, chunk: int = 2**16) -> None:
        """Evaluate ``density_fn`` at one random point in each chosen cell and refresh the grid.

        ``all_cells`` updates every cell (early training); otherwise a random quarter of the cells
        plus up to as many occupied ones (Instant-NGP's schedule). Without ``cull`` the values are
        kept but every cell stays occupied (warm-up: the young field's density says little yet).
        ``relative`` keeps a cell above ``min(mean, threshold)`` (Instant-NGP: a young field,
        fainter everywhere than the threshold, is not culled away); otherwise only cells above
        ``threshold``: once the field has formed, a faint haze that the mean lets through would
        be marched through on every ray.
        """
        r, n_cells, dev = self.res, self.res**3, self.density.device
        if all_cells:
            cells = torch.arange(n_cells, device=dev)
        else:
            k = n_cells // 4
            rand = torch.randint(0, n_cells, (k,), generator=generator, device=dev)
            occ = torch.nonzero(self.occupied).squeeze(1)
            if occ.numel() > k:
                occ = occ[torch.randperm(occ.numel(), generator=generator, device=dev)[:k]]
            cells = torch.unique(torch.cat([rand, occ]))
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], -1).float()
        x = (ijk + torch.rand(ijk.shape, generator=generator, device=dev)) / r
        sigma = torch.cat([density_fn(x[i:i + chunk]) for i in range(0, len(x), chunk)])
        old = self.density[cells]
        self.density[cells] = torch.where(torch.isinf(old), sigma, torch.maximum(old * self.decay, sigma))
        seen = self.density[torch.isfinite(self.density)]
        mean = float(seen.mean()) if seen.numel() else 0.0
        if cull:
            self.occupied.copy_(self.density > (min(mean, self.threshold) if relative else self.threshold))
        else:
            self.occupied.fill_(True)

    def voxel_centers(self) -> Tensor:
        """``(res^3, 3)`` centres of the cells in the unit cube, in flat index order."""
        r = self.res
        g = (torch.arange(r, device=self.density.device).float() + 0.5) / r
        return torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
