"""The predict and evaluate loops over a loader, and over a whole prepared split for any checkpoint kind."""

from __future__ import annotations

import os
from collections.abc import Iterable
from typing import Any

import numpy as np
import torch

from flows.checkpoint.kinds import Predictor
from flows.evaluation.loaders import eval_loader, to_device
from flows.evaluation.predictors import load_predictor
from flows.metrics.ground_truth import from_batch
from flows.metrics.motion_metrics import MotionMetrics
from flows.model.frames import predictions_in_scene_frame


@torch.no_grad()
def predict_loader(predictor: Predictor, loader: Iterable[dict]) -> dict[str, np.ndarray]:
    """Run predict_step over `loader` -> contracts §6 arrays (scenario_id, object_id, trajectory, score)."""
    module, device = predictor.module, predictor.device
    ids: list[str] = []
    objects, trajs, scores = [], [], []
    for i, batch in enumerate(loader):
        out = module.predict_step(to_device(batch, device), i)
        ids.extend(out["scenario_id"])
        objects.append(out["object_id"].cpu().numpy().astype(np.int64))
        trajs.append(out["trajectory"].cpu().numpy().astype(np.float32))
        scores.append(out["score"].cpu().numpy().astype(np.float32))
    if not objects:
        raise ValueError("no scenes to predict")
    return {
        "scenario_id": np.asarray(ids, dtype=str),
        "object_id": np.concatenate(objects),
        "trajectory": np.concatenate(trajs),
        "score": np.concatenate(scores),
    }


def predict_split(ckpt_path: str | os.PathLike, data_dir: str | os.PathLike, device: str | torch.device = "cpu",
                  batch_size: int | None = None, num_workers: int | None = None) -> dict[str, np.ndarray]:
    """Predictions of any checkpoint kind for every scene of a prepared split, global frame (contracts §6)."""
    predictor = load_predictor(ckpt_path, device=device)
    return predict_loader(predictor, eval_loader(predictor, data_dir, batch_size, num_workers))


@torch.no_grad()
def evaluate_loader(predictor: Predictor, loader: Iterable[dict], steps: int | None = None,
                    tau: float | None = None) -> dict[str, Any]:
    """Official WOMD metrics of `predictor.module.predict(batch, steps, tau)` over `loader` (the metrics report dict).

    steps / tau None: the checkpoint's inference settings (what `validation_step` uses)."""
    module, device = predictor.module, predictor.device
    metric = MotionMetrics().to(device)
    seen = 0
    for batch in loader:
        if "gt" not in batch:
            raise ValueError("the split has no ground truth (a test split?): use `flows predict` / `flows submit`")
        batch = to_device(batch, device)
        out = module.predict(batch, steps=steps, tau=tau)
        trajectory, score = predictions_in_scene_frame(out, batch)
        if trajectory.shape[0]:
            metric.update(trajectory, score, from_batch(batch))
            seen += int(trajectory.shape[0])
    if seen == 0:
        raise ValueError("no valid targets to evaluate")
    return metric.compute()


def evaluate_split(ckpt_path: str | os.PathLike, data_dir: str | os.PathLike, device: str | torch.device = "cpu",
                   batch_size: int | None = None, num_workers: int | None = None) -> dict[str, Any]:
    """Metrics report (breakdowns, by_object_type, by_horizon, average) of any checkpoint kind on a split."""
    predictor = load_predictor(ckpt_path, device=device)
    return evaluate_loader(predictor, eval_loader(predictor, data_dir, batch_size, num_workers))
