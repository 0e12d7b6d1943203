"""Logs the global L2 norm of the gradients (before clipping) as `train/grad_norm`."""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import grad_norm


class GradNormLogger(Callback):
    """One scalar per optimizer step; Lightning calls this hook before it clips."""

    def on_before_optimizer_step(self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer: torch.optim.Optimizer) -> None:
        """Norm over every parameter that has a gradient (lightning.pytorch.utilities.grad_norm's total)."""
        total = grad_norm(pl_module, norm_type=2).get("grad_2.0_norm_total")
        if total is None:
            return
        pl_module.log("train/grad_norm", total, on_step=True, on_epoch=False, batch_size=1)
