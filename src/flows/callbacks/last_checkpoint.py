"""Writes last.ckpt at the final training batch when `trainer.max_steps` ends the run.

Saved from `on_train_batch_end` the loop state is one Lightning resumes mid-epoch exactly; a save
after `fit` returns would mark the interrupted epoch as finished. (Runs that end by max_epochs
are saved after fit by `flows.train.fit`, at the epoch boundary.)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback


class FinalStepCheckpoint(Callback):
    """Save `path` once `global_step` reaches `max_steps`."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.saved = False

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        """Save at the step that reaches max_steps."""
        if trainer.max_steps > 0 and trainer.global_step >= trainer.max_steps and not trainer.fast_dev_run:
            trainer.save_checkpoint(str(self.path))
            self.saved = True
