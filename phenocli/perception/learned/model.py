"""The network: a small 2D U-Net over the bird's-eye-view rasters with a CenterNet-style head.

Input (B, C, H, W) rasters (``data.rasterize``), H and W multiples of ``ModelConfig.stride``.
Output (B, 1 + N_REG, H, W): the centre heatmap's logit, then per cell the sub-cell offset of the
centre, the log box size along and across its yaw, sin and cos of twice the yaw, the log height
and the stem's offset from the box centre (m). Four scales (1, 1/2, 1/4, 1/8 of the input
cell), joined back up through skip connections (the paper's feature pyramid, in small).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from phenocli.errors import InputError
from phenocli.perception.learned.data import N_REG

__all__ = ["BevNet", "ModelConfig", "centernet_loss"]

HEAT_PRIOR = 0.01
"""Initial heatmap probability (CenterNet's focal-loss prior): the head starts near "no plant"."""


@dataclass
class ModelConfig:
    in_channels: int = 10
    width: int = 16
    """Channels at the finest scale; each coarser scale doubles them (at most 4x)."""
    levels: int = 3
    """Downsamplings (the input side must be a multiple of 2^levels)."""

    def __post_init__(self) -> None:
        if self.in_channels < 1 or self.width < 4 or not 1 <= self.levels <= 5:
            raise InputError(f"bad model config {self!r}")

    @property
    def stride(self) -> int:
        return 2 ** self.levels

    @property
    def margin(self) -> int:
        """Cells of context each side that a tile needs so that its core does not depend on
        where the tile ends: the receptive field's half-width, rounded up to the stride."""
        rf = 2  # the two 3x3 convs at full scale
        for k in range(1, self.levels + 1):
            rf += 3 * 2 ** k  # a strided conv and two convs at scale 2^k, then the way back up
        rf += 2 * self.levels + 2  # the decoder's convs and the head
        return ((rf + self.stride - 1) // self.stride) * self.stride

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BevNet(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = [cfg.width * min(2 ** k, 4) for k in range(cfg.levels + 1)]
        self.stem = nn.Sequential(_block(cfg.in_channels, w[0]), _block(w[0], w[0]))
        self.down = nn.ModuleList(nn.Sequential(_block(w[k], w[k + 1], 2), _block(w[k + 1], w[k + 1]),
                                                _block(w[k + 1], w[k + 1]))
                                  for k in range(cfg.levels))
        self.up = nn.ModuleList(_block(w[k + 1] + w[k], w[k]) for k in range(cfg.levels))
        out = nn.Conv2d(w[0], 1 + N_REG, 1)
        self.head = nn.Sequential(_block(w[0], w[0]), out)
        self.out_channels = 1 + N_REG
        bias = out.bias
        assert bias is not None
        with torch.no_grad():
            bias.zero_()
            bias[0] = -float(torch.log(torch.tensor((1 - HEAT_PRIOR) / HEAT_PRIOR)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [self.stem(x)]
        for d in self.down:
            skips.append(d(skips[-1]))
        y = skips[-1]
        for k in reversed(range(self.cfg.levels)):
            y = nn.functional.interpolate(y, scale_factor=2.0, mode="nearest")
            y = self.up[k](torch.cat([y, skips[k]], dim=1))
        return self.head(y)  # type: ignore[no-any-return]


def centernet_loss(out: torch.Tensor, heat: torch.Tensor, reg: torch.Tensor, reg_mask: torch.Tensor,
                   stem_mask: torch.Tensor, valid: torch.Tensor) -> dict[str, torch.Tensor]:
    """CenterNet's penalty-reduced focal loss on the heatmap (over the ``valid`` cells) plus
    L1 on the regressions at the cells round each centre (the stem offset where known).

    out (B, 1 + N_REG, H, W); heat, reg_mask, stem_mask, valid (B, H, W); reg (B, N_REG, H, W).
    """
    logit = out[:, 0]
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = (heat >= 0.999).float() * valid
    neg = (1 - pos) * valid
    lp = -torch.log(p) * (1 - p) ** 2 * pos
    ln = -torch.log(1 - p) * p ** 2 * (1 - heat) ** 4 * neg
    n_pos = pos.sum().clamp(min=1.0)
    focal = (lp.sum() + ln.sum()) / n_pos
    m = reg_mask.unsqueeze(1)
    err = (out[:, 1:] - reg).abs()
    w = torch.ones(N_REG, device=out.device).view(1, -1, 1, 1)
    core = (err[:, :7] * m * w[:, :7]).sum() / (m.sum() * 7).clamp(min=1.0)
    sm = stem_mask.unsqueeze(1)
    stem = (err[:, 7:] * sm).sum() / (sm.sum() * 2).clamp(min=1.0)
    total = focal + core + 2.0 * stem
    return {"loss": total, "focal": focal.detach(), "reg": core.detach(), "stem": stem.detach()}
