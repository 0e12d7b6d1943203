"""Re-seeds every RNG from (seed, rank, step) so a resumed run draws exactly what an uninterrupted one did.

The random draws of a training step (dropout, flow times t and step sizes d, anchor noise, the
consistency subset) then depend only on the global step, not on how many steps this process
has run; a checkpoint needs no RNG state and mid-epoch resume stays exact, on every rank.
"""

from __future__ import annotations

import random
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback


def step_seed(seed: int, rank: int, step: int) -> int:
    """A 63-bit seed that differs for every (seed, rank, step)."""
    ss = np.random.SeedSequence([int(seed), int(rank), int(step)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


class StepSeed(Callback):
    """Seeds torch (CPU and CUDA), numpy and random at the start of each training batch."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any, batch_idx: int) -> None:
        """Seed from the global step (the number of optimizer steps taken so far)."""
        s = step_seed(self.seed, trainer.global_rank, trainer.global_step)
        torch.manual_seed(s)  # also seeds every CUDA device
        np.random.seed(s % (2**32))
        random.seed(s)
