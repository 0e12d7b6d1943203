"""The predictor interface single models (FlowsModel) and ensembles (EnsembleModel) both implement."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from flows.model.frames import global_prediction_rows


@runtime_checkable
class TrajectoryPredictor(Protocol):
    """`predict(batch, steps, tau, generator)` -> contracts §5 outputs.

    steps: refinement steps of the displacement field (1 = the one-step prediction, eq. 19);
    tau: anchor temperature (A_k = mu_k + tau sigma_k eps, eq. 7); both are arguments, never state.
    Returns trajectory [B, N, 6, T, 2] metres (target frame), score [B, N, 6], candidates
    [B, N, Q, T, 2], candidate_score [B, N, Q].
    """

    def predict(self, batch: dict, steps: int = 1, tau: float = 0.0,
                generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Six scored trajectories per target of the batch."""


class PredictionSteps:
    """The evaluation steps of a LightningModule (FlowsModule, EnsembleModule) over its `eval_model()`.

    `inference_cfg` holds the configured `steps` and `tau`: the defaults of `predict`, which is
    what validation_step / test_step / predict_step run (contracts §10)."""

    inference_cfg: dict

    def eval_model(self) -> TrajectoryPredictor:
        """The model evaluation runs."""
        raise NotImplementedError

    def predict(self, batch: dict, steps: int | None = None, tau: float | None = None) -> dict:
        """eval_model().predict with `steps` refinement steps and anchor temperature `tau` (None: inference.steps / tau)."""
        model = self.eval_model()
        model.eval()
        steps = int(self.inference_cfg["steps"] if steps is None else steps)
        tau = float(self.inference_cfg["tau"] if tau is None else tau)
        return model.predict(batch, steps=steps, tau=tau)

    def validation_step(self, batch: dict, batch_idx: int = 0) -> dict:
        """predict output (target frame, metres) for the metrics callback's on_validation_batch_end."""
        return self.predict(batch)

    def test_step(self, batch: dict, batch_idx: int = 0) -> dict:
        """As validation_step."""
        return self.predict(batch)

    def predict_step(self, batch: dict, batch_idx: int = 0, dataloader_idx: int = 0) -> dict:
        """Global-frame predictions of the valid targets: scenario_id, object_id [R], trajectory [R, 6, T, 2] f64, score [R, 6]."""
        return global_prediction_rows(batch, self.predict(batch))
