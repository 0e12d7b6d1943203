"""Short runs behave (issue 14 item 8): the schedule follows trainer.max_steps, the last step is logged, the whole
resolved config reaches hparams.yaml, and the framework's own start-up warnings are gone."""

from __future__ import annotations

import logging
import math
import warnings

import pytest
import torch
import yaml
from fit_utils import DEMO_CONFIG, logged_series, make_data_root, tiny_overrides

from flows.cli import main

MAX_STEPS = 4
# the framework's own noise in every fit before issue 14
NOISE = ("was configured so", "Total Flops", "module(s) in eval mode", "modules in eval mode",
         "smaller than the logging interval")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("short")
    data = make_data_root(root / "data", num_train=4, num_val=2)
    run = root / "run"
    args = ["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), f"trainer.max_steps={MAX_STEPS}",
            "trainer.max_epochs=100", "trainer.log_every_n_steps=10", "trainer.limit_train_batches=1.0",
            "trainer.check_val_every_n_epoch=100"]
    handler = _Collect()
    lightning_logger = logging.getLogger("lightning.pytorch")
    lightning_logger.addHandler(handler)
    old_level = lightning_logger.level
    lightning_logger.setLevel(logging.INFO)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert main(args) == 0
    finally:
        lightning_logger.removeHandler(handler)
        lightning_logger.setLevel(old_level)
    return run, data, [str(w.message) for w in caught], handler.lines


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_schedule_length_follows_max_steps(short_run):
    run, *_ = short_run
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == MAX_STEPS
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    base, floor = cfg["optim"]["lr"], cfg["optim"]["min_lr_ratio"]
    lr = ckpt["optimizer_states"][0]["param_groups"][0]["lr"]
    # a cosine over the 4 steps has reached its floor; over the former fixed 1500 steps it would still be ~base
    assert math.isclose(lr, base * floor, rel_tol=1e-6), (lr, base * floor)


def test_last_step_metrics_logged(short_run):
    run, *_ = short_run
    series = logged_series(run, "loss/total")
    assert list(series) == [MAX_STEPS - 1]  # Lightning alone (every 10 steps) logs nothing in 4 steps
    assert math.isfinite(series[MAX_STEPS - 1])


def test_hparams_hold_the_whole_config(short_run):
    run, data, *_ = short_run
    hparams = yaml.safe_load(next((run / "logs").glob("version_*/hparams.yaml")).read_text())
    assert hparams["seed"] == 0
    assert hparams["trainer"]["max_steps"] == MAX_STEPS
    assert hparams["data"]["root"] == str(data.resolve())
    assert hparams["run"]["dir"] == str(run.resolve())
    assert "normalization" in hparams and hparams["model"]["encoder"]["d_model"] == 16  # the module's own, still there


def test_no_framework_warnings(short_run):
    _, _, caught, infos = short_run
    noisy = [m for m in [*caught, *infos] if any(n in m for n in NOISE)]
    assert not noisy, noisy
    assert any(m.startswith("model: ") and "EMA teacher" in m for m in infos)  # the summary that replaces Lightning's


def test_check_eval_modules_names_a_stray_module():
    from tiny_model import tiny_config

    from flows.module import FlowsModule
    from flows.train import check_eval_modules

    cfg = tiny_config()
    module = FlowsModule(model=cfg["model"], loss=cfg["loss"], optim=cfg["optim"], inference=cfg["inference"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_eval_modules(module)  # only the EMA teacher is in eval mode: intended, no warning
        assert not caught
        module.model.encoder.eval()
        check_eval_modules(module)
    assert len(caught) == 1 and "model.encoder" in str(caught[0].message)
