"""EnsembleModule: the LightningModule face of an EnsembleModel (the evaluation steps of FlowsModule, contracts §10)."""

from __future__ import annotations

from typing import Any

import lightning as L

from flows.ensemble.ensemble_model import EnsembleModel
from flows.model.predictor import PredictionSteps


class EnsembleModule(PredictionSteps, L.LightningModule):
    """FlowsModule's evaluation steps (PredictionSteps) with the ensemble as evaluation model.

    `inference_cfg` holds the file's `inference` section (steps, tau): the defaults of `predict`."""

    def __init__(self, model: EnsembleModel, inference: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.model = model
        inf = dict(inference or {})
        self.inference_cfg = {"steps": int(inf.get("steps", 1)), "tau": float(inf.get("tau", 0.0))}

    def eval_model(self) -> EnsembleModel:
        """The ensemble (members already hold their evaluation weights)."""
        return self.model
