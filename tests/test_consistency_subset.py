"""The teacher's consistency target on the consistency subset equals the full teacher pass restricted to it."""

from __future__ import annotations

import pytest
import torch
from batch_factory import random_batch
from tiny_model import student_and_teacher

from flows.losses.flow_matching import consistency_target, interpolant, sample_steps
from flows.losses.objective import FlowsObjective


@pytest.mark.parametrize("teacher_context", ["ema", "student"])
@pytest.mark.parametrize("consistency_base", ["velocity", "field"])
@pytest.mark.parametrize("pairing", ["wta", "uniform"])
def test_subset_target_equals_full_teacher_pass(teacher_context, consistency_base, pairing):
    batch = random_batch(batch_size=4, num_targets=3, seed=11)
    model, teacher = student_and_teacher(pairing)
    obj = FlowsObjective(consistency_fraction=0.4, teacher_context=teacher_context, consistency_base=consistency_base)
    ctx = model.encode(batch)
    base = model.base(ctx, 0.0)
    pa, pmode = base.anchors, base.slot
    if pairing == "wta":
        pa, pmode = pa[:, :, :1], pmode[:, :, :1]
    g = torch.Generator().manual_seed(3)
    steps = sample_steps(pa.shape[:3], 0.4, 3, pa.device, g)
    x_t = interpolant(pa, torch.randn(pa.shape, generator=g), steps.t)
    s = model.field(x_t, steps.t, steps.d_student, pmode, ctx, pa)
    cons = steps.is_consistency & batch["target_mask"][..., None]
    cons[1] = False  # a scene without any consistency pair: the teacher's encoder skips it
    cons[2, 0, 0] = cons[3, 0, 0] = True  # later scenes present: their rows shift in the sub-batch
    assert cons.any()
    got = obj.consistency_target(teacher, batch, ctx, x_t, steps, pmode, pa, cons, s)
    # The student's geometry handed to the teacher (as FlowsObjective.__call__ does) changes nothing.
    shared = obj.consistency_target(teacher, batch, ctx, x_t, steps, pmode, pa, cons, s, model.geometry(batch))
    torch.testing.assert_close(shared, got, atol=0, rtol=0)

    # Reference: the whole teacher network on every pair, as eq. 14 reads.
    with torch.no_grad():
        tctx = teacher.encode(batch) if teacher_context == "ema" else model.encode(batch)
        d_token = steps.d_half
        if consistency_base == "velocity":
            d_token = torch.where(steps.d_half <= 0.5**obj.consistency_levels, torch.zeros_like(d_token), d_token)
        ref = consistency_target(lambda x, t, d: teacher.field(x, t, d, pmode, tctx, pa), x_t, steps.t, steps.d_half, d_token)
    torch.testing.assert_close(got[cons], ref[cons], atol=1e-5, rtol=1e-5)
    assert torch.equal(got[~cons], s.detach()[~cons])  # outside the subset: zero error by construction


def test_no_consistency_pair_leaves_the_teacher_idle():
    batch = random_batch(batch_size=2, seed=2)
    model, teacher = student_and_teacher("wta")
    calls = []
    teacher.encode = lambda b: calls.append(b)  # must not be called
    ctx = model.encode(batch)
    base = model.base(ctx, 0.0)
    pa, pmode = base.anchors[:, :, :1], base.slot[:, :, :1]
    steps = sample_steps(pa.shape[:3], 0.5, 3, pa.device, torch.Generator().manual_seed(0))
    s = model.field(pa, steps.t, steps.d_student, pmode, ctx, pa)
    none = torch.zeros(pa.shape[:3], dtype=torch.bool)
    got = FlowsObjective().consistency_target(teacher, batch, ctx, pa, steps, pmode, pa, none, s)
    assert calls == [] and torch.equal(got, s.detach())
