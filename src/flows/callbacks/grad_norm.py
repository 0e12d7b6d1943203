"""Logs the global L2 norm of the gradients (before clipping) as `train/grad_norm`."""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback


class GradNormLogger(Callback):
    """One scalar per optimizer step; Lightning calls this hook before it clips."""

    def on_before_optimizer_step(self, trainer: pl.Trainer, pl_module: pl.LightningModule, optimizer: torch.optim.Optimizer) -> None:
        """Norm over every parameter that has a gradient."""
        norms = [p.grad.detach().norm(2) for p in pl_module.parameters() if p.grad is not None]
        if not norms:
            return
        total = torch.linalg.vector_norm(torch.stack(norms).float(), 2)
        pl_module.log("train/grad_norm", total, on_step=True, on_epoch=False, batch_size=1)
