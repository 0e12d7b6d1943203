"""One pass of `FlowsModel.predict` over a split, with the official WOMD metrics and wall-clock timing."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import torch

from flows.analysis.common import AnalysisInputs
from flows.metrics.ground_truth import from_batch
from flows.metrics.motion_metrics import MotionMetrics
from flows.model.frames import predictions_in_scene_frame


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def predicted_batches(inputs: AnalysisInputs, steps: int | None = None, tau: float | None = None,
                      timed: bool = False, repeats: int = 1) -> Iterator[tuple[dict, dict, float]]:
    """(batch, predict output, seconds of the predict call) for every batch; steps/tau default to the checkpoint's.

    With `timed`, the first batch is predicted once untimed first (warm-up: kernels, allocator), and
    each batch's time is the minimum over `repeats` calls (the least noisy estimate on a shared
    machine); the output kept is always the first call's, so the metrics do not depend on `repeats`.
    """
    model = inputs.model
    steps = int(inputs.inference.get("steps", 1) if steps is None else steps)
    tau = float(inputs.inference.get("tau", 0.0) if tau is None else tau)
    gen = inputs.generator()
    warm = not timed
    for batch in inputs.batches():
        if not warm:
            model.predict(batch, steps=steps, tau=tau, generator=inputs.generator(-1))
            warm = True
        _sync(inputs.device)
        t0 = time.perf_counter()
        out = model.predict(batch, steps=steps, tau=tau, generator=gen)
        _sync(inputs.device)
        best = time.perf_counter() - t0
        for r in range(1, repeats if timed else 1):
            t0 = time.perf_counter()
            model.predict(batch, steps=steps, tau=tau, generator=inputs.generator(-1 - r))
            _sync(inputs.device)
            best = min(best, time.perf_counter() - t0)
        yield batch, out, best


def gt_present(batch: dict) -> None:
    """Refuse a split without ground truth (the test split) with a clear message."""
    if "gt" not in batch:
        raise ValueError("the split has no ground truth (a test split?): the analyses need a train/val split")


def metrics_pass(inputs: AnalysisInputs, steps: int | None = None, tau: float | None = None,
                 timed: bool = False, repeats: int = 1) -> dict[str, Any]:
    """Official metrics report of one predict pass plus `seconds`, `scenes`, `ms_per_scene`."""
    metric = MotionMetrics().to(inputs.device)
    seconds, scenes, targets = 0.0, 0, 0
    for batch, out, dt in predicted_batches(inputs, steps, tau, timed, repeats):
        gt_present(batch)
        trajectory, score = predictions_in_scene_frame(out, batch)
        if trajectory.shape[0]:
            metric.update(trajectory, score, from_batch(batch))
        seconds += dt
        scenes += int(batch["target_mask"].shape[0])
        targets += int(trajectory.shape[0])
    if targets == 0:
        raise ValueError(f"{inputs.data}: no valid targets to evaluate")
    report = metric.compute()
    report.update(seconds=seconds, scenes=scenes, targets=targets, ms_per_scene=1000.0 * seconds / max(scenes, 1))
    return report
