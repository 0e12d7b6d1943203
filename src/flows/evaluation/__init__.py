"""Evaluation of any checkpoint kind: loaders over a prepared split, the predict and evaluate loops.

`load_predictor` here knows every kind (importing `flows.evaluation.predictors` registers them)."""

from flows.evaluation.loaders import eval_loader, to_device
from flows.evaluation.loops import evaluate_loader, evaluate_split, predict_loader, predict_split
from flows.evaluation.predictors import Predictor, PredictorModule, load_predictor

__all__ = ["Predictor", "PredictorModule", "eval_loader", "evaluate_loader", "evaluate_split", "load_predictor",
           "predict_loader", "predict_split", "to_device"]
