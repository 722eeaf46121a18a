"""The radiance field: hash encoding → density MLP; SH(direction) + geometry features → colour MLP.

Also the background model (a colour per ray direction, for sky and far ground) and the model
configuration that the checkpoint stores.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

from phenocli.nerf.encoding import HashEncoding, SHEncoding, trunc_exp

__all__ = ["BACKGROUNDS", "Background", "FieldConfig", "NerfField", "ViewAppearance"]

BACKGROUNDS = ("learned", "white", "black", "random")


@dataclass
class FieldConfig:
    """Sizes of the model (Instant-NGP's defaults; the CPU presets shrink them)."""

    n_levels: int = 16
    """Hash-grid levels L."""
    n_features: int = 2
    """Features per level F."""
    log2_table: int = 19
    """log2 of the hash table size per level T."""
    base_res: int = 16
    """Resolution of the coarsest level."""
    max_res: int = 2048
    """Resolution of the finest level (over the scene box)."""
    hidden: int = 64
    """Width of the density MLP (one hidden layer)."""
    geo_features: int = 15
    """Geometry features passed from the density to the colour MLP."""
    color_hidden: int = 64
    """Width of the colour MLP."""
    color_layers: int = 2
    """Hidden layers of the colour MLP."""
    sh_degree: int = 4
    """Spherical-harmonics degree of the direction encoding (degree^2 coefficients)."""
    background: str = "learned"
    """learned (colour per direction: sky, far ground), white, black, random (RGBA images)."""

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FieldConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def mlp(n_in: int, width: int, n_out: int, n_hidden: int) -> nn.Sequential:
    """ReLU MLP without biases, like tiny-cuda-nn's fully fused networks."""
    layers: list[nn.Module] = []
    d = n_in
    for _ in range(n_hidden):
        layers += [nn.Linear(d, width, bias=False), nn.ReLU(inplace=True)]
        d = width
    layers.append(nn.Linear(d, n_out, bias=False))
    return nn.Sequential(*layers)


class NerfField(nn.Module):
    """σ, c = H(x, d) (the paper's equation (9)) with Instant-NGP's architecture.

    Points ``x`` are in the unit cube of the scene box; σ is per unit of that cube's side.
    """

    def __init__(self, cfg: FieldConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoding = HashEncoding(cfg.n_levels, cfg.n_features, cfg.log2_table, cfg.base_res, cfg.max_res)
        self.density_net = mlp(self.encoding.out_dim, cfg.hidden, 1 + cfg.geo_features, 1)
        self.dir_encoding = SHEncoding(cfg.sh_degree)
        self.color_net = mlp(self.dir_encoding.out_dim + cfg.geo_features, cfg.color_hidden, 3, cfg.color_layers)

    def density(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(n, 3)`` unit-cube points → σ ``(n,)`` and geometry features ``(n, geo_features)``."""
        h = self.density_net(self.encoding(x))
        # exp(h - 1): starts nearly transparent; the gradient of exp is clamped (trunc_exp)
        return trunc_exp(h[:, 0] - 1.0), h[:, 1:]

    def color(self, geo: Tensor, d: Tensor) -> Tensor:
        """Geometry features ``(n, g)`` and unit directions ``(n, 3)`` → RGB ``(n, 3)`` in [0, 1]."""
        return torch.sigmoid(self.color_net(torch.cat([self.dir_encoding(d), geo], -1)))

    def forward(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        sigma, geo = self.density(x)
        return sigma, self.color(geo, d)


class Background(nn.Module):
    """Colour where a ray leaves the scene box: learned per direction, or a constant.

    ``learned`` suits outdoor images (sky, far ground: whatever lies outside the box is seen as
    lying at infinity); ``white``/``black`` suit synthetic renders on a plain background;
    ``random`` is Instant-NGP's trick for RGBA images (a random colour per ray while training, so
    that the model learns the alpha; white when evaluating).
    """

    def __init__(self, kind: str, sh_degree: int = 3, width: int = 32) -> None:
        super().__init__()
        if kind not in BACKGROUNDS:
            raise ValueError(f"unknown background {kind!r} (one of {', '.join(BACKGROUNDS)})")
        self.kind = kind
        if kind == "learned":
            self.enc = SHEncoding(sh_degree)
            self.net = mlp(self.enc.out_dim, width, 3, 1)

    def forward(self, d: Tensor) -> Tensor:
        """Unit directions ``(n, 3)`` → RGB ``(n, 3)`` (white for ``random`` outside training)."""
        if self.kind == "learned":
            return torch.sigmoid(self.net(self.enc(d)))
        value = 0.0 if self.kind == "black" else 1.0
        return torch.full_like(d, value)


class ViewAppearance(nn.Module):
    """A gain per colour channel and training view, ``c' = exp(g_k - mean_j g_j) * c``, for the
    light and the camera that change between photos (auto-exposure, white balance, a cloud over
    the sun).

    The field holds one appearance for all views; each view's rendered colour is scaled to what
    that view's camera recorded: an exposure and a white balance, as ADOP's and RawNeRF's
    per-image exposure, rather than nerfacto's appearance embedding in the colour MLP, which can
    recolour the geometry view by view. The log-gains are taken relative to their mean over the
    views, so the field's appearance is the views' (geometric) mean exactly; held-out views, whose
    camera settings are unknown, are rendered with it (nerfacto renders them with the mean
    embedding). A full affine map per view (3x3 and an offset) was tried first: on a small
    scene it took up the young field's errors as well (the views' gains came out 1.5x too
    spread), and the field's appearance drifted from the views' mean (held-out PSNR 16.2 -> 14.5
    dB against no maps)."""

    def __init__(self, n_views: int) -> None:
        super().__init__()
        self.log_gain = nn.Parameter(torch.zeros(n_views, 3))

    def gains(self) -> Tensor:
        """``(n_views, 3)`` the views' gains over the field's appearance."""
        return torch.exp(self.log_gain - self.log_gain.mean(0, keepdim=True))

    def forward(self, rgb: Tensor, view: Tensor) -> Tensor:
        """Colours ``(n, 3)`` rendered for rays of training views ``view`` ``(n,)`` → those views' colours."""
        return rgb * self.gains()[view]
