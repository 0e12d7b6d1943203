"""Any checkpoint kind -> Predictor: the kinds' packages imported here register their loaders."""

from __future__ import annotations

import flows.ensemble.io  # noqa: F401  (registers the `ensemble` kind)
import flows.module  # noqa: F401  (registers the `training` and `inference` kinds)
from flows.checkpoint.kinds import Predictor, PredictorModule, load_predictor

__all__ = ["Predictor", "PredictorModule", "load_predictor"]
