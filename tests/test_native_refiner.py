"""The prior's temporal refiner by its C kernel (csrc/temporal_refiner*) against the torch path of TemporalRefiner."""

from __future__ import annotations

import math

import pytest
import torch
from kernel_threads import kernel_threads

from flows.model import native_kernels as nk
from flows.model import product_kernels as pk
from flows.model.prior import TemporalRefiner

pytestmark = pytest.mark.skipif(pk.library() is None,
                                reason=f"C refiner kernel unavailable: {pk.unavailable_reason()}")


def _refiner(cond_dim: int, channels: int, kernel: int, dtype: torch.dtype, seed: int = 0) -> TemporalRefiner:
    torch.manual_seed(seed)
    ref = TemporalRefiner(cond_dim, channels, kernel_size=kernel, padding_mode="replicate").to(dtype).eval()
    for p in ref.parameters():  # conv_out starts at zero: random weights make every part of the kernel count
        torch.nn.init.normal_(p, std=1.0 / math.sqrt(p[0].numel()) if p.dim() > 1 else 0.3)
    return ref


def _weights(ref: TemporalRefiner) -> tuple[torch.Tensor, ...]:
    """The refiner's weights in the kernel's layout (as TemporalRefiner._native passes them)."""
    return (ref.conv_in.weight[:, :2].permute(2, 1, 0), ref.conv_in.bias, ref.conv_mid.weight.permute(2, 1, 0),
            ref.conv_mid.bias, ref.conv_out.weight.permute(0, 2, 1), ref.conv_out.bias)


def _both(ref: TemporalRefiner, coarse: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        ref.cpu_kernels = "torch"
        expected = ref(coarse, z)
        ref.cpu_kernels = "native"
        got = ref(coarse, z)
    return expected, got


# 32 and 64 channels with kernel 5: the demo's and the paper's shapes, compiled with constant bounds; 16 and 48, and
# kernel 3 and 7: the kernel's general path; T = 3 and 1: rows shorter than the kernel (every tap padding)
@pytest.mark.parametrize("channels,kernel,steps", [(32, 5, 80), (64, 5, 80), (16, 3, 13), (48, 7, 9), (32, 5, 3),
                                                   (32, 5, 1)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kernel_equals_the_torch_path(channels, kernel, steps, dtype):
    ref = _refiner(24, channels, kernel, dtype)
    g = torch.Generator().manual_seed(1)
    coarse = torch.randn(37, steps, 2, generator=g, dtype=dtype) * 5
    z = torch.randn(37, 24, generator=g, dtype=dtype)
    expected, got = _both(ref, coarse, z)
    assert got.shape == expected.shape == coarse.shape
    scale = expected.abs().max().item()
    # float64: libm's erf, only the sums' order differs; float32: the kernel's erf (within 2.1e-9 of erf) and FMAs
    tol = 1e-12 if dtype == torch.float64 else 2e-6
    assert (got - expected).abs().max().item() <= tol * max(scale, 1.0)
    assert not torch.equal(got, coarse)  # the refinement is not a no-op here


@pytest.mark.parametrize("threads", [1, 3])
def test_rows_split_across_threads_give_the_same_rows(threads, monkeypatch):
    ref = _refiner(16, 32, 5, torch.float32)
    g = torch.Generator().manual_seed(2)
    coarse, z = torch.randn(50, 80, 2, generator=g), torch.randn(50, 16, generator=g)
    one = _both(ref, coarse, z)[1]
    with kernel_threads(threads, monkeypatch):
        assert len(nk.thread_ranges(50)) == threads
        split = _both(ref, coarse, z)[1]
    assert torch.equal(split, one)  # each row's arithmetic does not depend on which thread runs it
    # nor on its neighbours (one row's call, with the same condition: torch's products of 1 and 50 rows may round apart)
    shift = torch.nn.functional.linear(ref.cond(z), ref.conv_in.weight[:, 2:].sum(-1)).detach()
    with torch.no_grad():
        rows = pk.temporal_refiner(coarse, shift, *_weights(ref))
        row = pk.temporal_refiner(coarse[7:8], shift[7:8], *_weights(ref))
    assert torch.equal(rows, one) and torch.equal(row[0], one[7])


def test_gelu_of_the_kernel_against_float64_erf():
    """One channel whose conv_in is the identity of the first coordinate and nothing else: the refinement is
    conv_out(gelu(gelu(x)) + gelu(x)) with conv_out reading that channel alone, so the kernel's GELU is checked
    against float64 over [-10, 10], NaN kept."""
    ref = _refiner(4, 16, 1, torch.float32)
    with torch.no_grad():
        for p in ref.parameters():
            p.zero_()
        ref.conv_in.weight[0, 0, 0] = 1.0
        ref.conv_mid.weight[0, 0, 0] = 1.0
        ref.conv_out.weight[0, 0, 0] = 1.0
    x = torch.linspace(-10, 10, 4001, dtype=torch.float32)
    coarse = torch.stack([x, torch.zeros_like(x)], -1).reshape(1, -1, 2)
    coarse[0, 5, 0] = float("nan")
    got = _both(ref, coarse, torch.zeros(1, 4))[1]
    x64 = coarse.double()[..., 0]
    g1 = torch.nn.functional.gelu(x64)
    exact = x64 + torch.nn.functional.gelu(g1) + g1
    assert torch.isnan(got[0, 5, 0]) and torch.isnan(exact[0, 5])
    keep = ~torch.isnan(exact)
    assert (got[..., 0].double() - exact)[keep].abs().max().item() < 4e-6 * 10  # float32 rounding of values up to ~30
    assert torch.isnan(got[0, 5, 1])  # 0 x NaN: the NaN step reaches the other output channel too, as in torch
    assert torch.equal(got[..., 1][keep], torch.zeros(int(keep.sum())))


def test_the_torch_path_runs_where_the_kernel_does_not_apply(monkeypatch):
    calls = []
    real = pk.temporal_refiner
    monkeypatch.setattr(pk, "temporal_refiner", lambda *a: calls.append(1) or real(*a))
    coarse, z = torch.randn(4, 80, 2), torch.randn(4, 16)
    ref = _refiner(16, 32, 5, torch.float32)
    with torch.no_grad():
        ref(coarse, z)
    assert calls == [1]
    ref(coarse, z)  # autograd on: torch ops
    ref.cpu_kernels = "torch"
    with torch.no_grad():
        ref(coarse, z)
    zeros = TemporalRefiner(16, 32, padding_mode="zeros").eval()  # zero padding: the torch path's own
    with torch.no_grad():
        zeros(coarse, z)
    odd = _refiner(16, 24, 5, torch.float32)  # 24 channels: not a multiple of the kernel's 16 lanes
    with torch.no_grad():
        odd(coarse, z)
    assert calls == [1]
    assert nk.set_cpu_kernels(torch.nn.Sequential(ref, zeros), "native") == 2


def test_wrong_shapes_are_refused_with_what_was_expected():
    ref = _refiner(16, 32, 5, torch.float32)
    coarse, shift = torch.randn(3, 80, 2), torch.randn(3, 32)
    w = _weights(ref)
    with torch.no_grad():
        pk.temporal_refiner(coarse, shift, *w)
        with pytest.raises(ValueError, match=r"expected torch.float32\(3, 80, 2\), torch.float32\(3, 32\)"):
            pk.temporal_refiner(coarse, shift[:, :16], *w)
        with pytest.raises(ValueError, match="expected"):
            pk.temporal_refiner(coarse.double(), shift, *w)
