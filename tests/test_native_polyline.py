"""The polyline encoders' point layers and pools by one C kernel (csrc/polyline_mlp*) against PolylineEncoder's torch
path, and the FLOPs both kernels of the product library report against the torch paths' counts."""

from __future__ import annotations

import pytest
import torch
from kernel_threads import kernel_threads
from torch.utils.flop_counter import FlopCounterMode

from flows.model import native_kernels as nk
from flows.model import product_kernels as pk
from flows.model.polyline_encoder import PolylineEncoder
from flows.model.prior import TemporalRefiner

pytestmark = pytest.mark.skipif(pk.library() is None,
                                reason=f"C product kernels unavailable: {pk.unavailable_reason()}")


def _encoder(in_dim: int, hidden: int, layers: int, dtype: torch.dtype) -> PolylineEncoder:
    torch.manual_seed(0)
    enc = PolylineEncoder(in_dim, hidden, 24, layers).to(dtype).eval()
    for p in enc.parameters():
        torch.nn.init.normal_(p, std=0.3)
    return enc


def _inputs(dtype: torch.dtype, in_dim: int, polylines: int = 29, points: int = 20, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(2, polylines, points, in_dim, generator=g, dtype=dtype)
    valid = torch.rand(2, polylines, points, generator=g) > 0.3
    valid[0, 3] = False  # a polyline with no valid element: its token is 0
    valid[1, 4] = True
    features[~valid] = float("nan")  # what invalid elements hold must never reach a token
    return features, valid


def _both(enc: PolylineEncoder, features: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        enc.cpu_kernels = "torch"
        expected = enc(features, valid)
        enc.cpu_kernels = "native"
        got = enc(features, valid)
    return expected, got


# 64 wide with 3 layers: the map encoders' and the demo's agent encoder's shape (constant bounds in the kernel); 256:
# the paper's agent encoder's; 32 and 48: the general path (48 = 3 vectors, under a block of 4); 1, 2 and 5 layers:
# no concat layer, a concat layer last, two layers after it
@pytest.mark.parametrize("in_dim,hidden,layers", [(11, 64, 3), (21, 256, 3), (5, 32, 1), (5, 48, 2), (7, 32, 5)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kernel_equals_the_torch_path(in_dim, hidden, layers, dtype):
    enc = _encoder(in_dim, hidden, layers, dtype)
    features, valid = _inputs(dtype, in_dim)
    expected, got = _both(enc, features, valid)
    assert not torch.isnan(got).any()
    assert torch.equal(got[0, 3], torch.zeros(24, dtype=dtype))
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert (got - expected).abs().max().item() <= tol * max(expected.abs().max().item(), 1.0)


@pytest.mark.parametrize("threads", [1, 3])
def test_polylines_split_across_threads_give_the_same_tokens(threads, monkeypatch):
    enc = _encoder(11, 64, 3, torch.float32)
    features, valid = _inputs(torch.float32, 11)
    one = _both(enc, features, valid)[1]
    with kernel_threads(threads, monkeypatch):
        assert len(nk.thread_ranges(58)) == threads
        split = _both(enc, features, valid)[1]
    assert torch.equal(split, one)
    # one polyline's token does not depend on the others (to the rounding of torch's output MLP, whose product of one
    # row may sum in another order than of 58)
    alone = _both(enc, features[1:, 5:6], valid[1:, 5:6])[1]
    torch.testing.assert_close(alone[0, 0], one[1, 5], rtol=1e-6, atol=1e-6)


def test_the_kernel_is_called_only_where_it_applies(monkeypatch):
    calls = []
    real = pk.polyline_mlp
    monkeypatch.setattr(pk, "polyline_mlp", lambda *a: calls.append(1) or real(*a))
    features, valid = _inputs(torch.float32, 11)
    enc = _encoder(11, 64, 3, torch.float32)
    with torch.no_grad():
        enc(features, valid)
    assert calls == [1]
    enc(features, valid)  # autograd on: torch ops
    narrow = _encoder(11, 24, 3, torch.float32)  # 24 channels: not a multiple of 16 lanes (the LayerNorm kernel's path)
    with torch.no_grad():
        narrow(features, valid)
    assert calls == [1]


def test_wrong_arguments_are_refused_with_what_was_expected():
    features, valid = torch.randn(3, 5, 4), torch.ones(3, 5, dtype=torch.bool)
    params = torch.zeros(4 * 16 + 3 * 16)
    with torch.no_grad():
        pk.polyline_mlp(features, valid, params, [4], [1e-5], -1, 16)
        with pytest.raises(ValueError, match=r"expected valid bool\(3, 5\)"):
            pk.polyline_mlp(features, valid[:, :4], params, [4], [1e-5], -1, 16)
        with pytest.raises(ValueError, match="params of 112"):
            pk.polyline_mlp(features, valid, params[:-1], [4], [1e-5], -1, 16)
        with pytest.raises(ValueError, match="concat -1 or in"):
            pk.polyline_mlp(features, valid, params, [4], [1e-5], 0, 16)


def _flops(module: torch.nn.Module, *args) -> int:
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        module(*args)
    return counter.get_total_flops()


def test_the_operators_report_the_flops_the_torch_paths_count():
    enc = _encoder(11, 64, 3, torch.float32)
    features, valid = _inputs(torch.float32, 11)
    enc.cpu_kernels = "torch"
    torch_count = _flops(enc, features, valid)
    enc.cpu_kernels = "native"
    assert _flops(enc, features, valid) == torch_count > 0
    ref = TemporalRefiner(16, 32, padding_mode="replicate").eval()
    coarse, z = torch.randn(7, 80, 2), torch.randn(7, 16)
    ref.cpu_kernels = "torch"
    torch_count = _flops(ref, coarse, z)
    ref.cpu_kernels = "native"
    assert _flops(ref, coarse, z) == torch_count > 0
