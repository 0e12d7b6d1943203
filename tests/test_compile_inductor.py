"""torch.compile with the inductor backend on CPU: compiled equals eager for one training step and one prediction.

One tiny model (D = 32, one encoder layer, encoder dropout 0.1 so the compiled dropout path runs)
with its scene encoder compiled by inductor with dynamic shapes (what `trainer.compile` /
`inference.compile` apply to every part, flows.model.compile.compile_model; the encoder is the part
with compile-specific paths: padded grid, one attention block), against the same weights eagerly.
Tolerance 1e-4 (absolute and relative, float32): compiled graphs fuse and reorder float operations.
The prediction (`candidates` + `select`, what `predict` computes) runs in eval mode without
gradients, as validation and `flows predict` run it: an inference graph of its own (no joint
forward-backward trace), built once. The training step builds scalar kernels (`cpp.simdlen` 1),
the prediction vectorised ones: what a CPU user compiles (`inference.compile`) is checked as it
runs, and the training graph, which users compile on GPUs, builds faster (the whole test took
~170 s from a cold inductor cache on a 2-core machine, ~200 s all vectorised, ~120 s all scalar).
`inference.compile` on CPU compiles the parts after the encoder (`inference.compile_encoder: auto`):
their prediction is checked compiled by inductor as well, with scalar kernels (79 s from a cold
cache on a 2-core machine, 129 s vectorised; the vectorised prediction is the encoder's above).
`inference.compile` reaching `compile_model` is checked with the eager backend (fast).
"""

from __future__ import annotations

import copy

import pytest
import torch
from batch_factory import random_batch
from tiny_model import activate_field, tiny_config

from flows.model import product_kernels
from flows.model.compile import compile_model, inference_skip, is_compiled
from flows.module import FlowsModule

TOL = dict(atol=1e-4, rtol=1e-4)


def _module(compile_inference: bool = False) -> FlowsModule:
    cfg = tiny_config(encoder={"dropout": 0.1, "agent_polyline_layers": 1, "map_polyline_layers": 1})  # fewer kernels to build
    torch.manual_seed(0)
    module = FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], {**cfg["inference"], "compile": compile_inference}, None)
    activate_field(module.model)
    module.model.encoder.check_inputs = False  # its host syncs would split the graph
    return module


def _batch() -> dict:
    batch = random_batch(2, 10, 14, 6, 3, seed=3)
    batch["agent_mask"][1, 7:] = False  # padding, as real batches have
    batch["map_mask"][1, 9:] = False
    return batch


def test_training_step_and_prediction_compiled_equal_eager():
    eager = _module()
    compiled = copy.deepcopy(eager)
    # the compiled encoder runs the padded grid; eager packs valid tokens unless told not to, which draws a
    # different number of dropout numbers (tests/test_encoder_packing.py: the two are equal without dropout)
    eager.model.encoder.pack_tokens = False
    torch._dynamo.reset()
    compiled.model.encoder.compile(backend="inductor", dynamic=True)
    batch = _batch()
    results = []
    try:
        with torch._inductor.config.patch(fallback_random=True):  # eager's RNG stream (dropout) inside the graphs
            for module in (eager, compiled):
                module.train()
                module.ema_model.eval()
                torch.manual_seed(11)
                with torch._inductor.config.patch({"cpp.simdlen": 1}):
                    losses = module.objective(module.model, batch, teacher=module.ema_model, tau=0.0)
                    params = [p for p in module.model.parameters() if p.requires_grad]
                    grads = torch.autograd.grad(losses["total"], params, allow_unused=True)
                module.model.eval()
                with torch.no_grad():
                    cand, conf, selection = module.model.candidates(batch)
                    pred = module.model.select(cand, conf, selection)
                results.append((losses, grads, {"candidates": cand, **pred}))
    finally:
        torch._dynamo.reset()
    (le, ge, pe), (lc, gc, pc) = results
    assert le["total"] > 0 and torch.isfinite(le["total"])
    for name in le:
        torch.testing.assert_close(lc[name], le[name], **TOL, msg=name)
    encoder_grads = [g for (n, _), g in zip(eager.model.named_parameters(), ge, strict=True) if n.startswith("encoder.")]
    assert any(g is not None and g.abs().sum() > 0 for g in encoder_grads)
    for a, b in zip(gc, ge, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, **TOL)
    for key in ("trajectory", "score", "candidates"):
        torch.testing.assert_close(pc[key], pe[key], **TOL, msg=key)


