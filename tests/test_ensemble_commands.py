"""Every command takes an ensemble file where it takes a checkpoint: validate, test, predict, submit, profile."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.cli import main
from flows.io.submission import read_submission, submission_to_predictions

NUM_VAL = 4


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory):
    root = tmp_path_factory.mktemp("ens_cmd")
    data = make_data_root(root / "data", num_train=4, num_val=NUM_VAL)
    members = []
    for seed in (1, 2):
        run = root / f"run{seed}"
        assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=2", f"seed={seed}"]) == 0
        members.append(str(run / "export" / "flows.ckpt"))
    out = root / "ens.ckpt"
    assert main(["ensemble", "--out", str(out), "--weights", "0.7,0.3", *members]) == 0
    return data, out


def test_validate_and_test_take_the_ensemble(ensemble, tmp_path):
    data, ens = ensemble
    for command in ("validate", "test"):
        path = tmp_path / f"{command}.json"
        assert main([command, "--ckpt", str(ens), "--data", str(data / "val"), "--json", str(path)]) == 0
        avg = json.loads(path.read_text())["average"]
        assert all(np.isfinite(float(avg[k])) for k in ("minADE", "minFDE", "MissRate", "mAP"))
        assert 0.0 <= float(avg["mAP"]) <= 1.0


def test_predict_and_submit_agree(ensemble, tmp_path):
    data, ens = ensemble
    npz = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", str(ens), "--data", str(data / "val"), "--out", str(npz)]) == 0
    sub = tmp_path / "sub.tar.gz"
    assert main(["submit", "--ckpt", str(ens), "--data", str(data / "val"), "--out", str(sub),
                 "--account-name", "a@example.org", "--method-name", "flows-ens", "--authors", "A",
                 "--affiliation", "Lab", "--description", "d", "--num-model-parameters", "2x12k", "--uses-lidar-data", "false"]) == 0
    got = submission_to_predictions(read_submission(sub))
    with np.load(npz) as f:
        ref = {k: f[k] for k in ("scenario_id", "object_id", "trajectory", "score")}
    assert ref["trajectory"].shape[1:] == (6, 80, 2) and len(ref["object_id"]) == 2 * NUM_VAL
    keys = list(zip(got["scenario_id"].tolist(), got["object_id"].tolist(), strict=True))
    row = {k: i for i, k in enumerate(zip(ref["scenario_id"].tolist(), ref["object_id"].tolist(), strict=True))}
    assert set(row) == set(keys)
    order = np.array([row[k] for k in keys])
    two_hz = ref["trajectory"][order][:, :, np.arange(4, 80, 5)]  # [R, 6, 16, 2]
    np.testing.assert_array_equal(got["trajectory"], two_hz.astype(np.float32))
    np.testing.assert_array_equal(got["score"], ref["score"][order].astype(np.float32))


def test_profile_takes_the_ensemble(ensemble, tmp_path):
    data, ens = ensemble
    out = tmp_path / "prof"
    assert main(["profile", "--ckpt", str(ens), "--data", str(data / "val"), "--out", str(out), "--steps", "1",
                 "--batch-sizes", "2", "--repeats", "1", "--latency-scenes", "2"]) == 0
    result = json.loads((out / "profile.json").read_text())
    assert result["kind"] == "ensemble" and [(r["steps"], r["batch_size"]) for r in result["rows"]] == [(1, 2)]
