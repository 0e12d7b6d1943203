"""The last training step's metrics always reach the loggers (Lightning logs every `log_every_n_steps` only)."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
from lightning.fabric.utilities.apply_func import convert_tensors_to_scalars
from lightning.pytorch.callbacks import Callback


class LastStepLog(Callback):
    """Keeps the metrics of each step Lightning does not log; at the end of fit, logs the final one if it was not.

    A 4-step smoke run with log_every_n_steps=10 otherwise leaves no metrics.csv at all.
    """

    def __init__(self) -> None:
        self.pending: tuple[dict[str, Any], int, int] | None = None

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        """Remember this step's logged values when Lightning is about to skip them (the same test it applies)."""
        connector = trainer._logger_connector
        if trainer.fit_loop._should_accumulate() or connector.should_update_logs or not trainer.loggers:
            self.pending = None
            return
        # the step number Lightning itself gives these metrics (counted before this batch's increment)
        step = trainer.fit_loop.epoch_loop._batches_that_stepped
        self.pending = (dict(connector.metrics["log"]), step, trainer.current_epoch)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Log the final step's metrics when its step was not a logging step."""
        if self.pending is None:
            return
        metrics, step, epoch = self.pending
        self.pending = None
        scalars = convert_tensors_to_scalars(metrics)
        if not scalars:
            return
        scalars.setdefault("epoch", epoch)
        for logger in trainer.loggers:
            logger.log_metrics(scalars, step=step)
            logger.save()
