"""Training a NeRF on posed images: L = L_color + λ_occ L_occ, Adam with Instant-NGP's settings.

Output folder (``write_outputs``): ``checkpoint.pt``, ``config.json`` (resolved settings),
``metrics.json`` (held-out PSNR/SSIM, steps, seconds, device, throughput), ``renders/`` (each
held-out view rendered, and beside its truth). While training, checkpoints go to
``checkpoint.partial.pt`` so that a run stopped half-way never touches the previous output;
``resume`` continues from it (or from a finished ``checkpoint.pt``) exactly: same parameters,
optimiser moments, occupancy grid, random stream and step.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch

from phenocli.errors import InputError, RunError
from phenocli.log import get_logger
from phenocli.nerf.data import RayBank, SceneBox, View, load_views, scene_box, split, view_rays
from phenocli.nerf.field import FieldConfig, ViewAppearance
from phenocli.nerf.metrics import color_aligned, psnr, ssim
from phenocli.nerf.model import CHECKPOINT_NAME, NerfModel, model_from_checkpoint
from phenocli.nerf.render import RenderOptions, render_rays

__all__ = ["PARTIAL_NAME", "PRESETS", "NerfSettings", "Preset", "StepInfo", "TrainResult", "Trainer",
           "resolve_device", "train_nerf"]

log = get_logger(__name__)
PARTIAL_NAME = "checkpoint.partial.pt"
METRICS_SCHEMA = "phenocli.nerf-metrics/1"
DIST_WEIGHT = 0.01
"""mip-NeRF 360's λ_dist, the default in contracted space."""
CONFIG_SCHEMA = "phenocli.nerf-config/1"
BG_WARMUP = 300
"""Steps of ``bg_warmup`` where it is on (auto)."""
GRID_RELATIVE_WARMUPS = 8
"""The occupancy grid keeps cells above ``min(mean, threshold)`` for this many grid warm-ups, then
only those above the threshold (``OccupancyGrid.update``'s ``relative``). With the far shell's
density per contracted length the mean is small, and under it a faint haze stayed in the grid:
the ground-plane scene marched 52 samples a ray inside the box (2 CPU-minutes, 321 steps); with
the threshold alone after 128 steps, 22 (641 steps). Only with ``shell_density``: without it, in
contracted space the mean, raised by the shell's stretched densities, is above the threshold
anyway, and box-only fields (RGBA images) keep Instant-NGP's rule, as they were measured."""
EVAL_ALLOWANCE_MIN = 1.0
"""--minutes N with held-out views: the run, evaluation included, ends within N + this (issue 14)."""
EVAL_PROBE_RAYS = 4096
"""Held-out rays rendered to time the evaluation (a fraction of a second; a few thousand rays
average over sky, ground and plant)."""
EVAL_PROBE_SAFETY = 1.25
"""The timed evaluation is scaled up by this (rays of the sample differ from the views' mix)."""
EVAL_FIXED_S = 5.0
"""Seconds the evaluation takes besides rendering (SSIM, PNGs, checkpoint, metrics)."""

PresetName = Literal["auto", "quick", "cpu", "ngp"]
BackgroundChoice = Literal["auto", "learned", "white", "black", "random"]
SpaceChoice = Literal["auto", "box", "contract"]
# settings that count something and must be at least 1 when given
_POSITIVE_INTS = ("steps", "batch_rays", "march_steps", "grid_res", "lr_decay_steps", "checkpoint_every",
                  "grid_every")


