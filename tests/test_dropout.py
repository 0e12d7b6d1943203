"""flows.model.dropout: the 16-bit keep masks, dropout and ReLU + dropout against their definitions."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from flows.model.dropout import (
    MIN_ELEMENTS,
    Dropout,
    ReLUDropout,
    dropout,
    keep_mask,
    keep_probability,
    keep_threshold,
    relu_dropout,
)
from flows.model.local_attention import LocalAttentionLayer


def test_keep_probability_is_one_minus_p_to_the_nearest_level():
    assert keep_threshold(0.1) == round(0.9 * 65536) == 58982
    assert keep_probability(0.1) == 58982 / 65536
    assert keep_threshold(0.0) == 65536 and keep_threshold(1.0) == 0
    for p in (0.05, 0.1, 0.15, 0.5, 0.9):
        assert abs(keep_probability(p) - (1 - p)) <= 0.5 / 65536


@pytest.mark.parametrize("p", [0.1, 0.5, 0.97])
def test_keep_mask_rate_and_independence(p):
    torch.manual_seed(0)
    n = 1 << 20
    mask = keep_mask((n,), p)
    assert mask.dtype == torch.bool and mask.shape == (n,)
    q = keep_probability(p)
    sd = math.sqrt(q * (1 - q) / n)
    assert abs(mask.float().mean().item() - q) < 5 * sd
    # the four 16-bit lanes of one 64-bit draw, and neighbouring draws, are independent
    m = mask.float()
    for lag in (1, 2, 3, 4, 5):
        both = (m[:-lag] * m[lag:]).mean().item()
        assert abs(both - q * q) < 6 * math.sqrt(q * q * (1 - q * q) / n)


def test_keep_mask_shapes_and_seed():
    torch.manual_seed(3)
    a = keep_mask((7, 5, 3), 0.2)
    torch.manual_seed(3)
    b = keep_mask((7, 5, 3), 0.2)
    assert a.shape == (7, 5, 3) and torch.equal(a, b)
    assert keep_mask((4, 4), 0.0).all()  # every level keeps
    assert not keep_mask((4, 4), 1.0).any()
    torch.manual_seed(3)
    as_float = keep_mask((7, 5, 3), 0.2, dtype=torch.float32)
    assert as_float.dtype == torch.float32 and torch.equal(as_float, a.float())


@pytest.mark.parametrize("fn, definition, derivative", [
    (dropout, lambda x, m: x * m, lambda x, m: m),  # x times the keep mask over the keep probability
    (relu_dropout, lambda x, m: torch.relu(x * m), lambda x, m: m * (x > 0)),  # ReLU, then the same mask
])
def test_values_and_gradients_are_the_definition_under_the_same_mask(fn, definition, derivative):
    x = torch.randn(64, 1024, requires_grad=True)
    p = 0.1
    torch.manual_seed(5)
    out = fn(x, p, training=True)
    torch.manual_seed(5)
    m = keep_mask(x.shape, p).float() * (1.0 / keep_probability(p))  # 0 or the scale
    assert torch.equal(out, definition(x.detach(), m))
    out.backward(torch.ones_like(out))
    assert torch.equal(x.grad, derivative(x.detach(), m))


def test_dropout_is_unbiased():
    torch.manual_seed(1)
    x = torch.full((1 << 20,), 2.0)
    out = dropout(x, 0.3, training=True)
    values = torch.unique(out)
    assert len(values) == 2 and values[0] == 0.0
    assert values[1].item() == pytest.approx(2.0 / keep_probability(0.3), rel=1e-6)
    q = keep_probability(0.3)
    assert abs(out.mean().item() - 2.0) < 5 * 2.0 / q * math.sqrt(q * (1 - q) / x.numel())


def test_relu_dropout_saves_only_its_output():
    x = torch.randn(32, 2048, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t) or t, lambda t: t):
        out = relu_dropout(x, 0.1, training=True)
    assert len(saved) == 1 and saved[0].data_ptr() == out.data_ptr()


def test_dropout_gradients_match_autograd_of_the_definition():
    torch.manual_seed(0)
    x = torch.randn(4, 4096, dtype=torch.float64, requires_grad=True)
    for fn in (dropout, relu_dropout):
        assert torch.autograd.gradcheck(lambda t, fn=fn: (torch.manual_seed(7), fn(t, 0.2, True))[1], (x,), fast_mode=True)


def test_eval_and_zero_p_are_identity_and_relu():
    x = torch.randn(40, 1000)
    assert dropout(x, 0.5, training=False) is x
    assert dropout(x, 0.0, training=True) is x
    assert torch.equal(relu_dropout(x.clone(), 0.5, training=False), torch.relu(x))
    with torch.no_grad():
        y = x.clone()
        assert torch.equal(relu_dropout(y, 0.0, training=True), torch.relu(x))
    # with autograd on, the ReLU is not in place (its input may be needed)
    xg = x.clone().requires_grad_()
    out = relu_dropout(xg, 0.0, training=True)
    out.sum().backward()
    assert torch.equal(xg.grad, (x > 0).float())
    m = Dropout(0.5).eval()
    assert m(x) is x
    assert torch.equal(ReLUDropout(0.5).eval()(x.clone()), torch.relu(x))


def test_small_tensors_and_p_one_use_torch_dropout():
    x = torch.randn(MIN_ELEMENTS // 4)
    torch.manual_seed(2)
    a = dropout(x, 0.3, training=True)
    torch.manual_seed(2)
    b = F.dropout(x, 0.3, training=True)
    assert torch.equal(a, b)
    big = torch.randn(MIN_ELEMENTS * 2)
    assert not dropout(big, 1.0, training=True).any()
    # half precision: torch's kernels scale in float32 (a bf16 scale would round)
    half = torch.randn(MIN_ELEMENTS * 2).to(torch.bfloat16)
    for fn, ref in ((dropout, lambda t: F.dropout(t, 0.1, True)), (relu_dropout, lambda t: F.dropout(torch.relu(t), 0.1, True))):
        torch.manual_seed(6)
        a = fn(half, 0.1, True)
        torch.manual_seed(6)
        assert torch.equal(a, ref(half))


def test_inplace_dropout_module_keeps_torch_semantics():
    x = torch.ones(4096 * 8)
    torch.manual_seed(4)
    out = Dropout(0.25, inplace=True)(x)
    assert out.data_ptr() == x.data_ptr()
    assert set(torch.unique(out).tolist()) <= {0.0, torch.tensor(1 / 0.75).item()}


def test_relu_dropout_rejects_bad_p():
    with pytest.raises(ValueError, match="dropout probability"):
        ReLUDropout(1.5)


def test_local_attention_ffn_keeps_its_state_dict_keys():
    layer = LocalAttentionLayer(d_model=16, num_heads=2, ffn_dim=32, dropout=0.1, pose_dim=5)
    keys = {k for k in layer.state_dict() if k.startswith("ffn.")}
    assert keys == {"ffn.0.weight", "ffn.0.bias", "ffn.3.weight", "ffn.3.bias"}
