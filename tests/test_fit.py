"""`flows fit` on CPU: fast_dev_run of every experiment config (shrunk), and a full tiny run's directory layout."""

from __future__ import annotations

import pytest
import torch
import yaml
from fit_utils import DEMO_CONFIG, REPO_ROOT, make_data_root, tiny_overrides

from flows.cli import main

EXPERIMENTS = sorted(p.stem for p in (REPO_ROOT / "configs" / "experiment").glob("*.yaml"))


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_data_root(tmp_path_factory.mktemp("data"))


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_fast_dev_run_every_experiment(experiment, data_root, tmp_path):
    config = REPO_ROOT / "configs" / "experiment" / f"{experiment}.yaml"
    rc = main(["fit", "--config", str(config), *tiny_overrides(data_root, tmp_path / "run"), "trainer=cpu",
               "trainer.fast_dev_run=1", "trainer.precision=32-true"])
    assert rc == 0
    stored = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert stored["run"]["name"] == experiment and stored["model"]["encoder"]["d_model"] == 16


def test_demo_config_full_run_layout(data_root, tmp_path):
    run = tmp_path / "run"
    rc = main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data_root, run), "callbacks=default",
               "callbacks.latency.warmup=1", "callbacks.latency.repeats=1", "trainer.max_epochs=2", "seed=1"])
    assert rc == 0
    for rel in ("config.yaml", "checkpoints/last.ckpt", "checkpoints/best.ckpt", "export/flows.ckpt", "export/best.ckpt"):
        assert (run / rel).is_file(), rel
    assert sorted(p.name for p in (run / "plots").glob("*.png")) == ["val_epoch000.png", "val_epoch001.png", "val_latest.png"]
    metrics = (next((run / "logs").glob("version_*/metrics.csv"))).read_text().splitlines()
    header = metrics[0].split(",")
    for key in ("loss/total", "loss/flow", "loss/cons", "val/mAP", "val/minADE", "train/grad_norm", "lr-AdamW",
                "latency/ms_per_scene", "latency/fps", "val/VEHICLE/mAP"):
        assert key in header, key
    last = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert last["kind"] == "training" and last["flows"]["config"]["seed"] == 1
    assert last["global_step"] == 8  # 2 epochs x 4 batches of 2 scenes
    best = torch.load(run / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=False)
    assert best["flows"]["config"]["run"]["dir"] == str(run)


def test_missing_data_is_a_clear_error(tmp_path, capsys):
    rc = main(["fit", "--config", str(DEMO_CONFIG), f"data.root={tmp_path}/nothing", f"run.dir={tmp_path}/run"])
    assert rc == 2
    assert "no prepared split 'train'" in capsys.readouterr().err


def test_config_error_exit_code(tmp_path, capsys):
    rc = main(["fit", "--config", str(DEMO_CONFIG), "trainer.max_stepz=3"])
    assert rc == 2 and "valid keys at 'trainer'" in capsys.readouterr().err
