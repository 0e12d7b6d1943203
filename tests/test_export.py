"""The exported inference checkpoint: no optimizer, config + normalisation + schema version, same predictions."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.checkpoint.errors import CheckpointError
from flows.checkpoint.kinds import register_kind
from flows.checkpoint.reading import INFERENCE_FORMAT_VERSION, read_checkpoint
from flows.cli import main
from flows.evaluation import load_predictor, predict_split


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    data = make_data_root(root / "data")
    run = root / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=6",
                 "optim.ema_decay=0.5"]) == 0
    return data, run


def test_export_contents(trained):
    _, run = trained
    exp = read_checkpoint(run / "export" / "flows.ckpt")
    assert exp["kind"] == "inference" and exp["format_version"] == INFERENCE_FORMAT_VERSION and exp["config_schema_version"] >= 1
    assert "optimizer_states" not in exp and "lr_schedulers" not in exp
    assert exp["config"]["run"]["dir"] == str(run) and exp["normalization"]["types"][0] == "VEHICLE"
    assert exp["weights"] == "ema" and exp["global_step"] == 6
    full = read_checkpoint(run / "checkpoints" / "last.ckpt")
    # the exported weights are the EMA weights of the training checkpoint
    for k, v in exp["model_state_dict"].items():
        assert torch.equal(v, full["state_dict"][f"ema_model.{k}"]), k
    assert any(not torch.equal(full["state_dict"][f"model.{k}"], full["state_dict"][f"ema_model.{k}"])
               for k in exp["model_state_dict"])  # EMA really differs from the raw weights here


def test_export_predicts_like_full_checkpoint(trained, tmp_path):
    data, run = trained
    a = predict_split(run / "checkpoints" / "last.ckpt", data / "val")
    b = predict_split(run / "export" / "flows.ckpt", data / "val")
    assert a["trajectory"].shape == (8, 6, 80, 2)  # 4 scenes x 2 targets
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    out = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", str(run / "export" / "flows.ckpt"), "--data", str(data / "val"), "--out", str(out)]) == 0
    with np.load(out) as f:
        np.testing.assert_allclose(f["trajectory"], a["trajectory"])
        assert list(f["scenario_id"][:2]) == ["va0", "va0"]


def test_validate_json_same_for_both(trained, tmp_path):
    data, run = trained
    reports = []
    for ckpt in (run / "checkpoints" / "last.ckpt", run / "export" / "flows.ckpt"):
        out = tmp_path / f"{ckpt.stem}.json"
        assert main(["validate", "--ckpt", str(ckpt), "--data", str(data / "val"), "--json", str(out)]) == 0
        reports.append(json.loads(out.read_text()))
    assert set(reports[0]) >= {"breakdowns", "by_object_type", "by_horizon", "average"}
    assert reports[0] == reports[1]
    # default split from the stored config: data.root/val
    assert main(["validate", "--ckpt", str(run / "export" / "flows.ckpt")]) == 0


def test_unknown_kind_and_bad_file(tmp_path):
    torch.save({"kind": "mystery"}, tmp_path / "m.ckpt")
    with pytest.raises(CheckpointError, match="unknown checkpoint kind 'mystery'"):
        load_predictor(tmp_path / "m.ckpt")
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.ckpt"):
        load_predictor(tmp_path / "junk.ckpt")


def test_register_kind_dispatch(trained, tmp_path):
    _, run = trained
    seen = {}

    def loader(ckpt, path):
        seen["path"] = path
        return load_predictor(ckpt["member"])

    register_kind("wrapper_for_test", loader)
    torch.save({"kind": "wrapper_for_test", "member": str(run / "export" / "flows.ckpt")}, tmp_path / "w.ckpt")
    p = load_predictor(tmp_path / "w.ckpt")
    assert p.kind == "inference" and seen["path"] == tmp_path / "w.ckpt"


def test_checkpoint_from_before_refiner_padding_keeps_zero_padding(trained, tmp_path):
    _, run = trained
    ckpt = torch.load(run / "export" / "flows.ckpt", map_location="cpu", weights_only=False)
    now = load_predictor(run / "export" / "flows.ckpt").module.model.prior.refiner
    assert now.conv_in.padding_mode == "replicate"  # today's default
    del ckpt["hyper_parameters"]["model"]["prior"]["refiner_padding"]  # as written before the key existed
    old = tmp_path / "old.ckpt"
    torch.save(ckpt, old)
    with pytest.warns(UserWarning, match="refiner_padding existed"):
        refiner = load_predictor(old).module.model.prior.refiner
    assert {c.padding_mode for c in (refiner.conv_in, refiner.conv_mid, refiner.conv_out)} == {"zeros"}
