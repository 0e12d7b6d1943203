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


def test_endpoint_field_one_step_is_its_predicted_end_and_steps_compose_on_a_fixed_end():
    """'endpoint': one step from the anchor lands on Y_hat = P(A) + h; with an end independent of (x, t),
    n steps land on the same end (s = (Y_hat - X_t) / (1 - t) walks the straight line to it)."""
    from flows.model.trajectory_basis import basis_projection

    model, batch = _model(field={"parametrization": "endpoint"}), random_batch()
    field = model.field
    with torch.no_grad():
        ctx = model.encode(batch)
        base = model.base(ctx, tau=0.0)
        a = base.anchors
        ones = torch.ones(a.shape[:3])
        h = field.out(field.out_norm(torch.randn(*a.shape[:3], field.out_norm.normalized_shape[0]))).reshape(a.shape)
        P = basis_projection(field.out.basis)
        end = h + torch.einsum("bnqtj,ts->bnqsj", a, P)
        assert torch.allclose(a + field._displacement(h, a, 0 * ones, a), end, atol=1e-5)
        x = a
        for i in range(4):  # four jumps of 1/4 towards the same end
            x = x + 0.25 * field._displacement(h, x, ones * (i / 4), a)
        assert torch.allclose(x, end, atol=1e-4)
        # the whole model: one step = the head's end, which lies in the spline space (smooth)
        one = model.refine(a, base.slot, ctx, steps=1)
        assert torch.allclose(torch.einsum("bnqtj,ts->bnqsj", one, P), one, atol=1e-4)


def test_basis_projection_is_the_least_squares_projection_onto_the_splines():
    from flows.model.trajectory_basis import basis_projection, bspline_basis

    B = bspline_basis(16, 80)
    P = basis_projection(B)
    assert torch.allclose(P, P.T, atol=1e-5) and torch.allclose(P @ P, P, atol=1e-4)
    curve = torch.randn(16) @ B  # a spline is its own projection
    assert torch.allclose(curve @ P, curve, atol=1e-4)
    x = torch.randn(80)
    coef = torch.linalg.lstsq(B.T.double(), x.double()[:, None]).solution[:, 0]
    assert torch.allclose(x @ P, (coef @ B.double()).float(), atol=1e-4)  # the least-squares fit, computed independently


def test_endpoint_loss_weight_turns_displacement_error_into_endpoint_error():
    """On the conditional path X_t = (1 - t) A + t Y: (1 - t)^2 |s - (Y - A)|^2 = |Y_hat - Y|^2."""
    model = _model(field={"parametrization": "endpoint", "endpoint_reference": "zero"})
    field = model.field
    a, y, end = torch.randn(3, 1, 2, 4, 80, 2).unbind(0)
    t = torch.rand(1, 2, 4) * 0.9
    x_t = a + t[..., None, None] * (y - a)
    s = field._displacement(end, x_t, t, a)
    lhs = field.loss_weight(t)[..., None, None] * (s - (y - a)) ** 2
    assert torch.allclose(lhs, (end - y) ** 2, atol=1e-4)
    assert torch.equal(_model().field.loss_weight(t), torch.ones_like(t))  # displacement form: unweighted


def test_cross_attention_over_shared_and_own_keys_equals_the_materialised_keys():
    """A row's memory keys projected once for its Q queries give what each query attending over its own copy of
    [memory, path keys] gives (the materialised form through scaled_dot_product_attention): values and gradients,
    with rows whose memory or whose every key is padding."""
    from flows.model.displacement_field import CrossAttentionBlock, memory_attention_mask

    torch.manual_seed(0)
    R, Q, H, D, Km, W = 5, 3, 16, 12, 4, 6
    block = CrossAttentionBlock(H, D, num_heads=4).double().train()
    x = torch.randn(R, Q, H, dtype=torch.float64, requires_grad=True)
    memory = torch.randn(R, Km, D, dtype=torch.float64, requires_grad=True)
    path = torch.randn(R * Q, W, D, dtype=torch.float64, requires_grad=True)
    memory_mask, path_mask = torch.rand(R, Km) > 0.3, torch.rand(R * Q, W) > 0.4
    memory_mask[1], memory_mask[2] = False, False  # row 1: memory padded, its path keys valid
    path_mask[1 * Q:2 * Q], path_mask[2 * Q:3 * Q] = True, False  # row 2: no valid key at all
    path_mask[2 * Q + 1, 0] = True  # ... except one candidate's one path key

    def materialised(x, memory, path):
        keys = torch.cat([memory[:, None].expand(R, Q, Km, D).reshape(R * Q, Km, D), path], dim=1)
        allowed = memory_attention_mask(torch.cat([memory_mask[:, None].expand(R, Q, Km).reshape(R * Q, Km), path_mask], 1))
        return block._shared_keys(x.reshape(R * Q, 1, H), keys, allowed).reshape(R, Q, H)

    out, ref = block(x, memory, memory_mask, path, path_mask), materialised(x, memory, path)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    w = torch.randn_like(out)
    inputs = [x, memory, path, *block.parameters()]
    got = torch.autograd.grad((out * w).sum(), inputs)
    expect = torch.autograd.grad((ref * w).sum(), inputs)
    for a, b in zip(got, expect, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_field_under_no_grad_on_a_context_with_gradients_runs_inside_flop_counting():
    """The objective's one-step candidates (no_grad over a context that records gradients), as bench/train.py
    counts them with FlopCounterMode, whose module tracker hooks every module's tensor inputs."""
    from torch.utils.flop_counter import FlopCounterMode

    model, batch = _model(), random_batch()
    ctx = model.encode(batch)
    assert ctx.memory.requires_grad
    base = model.base(ctx, tau=0.0)
    with torch.no_grad():
        plain = model.refine(base.anchors.detach(), base.slot, ctx, steps=1)
        with FlopCounterMode(display=False) as counter:
            counted = model.refine(base.anchors.detach(), base.slot, ctx, steps=1)
    assert counter.get_total_flops() > 0
    torch.testing.assert_close(counted, plain, rtol=0, atol=0)
