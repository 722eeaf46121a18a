"""``pheno train-nerf``: posed images to a NeRF folder (checkpoint, config, metrics, renders)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

if TYPE_CHECKING:
    import logging

    from phenocli.nerf.train import Trainer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, config_table, parse_box, start


def train_nerf_command(
    ctx: typer.Context,
    transforms: Annotated[Path, typer.Argument(help="transforms.json (ours, nerfstudio's or instant-ngp's), "
                                               "or its folder.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="NeRF folder to write.")],
    preset: Annotated[Optional[str], typer.Option(help="quick (CPU demo), cpu, ngp (Instant-NGP sizes, CUDA), "
                                                  "auto (ngp on CUDA, cpu otherwise; the default).")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Training steps (default: the preset's).")] = None,
    minutes: Annotated[Optional[float], typer.Option(help="Training time limit; with --steps, whichever "
                                                     "comes first. With held-out views the run, their "
                                                     "evaluation included, ends within one more minute.")] = None,
    device: Annotated[Optional[str], typer.Option(help="cpu, cuda, cuda:N or auto (the default).")] = None,
    threads: Annotated[Optional[int], typer.Option(help="CPU threads (default 0: the cores this "
                                             "process may run on).")] = None,
    downscale: Annotated[Optional[float], typer.Option(help="Divide the image size by this (default 1).")] = None,
    holdout: Annotated[Optional[int], typer.Option(help="Hold out every N-th frame for evaluation "
                                                   "(default 8; 0: none).")] = None,
    space: Annotated[Optional[str], typer.Option(help="box (model the box only) or contract (the box and, "
                                                 "contracted, all space beyond: neighbours, posts, ground); auto "
                                                 "(the default): contract for photos, box for RGBA images.")] = None,
    box: Annotated[Optional[str], typer.Option(help="Scene box xmin,ymin,zmin,xmax,ymax,zmax (e.g. the "
                                               "plant's box); default: from the poses.")] = None,
    instances: Annotated[Optional[Path], typer.Option(help="instances.json: the scene box around the plant's "
                                                      "box (--plant, or the transforms' instance id).")] = None,
    plant: Annotated[Optional[int], typer.Option(help="Plant id in --instances.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --output from its last checkpoint.")] = False,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Train an Instant-NGP-style NeRF with the FreeNeRF occlusion term; evaluate on held-out views.

    Writes checkpoint.pt, config.json, metrics.json (held-out PSNR/SSIM) and renders/ into the
    folder; checkpoints during training go to checkpoint.partial.pt (--resume continues from it).

    Every other setting of phenocli.nerf.NerfSettings (lr, occ_weight, occ_k, batch_rays,
    march_steps, grid_res, bound_scale, background, space, far_steps, checkpoint_every, ...) is
    set in the \\[train-nerf] table of --config, and the model sizes in \\[train-nerf.model]
    (n_levels, n_features, log2_table, max_res, hidden, color_hidden, color_layers, ...).

    Example: pheno train-nerf plants/plant_0003/transforms.json -o nerf/plant_0003 --minutes 5
    """
    start(ctx, verbose, quiet, seed)
    from phenocli.errors import InputError
    from phenocli.log import get_logger
    from phenocli.nerf.train import NerfSettings, Trainer

    log = get_logger("train-nerf")
    if not transforms.exists():
        raise InputError("no such file", transforms)
    box_xyz = parse_box(box, "--box")
    if instances is not None:
        if box_xyz is not None:
            raise InputError("give --box or --instances, not both")
        from phenocli.nerf.data import plant_box

        box_xyz = plant_box(instances, transforms, plant)
    settings = build_params(NerfSettings, ctx, config, preset=preset, steps=steps, minutes=minutes, device=device,
                            threads=threads, downscale=downscale, holdout=holdout, space=space, box=box_xyz,
                            seed=seed)
    user_model = {k.replace("-", "_") for k in config_table(ctx, config).get("model", {})}
    trainer = Trainer(transforms, output, settings, user_model=user_model, resume=resume)
    output.mkdir(parents=True, exist_ok=True)
    s = trainer.settings
    log.info(f"{transforms}: {len(trainer.train_views)} training and {len(trainer.test_views)} held-out views "
             f"at {trainer.train_views[0].K.w}x{trainer.train_views[0].K.h}, preset {s.preset}, space {s.space}, "
             f"device {trainer.device} ({trainer.threads} threads), "
             f"{s.model.n_levels}x{s.model.n_features} levels of 2^{s.model.log2_table}")
    _train(trainer, quiet, log)
    metrics = trainer.write_outputs()
    if not quiet:
        p = metrics["psnr_test"]
        held = f"held-out PSNR {p:.2f} dB, SSIM {metrics['ssim_test']:.3f}" if p is not None else "no held-out views"
        typer.echo(f"wrote {output} ({metrics['steps']} steps in {metrics['train_seconds']:.0f} s on "
                   f"{metrics['device']}; {held})", err=True)


def _train(trainer: Trainer, quiet: bool, log: logging.Logger) -> None:
    """Run the training loop: a log line every 5 %, and a progress bar on a terminal."""
    from phenocli.nerf.train import StepInfo

    s = trainer.settings
    total = s.steps
    every = max(1, (total or 1000) // 20)

    def report(info: StepInfo) -> None:
        if info.step % every == 0:
            log.info(f"step {info.step}{'/' + str(total) if total else ''}: loss {info.loss:.5f}, "
                     f"PSNR {info.psnr:.2f} dB, {info.samples_per_ray:.1f} samples/ray, {info.train_seconds:.0f} s")

    if quiet or not _tty():
        trainer.run(lambda info, _: report(info))
    else:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeElapsedColumn(), transient=True) as bar:
            task = bar.add_task("training", total=total, completed=trainer.step)

            def show(info: StepInfo, _: Trainer) -> None:
                report(info)
                bar.update(task, completed=info.step,
                           description=f"loss {info.loss:.4f}  PSNR {info.psnr:5.2f} dB")

            trainer.run(show)


def _tty() -> bool:
    import sys

    return sys.stderr.isatty()


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("train-nerf", no_args_is_help=True)(train_nerf_command)
