"""flows.model.linear: the oneDNN product equals F.linear (values and gradients); the switch and its fallbacks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from batch_factory import random_batch
from tiny_model import tiny_config
from torch import nn

from flows.model import linear as linear_mod
from flows.model.flows_model import FlowsModel
from flows.model.linear import CPU_GEMMS, Linear, linear, onednn_available, set_cpu_gemm

needs_onednn = pytest.mark.skipif(not onednn_available(), reason="this torch build has no oneDNN linear op")
TOL = dict(atol=1e-5, rtol=1e-5)  # float32 products that differ only in summation order
MIN_FLOPS = linear_mod.ONEDNN_MIN_FLOPS


@pytest.fixture(autouse=True)
def every_product_by_onednn(monkeypatch):
    """The small products of these tests through oneDNN too (by default they keep the BLAS: test_small_products_keep_the_blas)."""
    monkeypatch.setattr(linear_mod, "ONEDNN_MIN_FLOPS", 0)


def _grads(fn, *tensors):
    leaves = [t.detach().clone().requires_grad_(True) for t in tensors]
    out = fn(*leaves)
    (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    return out.detach(), [t.grad for t in leaves]


@needs_onednn
@pytest.mark.parametrize("shape", [(7, 13), (3, 5, 13), (2, 3, 4, 13), (13,)])
@pytest.mark.parametrize("bias", [True, False])
def test_forward_and_backward_equal_f_linear(shape, bias):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(*shape, generator=g)
    w = torch.randn(11, 13, generator=g)
    b = torch.randn(11, generator=g) if bias else None
    args = (x, w, b) if bias else (x, w)
    ref, ref_grads = _grads(lambda *t: F.linear(*t), *args)
    out, grads = _grads(lambda *t: linear(*t, cpu_gemm="onednn") if bias else linear(t[0], t[1], None, "onednn"), *args)
    assert out.shape == ref.shape == (*shape[:-1], 11)
    torch.testing.assert_close(out, ref, **TOL)
    for got, want in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got, want, **TOL)


@needs_onednn
def test_strided_inputs_and_sliced_weights():
    g = torch.Generator().manual_seed(1)
    wide = torch.randn(9, 20, generator=g)
    w = wide[:, 4:14]  # a column slice: neither row- nor column-major dense
    x = torch.randn(10, 6, generator=g).t()  # [6, 10] column-major
    x3 = torch.randn(5, 4, 12, generator=g)[:, :, 1:11]  # non-contiguous last axis
    torch.testing.assert_close(linear(x, w, None, "onednn"), F.linear(x, w), **TOL)
    torch.testing.assert_close(linear(x3, w.t().contiguous().t(), None, "onednn"), F.linear(x3, w), **TOL)
    ref, ref_grads = _grads(lambda a, b: F.linear(a, b[:, 4:14]), x3, wide)
    out, grads = _grads(lambda a, b: linear(a, b[:, 4:14], None, "onednn"), x3, wide)
    torch.testing.assert_close(out, ref, **TOL)
    for got, want in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(got, want, **TOL)


def test_empty_input_and_no_grad():
    layer = Linear(4, 3)
    assert layer(torch.zeros(0, 4)).shape == (0, 3)
    assert layer(torch.zeros(2, 0, 4)).shape == (2, 0, 3)
    x = torch.randn(5, 4)
    with torch.no_grad():
        out = layer(x)
    assert not out.requires_grad
    torch.testing.assert_close(out, F.linear(x, layer.weight, layer.bias), **TOL)


def test_inplace_relu_after_a_layer_keeps_gradients():
    torch.manual_seed(0)
    ours = nn.Sequential(Linear(6, 8), nn.ReLU(inplace=True), Linear(8, 2))
    ref = nn.Sequential(nn.Linear(6, 8), nn.ReLU(inplace=True), nn.Linear(8, 2))
    ref.load_state_dict(ours.state_dict())  # same parameters and state dict keys as nn.Linear
    x = torch.randn(3, 4, 6)
    ours(x).square().sum().backward()
    ref(x).square().sum().backward()
    for a, b in zip(ours.parameters(), ref.parameters(), strict=True):
        torch.testing.assert_close(a.grad, b.grad, **TOL)


def _count_onednn_calls(monkeypatch) -> list[int]:
    calls = [0]
    real = linear_mod._product

    def counted(*args):
        calls[0] += 1
        return real(*args)

    monkeypatch.setattr(linear_mod, "_product", counted)
    return calls


@needs_onednn
def test_fallbacks_take_f_linear(monkeypatch):
    calls = _count_onednn_calls(monkeypatch)
    x, w = torch.randn(4, 5), torch.randn(3, 5)
    linear(x, w, None, "blas")
    linear(x.double(), w.double(), None, "onednn")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = linear(x, w, None, "onednn")
    assert out.dtype == torch.bfloat16  # autocast's own lowering, not ours
    assert calls[0] == 0
    linear(x, w, None, "onednn")
    assert calls[0] == 1


def test_set_cpu_gemm_sets_every_layer_and_names_the_key():
    model = nn.Sequential(Linear(2, 3), nn.ReLU(), nn.Sequential(Linear(3, 3), nn.Linear(3, 1)))
    assert set_cpu_gemm(model, "blas") == 2
    assert [m.cpu_gemm for m in model.modules() if isinstance(m, Linear)] == ["blas", "blas"]
    with pytest.raises(ValueError, match=r"model\.cpu_gemm.*'mkl'"):
        set_cpu_gemm(model, "mkl")


@needs_onednn
def test_model_config_key_switches_and_predictions_agree(monkeypatch):
    """model.cpu_gemm reaches every layer; a tiny model predicts the same through either GEMM."""
    batch = random_batch(batch_size=2, num_agents=10, num_map=12, num_targets=2, seed=3)
    preds = {}
    for name in CPU_GEMMS:
        cfg = tiny_config()["model"]
        cfg["cpu_gemm"] = name
        torch.manual_seed(0)
        model = FlowsModel.build(cfg).eval()
        layers = [m for m in model.modules() if isinstance(m, Linear)]
        assert layers and all(m.cpu_gemm == name for m in layers)
        calls = _count_onednn_calls(monkeypatch)
        with torch.no_grad():
            preds[name] = model.predict(batch)
        assert (calls[0] > 0) == (name == "onednn")
    for key in ("trajectory", "score"):
        torch.testing.assert_close(preds["onednn"][key], preds["blas"][key], atol=1e-4, rtol=1e-4)
    cfg = tiny_config()["model"]
    cfg["cpu_gemm"] = "fast"
    with pytest.raises(ValueError, match="model.cpu_gemm"):
        FlowsModel.build(cfg)


@needs_onednn
def test_flop_counter_counts_the_onednn_products():
    """torch.utils.flop_counter counts a layer's forward and backward as it counts F.linear's."""
    from torch.utils.flop_counter import FlopCounterMode

    counts = {}
    for name in CPU_GEMMS:
        layer = Linear(13, 11)
        set_cpu_gemm(layer, name)
        x = torch.randn(3, 7, 13, requires_grad=True)
        with FlopCounterMode(display=False) as counter:
            layer(x).sum().backward()
        counts[name] = counter.get_total_flops()
    assert counts["onednn"] == counts["blas"] == 3 * (2 * 21 * 13 * 11)  # forward, grad of x, grad of W
    # without autograd the fused forms: the ReLU and the sum (`.binary`, whose second argument is the summand)
    layer, x, other = Linear(13, 11), torch.randn(3, 7, 13), torch.randn(3, 7, 11)
    for fused in (lambda: layer.forward_relu(x), lambda: layer.forward_add(x, other)):
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            fused()
        assert counter.get_total_flops() == 2 * 21 * 13 * 11


@needs_onednn
def test_small_products_keep_the_blas(monkeypatch):
    """Under ONEDNN_MIN_FLOPS a product takes F.linear (oneDNN's per-call cost would exceed its gain)."""
    monkeypatch.setattr(linear_mod, "ONEDNN_MIN_FLOPS", MIN_FLOPS)
    calls = _count_onednn_calls(monkeypatch)
    out_features, in_features = 64, 64
    rows_at_threshold = -(-MIN_FLOPS // (2 * in_features * out_features))
    w = torch.randn(out_features, in_features)
    linear(torch.randn(rows_at_threshold - 1, in_features), w, None, "onednn")
    assert calls[0] == 0
    x = torch.randn(rows_at_threshold, in_features)
    torch.testing.assert_close(linear(x, w, None, "onednn"), F.linear(x, w), **TOL)
    assert calls[0] == 1


@needs_onednn
@pytest.mark.parametrize("bias", [True, False])
def test_forward_relu_equals_relu_of_the_layer(bias, monkeypatch):
    """Linear.forward_relu: one oneDNN call with a fused ReLU without autograd, the same values as relu(layer(x));
    with autograd, relu(layer(x)) and its gradients; linear_relu falls back to relu(layer(x)) for other layers."""
    from flows.model.linear import linear_relu

    torch.manual_seed(0)
    layer = Linear(13, 11, bias=bias)
    x = torch.randn(4, 7, 13)
    calls = _count_onednn_calls(monkeypatch)
    with torch.no_grad():
        fused = layer.forward_relu(x)
        assert calls[0] == 1  # the ReLU rode along with the product
        expect = torch.relu(layer(x))
    assert (expect == 0).any() and (expect > 0).any()
    assert torch.equal(fused, expect)
    got, got_grads = _grads(lambda x, w: linear(x, w, layer.bias, "onednn", relu=True), x, layer.weight)
    ref, ref_grads = _grads(lambda x, w: torch.relu(F.linear(x, w, layer.bias)), x, layer.weight)
    torch.testing.assert_close(got, ref, **TOL)
    for a, b in zip(got_grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, **TOL)
    other = nn.Linear(13, 11)
    assert torch.equal(linear_relu(other, x), torch.relu(other(x)))
    assert torch.equal(linear_relu(layer, x), layer.forward_relu(x))


@needs_onednn
@pytest.mark.parametrize("bias", [True, False])
def test_forward_add_equals_the_residual_sum(bias, monkeypatch):
    """Linear.forward_add: one oneDNN call with the sum fused without autograd, bit-equal to other + layer(x); with
    autograd the plain sum and its gradients; a broadcast `other` and other layers fall back."""
    from flows.model.linear import linear_add

    torch.manual_seed(0)
    layer = Linear(13, 11, bias=bias)
    x, other = torch.randn(4, 7, 13), torch.randn(4, 7, 11)
    calls = _count_onednn_calls(monkeypatch)
    with torch.no_grad():
        before = other.clone()
        fused = layer.forward_add(x, other)
        assert calls[0] == 1  # the sum rode along with the product
        assert torch.equal(other, before)  # a new output: the summand (a layer's input rows) is left as it was
        assert torch.equal(fused, other + layer(x))
        row = torch.randn(11)  # broadcast over the rows: the product, then the sum
        assert torch.equal(layer.forward_add(x, row), row + layer(x))
    got, got_grads = _grads(lambda x, o: linear(x, layer.weight, layer.bias, "onednn", add=o), x, other)
    ref, ref_grads = _grads(lambda x, o: o + F.linear(x, layer.weight, layer.bias), x, other)
    torch.testing.assert_close(got, ref, **TOL)
    for a, b in zip(got_grads, ref_grads, strict=True):  # the gradients of x and of the summand
        torch.testing.assert_close(a, b, **TOL)
    plain = nn.Linear(13, 11)
    assert torch.equal(linear_add(plain, x, other), other + plain(x))
    with pytest.raises(ValueError, match="relu and add are separate post-ops"):
        linear(x, layer.weight, layer.bias, "onednn", relu=True, add=other)


@needs_onednn
@pytest.mark.skipif(not linear_mod._REORDER, reason="this torch build cannot reorder oneDNN weights")
def test_packed_weight_gives_the_same_values_and_follows_every_change_of_the_weight():
    """Without autograd a Linear hands oneDNN its weight packed once into oneDNN's layout: the same values bit for
    bit as the plain weight (one row keeps the plain one), remade when the weight changes in place, by a loaded
    state dict or a move; never in a deepcopy or a pickle (an opaque tensor), and never with autograd."""
    import copy
    import io

    torch.manual_seed(0)
    layer = Linear(96, 160)
    plain = lambda x: linear(x, layer.weight, layer.bias, "onednn")  # noqa: E731 (the unpacked product)
    with torch.no_grad():
        for rows in (1, 2, 37, 2048):
            x = torch.randn(rows, 96)
            assert torch.equal(layer(x), plain(x)), rows
            assert torch.equal(layer.forward_relu(x), torch.relu(plain(x)))
        packed = layer.packed_weight()
        assert packed.is_mkldnn and layer.packed_weight() is packed  # made once
        x = torch.randn(300, 96)
        layer.weight.mul_(2.0)  # an optimizer step or an EMA update: in place
        assert layer.packed_weight() is not packed
        torch.testing.assert_close(layer(x), F.linear(x, layer.weight, layer.bias), rtol=1e-5, atol=1e-4)
        assert torch.equal(layer(x), plain(x))
        other = Linear(96, 160)
        layer.load_state_dict(other.state_dict())
        assert torch.equal(layer(x), other(x))
        twin = copy.deepcopy(layer)
        assert "_packed" not in twin.__dict__ and torch.equal(twin(x), layer(x))
        buffer = io.BytesIO()
        torch.save(layer, buffer)  # a whole module, as some users save one
        buffer.seek(0)
        assert torch.equal(torch.load(buffer, weights_only=False)(x), layer(x))
    x = torch.randn(300, 96, requires_grad=True)
    layer(x).sum().backward()  # with autograd: the plain weight and its gradient
    assert layer.weight.grad is not None and x.grad is not None
