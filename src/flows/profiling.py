"""Quality-latency profile of a checkpoint: latency per (inference steps, batch size) and mAP per steps.

The paper's quality-latency figure: mAP (left axis) and ms/scene (right axis) against the number of
inference steps, one latency curve per batch size. Latency comes from `measure_latency` (warm-up
excluded, device-synchronised) over the eval forward pass (`module.predict(batch, steps)`: encoder, prior,
displacement field, scoring and NMS); mAP from `evaluate_loader` (the official metrics, the same
code as `flows validate`) over the whole split at the checkpoint's eval batch size.

mAP does not depend on the batch size (inference is deterministic at tau = 0; only padding
changes), so it is computed once per step count.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from data_prep.synthetic_split import write_synthetic_split
from flows.evaluation import Predictor, eval_loader, evaluate_loader, to_device
from flows.io.atomic import atomic_write
from flows.metrics.latency import measure_latency

DEFAULT_STEPS = (1, 2, 4, 8, 16)
DEFAULT_BATCH_SIZES = (1, 4, 16)
METRIC_KEYS = ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "soft_mAP")


@dataclass
class ProfileResult:
    """Rows of the table (one per (steps, batch size)) and the metric averages per step count."""

    rows: list[dict[str, Any]]
    metrics_by_steps: dict[int, dict[str, float]]  # empty when no ground truth was used
    meta: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (integer keys as strings)."""
        return {
            **self.meta,
            "rows": self.rows,
            "metrics_by_steps": {str(k): v for k, v in self.metrics_by_steps.items()},
        }


