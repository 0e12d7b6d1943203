"""Shared pieces of the analyses: loading, per-batch model passes, trajectory norms, summaries."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from flows.evaluation import Predictor, eval_loader, load_predictor, to_device
from flows.model.flows_model import FlowsModel


@dataclass
class AnalysisResult:
    """What an analysis produced: JSON-ready data, a Markdown table and an optional matplotlib figure."""

    kind: str
    data: dict[str, Any]
    markdown: str
    figure: Any = None  # matplotlib.figure.Figure | None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class AnalysisInputs:
    """A loaded checkpoint and the in-order loader of the split it is analysed on."""

    predictor: Predictor
    loader: Any
    ckpt: str
    data: str
    seed: int = 0

    @property
    def device(self) -> torch.device:
        """Device of the model."""
        return self.predictor.device

    @property
    def model(self):
        """The FlowsModel evaluation uses (EMA weights when inference.use_ema), in eval mode."""
        return self.predictor.module.eval_model().eval()

    @property
    def inference(self) -> dict[str, Any]:
        """The checkpoint's inference settings (steps, tau, use_ema)."""
        return dict(getattr(self.predictor.module, "inference_cfg", {}) or {})

    def generator(self, offset: int = 0) -> torch.Generator:
        """A generator on the model's device seeded with seed + offset (Gaussian samples, anchor noise)."""
        g = torch.Generator(device=self.device)
        g.manual_seed(int(self.seed) + int(offset))
        return g

    def batches(self) -> Iterator[dict]:
        """Every batch of the split on the model's device."""
        for batch in self.loader:
            yield to_device(batch, self.device)


def open_inputs(ckpt: str | os.PathLike, data: str | os.PathLike, device: str | torch.device = "cpu",
                batch_size: int | None = None, max_scenes: int | None = None, seed: int = 0) -> AnalysisInputs:
    """Load any checkpoint kind and an in-order loader over the prepared split `data`."""
    predictor = load_predictor(ckpt, device=device)
    if not isinstance(predictor.module.eval_model(), FlowsModel):
        raise ValueError(f"{ckpt}: the analyses need a FlowsModule checkpoint (kind {predictor.kind!r} has no single model)")
    loader = eval_loader(predictor, data, batch_size=batch_size, num_workers=0, max_scenes=max_scenes)
    return AnalysisInputs(predictor, loader, str(ckpt), str(data), seed)


def traj_l2(x: torch.Tensor) -> torch.Tensor:
    """l2 norm over the whole trajectory (paper eq. 5): [..., T, 2] -> [...]."""
    return torch.linalg.vector_norm(x.flatten(-2), dim=-1)


def traj_cosine(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Cosine between two trajectories flattened to R^{2T}: [..., T, 2] x2 -> [...] (0 where either is 0)."""
    a, b = a.flatten(-2), b.flatten(-2)
    den = torch.linalg.vector_norm(a, dim=-1) * torch.linalg.vector_norm(b, dim=-1)
    return torch.where(den > eps, (a * b).sum(-1) / den.clamp(min=eps), torch.zeros_like(den))


def fully_valid_targets(batch: dict) -> torch.Tensor:
    """[B, N] targets of the batch whose future is valid at every step (the l2 over R^{T x 2} is defined)."""
    return batch["target_mask"].bool() & batch["target_future_valid"].bool().all(-1)


def summary(values: np.ndarray) -> dict[str, float | int | None]:
    """count, mean, std, median, p95, p99 of a 1-D array (None for an empty one)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return {"count": 0, "mean": None, "std": None, "median": None, "p95": None, "p99": None}
    return {
        "count": int(v.size),
        "mean": float(v.mean()),
        "std": float(v.std()),
        "median": float(np.percentile(v, 50)),
        "p95": float(np.percentile(v, 95)),
        "p99": float(np.percentile(v, 99)),
    }


def cat(parts: list[torch.Tensor]) -> np.ndarray:
    """Concatenate per-batch 1-D tensors to one float64 numpy array."""
    if not parts:
        return np.zeros(0, dtype=np.float64)
    return torch.cat([p.reshape(-1).double().cpu() for p in parts]).numpy()


def sqrt_dim(future_steps: int) -> float:
    """sqrt(2T): divides an l2 over R^{T x 2} into a root-mean-square per coordinate."""
    return math.sqrt(2 * future_steps)


def describe_inputs(inputs: AnalysisInputs) -> dict[str, Any]:
    """Provenance of a result: checkpoint, split, scenes, model switches, inference settings."""
    model = inputs.model
    field_cfg = ((inputs.predictor.config or {}).get("model") or {}).get("field") or {}  # training-only switches
    return {
        "ckpt": inputs.ckpt,
        "data": inputs.data,
        "scenes": len(inputs.loader.dataset),
        "seed": inputs.seed,
        "prior_enabled": bool(model.prior_enabled),
        "field_enabled": bool(model.field_enabled),
        "step_tokens": list(model.step_tokens),
        **{k: field_cfg[k] for k in ("consistency", "pairing") if k in field_cfg},
        "num_candidates": int(model.num_candidates),
        "inference": inputs.inference,
        "device": str(inputs.device),
    }
