"""The trainer's precision and compile switches on CPU: bf16 autocast fast_dev_run, and `trainer.compile` reaching torch.compile."""

from __future__ import annotations

import math

import pytest
import torch
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.config import load_config
from flows.module import LOSS_NAMES
from flows.train import build_datamodule, build_module, fit


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_data_root(tmp_path_factory.mktemp("precision_data"), num_train=4, num_val=2)


def _fast_dev_run(data_root, run_dir, *extra: str):
    """fast_dev_run=1 through flows.train.fit with a module we keep, so its trainer's logged metrics can be read."""
    cfg = load_config(DEMO_CONFIG, tiny_overrides(data_root, run_dir, "trainer=cpu", "trainer.fast_dev_run=1", *extra))
    module = build_module(cfg, build_datamodule(cfg).normalization)
    return cfg, module


def _losses(module) -> dict[str, float]:
    metrics = module.trainer.callback_metrics
    return {name: float(metrics[f"loss/{name}"]) for name in (*LOSS_NAMES, "total")}


def test_bf16_mixed_fast_dev_run(data_root, tmp_path):
    cfg, module = _fast_dev_run(data_root, tmp_path / "run", "trainer.precision=bf16-mixed")
    seen = []

    def record(_mod, _inputs, output):
        if _mod.training:
            seen.append((torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")))

    handle = module.model.encoder.register_forward_hook(record)
    try:
        result = fit(cfg, module=module)
    finally:
        handle.remove()
    assert result.global_step == 1
    assert module.trainer.precision == "bf16-mixed"
    # the training forward really ran under CPU bf16 autocast
    assert seen and all(enabled and dtype == torch.bfloat16 for enabled, dtype in seen)
    losses = _losses(module)
    assert all(math.isfinite(v) for v in losses.values()), losses
    assert losses["total"] > 0
    assert all(torch.isfinite(p).all() and p.dtype == torch.float32 for p in module.model.parameters())


def test_compile_switch_reaches_torch_compile(data_root, tmp_path, monkeypatch):
    """`trainer.compile=true` compiles every part of the model with torch.compile, and a fast_dev_run trains through it.

    The project's switch takes no backend (inductor always); an inductor build on a loaded 2-core CPU takes far more
    than the test budget, so torch.compile is wrapped to force the `eager` backend: Dynamo still traces the model's
    parts (the code path of the switch), only the inductor code generation is skipped.
    """
    real_compile = torch.compile
    calls = []

    def eager_compile(fn, *args, **kwargs):
        calls.append(kwargs)
        kwargs["backend"] = "eager"
        return real_compile(fn, *args, **kwargs)

    monkeypatch.setattr(torch, "compile", eager_compile)
    cfg, module = _fast_dev_run(data_root, tmp_path / "run", "trainer.compile=true")
    torch._dynamo.reset()
    try:
        result = fit(cfg, module=module)
        counters = dict(torch._dynamo.utils.counters["stats"])
    finally:
        torch._dynamo.reset()
    assert result.global_step == 1
    parts = [name for name, child in module.model.named_children() if any(True for _ in child.parameters())]
    assert parts and len(calls) == len(parts) and all(c.get("dynamic") is True for c in calls)
    for name in parts:
        assert getattr(module.model, name)._compiled_call_impl is not None, name
    assert counters.get("unique_graphs", 0) > 0  # Dynamo really traced (and ran) graphs
    losses = _losses(module)
    assert all(math.isfinite(v) for v in losses.values()), losses
    # state-dict keys are unchanged by the in-place compile (no _orig_mod prefix)
    assert not any("_orig_mod" in k for k in module.model.state_dict())


def test_compile_off_is_plain(data_root, tmp_path):
    cfg, module = _fast_dev_run(data_root, tmp_path / "run")
    assert fit(cfg, module=module).global_step == 1
    assert all(child._compiled_call_impl is None for child in module.model.children())
