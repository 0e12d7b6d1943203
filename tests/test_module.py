"""FlowsModule: logged loss names, EMA after each optimiser step and in checkpoints, schedules, predict_step, overfitting."""

from __future__ import annotations

import csv
import math

import lightning as L
import torch
from batch_factory import random_batch
from lightning.pytorch.loggers import CSVLogger
from tiny_model import tiny_config
from torch.utils.data import DataLoader

from flows.losses.objective import LOSS_NAMES
from flows.model.ema import ema_update, warmup_decay
from flows.module import FlowsModule, make_lr_lambda


def _module(**overrides) -> FlowsModule:
    torch.manual_seed(0)
    cfg = tiny_config(**overrides)
    return FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], cfg["inference"], None)


def _loader(n=2):
    return DataLoader([random_batch(seed=i) for i in range(n)], batch_size=None, collate_fn=lambda b: b)


def _trainer(tmp_path, **kw):
    return L.Trainer(
        accelerator="cpu", enable_progress_bar=False, enable_model_summary=False, enable_checkpointing=False,
        default_root_dir=tmp_path, **kw,
    )


def test_training_logs_every_loss_and_ema_follows_each_optimizer_step(tmp_path):
    mod = _module()
    p0 = {k: v.detach().clone() for k, v in mod.model.named_parameters()}
    tr = _trainer(tmp_path, max_steps=1, logger=CSVLogger(tmp_path, name="log"), log_every_n_steps=1)
    tr.fit(mod, _loader(1))
    assert int(mod.ema_updates) == 1
    d = warmup_decay(mod.optim_cfg["ema_decay"], 0)
    ema = dict(mod.ema_model.named_parameters())
    changed = 0
    for name, p1 in mod.model.named_parameters():
        assert torch.allclose(ema[name], d * p0[name] + (1 - d) * p1, atol=1e-6), name
        changed += int(not torch.equal(p1, p0[name]))
    assert changed > 0
    with open(tr.logger.experiment.metrics_file_path) as f:
        header = next(csv.reader(f))
    for name in (*LOSS_NAMES, "total"):
        assert f"loss/{name}" in header


def test_ema_is_in_checkpoint_and_restored(tmp_path):
    mod = _module()
    tr = _trainer(tmp_path, max_steps=3, logger=False)
    tr.fit(mod, _loader(2))
    path = tmp_path / "m.ckpt"
    tr.save_checkpoint(path)
    state = torch.load(path, weights_only=False)["state_dict"]
    assert any(k.startswith("ema_model.") for k in state) and "ema_updates" in state
    loaded = FlowsModule.load_from_checkpoint(path)
    assert int(loaded.ema_updates) == 3
    for (name, a), (_, b) in zip(mod.ema_model.state_dict().items(), loaded.ema_model.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    # EMA and raw weights differ after training, so the restore is not the raw weights by accident
    assert any(not torch.equal(a, b) for a, b in zip(mod.ema_model.parameters(), mod.model.parameters(), strict=True))


def test_ema_update_formula():
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    wa = a.weight.detach().clone()
    ema_update(a, b, 0.9)
    assert torch.allclose(a.weight, 0.9 * wa + 0.1 * b.weight)


def test_lr_schedules():
    const = make_lr_lambda("constant", 10, 100, 10, (), 0.5, 0.0)
    assert abs(const(4) - 0.5) < 1e-9 and const(50) == 1.0
    multi = make_lr_lambda("multistep", 0, 100, 10, (2, 4), 0.5, 0.0)
    assert [multi(s) for s in (0, 19, 20, 39, 40, 99)] == [1.0, 1.0, 0.5, 0.5, 0.25, 0.25]
    cos = make_lr_lambda("cosine", 10, 110, 10, (), 0.5, 0.01)
    assert abs(cos(10) - 1.0) < 1e-9 and abs(cos(110) - 0.01) < 1e-9
    assert abs(cos(60) - (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 0.5)))) < 1e-9


def test_validation_and_predict_step_outputs():
    mod = _module().eval()
    batch = random_batch(seed=1)
    val = mod.validation_step(batch, 0)
    assert val["trajectory"].shape == (2, 3, 6, 80, 2) and val["score"].shape == (2, 3, 6)
    out = mod.predict_step(batch, 0)
    R = int(batch["target_mask"].sum())
    assert len(out["scenario_id"]) == R and out["object_id"].shape == (R,)
    assert out["trajectory"].shape == (R, 6, 80, 2) and out["trajectory"].dtype == torch.float64
    assert out["score"].shape == (R, 6) and torch.allclose(out["score"].sum(-1), torch.ones(R))
    assert out["object_id"].tolist() == batch["target_ids"][batch["target_mask"]].tolist()
    assert out["scenario_id"][-1] == "scene1"


def test_tiny_model_overfits_a_handful_of_scenes():
    torch.manual_seed(0)
    T = 20  # a 2 s horizon keeps this test to a few seconds on a loaded CPU
    batch = random_batch(batch_size=2, num_targets=3, seed=11, future_steps=T)
    fut, vf = batch["target_future"], batch["target_future_valid"].float()
    mean = (fut * vf[..., None]).sum((0, 1)) / vf[..., None].sum((0, 1)).clamp(min=1)
    std = (((fut - mean) ** 2 * vf[..., None]).sum((0, 1)) / vf[..., None].sum((0, 1)).clamp(min=1)).sqrt().clamp(min=0.1)
    norm = {"types": ["VEHICLE", "PEDESTRIAN", "CYCLIST"], "mean": [mean.tolist()] * 3, "std": [std.tolist()] * 3, "count": [1] * 3}
    cfg = tiny_config(prior={"future_steps": T, "num_waypoints": 5}, field={"path_waypoints": [4, 9, 14, 19]})
    cfg["optim"].update(ema_decay=0.9)
    mod = FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], cfg["inference"], norm)

    def min_ade() -> float:
        pred = mod.model.eval().predict(batch)
        err = ((pred["trajectory"] - fut[:, :, None]).norm(dim=-1) * vf[:, :, None]).sum(-1) / vf[:, :, None].sum(-1).clamp(min=1)
        return err.min(-1).values[batch["target_mask"]].mean().item()

    start = min_ade()
    steps = 240  # the default posterior pairing fits more slowly than wta: 0.35 m after 120 steps, 0.23 after 240
    opt = torch.optim.Adam(mod.model.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, make_lr_lambda("cosine", 10, steps, steps, (), 0.5, 0.01))
    for _ in range(steps):
        mod.model.train()
        loss = mod.objective(mod.model, batch, teacher=mod.ema_model)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        ema_update(mod.ema_model, mod.model, 0.9)
    end = min_ade()
    assert start > 2.0  # untrained: metres off
    print(f"overfit minADE {start:.3f} -> {end:.3f}")
    # 240 steps of this fit are chaotic: the EMA teacher's LayerNorm outputs scaled by 1 + 1e-7 moved the end from 0.23
    # to 0.32 m (seed 0) and from 0.18 to 0.11 m (seed 1), and the C LayerNorm's roundings to 0.38 and 0.27 m; a bound
    # with room for that still fails a model that does not fit (it stays at metres)
    assert end < 0.6 and end < start / 4, f"minADE after overfitting {end:.3f} m (start {start:.3f} m)"
