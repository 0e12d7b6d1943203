"""EnsembleModule: the LightningModule face of an EnsembleModel (the evaluation steps of FlowsModule, contracts §10)."""

from __future__ import annotations

from typing import Any

import lightning as L

from flows.ensemble.ensemble_model import EnsembleModel
from flows.model.frames import global_prediction_rows


class EnsembleModule(L.LightningModule):
    """validation_step / test_step / predict_step as FlowsModule's, with the ensemble as evaluation model."""

    def __init__(self, model: EnsembleModel, inference: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.model = model
        inf = dict(inference or {})
        self.inference_cfg = {"steps": int(inf.get("steps", 1)), "tau": float(inf.get("tau", 0.0)), "use_ema": True}

    def eval_model(self) -> EnsembleModel:
        """The ensemble (members already hold their evaluation weights)."""
        return self.model

    def _predict(self, batch: dict) -> dict:
        self.model.eval()
        return self.model.predict(batch, steps=self.inference_cfg["steps"], tau=self.inference_cfg["tau"])

    def validation_step(self, batch: dict, batch_idx: int = 0) -> dict:
        """EnsembleModel.predict output (target frame, metres) for the metrics callback."""
        return self._predict(batch)

    def test_step(self, batch: dict, batch_idx: int = 0) -> dict:
        """As validation_step."""
        return self._predict(batch)

    def predict_step(self, batch: dict, batch_idx: int = 0, dataloader_idx: int = 0) -> dict:
        """Global-frame predictions of the valid targets: scenario_id, object_id [R], trajectory [R, 6, T, 2] f64, score [R, 6]."""
        return global_prediction_rows(batch, self._predict(batch))
