"""Instant-NGP-style NeRF in pure PyTorch (paper section III-C): hash grid, occupancy grid,
volume rendering, the FreeNeRF occlusion term, training, evaluation, and a trained model's
density and colour queries (``load_nerf``) for mesh extraction.

Importing this package imports torch; the CLI imports it inside its command.
"""

from phenocli.nerf.model import NerfModel, load_nerf
from phenocli.nerf.train import NerfSettings, TrainResult, train_nerf

__all__ = ["NerfModel", "NerfSettings", "TrainResult", "load_nerf", "train_nerf"]
