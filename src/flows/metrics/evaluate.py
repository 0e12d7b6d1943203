"""Metrics of a predictions file against scenarios (TFRecords) or a prepared split, with coverage checks."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterable, Sequence

import numpy as np
import torch

from flows.io.predictions import PredictionsError
from flows.metrics.ground_truth import TargetGroundTruth, from_scenarios, from_scene_records
from flows.metrics.motion_metrics import MotionMetrics

# Scenes per metric update: bounds the memory of the per-chunk box arrays.
SCENE_CHUNK = 256
MAX_LISTED = 50


class PredictionMatcher:
    """Looks up the prediction rows of GT targets and collects every coverage problem."""

    def __init__(self, pred: dict, source: str = "predictions") -> None:
        self.pred = pred
        self.source = source
        keys = zip(pred["scenario_id"].tolist(), pred["object_id"].tolist(), strict=True)
        self.index = {k: i for i, k in enumerate(keys)}
        self.used = np.zeros(len(self.index), dtype=bool)
        self.missing: list[tuple[str, int]] = []
        self.seen_scenarios: set[str] = set()
        self.duplicate_scenarios: list[str] = []

    def rows(self, gt: TargetGroundTruth) -> np.ndarray:
        """Prediction row of each target of `gt` (-1 where missing, recorded as a problem)."""
        for sid in gt.scenario_ids:
            if sid in self.seen_scenarios:
                self.duplicate_scenarios.append(sid)
            self.seen_scenarios.add(sid)
        out = np.full(len(gt.scene_index), -1, dtype=np.int64)
        for r, (scene, oid) in enumerate(zip(gt.scene_index.tolist(), gt.object_id.tolist(), strict=True)):
            key = (gt.scenario_ids[scene], oid)
            row = self.index.get(key)
            if row is None:
                self.missing.append(key)
            else:
                out[r] = row
                self.used[row] = True
        return out

    def problems(self) -> list[str]:
        """Every coverage problem found so far (missing agents, predictions for unknown agents)."""
        out = []
        if self.missing:
            listed = ", ".join(f"scenario {s} object {o}" for s, o in self.missing[:MAX_LISTED])
            out.append(f"{len(self.missing)} tracks_to_predict without a prediction: {listed}")
        extra = [k for k, i in self.index.items() if not self.used[i]]
        if extra:
            listed = ", ".join(
                f"scenario {s} object {o}" + ("" if s in self.seen_scenarios else " (unknown scenario)")
                for s, o in extra[:MAX_LISTED]
            )
            out.append(f"{len(extra)} predictions for objects that are not tracks_to_predict: {listed}")
        if self.duplicate_scenarios:
            out.append(f"scenarios given more than once: {', '.join(sorted(set(self.duplicate_scenarios))[:MAX_LISTED])}")
        return out

    def check(self) -> None:
        """Raise PredictionsError listing every problem, if any."""
        problems = self.problems()
        if problems:
            raise PredictionsError(self.source, problems)


def _chunks(items: Iterable, size: int) -> Iterable[list]:
    chunk = []
    for item in items:
        chunk.append(item)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _update(metric: MotionMetrics, matcher: PredictionMatcher, gt: TargetGroundTruth, to_frame=None) -> None:
    rows = matcher.rows(gt)
    if (rows < 0).any() or len(rows) == 0:
        return  # the run fails at the end with the full list of problems
    trajectory = torch.from_numpy(matcher.pred["trajectory"][rows]).double()  # [R, K, T, 2] global
    if to_frame is not None:
        trajectory = to_frame(trajectory, gt)
    metric.update(trajectory, torch.from_numpy(matcher.pred["score"][rows]), gt)


def iter_scenario_protos(paths: Sequence[str | os.PathLike]) -> Iterable:
    """Every Scenario of the given TFRecord files (validation-style: tracks_to_predict required)."""
    from data_prep.scenarios import iter_scenarios

    for path in paths:
        for _, scenario in iter_scenarios(path, split="val"):
            yield scenario


def evaluate_scenarios(
    scenario_paths: Sequence[str | os.PathLike], pred: dict, source: str = "predictions",
    on_scenes: Callable[[int], None] | None = None,
) -> dict:
    """Report of validated predictions (global frame) against the scenarios of TFRecord files.

    Raises PredictionsError listing every scenario/object not covered exactly. `on_scenes(n)` is called
    after each chunk of n scenes (a progress hook).
    """
    metric = MotionMetrics()
    matcher = PredictionMatcher(pred, source)
    for chunk in _chunks(iter_scenario_protos(scenario_paths), SCENE_CHUNK):
        _update(metric, matcher, from_scenarios(chunk), None)
        if on_scenes is not None:
            on_scenes(len(chunk))
    matcher.check()
    return metric.compute()


def global_to_scene(trajectory: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """[R, K, T, 2] global xy, origin [R, 3] (x0, y0, h0) -> scene frame, float64."""
    o = origin.double()[:, None, None, :]
    d = trajectory.double() - o[..., :2]
    c, s = torch.cos(o[..., 2]), torch.sin(o[..., 2])
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], dim=-1)


def evaluate_split(pred: dict, data_dir: str | os.PathLike, source: str = "predictions",
                   on_scenes: Callable[[int], None] | None = None) -> dict:
    """Report of validated predictions (global frame) against the targets of a prepared split (`on_scenes`: as
    evaluate_scenarios)."""
    from data_prep.shards import open_split

    split = open_split(data_dir)
    metric = MotionMetrics()
    matcher = PredictionMatcher(pred, source)
    records = (split[i] for i in range(len(split)))
    for chunk in _chunks(records, SCENE_CHUNK):
        origins = torch.as_tensor(np.stack([np.asarray(r["origin"], dtype=np.float64) for r in chunk]))

        def to_scene(trajectory: torch.Tensor, gt: TargetGroundTruth, origins=origins) -> torch.Tensor:
            return global_to_scene(trajectory, origins[gt.scene_index])

        _update(metric, matcher, from_scene_records(chunk), to_scene)
        if on_scenes is not None:
            on_scenes(len(chunk))
    matcher.check()
    return metric.compute()


def json_safe(report: dict) -> dict:
    """The report with non-finite floats replaced by None (strict JSON)."""
    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v
    return clean(report)
