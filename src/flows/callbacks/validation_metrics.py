"""Official WOMD metrics of the one-step (NMS'd) predictions, each validation and test epoch."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn

from flows.metrics.ground_truth import from_batch
from flows.metrics.motion_metrics import MotionMetrics
from flows.metrics.report import flat_metrics, format_table
from flows.model.frames import predictions_in_scene_frame


class ValidationMetrics(Callback):
    """Feeds `validation_step`/`test_step` outputs to `MotionMetrics`; logs `val/mAP`, `val/VEHICLE_8s/mAP`, ...

    The metric state is synchronised across DDP ranks by torchmetrics in `compute()`; the table is
    printed on rank zero. `last_report` keeps the last epoch's full report dict.
    """

    def __init__(self, print_table: bool = True) -> None:
        super().__init__()
        self.print_table = print_table
        self.metric = MotionMetrics()
        self.last_report: dict | None = None
        self._warned = False

    def _start(self, pl_module: pl.LightningModule) -> None:
        self.metric = self.metric.to(pl_module.device)
        self.metric.reset()

    def _batch(self, outputs: Any, batch: dict) -> None:
        if not isinstance(outputs, dict) or "trajectory" not in outputs:
            return
        if "gt" not in batch:
            if not self._warned:
                rank_zero_warn("ValidationMetrics: batch has no `gt` (test split?); metrics skipped")
                self._warned = True
            return
        trajectory, score = predictions_in_scene_frame(outputs, batch)
        if trajectory.shape[0]:
            self.metric.update(trajectory.detach(), score.detach(), from_batch(batch))

    def _end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, prefix: str) -> None:
        if trainer.sanity_checking:
            self.metric.reset()
            return
        report = self.metric.compute()
        self.last_report = report
        for name, value in flat_metrics(report, prefix).items():
            # Already reduced across ranks by the metric: no further sync.
            pl_module.log(name, value, sync_dist=False, rank_zero_only=False)
        if self.print_table and report["breakdowns"]:
            rank_zero_info(f"\n{prefix} metrics (epoch {trainer.current_epoch}):\n{format_table(report)}")
        self.metric.reset()

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._start(pl_module)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._batch(outputs, batch)

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._end(trainer, pl_module, "val")

    def on_test_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._start(pl_module)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0) -> None:
        self._batch(outputs, batch)

    def on_test_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._end(trainer, pl_module, "test")
