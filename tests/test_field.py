"""Displacement field and the multi-step decoder: Euler steps, candidate independence, inference modes."""

from __future__ import annotations

import torch
from batch_factory import random_batch
from tiny_model import activate_field, tiny_config

from flows.model.flows_model import FlowsModel


def _model(**overrides):
    torch.manual_seed(0)
    model = FlowsModel.build(tiny_config(**overrides)["model"])
    if model.field is not None:
        activate_field(model)
    return model.eval()


def test_one_step_is_one_explicit_euler_step_with_d_one():
    model, batch = _model(), random_batch()
    with torch.no_grad():
        ctx = model.encode(batch)
        base = model.base(ctx, tau=0.0)
        a = base.anchors
        ones = torch.ones(a.shape[:3])
        explicit = a + model.field(a, torch.zeros_like(ones), ones, base.slot, ctx, a)
        assert torch.allclose(model.refine(a, base.slot, ctx, steps=1), explicit, atol=1e-6)
        pred = model.predict(batch, steps=1)
        expected = model.normalizer.denormalize(explicit, batch["target_type"])
        valid = batch["target_mask"]
        assert not valid.all()  # the batch has padding: predict runs valid targets only, zeros elsewhere
        assert torch.allclose(pred["candidates"][valid], expected[valid], atol=1e-5)
        assert (pred["candidates"][~valid] == 0).all() and (pred["candidate_score"][~valid] == 0).all()
        # n steps: X <- X + (1/n) s(X, i/n, 1/n)
        x = a
        for i in range(4):
            x = x + 0.25 * model.field(x, ones * (i / 4), ones * 0.25, base.slot, ctx, a)
        assert torch.allclose(model.refine(a, base.slot, ctx, steps=4), x, atol=1e-6)
        assert not torch.allclose(model.refine(a, base.slot, ctx, steps=4), explicit, atol=1e-4)


def test_field_treats_candidates_independently_and_uses_t_and_d():
    model, batch = _model(), random_batch()
    with torch.no_grad():
        ctx = model.encode(batch)
        base = model.base(ctx, tau=0.0)
        a, mode = base.anchors, base.slot
        t, d = torch.zeros(a.shape[:3]), torch.ones(a.shape[:3])
        ref = model.field(a, t, d, mode, ctx, a)
        a2 = a.clone()
        a2[:, :, 0] += 5.0  # change only candidate 0
        out = model.field(a2, t, d, mode, ctx, a2)
        assert torch.allclose(out[:, :, 1:], ref[:, :, 1:], atol=1e-6)
        assert not torch.allclose(out[:, :, 0], ref[:, :, 0], atol=1e-4)
        assert not torch.allclose(model.field(a, t, torch.zeros_like(d), mode, ctx, a), ref, atol=1e-4)  # d = 0 regime differs
        assert not torch.allclose(model.field(a, t + 0.5, d, mode, ctx, a), ref, atol=1e-4)


def test_prior_only_mode_predicts_the_anchor_means():
    model, batch = _model(field={"enabled": False}), random_batch()
    assert model.field is None
    with torch.no_grad():
        pred = model.predict(batch)
        out = model.prior(model.encode(batch).target_context)
    mu_m = model.normalizer.denormalize(out.mu, batch["target_type"])
    valid = batch["target_mask"]
    assert torch.allclose(pred["candidates"][valid], mu_m[valid], atol=1e-5)
    assert pred["trajectory"].shape == (2, 3, 6, 80, 2)


def test_predict_outputs_per_contract_with_more_candidates_than_outputs():
    model, batch = _model(prior={"samples": 3}), random_batch()
    pred = model.predict(batch, steps=2, tau=0.5, generator=torch.Generator().manual_seed(0))
    assert pred["trajectory"].shape == (2, 3, 6, 80, 2) and pred["candidates"].shape == (2, 3, 18, 80, 2)
    assert pred["candidate_score"].shape == (2, 3, 18)
    assert torch.allclose(pred["score"].sum(-1), torch.ones(2, 3), atol=1e-6)
    idx = pred["index"]
    assert torch.equal(pred["trajectory"], torch.gather(pred["candidates"], 2, idx[..., None, None].expand(-1, -1, -1, 80, 2)))
