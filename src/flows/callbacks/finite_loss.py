"""Stops training at the first non-finite loss, saving the weights it still had (before that step).

A NaN or infinite loss makes every later step NaN: going on wastes the run and overwrites good
checkpoints with NaN weights. The check runs in `on_before_backward`, before the optimizer step,
so the checkpoint written holds the last finite weights. Under DDP the ranks agree (any rank's
non-finite loss stops all of them at the same step).
"""

from __future__ import annotations

import os
from pathlib import Path

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback


class NonFiniteLossError(RuntimeError):
    """Training stopped: the loss was NaN or infinite (names the step and the checkpoint saved)."""


class FiniteLossGuard(Callback):
    """Raise NonFiniteLossError (after saving `path`) at the first non-finite training loss."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def on_before_backward(self, trainer: pl.Trainer, pl_module: pl.LightningModule, loss: torch.Tensor) -> None:
        """Check the loss before it reaches the weights."""
        bad = not bool(torch.isfinite(loss.detach()).all())
        if trainer.world_size > 1:
            bad = trainer.strategy.reduce_boolean_decision(bad, all=False)
        if not bad:
            return
        value = float(loss.detach().float().flatten()[0]) if loss.numel() else float("nan")
        trainer.save_checkpoint(str(self.path))
        raise NonFiniteLossError(
            f"training loss is {value} at step {trainer.global_step} (epoch {trainer.current_epoch}): stopped; "
            f"the last finite weights (before this step) are saved in {self.path}"
        )
