"""Latency of one-step inference: ms/scene, ms/agent and FPS, warm-up excluded, CUDA-synchronised.

`measure_latency` is the measurement (used by `flows profile` too); `LatencyProfiler` runs it on a
few fixed validation batches after each validation epoch and logs `latency/*`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.no_grad()
def measure_latency(run: Callable[[dict], Any], batches: Sequence[dict], warmup: int = 2, repeats: int = 3) -> dict[str, float]:
    """Time `run(batch)` over `batches` `repeats` times after `warmup` untimed passes.

    Returns ms_per_scene, ms_per_agent (per predicted target), fps (scenes/s), ms_per_batch and
    the counts; the clock is read after a device synchronisation so queued GPU work is counted.
    """
    if not batches:
        raise ValueError("measure_latency needs at least one batch")
    device = batches[0]["agent_pose"].device
    for i in range(max(warmup, 0)):
        run(batches[i % len(batches)])
    _sync(device)
    scenes = sum(int(b["target_mask"].shape[0]) for b in batches) * repeats
    agents = sum(int(b["target_mask"].sum()) for b in batches) * repeats
    start = time.perf_counter()
    for _ in range(repeats):
        for b in batches:
            run(b)
    _sync(device)
    elapsed = time.perf_counter() - start
    return {
        "ms_per_scene": 1000.0 * elapsed / max(scenes, 1),
        "ms_per_agent": 1000.0 * elapsed / max(agents, 1),
        "fps": scenes / elapsed if elapsed > 0 else float("inf"),
        "ms_per_batch": 1000.0 * elapsed / (repeats * len(batches)),
        "scenes": float(scenes),
        "agents": float(agents),
    }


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
