"""A shrunk `python -m flows.demo` end to end: synth, prep, fit, validate, baseline, summary.json."""

from __future__ import annotations

import json

import torch
from fit_utils import TINY_MODEL

from flows.demo import constant_velocity, main


def test_constant_velocity_is_x_plus_vt():
    current = torch.zeros(1, 2, 7)
    current[0, 0, :5] = torch.tensor([1.0, 2.0, 0.0, 3.0, -1.0])
    batch = {"gt": {"target_current": current}, "target_mask": torch.tensor([[True, False]])}
    traj, score = constant_velocity(batch)
    assert traj.shape == (1, 1, 80, 2) and score.tolist() == [[1.0]]
    assert torch.allclose(traj[0, 0, -1], torch.tensor([1.0 + 3.0 * 8.0, 2.0 - 8.0], dtype=torch.float64))
    assert torch.allclose(traj[0, 0, 0], torch.tensor([1.3, 1.9], dtype=torch.float64))


def test_shrunk_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["--out", str(out), "--num-train", "12", "--num-val", "4", "--max-steps", "3", "--max-epochs", "1", "--",
               *TINY_MODEL, "data.num_workers=0", "data.batch_size=4", "callbacks.latency.repeats=1"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    keys = {"minADE", "minFDE", "MissRate", "OverlapRate", "mAP", "soft_mAP"}
    assert set(summary["model"]) == keys and set(summary["baseline_constant_velocity"]) == keys
    assert summary["baseline_constant_velocity"]["minADE"] > 0
    printed = capsys.readouterr().out
    assert "const. vel." in printed and str(out / "run" / "export" / "flows.ckpt") in printed
    assert (out / "run" / "plots" / "val_latest.png").is_file()
