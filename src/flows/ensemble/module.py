"""EnsembleModule: the LightningModule face of an EnsembleModel (the evaluation steps of FlowsModule, contracts §10)."""

from __future__ import annotations

from typing import Any

import lightning as L

from flows.ensemble.ensemble_model import EnsembleModel
from flows.model.frames import global_prediction_rows


class EnsembleModule(L.LightningModule):
    """validation_step / test_step / predict_step as FlowsModule's, with the ensemble as evaluation model.

    `inference_cfg` holds the file's `inference` section (steps, tau): the defaults of `predict`."""

    def __init__(self, model: EnsembleModel, inference: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.model = model
        inf = dict(inference or {})
        self.inference_cfg = {"steps": int(inf.get("steps", 1)), "tau": float(inf.get("tau", 0.0))}

    def eval_model(self) -> EnsembleModel:
        """The ensemble (members already hold their evaluation weights)."""
        return self.model

    def predict(self, batch: dict, steps: int | None = None, tau: float | None = None) -> dict:
        """EnsembleModel.predict with `steps` and `tau` (None: the file's inference.steps / tau)."""
        self.model.eval()
        steps = int(self.inference_cfg["steps"] if steps is None else steps)
        tau = float(self.inference_cfg["tau"] if tau is None else tau)
        return self.model.predict(batch, steps=steps, tau=tau)

    def validation_step(self, batch: dict, batch_idx: int = 0) -> dict:
        """EnsembleModel.predict output (target frame, metres) for the metrics callback."""
        return self.predict(batch)

    def test_step(self, batch: dict, batch_idx: int = 0) -> dict:
        """As validation_step."""
        return self.predict(batch)

    def predict_step(self, batch: dict, batch_idx: int = 0, dataloader_idx: int = 0) -> dict:
        """Global-frame predictions of the valid targets: scenario_id, object_id [R], trajectory [R, 6, T, 2] f64, score [R, 6]."""
        return global_prediction_rows(batch, self.predict(batch))
