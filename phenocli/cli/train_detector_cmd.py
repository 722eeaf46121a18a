"""``pheno train-detector``: train the learned BEV detector on generator farms, or fine-tune it on
a user's labels."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from phenocli.cli.common import Config, Quiet, Seed, Verbose, build_params, check_suffix, start, write_settings


def train_detector_command(
    ctx: typer.Context,
    output: Annotated[Path, typer.Option("-o", "--output", help="Model file to write (.pt).")],
    farms: Annotated[Optional[int], typer.Option(help="Generator farms to train on (TrainParams.farms).")] = None,
    first_seed: Annotated[Optional[int], typer.Option("--farm-seed", help="Generator seed of the first farm "
                                                      "(farm i: seed + i; TrainParams.seed).")] = None,
    labels: Annotated[Optional[Path], typer.Option(help="Fine-tune on these labels: instances.json or its "
                                                   "GeoJSON, corrected by hand (needs --map).")] = None,
    map_file: Annotated[Optional[Path], typer.Option("--map", help="The map the labels are of.")] = None,
    init: Annotated[Optional[str], typer.Option(help="Start from this model (a path, or 'default': the "
                                                "shipped one).")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Training steps (TrainParams.steps).")] = None,
    minutes: Annotated[Optional[float], typer.Option(help="Training time limit; with --steps, whichever "
                                                     "comes first.")] = None,
    device: Annotated[Optional[str], typer.Option(help="cpu, cuda, cuda:N or auto (TrainParams.device).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run of --output from its resume file.")] = False,
    verbose: Verbose = 0, quiet: Quiet = False, seed: Seed = 0, config: Config = None,
) -> None:
    """Train the learned BEV detector (a small U-Net with a CenterNet head) on farms drawn from
    the varied generator, or fine-tune it on a user's labels of their own map (only the labelled
    part of the map counts). Writes the model, <stem>.log.jsonl (losses and validation figures)
    and <stem>.settings.json; <output>.partial.pt while training (--resume continues from it).

    Every other setting (batch, tile, lr, width, levels, cache, label_margin, \\[train-detector.raster],
    \\[train-detector.augment], ...) comes from the \\[train-detector] table of --config.

    Example: pheno train-detector -o detector.pt --farms 24 --farm-seed 1 --minutes 20

    Example: pheno train-detector -o mine.pt --init default --labels fixed.geojson --map map.ply --steps 200
    """
    start(ctx, verbose, quiet, seed)
    import dataclasses

    from phenocli.log import get_logger
    from phenocli.perception.learned.train import Trainer, TrainParams

    log = get_logger("train-detector")
    check_suffix(output, "output", ".pt")
    params = build_params(TrainParams, ctx, config, farms=farms, seed=first_seed, steps=steps, minutes=minutes,
                          device=device)
    trainer = Trainer(output, params, init=init, labels=labels, map_path=map_file, resume=resume, rng_seed=seed)
    trainer.load_data(lambda k, n, rec: log.info(f"farm {k}/{n}: seed {rec['seed']}, {rec['kind']} "
                                                 f"({rec['view']}), {rec['plants']} plants, {rec['points']} points"))
    what = (f"labels {labels} over {map_file}" if labels is not None
            else f"{len(trainer.farms)} farms from seed {trainer.params.seed}")
    log.info(f"training on {what}: {trainer.total or '-'} steps of {trainer.params.batch} tiles "
             f"({trainer.params.tile} cells), device {trainer.device}")
    _train(trainer, quiet, log)
    fig = trainer.write_outputs()
    write_settings(output, ctx, {"params": dataclasses.asdict(trainer.params), "farms": trainer.farms,
                                 "init": trainer.init, "figures": fig})
    if not quiet:
        typer.echo(f"wrote {output} ({trainer.step} steps in {trainer.seconds:.0f} s on {trainer.device}; "
                   f"validation recall {fig.get('val_recall', 0):.2f}, precision {fig.get('val_precision', 0):.2f})",
                   err=True)


def _train(trainer: object, quiet: bool, log: logging.Logger) -> None:
    """The loop: a log line every 5 %, a progress bar on a terminal."""
    import sys

    from phenocli.perception.learned.train import StepInfo, Trainer

    assert isinstance(trainer, Trainer)
    total = trainer.total
    every = max(1, (total or 1000) // 20)

    def report(info: StepInfo) -> None:
        if info.step % every == 0:
            val = trainer.history[-1]
            extra = (f", validation recall {val['val_recall']:.2f} precision {val['val_precision']:.2f}"
                     if "val_recall" in val else "")
            log.info(f"step {info.step}{'/' + str(total) if total else ''}: loss {info.loss:.4f} "
                     f"(heatmap {info.parts['focal']:.4f}, boxes {info.parts['reg']:.4f}), {info.seconds:.0f} s{extra}")

    if quiet or not sys.stderr.isatty():
        trainer.run(report)
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), transient=True) as bar:
        task = bar.add_task("training", total=total, completed=trainer.step)

        def show(info: StepInfo) -> None:
            report(info)
            bar.update(task, completed=info.step, description=f"loss {info.loss:.4f}")

        trainer.run(show)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    app.command("train-detector", no_args_is_help=True)(train_detector_command)
