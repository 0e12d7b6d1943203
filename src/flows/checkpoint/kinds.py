"""The kind registry: a checkpoint's `kind` -> the loader of the package that defines it -> a Predictor."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch

from flows.checkpoint.errors import CheckpointError
from flows.checkpoint.reading import checkpoint_kind, read_checkpoint


@runtime_checkable
class PredictorModule(Protocol):
    """The evaluation face of FlowsModule and EnsembleModule (contracts §10).

    `predict` runs the evaluation model (`eval_model()`, a `flows.model.predictor.TrajectoryPredictor`)
    with the number of refinement steps and the anchor temperature tau as arguments (None: the
    module's configured `inference.steps` / `inference.tau`); `validation_step` / `predict_step`
    use the configured values."""

    def eval_model(self) -> torch.nn.Module:
        """The model evaluation runs (single model: EMA or raw weights; ensemble: the ensemble)."""

    def predict(self, batch: dict, steps: int | None = None, tau: float | None = None) -> dict:
        """Target-frame predictions of the batch (contracts §5)."""

    def validation_step(self, batch: dict, batch_idx: int = 0) -> dict:
        """`predict(batch)` with the configured inference settings."""

    def predict_step(self, batch: dict, batch_idx: int = 0, dataloader_idx: int = 0) -> dict:
        """Global-frame rows of the valid targets (contracts §10)."""


@dataclass
class Predictor:
    """A loaded checkpoint ready to run: `module.predict(batch, steps, tau)`, `module.predict_step(batch)` (contracts §10)."""

    module: torch.nn.Module  # a LightningModule implementing PredictorModule, in eval mode
    config: dict[str, Any]  # the resolved run config (data.* sizes the eval loaders)
    kind: str
    path: Path
    normalization: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def to(self, device: str | torch.device) -> Predictor:
        """Move the module to `device`."""
        self.module.to(device)
        return self

    @property
    def device(self) -> torch.device:
        """Device of the module's parameters."""
        return next(self.module.parameters()).device


Loader = Callable[[dict[str, Any], Path], Predictor]
_LOADERS: dict[str, Loader] = {}


def register_kind(kind: str, loader: Loader) -> None:
    """Make `load_predictor` accept files whose `kind` is `kind` (the loader gets the raw dict and the path)."""
    _LOADERS[kind] = loader


def known_kinds() -> list[str]:
    """The kinds registered so far, sorted."""
    return sorted(_LOADERS)


def load_predictor(path: str | os.PathLike, device: str | torch.device = "cpu") -> Predictor:
    """A checkpoint of any registered kind -> Predictor in eval mode on `device`."""
    path = Path(path)
    ckpt = read_checkpoint(path)
    kind = checkpoint_kind(ckpt, path)
    loader = _LOADERS.get(kind)
    if loader is None:
        raise CheckpointError(f"{path}: unknown checkpoint kind {kind!r}; known: {', '.join(known_kinds())}")
    predictor = loader(ckpt, path)
    predictor.module.eval()
    return predictor.to(device)
