"""Latency of one-step inference: ms/scene, ms/agent and FPS, warm-up excluded, CUDA-synchronised.

`LatencyProfiler` runs `flows.metrics.latency.measure_latency` (also used by `flows profile`) on a
few fixed validation batches after each validation epoch and logs `latency/*`.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

from flows.metrics.latency import measure_latency


class LatencyProfiler(Callback):
    """Caches the first `num_batches` validation batches; after each validation epoch times the eval predict."""

    def __init__(self, num_batches: int = 2, warmup: int = 2, repeats: int = 3) -> None:
        self.num_batches, self.warmup, self.repeats = num_batches, warmup, repeats
        self._batches: list[dict] = []
        self.last: dict[str, float] | None = None

    def on_validation_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any,
                                batch: Any, batch_idx: int, dataloader_idx: int = 0) -> None:
        """Keep the first batches (already on the module's device)."""
        if len(self._batches) < self.num_batches and dataloader_idx == 0:
            self._batches.append(batch)

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Measure and log (rank-local; not synchronised across ranks)."""
        if trainer.sanity_checking or not self._batches:
            return
        was_training = pl_module.training
        pl_module.eval()
        self.last = measure_latency(lambda b: pl_module.validation_step(b, 0), self._batches, self.warmup, self.repeats)
        pl_module.train(was_training)
        for key in ("ms_per_scene", "ms_per_agent", "fps"):
            pl_module.log(f"latency/{key}", self.last[key], on_epoch=True, sync_dist=False, rank_zero_only=True)
