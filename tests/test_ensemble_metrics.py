"""A trained model ensembled with itself scores exactly as the model, through the real pipeline.

The check that a default ensemble of two trained members beats their mean is a claim about training
quality, so it lives in bench/ensemble_quality.py (bench/results/ensemble_quality.json), not here.
"""

from __future__ import annotations

import math

import pytest
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.config import load_config
from flows.ensemble.io import build_from_files, save_ensemble
from flows.evaluation.loaders import eval_loader
from flows.evaluation.loops import evaluate_loader
from flows.evaluation.predictors import load_predictor
from flows.train import fit

METRICS = ("minADE", "minFDE", "MissRate", "mAP", "soft_mAP")


def _averages(path, val):
    predictor = load_predictor(path)
    return evaluate_loader(predictor, eval_loader(predictor, val, batch_size=4, num_workers=0))["average"]


@pytest.fixture(scope="module")
def member(tmp_path_factory):
    root = tmp_path_factory.mktemp("ens_self")
    make_data_root(root / "data")
    cfg = load_config(DEMO_CONFIG, [*tiny_overrides(root / "data", root / "runs" / "a"), "trainer.max_steps=8",
                                    "optim.ema_decay=0.5"])
    return fit(cfg).export, root / "data" / "val"


def test_trained_model_with_itself_scores_as_the_model(member):
    export, val = member
    alone = _averages(export, val)
    pair = _averages(save_ensemble(build_from_files([export, export]), export.parent / "aa.ckpt"), val)
    for key in METRICS:
        assert math.isfinite(float(alone[key])), key
        assert float(pair[key]) == pytest.approx(float(alone[key]), rel=1e-5, abs=1e-7), key
