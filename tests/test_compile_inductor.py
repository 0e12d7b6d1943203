"""torch.compile with the inductor backend on CPU (`trainer.compile`, `inference.compile`): compiled equals eager.

One tiny model (D = 32, one encoder layer), one training step (loss and every gradient) and one
prediction, compiled with inductor and dynamic shapes (flows.model.compile.compile_model) against
the same weights run eagerly. Tolerance 1e-4 (absolute and relative, float32): the compiled graphs
fuse and reorder float operations, nothing else differs.
"""

from __future__ import annotations

import copy

import pytest
import torch
from batch_factory import random_batch
from tiny_model import activate_field, tiny_config

from flows.model.compile import compile_model, is_compiled
from flows.module import FlowsModule

TOL = dict(atol=1e-4, rtol=1e-4)


@pytest.fixture(scope="module")
def modules():
    cfg = tiny_config()
    torch.manual_seed(0)
    eager = FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], {**cfg["inference"], "compile": True}, None)
    activate_field(eager.model)
    eager.ema_model.load_state_dict(eager.model.state_dict())
    compiled = copy.deepcopy(eager)
    eager.inference_cfg["compile"] = False
    return eager, compiled


def test_training_step_and_prediction_compiled_equal_eager(modules):
    eager, compiled = modules
    torch._dynamo.reset()
    assert compile_model(compiled.model) == ["encoder", "prior", "field", "scoring"]
    assert is_compiled(compiled.model) and not is_compiled(eager.model)
    batch = random_batch(2, 10, 14, 6, 3, seed=3)
    batch["agent_mask"][1, 7:] = False  # padding, as real batches have
    batch["map_mask"][1, 9:] = False
    results = []
    with torch._inductor.config.patch(fallback_random=True):  # eager's RNG stream inside compiled graphs
        for module in (eager, compiled):
            module.train()
            module.ema_model.eval()
            torch.manual_seed(11)
            losses = module.objective(module.model, batch, teacher=module.ema_model, tau=0.0)
            grads = torch.autograd.grad(losses["total"], [p for p in module.model.parameters() if p.requires_grad],
                                        allow_unused=True)
            results.append((losses, grads))
        (le, ge), (lc, gc) = results
        for name in le:
            torch.testing.assert_close(lc[name], le[name], **TOL, msg=name)
        assert sum(g is not None for g in ge) > 0
        for a, b in zip(gc, ge, strict=True):
            assert (a is None) == (b is None)
            if a is not None:
                torch.testing.assert_close(a, b, **TOL)
        # prediction: inference.compile compiles the evaluation (EMA) model on first use
        eager.eval()
        compiled.eval()
        assert not is_compiled(compiled.ema_model)
        model_c = compiled.eval_model()
        assert is_compiled(model_c) and not is_compiled(eager.eval_model())
        pe = eager.eval_model().predict(batch)
        pc = model_c.predict(batch)
    for key in ("trajectory", "score", "candidates"):
        torch.testing.assert_close(pc[key], pe[key], **TOL, msg=key)
    torch._dynamo.reset()
