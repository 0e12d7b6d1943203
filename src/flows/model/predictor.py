"""The predictor interface single models (FlowsModel) and ensembles (EnsembleModel) both implement."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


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
