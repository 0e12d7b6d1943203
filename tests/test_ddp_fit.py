"""`flows fit` with 2 DDP processes on CPU (gloo): trains, validates over both ranks, checkpoints once."""

from __future__ import annotations

import torch
from fit_utils import DEMO_CONFIG, flows_cli, make_data_root, tiny_overrides


def test_ddp_two_gloo_processes(tmp_path):
    data = make_data_root(tmp_path / "data", num_train=8, num_val=5)
    run = tmp_path / "run"
    proc = flows_cli("fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.devices=2",
                     "trainer.strategy=ddp", "trainer.max_epochs=1", timeout=400)
    out = proc.stdout + proc.stderr
    assert "distributed_backend=gloo" in out and "All distributed processes registered" in out
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    # 8 scenes, batch 2, 2 ranks: 2 optimizer steps per epoch
    assert ckpt["global_step"] == 2
    best = next(v for k, v in ckpt["callbacks"].items() if k.startswith("ModelCheckpoint{'monitor': 'val/mAP'"))
    assert best["best_model_score"] is not None  # validation metrics were computed (synced over both ranks)
    assert (run / "checkpoints" / "best.ckpt").is_file() and (run / "export" / "flows.ckpt").is_file()
    assert len(list((run / "logs").glob("version_*"))) == 1  # one logger (rank 0), one run directory