@dataclass
class NerfSettings:
    """Every setting of a training run (a preset fills those left as None)."""

    preset: PresetName = "auto"
    """quick (CPU demo, ~1 min), cpu (small tables for CPUs), ngp (Instant-NGP's sizes, for CUDA);
    auto: ngp on CUDA, cpu otherwise."""
    steps: int | None = None
    """Training steps (one batch of rays each); with minutes, whichever comes first."""
    minutes: float | None = None
    """Training time limit in minutes. With held-out views the whole run (loading, training and
    evaluating them) takes at most ``minutes + EVAL_ALLOWANCE_MIN``: training stops early when
    evaluating the held-out views, as timed on a sample of their rays, would not fit."""
    batch_rays: int | None = None
    """Rays per step."""
    lr: float = 1e-2
    """Adam learning rate (Instant-NGP: 1e-2, betas 0.9/0.99, eps 1e-15)."""
    lr_decay_steps: int | None = None
    """The learning rate falls tenfold over this many steps (exponentially; not below lr/30)."""
    weight_decay: float = 1e-6
    """L2 on the MLP weights (not on the hash table), as Instant-NGP."""
    occ_weight: float = 0.01
    """λ_occ of the FreeNeRF occlusion term; 0 turns it off. It penalises density in the first
    ``occ_k`` steps of every ray. Off, with the box from the poses (6 CPU-minutes, one thread,
    0.01 -> 0): the greenhouse scene 23.07 -> 24.08 dB, whose walls and benches stand in front
    of the lenses; the ground plane 25.67 -> 25.77, infinity 24.12 -> 24.12, pass 24.65 -> 24.47;
    the sample greenhouse's plants around their box, 600 steps: 25.51 -> 25.40 and 25.90 ->
    25.81 dB. Left on: the ground scene side by side, 775 steps each, gave 23.94 against
    23.99 dB and meshes alike (Chamfer 1.24 / 1.30 %), and the one run with it off and
    ``appearance`` on grew a haze sheet at the upper ring of cameras."""
    occ_k: int = 32
    """K: the occlusion term penalises the density of the first K marching steps of each ray."""
    dist_weight: float | None = None
    """λ_dist of mip-NeRF 360's distortion loss (against haze and floaters); 0 turns it off; None:
    DIST_WEIGHT where space is contract, 0 in a box (measured only on contracted scenes: the
    ground-plane scene at 2 CPU-minutes 20.0 -> 22.5 dB, the ghost crowns gone)."""
    march_steps: int | None = None
    """Marching steps across the scene box's diagonal."""
    early_stop: float = 1e-4
    """When rendering, stop marching a ray once its transmittance is below this (0: off); training
    marches every sample the occupancy grid keeps (finding where rays end first costs more)."""
    grid_res: int | None = None
    """Occupancy grid cells per axis."""
    grid_every: int | None = None
    """Update the occupancy grid every so many steps."""
    grid_warmup: int | None = None
    """Warm-up: every cell is updated and none culled during the first so many steps; then the grid
    skips empty cells and updates a random subset of cells each time."""
    grid_decay: float | None = None
    """Each update multiplies a cell's remembered density by this before taking the new maximum
    (Instant-NGP: 0.95 over thousands of steps; CPU runs have hundreds, so they forget faster)."""
    holdout: int = 8
    """Every holdout-th frame is held out for evaluation (0: none)."""
    train_views: int | None = None
    """Train on only this many of the training views, evenly spaced (sparse-view runs)."""
    downscale: float = 1.0
    """Divide the image size by this."""
    bound_scale: float = 0.7
    """Scene box: half-side = this x median camera distance to the look-at point (around ``box``: at
    least 1.1 x the box); below 1 the cameras stay outside the box, which keeps floaters away."""
    box: tuple[float, float, float, float, float, float] | None = None
    """Scene box from the plant's box instead of the poses: xmin,ymin,zmin,xmax,ymax,zmax (world)."""
    background: BackgroundChoice = "auto"
    """learned, white, black or random; auto: random for RGBA images, learned otherwise."""
    space: SpaceChoice = "auto"
    """box (model the scene box only; the rest is background) or contract (the box plus all of
    space beyond it, contracted as in mip-NeRF 360: neighbours, posts and ground around the plant
    keep their parallax); auto: contract for photos (a learned background), box otherwise."""
    far_steps: int = 48
    """contract: samples beyond the box per ray, evenly spaced in disparity. Fewer train and
    render faster but were not kept (2 CPU-minutes, one thread; 48 / 24 / 16): the ground-plane
    scene 22.24 / 23.00 / 23.24 dB, the infinity scene 17.11 / 16.36 / 15.47 dB."""
    far: float = 32.0
    """contract: the last far sample lies this many times farther than where the box ends; what
    lies beyond is the background's (a colour per direction)."""
    shell_density: bool | None = None
    """contract: σ beyond the box is per unit of contracted length (world density σ / r²), so
    the far shell does not start as a wall and the background can show what lies at infinity.
    With world density the young shell, tens of box sides deep, caught the sky just outside the
    box as a haze. None (auto): on when the box comes from the poses, whose shell begins most
    of the way to the cameras, with ``bg_warmup``; off around a plant's box (``box``,
    ``--instances``), whose shell begins at the plant and holds the near scene (floor, posts,
    neighbours), and where a robot's camera looking up sees the greenhouse, not sky (the
    sample greenhouse's plant 12, 600 steps: 25.9 dB with both off, 20.4 dB with both on).
    Both on need the grid to keep only cells above its threshold once the field has formed
    (``GRID_RELATIVE_WARMUPS``; before, a haze under the mean stayed: 82 samples a ray). 6
    CPU-minutes on one thread, both on against both off: the ground-plane scene 23.60 -> 25.57
    dB, the infinity scene 15.75 -> 24.37 dB, the greenhouse scene 21.69 -> 22.95 dB, the pass
    scene 23.94 -> 24.47 dB; ``pheno mesh`` without a map, Chamfer over the plant's height:
    infinity (2 CPU-min before) 22.6 % -> 1.26 %, greenhouse 26.5 % -> 1.34 %, pass 41.0 % ->
    1.18 %, the ground plane 3.4 % -> 1.16 % (with the mesh's ground found below where the
    cameras look, under a patchy ground and a sheet of haze: :mod:`phenocli.meshing.ground`)."""
    appearance: bool = False
    """A gain per colour channel and training view (``ViewAppearance``) for photos whose exposure
    or white balance changes between shots (a phone's auto-exposure, clouds passing). Off by
    default: where the light does not change the gains take up what the field has not learned
    yet, view by view, and the held-out views, rendered with the views' mean, lose by it (the
    greenhouse scene, 6 CPU-minutes: the gains drift from 0.93 to 1.13 along the ring, and the
    held-out views' PSNR is 1.3 dB under their colour-aligned PSNR)."""
    bg_warmup: int | None = None
    """Before training, fit the learned background alone for this many steps (of 4096 rays; about a
    second on one CPU thread) to the training rays (contract: those that look above the cameras'
    horizon; box: all, since all outside the box is background), so that the sky is the
    background's from the start. Otherwise the young field, opaque at first,
    catches the sky just outside the box as a haze that each view sees differently, and the
    background (grey, behind it) never takes it over (2 CPU-minutes, with shell_density: the
    infinity scene 19.5 -> 23.2 dB; all of the background's directions pre-fitted gave the ground
    below the horizon to it as well, a blurred ground without the stem's shadow). 0: off; None
    (auto): 300 where ``shell_density`` is on, else 0."""
    checkpoint_every: int = 500
    """Write the resume checkpoint every so many steps."""
    seed: int = 0
    device: str = "auto"
    """cpu, cuda, cuda:N or auto."""
    threads: int = 0
    """CPU threads for torch (0: the cores this process may run on, os.sched_getaffinity)."""
    model: FieldConfig = field(default_factory=FieldConfig)
    """Model sizes (a preset fills them unless set)."""

    def __post_init__(self) -> None:
        """Every check of a setting lives here, so the Python API gets them as the CLI does."""
        for name, choices in (("preset", PresetName), ("background", BackgroundChoice), ("space", SpaceChoice)):
            if getattr(self, name) not in get_args(choices):
                raise InputError(f"{name} must be one of {', '.join(get_args(choices))}, got {getattr(self, name)!r}")
        if self.device not in ("auto", "cpu", "cuda") and not re.fullmatch(r"cuda:\d+", self.device):
            raise InputError(f"device must be cpu, cuda, cuda:N or auto, got {self.device!r}")
        for name in _POSITIVE_INTS:
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                raise InputError(f"{name} must be at least 1, got {v}")
        if self.bg_warmup is not None and self.bg_warmup < 0:
            raise InputError(f"bg_warmup must not be negative, got {self.bg_warmup}")
        if self.dist_weight is not None and self.dist_weight < 0:
            raise InputError(f"dist_weight must not be negative, got {self.dist_weight}")
        for name in ("far_steps", "occ_weight", "occ_k", "holdout", "threads", "early_stop",
                     "weight_decay"):
            if getattr(self, name) < 0:
                raise InputError(f"{name} must not be negative, got {getattr(self, name)}")
        for name in ("lr", "downscale", "bound_scale", "far"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)}")
        if self.minutes is not None and not self.minutes > 0:
            raise InputError(f"minutes must be positive, got {self.minutes}")
        if self.grid_decay is not None and not 0 < self.grid_decay <= 1:
            raise InputError(f"grid_decay must be in (0, 1], got {self.grid_decay}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["box"] = None if self.box is None else list(self.box)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NerfSettings:
        names = {f.name for f in fields(cls)}
        kw = {k: v for k, v in d.items() if k in names and k != "model"}
        if kw.get("box") is not None:
            kw["box"] = tuple(kw["box"])
        return cls(model=FieldConfig.from_dict(d.get("model", {})), **kw)


@dataclass(frozen=True)
class Preset:
    """Sizes and schedule of a preset: they fill the settings left unset (None) and the model
    sizes the user did not give."""

    steps: int
    batch_rays: int
    march_steps: int
    grid_res: int
    lr_decay_steps: int
    grid_warmup: int
    grid_decay: float
    grid_every: int
    model: FieldConfig = field(default_factory=FieldConfig)


PRESETS: dict[str, Preset] = {
    "quick": Preset(steps=300, batch_rays=1024, march_steps=256, grid_res=32, lr_decay_steps=300,
                    grid_warmup=16, grid_decay=0.7, grid_every=8,
                    model=FieldConfig(n_levels=8, n_features=2, log2_table=15, max_res=256, hidden=32,
                                      color_hidden=32, color_layers=1)),
    "cpu": Preset(steps=3000, batch_rays=1024, march_steps=256, grid_res=64, lr_decay_steps=3000,
                  grid_warmup=16, grid_decay=0.7, grid_every=8,
                  model=FieldConfig(n_levels=12, n_features=2, log2_table=16, max_res=1024, hidden=64,
                                    color_hidden=64, color_layers=2)),
    "ngp": Preset(steps=20000, batch_rays=8192, march_steps=1024, grid_res=128, lr_decay_steps=20000,
                  grid_warmup=256, grid_decay=0.95, grid_every=16),  # Instant-NGP's own model sizes
}
"""The presets by name ("auto": ngp on CUDA, cpu otherwise)."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda asked for but torch sees no CUDA device")
    return torch.device(name)


def resolve(settings: NerfSettings, device: torch.device, user_model: set[str] | None = None) -> NerfSettings:
    """Fill the unset settings from the preset; ``user_model`` names model fields given by the user."""
    s = NerfSettings.from_dict(settings.to_dict())
    preset = s.preset if s.preset != "auto" else ("ngp" if device.type == "cuda" else "cpu")
    s.preset = preset
    p = PRESETS[preset]
    for f in fields(Preset):
        if f.name != "model" and getattr(s, f.name) is None:
            if f.name == "steps" and s.minutes is not None:
                continue  # --minutes alone: train for the time given
            setattr(s, f.name, getattr(p, f.name))
    # a model size the user gave stands: named in user_model, or (from the Python API) set away
    # from Instant-NGP's default
    default = FieldConfig()
    given = user_model if user_model is not None else {
        f.name for f in fields(FieldConfig) if getattr(s.model, f.name) != getattr(default, f.name)}
    for f in fields(FieldConfig):
        if f.name not in given and f.name != "background":
            setattr(s.model, f.name, getattr(p.model, f.name))
    if s.lr_decay_steps is None:
        s.lr_decay_steps = s.steps or 3000
    if s.steps is None and s.minutes is None:
        raise InputError("give --steps or --minutes")
    return s


def default_threads() -> int:
    """The cores this process may run on (``os.sched_getaffinity``: a batch job's cgroup or
    ``taskset`` share, not the whole machine's). Not the load average: a run must not get fewer
    threads because of what else ran a minute ago (issue 14); ``--threads`` sets it."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@dataclass
class StepInfo:
    step: int
    total: int | None
    loss: float
    psnr: float
    train_seconds: float
    samples_per_ray: float


@dataclass
class TrainResult:
    out: Path
    metrics: dict[str, Any]
    model: NerfModel


class Trainer:
    """One training run: data, model, optimiser and the loop (resumable)."""

    def __init__(self, transforms: str | Path, out: str | Path, settings: NerfSettings,
                 user_model: set[str] | None = None, resume: bool = False) -> None:
        self.started = time.perf_counter()
        """When the run began (wall): --minutes bounds the run from here, evaluation included."""
        self.transforms = Path(transforms)
        self.out = Path(out)
        self.device = resolve_device(settings.device)
        ck = None
        if resume:
            ck = self._resume_checkpoint()
            stored = NerfSettings.from_dict(ck["settings"])
            if "space" not in ck["settings"]:  # written before contraction existed: a box-only field
                stored.space = "box"
            if "shell_density" not in ck["settings"]:  # written before it existed: world density
                stored.shell_density = False
            if "appearance" not in ck["settings"]:  # written before it existed: no colour maps
                stored.appearance = False
            # a resumed run keeps its model and schedule; only the stopping rule may change
            stored.steps, stored.minutes = settings.steps, settings.minutes
            stored.device, stored.threads = settings.device, settings.threads
            if stored.steps is None and stored.minutes is None:
                stored.steps = int(ck["settings"]["steps"] or 0) or None
                stored.minutes = ck["settings"]["minutes"]
            settings = stored
        if ck is not None:  # the stored model sizes stand
            user_model = {f.name for f in fields(FieldConfig)}
        self.settings = s = resolve(settings, self.device, user_model)
        self.threads = s.threads if s.threads > 0 else default_threads()
        """The torch threads this run uses (written to metrics.json and config.json)."""
        torch.set_num_threads(self.threads)
        views = load_views(self.transforms, s.downscale)
        train_idx, test_idx = split(len(views), s.holdout)
        if not train_idx:
            raise InputError("no frames left to train on", self.transforms)
        if s.train_views is not None and 0 < s.train_views < len(train_idx):
            pick = np.linspace(0, len(train_idx) - 1, s.train_views).round().astype(int)
            train_idx = [train_idx[i] for i in pick]
        self.train_views = [views[i] for i in train_idx]
        self.test_views = [views[i] for i in test_idx]
        if ck is not None:
            self.box = SceneBox(np.asarray(ck["box"]["min"], np.float64), float(ck["box"]["side"]))
        else:
            self.box = scene_box(np.stack([v.c2w for v in views]), s.bound_scale, s.box)
        alpha = any(v.image.shape[2] == 4 for v in views)
        s.model.background = s.background if s.background != "auto" else ("random" if alpha else "learned")
        if s.space == "auto":
            s.space = "contract" if s.model.background == "learned" else "box"
        if s.dist_weight is None:
            s.dist_weight = DIST_WEIGHT if s.space == "contract" else 0.0
        if s.shell_density is None:  # the shell holds only what lies beyond most of the way to the cameras
            s.shell_density = s.space == "contract" and s.box is None
        if s.bg_warmup is None:
            s.bg_warmup = BG_WARMUP if s.shell_density else 0
        opts = RenderOptions(n_steps=int(s.march_steps or 512), early_stop=s.early_stop, occ_k=s.occ_k,
                             space=s.space, far_steps=s.far_steps, far=s.far, shell_density=bool(s.shell_density),
                             distortion=s.dist_weight > 0)
        torch.manual_seed(s.seed)  # the initial weights: the same seed gives the same run
        self.model = NerfModel(s.model, self.box, opts, int(s.grid_res or 64), self.device)
        self.model.grid.decay = float(s.grid_decay or 0.95)
        self.bank = RayBank(self.train_views, self.box, self.device)
        self.appearance = ViewAppearance(len(self.train_views)).to(self.device) if s.appearance else None
        """The training views' colour maps (``appearance``), or None."""
        mlp_params = [p for n, p in self.model.field.named_parameters() if not n.startswith("encoding.")]
        mlp_params += list(self.model.background.parameters())
        groups: list[dict[str, Any]] = [{"params": [self.model.field.encoding.embeddings], "weight_decay": 0.0},
                                        {"params": mlp_params, "weight_decay": s.weight_decay}]
        if self.appearance is not None:
            groups.append({"params": list(self.appearance.parameters()), "weight_decay": 0.0})
        self.opt = torch.optim.Adam(groups, lr=s.lr, betas=(0.9, 0.99), eps=1e-15)
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(s.seed)
        self.step, self.train_seconds, self.train_cpu_seconds = 0, 0.0, 0.0
        self.stop_requested = False  # a callback may set this to end the run after the current step
        self.eval_estimate: float | None = None
        """Seconds the held-out evaluation is expected to take (timed on a sample of its rays)."""
        self.stopped_for_eval = False
        self._probe = self._probe_rays(s.seed)
        self._next_probe = 6.0 * (s.minutes or 0.0)  # a tenth of the budget: the grid has culled by then
        self.samples, self.candidates, self.after_grid, self.rays = 0, 0, 0, 0
        if ck is not None:
            self.model.load_state_dict(ck["model"])
            if self.appearance is not None:
                self.appearance.load_state_dict(ck["appearance"])
            self.opt.load_state_dict(ck["optimizer"])
            self.gen.set_state(ck["rng"].cpu() if self.device.type == "cpu" else ck["rng"])
            self.step, self.train_seconds = int(ck["step"]), float(ck["train_seconds"])
            self.train_cpu_seconds = float(ck.get("train_cpu_seconds", 0.0))
            st = ck.get("stats", {})
            self.samples, self.candidates = int(st.get("samples", 0)), int(st.get("candidates", 0))
            self.after_grid, self.rays = int(st.get("after_grid", 0)), int(st.get("rays", 0))
            log.info(f"resumed {self.out} at step {self.step} ({self.train_seconds:.0f} s trained)")

    # -- checkpoints ---------------------------------------------------------------------------
    def _resume_checkpoint(self) -> dict[str, Any]:
        from phenocli.io.checkpoint import read_checkpoint

        for name in (PARTIAL_NAME, CHECKPOINT_NAME):
            if (self.out / name).is_file():
                return read_checkpoint(self.out / name, map_location=self.device)
        raise InputError(f"--resume: no {PARTIAL_NAME} or {CHECKPOINT_NAME} to resume from", self.out)

    def checkpoint_payload(self) -> dict[str, Any]:
        return {"step": self.step, "train_seconds": self.train_seconds, "train_cpu_seconds": self.train_cpu_seconds,
                "settings": self.settings.to_dict(),
                "field_config": self.settings.model.to_dict(), "box": self.box.to_dict(),
                "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                "appearance": None if self.appearance is None else self.appearance.state_dict(),
                "rng": self.gen.get_state(),
                "stats": {"samples": self.samples, "candidates": self.candidates, "after_grid": self.after_grid,
                          "rays": self.rays},
                "frames": {"train": [v.name for v in self.train_views], "test": [v.name for v in self.test_views]}}

    def save(self, name: str = PARTIAL_NAME) -> Path:
        from phenocli.io.checkpoint import write_checkpoint

        path = self.out / name
        write_checkpoint(path, self.checkpoint_payload())
        return path

    # -- the loop ------------------------------------------------------------------------------
    def lr_at(self, step: int) -> float:
        s = self.settings
        return s.lr * max(1.0 / 30.0, 0.1 ** (step / float(s.lr_decay_steps or 1)))

    def done(self) -> bool:
        s = self.settings
        if s.steps is not None and self.step >= s.steps:
            return True
        if s.minutes is None:
            return False
        return self.train_seconds >= 60.0 * s.minutes or self._out_of_time_for_eval()

    def _probe_rays(self, seed: int) -> tuple[torch.Tensor, torch.Tensor, int] | None:
        """``EVAL_PROBE_RAYS`` random held-out rays and the number of held-out rays (None: none)."""
        if not self.test_views:
            return None
        rng = np.random.default_rng(seed)
        os_, ds_ = [], []
        n_total = sum(v.K.w * v.K.h for v in self.test_views)
        for v in self.test_views:
            n = v.K.w * v.K.h
            pick = torch.from_numpy(rng.choice(n, min(n, max(1, EVAL_PROBE_RAYS * n // n_total)), replace=False))
            o, d = view_rays(v, self.box)
            os_.append(o[pick])
            ds_.append(d[pick])
        return torch.cat(os_).to(self.device), torch.cat(ds_).to(self.device), n_total

    def estimate_eval_seconds(self) -> float | None:
        """Wall seconds that evaluating the held-out views would take now: a sample of their rays
        rendered and timed, scaled to all of them (None without held-out views)."""
        if self._probe is None:
            return None
        o, d, n_total = self._probe
        m = self.model
        m.field.eval()
        # as the evaluation renders: chunks on one worker per torch thread (NerfModel.render_views)
        step = max(1, -(-len(o) // m.default_workers()))
        t0 = time.perf_counter()
        m.render_chunks([(o, d)], [None], [(0, i) for i in range(0, len(o), step)], step)
        seconds = time.perf_counter() - t0
        m.field.train()
        return seconds * n_total / len(o) * EVAL_PROBE_SAFETY + EVAL_FIXED_S

    def _out_of_time_for_eval(self) -> bool:
        """--minutes with held-out views: would evaluating them now end the run past
        ``minutes + EVAL_ALLOWANCE_MIN``? Timed every tenth of the training budget."""
        s = self.settings
        if self._probe is None or s.minutes is None:
            return False
        if self.step < int(s.grid_warmup or 0) + 2 * int(s.grid_every or 16):
            return False  # the grid still holds every cell: rendering now is far slower than at the end
        budget = 60.0 * s.minutes
        if self.train_seconds >= self._next_probe:
            self.eval_estimate = self.estimate_eval_seconds()
            self._next_probe = self.train_seconds + budget / 10
        elapsed = time.perf_counter() - self.started
        if self.eval_estimate is not None and elapsed + self.eval_estimate >= budget + 60.0 * EVAL_ALLOWANCE_MIN:
            self.stopped_for_eval = True
            return True
        return False

    def fit_background(self, steps: int, batch: int = 4096) -> None:
        """The learned background alone, fitted to the training rays (``bg_warmup``): in
        contracted space those that look above the horizon (up is the cameras' mean up axis)."""
        from phenocli.meshing.ground import up_vector

        bg = self.model.background
        opt = torch.optim.Adam(bg.parameters(), lr=self.settings.lr, betas=(0.9, 0.99), eps=1e-15)
        up = torch.as_tensor(up_vector(np.stack([v.c2w for v in self.train_views])), dtype=torch.float32,
                             device=self.device)
        for _ in range(steps):
            _, d, target = self.bank.sample(batch, self.gen)
            # contracted space: only the sky is at infinity, the ground below the horizon is the
            # field's; in a box everything outside it is the background's, the ground included
            w = (d @ up > 0).float() if self.settings.space == "contract" else torch.ones_like(d[:, 0])
            loss = torch.sum(w[:, None] * (bg(d) - target[:, :3]) ** 2) / w.sum().clamp_min(1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    def train_step(self) -> tuple[float, float, int]:
        """One step; returns (loss, batch PSNR, samples evaluated)."""
        s, m = self.settings, self.model
        if self.step > 0 and self.step % int(s.grid_every or 16) == 0:
            warm = self.step < int(s.grid_warmup or 0)
            m.update_grid(self.gen, all_cells=warm, cull=not warm,
                          relative=not s.shell_density or self.step < GRID_RELATIVE_WARMUPS * int(s.grid_warmup or 0))
        o, d, target, view = self.bank.sample_views(int(s.batch_rays or 1024), self.gen)
        jitter = torch.rand(o.shape[0], generator=self.gen, device=self.device)
        bg = None
        if target.shape[1] == 4:  # RGBA: composite the truth over the background the model renders
            a = target[:, 3:]
            if m.background.kind == "random":
                bg = torch.rand(o.shape[0], 3, generator=self.gen, device=self.device)
            else:
                bg = m.background(d).detach()
            target = target[:, :3] * a + bg * (1 - a)
        out = render_rays(m.field, m.background, m.grid, o, d, m.render_options, jitter=jitter, bg=bg)
        rgb = out.rgb if self.appearance is None else self.appearance(out.rgb, view)
        mse = torch.mean((rgb - target) ** 2)
        loss = mse + s.occ_weight * out.occ if s.occ_weight > 0 else mse
        if out.dist is not None:
            loss = loss + float(s.dist_weight or 0.0) * out.dist
        for g in self.opt.param_groups:
            g["lr"] = self.lr_at(self.step)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.step += 1
        self.samples += out.n_samples
        self.candidates += out.n_candidates
        self.after_grid += out.n_after_grid
        self.rays += o.shape[0]
        mse_v = float(mse.detach())
        return float(loss.detach()), -10 * math.log10(max(mse_v, 1e-10)), out.n_samples

    def run(self, callback: Callable[[StepInfo, Trainer], None] | None = None) -> None:
        """Train until ``steps`` or ``minutes``; checkpoint every ``checkpoint_every`` steps.

        ``callback`` runs after each step; its time is not counted as training time.
        """
        s = self.settings
        self.model.field.train()
        self.stop_requested = False
        if self.step == 0 and (s.bg_warmup or 0) > 0 and self.model.background.kind == "learned":
            t0, c0 = time.perf_counter(), time.process_time()
            self.fit_background(int(s.bg_warmup or 0))
            self.train_seconds += time.perf_counter() - t0
            self.train_cpu_seconds += time.process_time() - c0
        while not self.done() and not self.stop_requested:
            t0, c0 = time.perf_counter(), time.process_time()
            loss, p, _ = self.train_step()
            if not math.isfinite(loss):
                raise RunError(f"training diverged at step {self.step} (loss {loss}); try a lower --lr")
            if self.step % s.checkpoint_every == 0:
                self.save()
            self.train_seconds += time.perf_counter() - t0
            self.train_cpu_seconds += time.process_time() - c0
            if callback is not None:
                callback(StepInfo(self.step, s.steps, loss, p, self.train_seconds,
                                  self.samples / max(self.rays, 1)), self)

    # -- evaluation and outputs ----------------------------------------------------------------
    def evaluate(self, views: list[View] | None = None, keep_images: bool = False) -> dict[str, Any]:
        """PSNR and SSIM of the held-out views (RGBA truths are composited over white)."""
        views = self.test_views if views is None else views
        self.model.field.eval()
        per: list[dict[str, Any]] = []
        images = []
        white = [v.image.shape[2] == 4 or self.model.background.kind == "random" for v in views]
        renders = self.model.render_views(views, bg=[1.0 if w else None for w in white])
        for v, r in zip(views, renders, strict=True):
            alpha = v.image.shape[2] == 4
            truth = v.image[:, :, :3] * v.image[:, :, 3:] + (1 - v.image[:, :, 3:]) if alpha else v.image
            per.append({"frame": v.name, "psnr": psnr(r["rgb"], truth), "ssim": ssim(r["rgb"], truth),
                        "psnr_aligned": psnr(color_aligned(r["rgb"], truth), truth)})
            if keep_images:
                images.append((r["rgb"], truth))
        self.model.field.train()
        out: dict[str, Any] = {"psnr_test": statistics.fmean(q["psnr"] for q in per) if per else None,
                               "ssim_test": statistics.fmean(q["ssim"] for q in per) if per else None,
                               "psnr_test_aligned": statistics.fmean(q["psnr_aligned"] for q in per) if per else None,
                               "per_frame": per}
        if keep_images:
            out["images"] = images
        return out

    def throughput(self) -> dict[str, Any]:
        rays = max(self.rays, 1)
        return {"samples_per_second": self.samples / max(self.train_seconds, 1e-9),
                "samples_per_cpu_second": self.samples / max(self.train_cpu_seconds, 1e-9),
                "rays_per_second": self.rays / max(self.train_seconds, 1e-9),
                "samples_per_ray": self.samples / rays,
                "candidates_per_ray": self.candidates / rays,
                "after_grid_per_ray": self.after_grid / rays,
                "grid_occupied": self.model.grid.fraction()}

    def write_outputs(self) -> dict[str, Any]:
        """Final checkpoint, evaluation, renders, config.json and metrics.json (each atomic)."""
        from phenocli.io.atomic import atomic_dir, write_json

        t0 = time.perf_counter()
        ev = self.evaluate(keep_images=True)
        eval_seconds = time.perf_counter() - t0
        self.save(CHECKPOINT_NAME)
        with atomic_dir(self.out / "renders") as tmp:
            for (rgb, truth), v in zip(ev.pop("images"), self.test_views, strict=True):
                stem = Path(v.name).stem
                _write_png(tmp / f"{stem}.png", rgb)
                _write_png(tmp / f"{stem}_vs_truth.png", np.concatenate([truth, rgb], 1))
        s = self.settings
        # the views by absolute path, and from the NeRF folder (found again when the folder and its
        # views move together, or from another working directory: pheno mesh needs the cameras)
        views = self.transforms.resolve()
        from_nerf = None
        with contextlib.suppress(ValueError):  # another drive on Windows: the absolute path alone
            from_nerf = os.path.relpath(views, self.out.resolve())
        config = {"schema": CONFIG_SCHEMA, "transforms": str(views), "transforms_from_nerf": from_nerf,
                  "settings": s.to_dict(),
                  "box": self.box.to_dict(), "device": str(self.device), "threads": self.threads,
                  "n_train": len(self.train_views), "n_test": len(self.test_views),
                  "image_size": [self.train_views[0].K.w, self.train_views[0].K.h]}
        write_json(self.out / "config.json", config)
        metrics = {"schema": METRICS_SCHEMA, "psnr_test": ev["psnr_test"], "ssim_test": ev["ssim_test"],
                   "psnr_test_aligned": ev["psnr_test_aligned"],
                   "steps": self.step, "train_seconds": self.train_seconds,
                   "train_cpu_seconds": self.train_cpu_seconds, "eval_seconds": eval_seconds,
                   "eval_estimate_seconds": self.eval_estimate, "stopped_for_eval": self.stopped_for_eval,
                   "run_seconds": time.perf_counter() - self.started,
                   "device": str(self.device), "threads": self.threads,
                   "threads_given": s.threads > 0, "test_frames": [v.name for v in self.test_views],
                   "train_frames": len(self.train_views), "per_frame": ev["per_frame"], **self.throughput()}
        write_json(self.out / "metrics.json", _finite(metrics))
        (self.out / PARTIAL_NAME).unlink(missing_ok=True)
        return metrics


def _finite(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _finite(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_finite(v) for v in d]
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    from phenocli.io.atomic import atomic_path

    img = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)[:, :, ::-1]
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), img):
            raise RunError("cannot write the image", path)


def train_nerf(transforms: str | Path, out: str | Path, settings: NerfSettings, resume: bool = False,
               user_model: set[str] | None = None,
               callback: Callable[[StepInfo, Trainer], None] | None = None) -> TrainResult:
    """Train a NeRF on ``transforms`` into the folder ``out``; returns the metrics and the model."""
    tr = Trainer(transforms, out, settings, user_model=user_model, resume=resume)
    tr.out.mkdir(parents=True, exist_ok=True)
    tr.run(callback)
    metrics = tr.write_outputs()
    return TrainResult(tr.out, metrics, tr.model)


def load_trainer_model(ck: dict[str, Any], device: str = "cpu") -> NerfModel:
    return model_from_checkpoint(ck, device)
