"""Every step token d a model is queried with lies in the set it was trained on (issue 17).

For each experiment config (and the demo), the tokens the objective feeds the student and the
EMA teacher during training are recorded, and so are the tokens `predict` (every step count of
`flows analyze steps` and `flows profile`), `flows analyze scale` and `flows analyze transport`
query; the queried set must lie inside the trained set saved with the weights.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from batch_factory import random_batch

from flows.analysis import scale, steps, transport
from flows.config.compose import load_config, to_dict
from flows.module import FlowsModule
from flows.profiling import DEFAULT_STEPS as PROFILE_STEPS

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted((REPO / "configs" / "experiment").glob("*.yaml")) + [REPO / "configs" / "demo.yaml"]
TINY = [
    "model.encoder.d_model=32", "model.encoder.num_layers=1", "model.encoder.num_heads=2", "model.encoder.ffn_dim=64",
    "model.encoder.num_neighbors=6", "model.encoder.memory_size=8", "model.prior.hidden_dim=32",
    "model.prior.decoder_channels=16", "model.field.hidden_dim=32", "model.field.num_heads=2",
    "model.field.time_embed_dim=16", "model.field.num_layers=1", "model.scoring.hidden_dim=32", "model.scoring.num_heads=2",
]


class TokenRecorder:
    """Wraps a field's forward and records every step token d it is called with."""

    def __init__(self, field: torch.nn.Module) -> None:
        self.tokens: set[float] = set()
        self._forward = field.forward
        field.forward = self  # instance attribute: only this field records

    def __call__(self, x, t, d, slot, ctx, start=None):
        self.tokens.update(round(float(v), 6) for v in torch.unique(d))
        return self._forward(x, t, d, slot, ctx, start)


def _module(config: Path) -> FlowsModule:
    cfg = to_dict(load_config(config, TINY))
    torch.manual_seed(0)
    module = FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], cfg["inference"], None)
    if module.model.field is not None:  # make the zero-initialised output act
        for m in (module.model, module.ema_model):
            for p in m.field.out.parameters():
                torch.nn.init.normal_(p, std=0.05)
    return module


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.stem)
def test_queried_step_tokens_lie_in_the_trained_set(config: Path) -> None:
    module = _module(config)
    model, teacher = module.model, module.ema_model
    if model.field is None:
        pytest.skip("no displacement field (anchors only)")
    trained = {round(t, 6) for t in model.step_tokens}
    assert trained == {round(t, 6) for t in module.objective.trained_step_tokens()}
    assert trained == {round(t, 6) for t in teacher.step_tokens}  # the EMA copy (and so the export) carries it

    student_rec, teacher_rec = TokenRecorder(model.field), TokenRecorder(teacher.field)
    torch.manual_seed(1)
    for i in range(6):
        module.objective(model, random_batch(batch_size=8, num_targets=8, seed=i), teacher=teacher)
    assert student_rec.tokens | teacher_rec.tokens <= trained
    # every trained token is actually exercised by training (the set is not merely declared)
    assert student_rec.tokens == trained

    query = TokenRecorder(teacher.field)  # evaluation runs the EMA weights
    teacher.eval()
    batch = random_batch(seed=9)
    with torch.no_grad():
        for n in sorted(set(steps.DEFAULT_STEPS) | set(PROFILE_STEPS)):
            teacher.predict(batch, steps=n)
        scale.scale_batch(teacher, batch, scale.DEFAULT_POINTS, tau=0.0)
        transport.transport_batch(teacher, batch, tau=0.0)
    assert query.tokens, "nothing queried the field"
    assert query.tokens <= trained, f"{config.stem}: queried {sorted(query.tokens)} outside trained {sorted(trained)}"
    if not module.objective.consistency:
        assert query.tokens == {0.0}  # plain flow matching integrates its velocity


def test_untrained_jump_is_refused_with_the_trained_set() -> None:
    module = _module(REPO / "configs" / "experiment" / "flows_womd.yaml")
    model = module.ema_model.eval()
    with pytest.raises(ValueError, match=r"d = 0.333333 was never trained.*jumps \[0.0625, 0.125, 0.25, 0.5, 1.0\]"):
        model.predict(random_batch(seed=2), steps=3)


def test_velocity_field_takes_euler_steps_of_the_velocity() -> None:
    module = _module(REPO / "configs" / "experiment" / "prior_only.yaml")
    model = module.ema_model.eval()
    batch = random_batch(seed=3)
    with torch.no_grad():
        ctx = model.encode(batch)
        base = model.base(ctx, tau=0.0)
        x = base.anchors
        for i in range(4):
            t = torch.full(x.shape[:3], i / 4)
            x = x + 0.25 * model.field(x, t, torch.zeros_like(t), base.slot, ctx, base.anchors)
        torch.testing.assert_close(model.refine(base.anchors, base.slot, ctx, steps=4), x)
