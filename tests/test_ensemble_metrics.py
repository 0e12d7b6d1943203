"""A trained pair (demo config, shrunk) and its ensemble on a synthetic validation split: metrics of the real pipeline."""

from __future__ import annotations

import math

import pytest
from data_scene_factory import write_split
from fit_utils import DEMO_CONFIG, tiny_overrides

from data_prep.scenario_features import extract_scene
from data_prep.synth.generate import generate_scenarios
from flows.config import load_config
from flows.ensemble.io import build_from_files, save_ensemble
from flows.inference import eval_loader, evaluate_loader, load_predictor
from flows.train import fit

# Shrunk demo model (D = 32) trained for a few dozen steps: seconds on one CPU thread.
SHRINK = [
    "model.encoder.d_model=32", "model.encoder.ffn_dim=64", "model.encoder.num_heads=2", "model.encoder.num_layers=1",
    "model.prior.hidden_dim=32", "model.prior.decoder_channels=16", "model.field.hidden_dim=32",
    "model.field.num_heads=2", "model.field.time_embed_dim=16", "model.scoring.hidden_dim=32", "model.scoring.num_heads=2",
    "data.batch_size=8", "data.max_agents=24", "data.max_map=96", "optim.warmup_steps=0", "optim.lr=3e-3",
    "trainer.max_steps=40", "trainer.max_epochs=100", "trainer.limit_val_batches=0", "trainer.num_sanity_val_steps=0",
]
LOWER_IS_BETTER = ("minADE", "minFDE", "MissRate")
HIGHER_IS_BETTER = ("mAP", "soft_mAP")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_split(root / "train", [extract_scene(s, "train") for s in generate_scenarios(48, seed=11)], "train", per_shard=16)
    write_split(root / "val", [extract_scene(s, "val") for s in generate_scenarios(16, seed=12)], "val", per_shard=16)
    return root


def _train(data_root, run_dir, seed: int):
    cfg = load_config(DEMO_CONFIG, [*tiny_overrides(data_root, run_dir), *SHRINK, f"seed={seed}"])
    result = fit(cfg)
    assert result.export is not None and result.export.is_file()
    return result.export


@pytest.fixture(scope="module")
def reports(data_root, tmp_path_factory):
    """Validation metrics (averages) of two members trained with different seeds, their ensemble, and a member with itself."""
    tmp = tmp_path_factory.mktemp("ens_runs")
    members = [_train(data_root, tmp / f"run{seed}", seed) for seed in (1, 2)]
    files = {
        "a": members[0], "b": members[1],
        "ensemble": save_ensemble(build_from_files(members), tmp / "ens.ckpt"),
        "a_with_a": save_ensemble(build_from_files([members[0], members[0]]), tmp / "aa.ckpt"),
    }
    out = {}
    for name, path in files.items():
        predictor = load_predictor(path)
        out[name] = evaluate_loader(predictor, eval_loader(predictor, data_root / "val", batch_size=8, num_workers=0))["average"]
    return out


def test_ensemble_metrics_are_computed(reports):
    for name, avg in reports.items():
        for key in (*LOWER_IS_BETTER, *HIGHER_IS_BETTER):
            assert math.isfinite(avg[key]), (name, key, avg)
        assert 0.0 <= avg["mAP"] <= 1.0 and 0.0 <= avg["MissRate"] <= 1.0 and avg["minADE"] > 0


def test_trained_model_with_itself_scores_as_the_model(reports):
    for key in (*LOWER_IS_BETTER, *HIGHER_IS_BETTER):
        assert reports["a_with_a"][key] == pytest.approx(reports["a"][key], rel=1e-5, abs=1e-7), key


@pytest.mark.xfail(strict=False, reason=(
    "not met at this training budget (40 steps): a member keeps all 6 of its candidates, so its minADE "
    "ignores its scores, while the ensemble picks 6 of 12 by barely trained scores; measured e.g. "
    "minADE 3.64 vs members' mean 3.58 (see the report of issue 6)"))
def test_ensemble_metrics_at_least_the_members_mean(reports):
    ens, a, b = reports["ensemble"], reports["a"], reports["b"]
    for key in LOWER_IS_BETTER:
        assert ens[key] <= (a[key] + b[key]) / 2 + 1e-9, (key, reports)
    for key in HIGHER_IS_BETTER:
        assert ens[key] >= (a[key] + b[key]) / 2 - 1e-9, (key, reports)
