"""Puts the resolved run config (and its schema version) into every checkpoint Lightning writes, and into the
loggers' hyperparameters (hparams.yaml, the wandb config): data, trainer, seed and run keys beside the module's."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

from flows.checkpoint.reading import TRAINING_KIND
from flows.config.schema import SCHEMA_VERSION


class RunRecord(Callback):
    """checkpoint['kind'] = 'training', checkpoint['flows'] = {config, config_schema_version}."""

    def __init__(self, config: dict[str, Any]) -> None:
        self.config = config

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Every logger gets the whole resolved config (Lightning itself logs only the module's arguments)."""
        for logger in trainer.loggers:
            logger.log_hyperparams(self.config)
            logger.save()

    def on_save_checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict[str, Any]) -> None:
        """Add the record (flows.checkpoint.kinds.load_predictor dispatches on `kind`)."""
        checkpoint["kind"] = TRAINING_KIND
        checkpoint["flows"] = {"config": self.config, "config_schema_version": SCHEMA_VERSION}
