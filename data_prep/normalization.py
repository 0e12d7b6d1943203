"""Normalisation statistics of a split (contracts section 3 `normalization`), mergeable across workers.

Per object type (VEHICLE, PEDESTRIAN, CYCLIST) and future step: mean / std of each target's
future position in its own frame (x forward, y left, origin at its position at the current step,
or at its last valid history step when it is invalid now, as `agent_pose` in contracts section 4),
over valid steps. Sums are kept in float64 so partial results add exactly across workers and jobs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from data_prep.womd import FUTURE_STEPS, OBJECT_TYPE_CODES, OBJECT_TYPE_NAMES

TYPES = OBJECT_TYPE_NAMES
TYPE_CODES = OBJECT_TYPE_CODES
STD_FLOOR = 1e-3


def target_future_local(scene: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Targets' future xy in their own frame, float64 [N, 80, 2], and its validity [N, 80]."""
    rows = np.asarray(scene["target_index"], dtype=np.int64)
    hist = np.asarray(scene["history"], dtype=np.float64)[rows]  # [N, 11, 9]
    hv = np.asarray(scene["history_valid"])[rows]  # [N, 11]
    n, steps = hv.shape
    last = steps - 1 - np.argmax(hv[:, ::-1], axis=1)
    pose = hist[np.arange(n), last][:, [0, 1, 6]]  # x, y, heading
    fut = np.asarray(scene["future"], dtype=np.float64)[..., :2]  # [N, 80, 2]
    valid = np.asarray(scene["future_valid"]) & hv.any(axis=1)[:, None]
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    d = fut - pose[:, None, :2]
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)
    local[~valid] = 0.0
    return local, valid


class NormalizationAccumulator:
    """Running per-type, per-step sums (count, sum, sum of squares) of target futures in their own frame."""

    def __init__(self) -> None:
        self.n = np.zeros((len(TYPES), FUTURE_STEPS), dtype=np.float64)
        self.sum = np.zeros((len(TYPES), FUTURE_STEPS, 2), dtype=np.float64)
        self.sumsq = np.zeros((len(TYPES), FUTURE_STEPS, 2), dtype=np.float64)
        self.targets = np.zeros(len(TYPES), dtype=np.int64)

    def add_scene(self, scene: dict[str, Any]) -> None:
        """Accumulate the valid future steps of a scene's targets."""
        if len(scene["target_index"]) == 0:
            return
        local, valid = target_future_local(scene)
        types = np.asarray(scene["object_types"])[np.asarray(scene["target_index"], dtype=np.int64)]
        for k, code in enumerate(TYPE_CODES):
            sel = types == code
            if not sel.any():
                continue
            v = valid[sel]
            x = local[sel]
            self.n[k] += v.sum(axis=0)
            self.sum[k] += x.sum(axis=0)  # invalid steps are 0
            self.sumsq[k] += (x * x).sum(axis=0)
            self.targets[k] += int(v.any(axis=1).sum())

    def merge(self, other: NormalizationAccumulator) -> NormalizationAccumulator:
        """Add another accumulator's sums into this one; returns self."""
        self.n += other.n
        self.sum += other.sum
        self.sumsq += other.sumsq
        self.targets += other.targets
        return self

    def state(self) -> dict[str, Any]:
        """JSON-able sums (for partial manifests)."""
        return {"n": self.n.tolist(), "sum": self.sum.tolist(), "sumsq": self.sumsq.tolist(),
                "targets": self.targets.tolist()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> NormalizationAccumulator:
        """Inverse of `state()`."""
        acc = cls()
        acc.n = np.asarray(state["n"], dtype=np.float64)
        acc.sum = np.asarray(state["sum"], dtype=np.float64)
        acc.sumsq = np.asarray(state["sumsq"], dtype=np.float64)
        acc.targets = np.asarray(state["targets"], dtype=np.int64)
        return acc

    def result(self) -> dict[str, Any]:
        """The manifest's `normalization` entry (types without samples use the pooled statistics)."""
        def stats(n, total, sq):
            safe = np.maximum(n, 1.0)[..., None]
            mean = total / safe
            var = np.maximum(sq / safe - mean * mean, 0.0)
            return mean, np.maximum(np.sqrt(var), STD_FLOOR)

        pooled_n = self.n.sum(axis=0)
        p_mean, p_std = stats(pooled_n, self.sum.sum(axis=0), self.sumsq.sum(axis=0))
        # steps nobody observed: identity normalisation
        p_mean[pooled_n == 0] = 0.0
        p_std[pooled_n == 0] = 1.0
        mean, std = stats(self.n, self.sum, self.sumsq)
        empty = self.n == 0  # [3, 80]: a type (or a step of it) with no samples
        mean = np.where(empty[..., None], p_mean[None], mean)
        std = np.where(empty[..., None], p_std[None], std)
        return {
            "types": list(TYPES),
            "mean": mean.tolist(),
            "std": std.tolist(),
            "count": self.targets.tolist(),
            "step_count": self.n.astype(np.int64).tolist(),
        }
