"""Writes the inference checkpoint (EMA weights + config + normalisation, no optimizer) at the end of fit
(`export/flows.ckpt`) and on each new best validation score (`export/best.ckpt`)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

from flows.checkpoint.export import export_inference_checkpoint


def _data_schema_version(trainer: pl.Trainer) -> Any:
    dm = getattr(trainer, "datamodule", None)
    try:
        return dm.dataset("train").manifest.get("schema_version") if dm is not None else None
    except (AttributeError, KeyError, OSError):
        return None


class InferenceExport(Callback):
    """Export on rank 0; the config comes from the RunRecord callback of the same trainer."""

    def __init__(self, final_path: str | os.PathLike, best_path: str | os.PathLike | None = None,
                 monitor: str = "val/mAP", mode: str = "max") -> None:
        if mode not in ("max", "min"):
            raise ValueError(f"callbacks.checkpoint.mode must be max or min, got {mode!r}")
        self.final_path = Path(final_path)
        self.best_path = Path(best_path) if best_path is not None else None
        self.monitor, self.mode = monitor, mode
        self.best_score: float | None = None

    @staticmethod
    def _config(trainer: pl.Trainer) -> dict[str, Any]:
        from flows.callbacks.run_record import RunRecord

        for cb in trainer.callbacks:
            if isinstance(cb, RunRecord):
                return cb.config
        return {}

    def _export(self, trainer: pl.Trainer, pl_module: pl.LightningModule, path: Path) -> None:
        if not trainer.is_global_zero:
            return
        extra = {"global_step": int(trainer.global_step), "epoch": int(trainer.current_epoch),
                 "data_schema_version": _data_schema_version(trainer)}
        export_inference_checkpoint(path, pl_module, self._config(trainer), extra)

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Export when the monitored value improved."""
        if self.best_path is None or trainer.sanity_checking or trainer.fast_dev_run:
            return
        value = trainer.callback_metrics.get(self.monitor)
        if value is None:
            return
        score = float(value)
        if math.isnan(score):
            return
        better = self.best_score is None or (score > self.best_score if self.mode == "max" else score < self.best_score)
        if better:
            self.best_score = score
            self._export(trainer, pl_module, self.best_path)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """The final weights."""
        self._export(trainer, pl_module, self.final_path)

    def state_dict(self) -> dict[str, Any]:
        """Best score so far (restored on resume, so a resumed run exports only real improvements)."""
        return {"best_score": self.best_score}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the best score."""
        self.best_score = state_dict.get("best_score")