def test_prediction_with_the_parts_after_the_encoder_compiled_equals_eager(monkeypatch):
    """What `inference.compile` runs on CPU: prior, field and scoring compiled by inductor, the encoder eager (and the
    prior's refiner, whose C kernel the compiled prior calls across a graph break)."""
    refiner_calls = []
    real_refiner = product_kernels.temporal_refiner
    monkeypatch.setattr(product_kernels, "temporal_refiner", lambda *a: refiner_calls.append(1) or real_refiner(*a))
    eager = _module().eval()
    compiled = copy.deepcopy(eager)
    torch._dynamo.reset()
    try:
        parts = compile_model(compiled.model, skip=inference_skip(compiled.model))
        assert parts == ["prior", "field", "scoring"]
        batch = _batch()
        with torch.no_grad(), torch._inductor.config.patch({"cpp.simdlen": 1}):
            pe, pc = eager.model.predict(batch), compiled.model.predict(batch)
            pc2 = compiled.model.predict(_batch())  # a second call reuses the graphs: the same values
    finally:
        torch._dynamo.reset()
    if product_kernels.library() is not None:
        assert len(refiner_calls) == 3  # eager, and both compiled calls
    for key in ("trajectory", "score", "candidates", "candidate_score"):
        torch.testing.assert_close(pc[key], pe[key], **TOL, msg=key)
        torch.testing.assert_close(pc2[key], pc[key], atol=0.0, rtol=0.0, msg=key)


def test_inference_skip_keeps_the_encoder_eager_on_cpu_only():
    model = _module().model
    assert inference_skip(model) == inference_skip(model, "auto") == ("encoder",)
    assert inference_skip(model, True) == inference_skip(model, "True") == ()
    assert inference_skip(model, False) == inference_skip(model, "false") == ("encoder",)
    assert inference_skip(copy.deepcopy(model).to("meta")) == ()  # any other device: every part compiled
    with pytest.raises(ValueError, match="compile_encoder"):
        inference_skip(model, "sometimes")
    with pytest.raises(ValueError, match="no parts named"):
        compile_model(model, backend="eager", skip=("decoder",))


def test_inference_compile_switch_compiles_the_evaluation_model_once(monkeypatch):
    """`inference.compile` compiles the EMA (evaluation) model's parts on first use, once; off by default."""
    real_compile = torch.compile
    calls = []

    def eager_compile(fn, *args, **kwargs):
        calls.append(kwargs)
        kwargs["backend"] = "eager"
        return real_compile(fn, *args, **kwargs)

    monkeypatch.setattr(torch, "compile", eager_compile)
    assert not is_compiled(_module().eval_model()) and not calls
    module = _module(compile_inference=True).eval()
    torch._dynamo.reset()
    try:
        model = module.eval_model()
        assert model is module.ema_model and is_compiled(model) and not is_compiled(module.model)
        # on CPU the encoder stays eager (inference.compile_encoder: auto)
        assert len(calls) == 3 and all(c.get("dynamic") is True for c in calls)
        assert getattr(model.encoder, "_compiled_call_impl", None) is None
        assert module.eval_model() is model and len(calls) == 3  # not twice
        out = model.predict(_batch())
        assert torch.isfinite(out["trajectory"]).all()
        forced = _module(compile_inference=True).eval()
        forced.inference_cfg["compile_encoder"] = True
        forced.eval_model()
        assert len(calls) == 7 and getattr(forced.ema_model.encoder, "_compiled_call_impl", None) is not None
    finally:
        torch._dynamo.reset()
