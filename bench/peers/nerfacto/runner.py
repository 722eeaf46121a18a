"""nerfacto on a transforms.json for a CPU-time budget, in nerfstudio's own venv (not phenocli's).

Run by ``bench/bench_nerf.py --peer nerfacto`` with the peer venv's python::

    <venv>/bin/python bench/peers/nerfacto/runner.py DATA OUT --cpu-seconds 120 --threads 1

What it does is ``ns-train nerfacto`` (the same TrainerConfig, pipeline, optimisers and training
callbacks, iteration by iteration, as ``Trainer.train``) with these changes, all said here:

- the budget: training stops once the process has used ``--cpu-seconds`` of CPU (or
  ``--wall-seconds``), the same clock as phenocli's bench; ``ns-train`` has only an iteration limit;
- CPU: ``machine.device_type cpu``, ``mixed_precision off``, ``implementation torch`` (there is no
  tiny-cuda-nn on CPU), ``--threads`` torch threads;
- the data manager is nerfstudio's ``VanillaDataManager`` rather than the ``ParallelDataManager``
  of the method config, whose worker process would use CPU outside the budget's clock;
- ``--rays`` rays a batch (1024 by default, as in issue 14; nerfacto's own is 4096);
- the split: ``eval_mode interval`` with ``eval_interval`` = phenocli's holdout (8): the same
  held-out frames (every 8th from the first) as ``pheno train-nerf``;
- LPIPS is stubbed: torchmetrics' LPIPS downloads its weights when nerfacto builds its model,
  which fails offline. LPIPS is only a metric (never in the loss), so training is unchanged, and
  our bench does not report it;
- no viewer.

The held-out views are rendered with ``model.get_outputs_for_camera`` and written as PNGs in
``OUT/renders/<frame stem>.png``; ``OUT/result.json`` has steps, seconds and the frames. PSNR and
SSIM are measured by the bench with phenocli's metrics, the same code for both methods.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def _stub_lpips() -> None:
    import torch
    import torchmetrics.image.lpip as lpip

    class NoLPIPS(torch.nn.Module):
        """Stands in for torchmetrics' LPIPS (its weights cannot be downloaded offline)."""

        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__()

        def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.zeros((), device=a.device)

    lpip.LearnedPerceptualImagePatchSimilarity = NoLPIPS  # type: ignore[misc,assignment]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("data", type=Path, help="transforms.json")
    ap.add_argument("out", type=Path)
    ap.add_argument("--cpu-seconds", type=float)
    ap.add_argument("--wall-seconds", type=float)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--holdout", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    _stub_lpips()
    from nerfstudio.configs.method_configs import method_configs
    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
    from nerfstudio.engine.callbacks import TrainingCallbackLocation
    from nerfstudio.utils import writer

    cfg = method_configs["nerfacto"]
    parser = cfg.pipeline.datamanager.dataparser
    parser.data = args.data
    parser.eval_mode = "interval"
    parser.eval_interval = args.holdout
    parser.downscale_factor = 1
    cfg.pipeline.datamanager = VanillaDataManagerConfig(dataparser=parser, train_num_rays_per_batch=args.rays,
                                                        eval_num_rays_per_batch=args.rays)
    cfg.pipeline.model.implementation = "torch"
    cfg.pipeline.model.eval_num_rays_per_chunk = 1 << 13
    cfg.machine.device_type = "cpu"
    cfg.machine.seed = args.seed
    cfg.mixed_precision = False
    cfg.vis = "tensorboard"
    cfg.output_dir = args.out
    cfg.data = args.data
    cfg.set_timestamp()
    trainer = cfg.setup(local_rank=0, world_size=1)
    trainer.setup()
    pipeline = trainer.pipeline
    pipeline.train()
    step, cpu0, wall0 = 0, time.process_time(), time.perf_counter()

    def spent() -> bool:
        return ((args.cpu_seconds is not None and time.process_time() - cpu0 >= args.cpu_seconds)
                or (args.wall_seconds is not None and time.perf_counter() - wall0 >= args.wall_seconds))

    while not spent():
        for cb in trainer.callbacks:
            cb.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        loss, _, _ = trainer.train_iteration(step)
        for cb in trainer.callbacks:
            cb.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        step += 1
        if step % 100 == 0:
            print(f"nerfacto step {step}: loss {float(loss):.4f}, {time.process_time() - cpu0:.0f} s cpu", flush=True)
    train_cpu, train_wall = time.process_time() - cpu0, time.perf_counter() - wall0
    writer.EVENT_STORAGE.clear()
    import cv2

    pipeline.eval()
    ds = pipeline.datamanager.eval_dataset
    (args.out / "renders").mkdir(parents=True, exist_ok=True)
    t0, c0 = time.perf_counter(), time.process_time()
    frames = []
    with torch.no_grad():
        for i in range(len(ds)):
            cam = ds.cameras[i: i + 1].to(pipeline.device)
            rgb = pipeline.model.get_outputs_for_camera(cam)["rgb"].clamp(0, 1).cpu().numpy()
            name = Path(ds.image_filenames[i]).name
            img = (rgb * 255 + 0.5).astype(np.uint8)[:, :, ::-1]
            cv2.imwrite(str(args.out / "renders" / (Path(name).stem + ".png")), img)
            frames.append(name)
    result = {"method": "nerfacto", "steps": step, "train_cpu_seconds": train_cpu, "train_seconds": train_wall,
              "eval_seconds": time.perf_counter() - t0, "eval_cpu_seconds": time.process_time() - c0,
              "threads": torch.get_num_threads(), "rays_per_batch": args.rays, "eval_frames": frames,
              "lpips": "stubbed (weights cannot be downloaded offline)"}
    (args.out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