def parse_int_list(text: str, name: str) -> list[int]:
    """'1,2,4' -> [1, 2, 4]; every value a positive integer, else a ValueError naming the option."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as e:
        raise ValueError(f"{name}: expected comma-separated positive integers, got {text!r}") from e
    if not values or any(v < 1 for v in values):
        raise ValueError(f"{name}: expected comma-separated positive integers, got {text!r}")
    return sorted(set(values))


def latency_batches(dataset: Any, collate_fn: Any, batch_size: int, num_scenes: int, device: torch.device) -> list[dict]:
    """Batches of exactly `batch_size` scenes covering `num_scenes` scenes (scenes reused cyclically when the split is smaller)."""
    if len(dataset) == 0:
        raise ValueError("the split has no scenes to time")
    count = max(1, math.ceil(num_scenes / batch_size))
    items = [dataset[i % len(dataset)] for i in range(count * batch_size)]
    return [to_device(collate_fn(items[j * batch_size:(j + 1) * batch_size]), device) for j in range(count)]


def profile(
    predictor: Predictor,
    split_dir: str | os.PathLike,
    steps: Sequence[int] = DEFAULT_STEPS,
    batch_sizes: Sequence[int] = DEFAULT_BATCH_SIZES,
    max_scenes: int | None = None,
    with_metrics: bool = True,
    warmup: int = 2,
    repeats: int = 3,
    latency_scenes: int = 16,
    track: Callable[[Iterable, str], Iterable] | None = None,
) -> ProfileResult:
    """Latency for every (steps, batch size) pair and, when `with_metrics`, the metrics per step count.

    `track(items, what)` may wrap each long loop (the metric passes, the timing grid) to show progress."""
    track = track or (lambda items, _what: items)
    device = predictor.device
    split_dir = Path(split_dir)
    base = eval_loader(predictor, split_dir, max_scenes=max_scenes)
    dataset, collate_fn = base.dataset, base.collate_fn
    pools = {b: latency_batches(dataset, collate_fn, b, max(latency_scenes, b), device) for b in batch_sizes}
    rows: list[dict[str, Any]] = []
    metrics: dict[int, dict[str, float]] = {}
    if with_metrics:
        for s in steps:
            report = evaluate_loader(predictor, track(base, f"profile: mAP at {s} step(s)"), steps=int(s))
            metrics[int(s)] = {k: float(report["average"][k]) for k in METRIC_KEYS}
    grid = [(int(s), int(b)) for s in steps for b in batch_sizes]
    for s, b in track(grid, "profile: latency (steps x batch size)"):
        lat = measure_latency(lambda batch, s=s: predictor.module.predict(batch, steps=s), pools[b], warmup, repeats)
        row = {"steps": s, "batch_size": b, **lat}
        row["mAP"] = metrics[s]["mAP"] if with_metrics else None
        rows.append(row)
    meta = {
        "checkpoint": str(predictor.path),
        "kind": predictor.kind,
        "device": str(device),
        "data": str(split_dir),
        "scenes_evaluated": len(dataset) if with_metrics else 0,
        "steps": [int(s) for s in steps],
        "batch_sizes": [int(b) for b in batch_sizes],
        "warmup": warmup,
        "repeats": repeats,
        "latency_scenes_per_batch_size": {str(b): len(pools[b]) * b for b in batch_sizes},
        "torch_threads": torch.get_num_threads(),
        "load_average_at_end": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    return ProfileResult(rows, metrics, meta)


def format_profile_table(result: ProfileResult) -> str:
    """A Markdown table: steps, batch size, ms/scene, ms/agent, FPS, mAP."""
    lines = ["| steps | batch | ms/scene | ms/agent | FPS | mAP |", "|---:|---:|---:|---:|---:|---:|"]
    for r in result.rows:
        m = "n/a" if r["mAP"] is None else f"{r['mAP']:.4f}"
        lines.append(f"| {r['steps']} | {r['batch_size']} | {r['ms_per_scene']:.2f} | {r['ms_per_agent']:.2f} "
                     f"| {r['fps']:.1f} | {m} |")
    return "\n".join(lines)


def plot_profile(result: ProfileResult, path: str | os.PathLike) -> Path:
    """The quality-latency figure: mAP (left axis) and ms/scene per batch size (right axis) vs steps; PNG written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    steps = result.meta["steps"]
    fig, ax_map = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax_lat = ax_map.twinx()
    handles = []
    if result.metrics_by_steps:
        maps = [result.metrics_by_steps[s]["mAP"] for s in steps]
        handles += ax_map.plot(steps, maps, "o-", color="tab:blue", lw=2, label="mAP")
        ax_map.set_ylim(0.0, max(0.05, 1.15 * max(maps)))
        ax_map.set_ylabel("mAP", color="tab:blue")
    else:
        ax_map.set_ylabel("mAP (no ground truth: not measured)")
        ax_map.set_yticks([])
    for i, b in enumerate(result.meta["batch_sizes"]):
        ms = [next(r["ms_per_scene"] for r in result.rows if r["steps"] == s and r["batch_size"] == b) for s in steps]
        handles += ax_lat.plot(steps, ms, "s--", color=plt.cm.Oranges(0.45 + 0.5 * i / max(1, len(result.meta["batch_sizes"]) - 1)),
                               label=f"latency, batch {b}")
    ax_lat.set_ylabel("latency (ms / scene)")
    ax_lat.set_ylim(bottom=0.0)
    ax_map.set_xscale("log", base=2)
    ax_map.set_xticks(steps)
    ax_map.set_xticklabels([str(s) for s in steps])
    ax_map.set_xlabel("inference steps")
    ax_map.set_title(f"quality vs latency ({result.meta['device']})")
    ax_map.legend(handles=handles, loc="best", fontsize=8)
    fig.tight_layout()
    with atomic_write(path) as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)
    return path


@contextlib.contextmanager
def synthetic_split(num_scenes: int, seed: int = 0) -> Iterator[Path]:
    """A temporary prepared split of `num_scenes` synthetic scenes (synth + prep; removed afterwards)."""
    with tempfile.TemporaryDirectory(prefix="flows-profile-") as tmp:
        yield write_synthetic_split(Path(tmp) / "raw", Path(tmp) / "data" / "val", num_scenes, seed, "val")
