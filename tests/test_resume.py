"""Exact resume: the loss sequence and final weights of an interrupted + resumed run equal an uninterrupted one
(stopped mid-epoch, at an epoch boundary, and by SIGTERM in a separate process)."""

from __future__ import annotations

import signal

import pytest
import torch
from fit_utils import (
    DEMO_CONFIG,
    flows_cli,
    logged_series,
    make_data_root,
    signal_after_first_checkpoint,
    tiny_overrides,
)

from flows.cli import main

TOTAL = 9  # 4 batches per epoch: the reference run crosses two epoch boundaries
# fixed schedule length (so stopping early does not change the lr), no validation (speed)
COMMON = ["optim.total_steps=20", "trainer.limit_val_batches=0", "trainer.max_epochs=50", "callbacks.metrics=false",
          "model.prior.dropout=0.1", "callbacks.checkpoint.every_n_train_steps=1"]


def _fit(data_root, run_dir, *extra):
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data_root, run_dir), *COMMON, *extra]) == 0


def _weights(run_dir):
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    return ckpt["state_dict"], ckpt["optimizer_states"][0], ckpt["global_step"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_data_root(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="module")
def reference(data_root, tmp_path_factory):
    run = tmp_path_factory.mktemp("reference") / "run"
    _fit(data_root, run, f"trainer.max_steps={TOTAL}")
    return run


def _assert_same_run(reference, run):
    ref_loss, loss = logged_series(reference, "loss/total"), logged_series(run, "loss/total")
    assert sorted(loss) == list(range(TOTAL)) == sorted(ref_loss)
    assert loss == ref_loss  # every step's loss, exactly
    ref_sd, ref_opt, ref_step = _weights(reference)
    sd, opt, step = _weights(run)
    assert step == ref_step == TOTAL
    assert ref_sd.keys() == sd.keys()
    for k in ref_sd:  # model, EMA teacher and its update counter
        assert torch.equal(ref_sd[k], sd[k]), k
    for pid, state in ref_opt["state"].items():
        assert torch.equal(state["exp_avg"], opt["state"][pid]["exp_avg"])


@pytest.mark.parametrize("stop", [3, 4])  # mid-epoch, and exactly at the end of epoch 0
def test_resume_equals_uninterrupted(stop, data_root, reference, tmp_path):
    run = tmp_path / "run"
    _fit(data_root, run, f"trainer.max_steps={stop}")
    assert _weights(run)[2] == stop
    _fit(data_root, run, f"trainer.max_steps={TOTAL}", "--resume", "last")
    _assert_same_run(reference, run)


def test_resume_by_path_and_missing(data_root, reference, tmp_path, capsys):
    run = tmp_path / "run"
    _fit(data_root, run, "trainer.max_steps=2")
    _fit(data_root, run, f"trainer.max_steps={TOTAL}", "--resume", str(run / "checkpoints" / "last.ckpt"))
    _assert_same_run(reference, run)
    rc = main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data_root, tmp_path / "iso" / "other"), "--resume", "last"])
    assert rc == 2 and "--resume last" in capsys.readouterr().err


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGUSR1"])
def test_signal_saves_and_resume_loses_nothing(signame, data_root, reference, tmp_path):
    run = tmp_path / "run"
    args = ["--config", str(DEMO_CONFIG), *tiny_overrides(data_root, run), *COMMON, "trainer.max_steps=1000"]
    status, out, last = signal_after_first_checkpoint(args, run, getattr(signal, signame))
    assert status == 128 + getattr(signal, signame), out[-3000:]  # interrupted: 143 for SIGTERM
    assert "pre-empted" in out or "interrupted" in out
    ckpt = torch.load(last, map_location="cpu", weights_only=False)
    stopped = ckpt["global_step"]
    assert 1 <= stopped < 1000
    if stopped > TOTAL:
        pytest.skip(f"the signal arrived after step {stopped} > {TOTAL} (machine too fast for this check)")
    flows_cli("fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data_root, run), *COMMON,
              f"trainer.max_steps={TOTAL}", "--resume", "last")
    _assert_same_run(reference, run)
