"""`flows finetune`: weights only (strict, with a clear listing on mismatch), new optimizer, frozen parts unchanged."""

from __future__ import annotations

import pytest
import torch
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.cli import main
from flows.evaluation import load_predictor


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    root = tmp_path_factory.mktemp("ft")
    data = make_data_root(root / "data")
    run = root / "src"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=4",
                 "callbacks.metrics=false"]) == 0
    return data, run


def _sd(path):
    return torch.load(path, map_location="cpu", weights_only=False)


def test_finetune_freezes_parts(source, tmp_path):
    data, src = source
    out = tmp_path / "ft"
    rc = main(["finetune", "--from", str(src / "checkpoints" / "last.ckpt"), f"run.dir={out}",
               "finetune.freeze=[encoder,prior]", "trainer.max_steps=3", "optim.lr=0.01", "callbacks.metrics=false"])
    assert rc == 0
    before = _sd(src / "checkpoints" / "last.ckpt")["state_dict"]
    after = _sd(out / "checkpoints" / "last.ckpt")
    assert after["global_step"] == 3  # a new run: step counter, optimizer and schedule start over
    assert after["flows"]["config"]["finetune"]["freeze"] == ["encoder", "prior"]
    sd = after["state_dict"]
    changed = {k.split(".")[1] for k in before if k.startswith("model.") and not torch.equal(sd[k], before[f"ema_{k}"])}
    # started from the source's evaluation (EMA) weights; frozen parts still hold exactly those
    for k in before:
        if k.startswith(("model.encoder.", "model.prior.")):
            assert torch.equal(sd[k], before[f"ema_{k}"]), k
    assert "field" in changed and "scoring" in changed
    assert not changed & {"encoder", "prior"}
    groups = after["optimizer_states"][0]["param_groups"]
    n_trainable = sum(len(g["params"]) for g in groups)
    model = load_predictor(out / "checkpoints" / "last.ckpt").module.model
    expected = sum(1 for name, _ in model.named_parameters() if not name.startswith(("encoder.", "prior.")))
    assert n_trainable == expected  # the new optimizer holds only the unfrozen parameters


def test_finetune_mismatch_lists_keys_and_shapes(source, tmp_path, capsys):
    data, src = source
    rc = main(["finetune", "--from", str(src / "export" / "flows.ckpt"), f"run.dir={tmp_path / 'x'}",
               "model.encoder.d_model=32", "trainer.max_steps=1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "weights do not fit" in err and "shape differences" in err
    assert "encoder." in err.split("shape differences")[1] and "checkpoint (16" in err


def test_finetune_unknown_part(source, tmp_path, capsys):
    _, src = source
    rc = main(["finetune", "--from", str(src / "checkpoints" / "last.ckpt"), f"run.dir={tmp_path / 'y'}",
               "finetune.freeze=[encoderr]"])
    assert rc == 2 and "unknown part(s) ['encoderr']" in capsys.readouterr().err
