"""Latency of a prediction function: ms/scene, ms/agent and FPS, warm-up excluded, device-synchronised."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import torch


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
