"""The small batched products' C kernel (csrc/small_products*, native_ops.bmm_nt) against torch's baddbmm."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from flows.model import native_kernels as nk
from flows.model import native_ops

pytestmark = pytest.mark.skipif(nk.refiner_library() is None,
                                reason=f"C product kernels unavailable: {nk._refiner_state['reason']}")


# K = 64: the field's own keys (compiled with the constant); 20 and 5: a vector and a tail, the tail alone
@pytest.mark.parametrize("M,N,K", [(4, 16, 64), (3, 7, 20), (2, 5, 5)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("with_bias", [True, False])
def test_kernel_equals_torch(M, N, K, dtype, with_bias):
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(37, M, K, generator=g, dtype=dtype), torch.randn(37, N, K, generator=g, dtype=dtype)
    bias = torch.randn(37, M, 1, generator=g, dtype=dtype) if with_bias else None
    with torch.no_grad():
        got = native_ops.bmm_nt(a, b, bias)
        expected = native_ops.bmm_nt(a, b, bias, cpu_kernels="torch")
    assert got.shape == (37, M, N)
    torch.testing.assert_close(got, expected, rtol=1e-12 if dtype == torch.float64 else 1e-5,
                               atol=1e-12 if dtype == torch.float64 else 1e-5)


def test_threads_autograd_flops_and_refusals(monkeypatch):
    a, b, bias = torch.randn(50, 4, 64), torch.randn(50, 16, 64), torch.randn(50, 4, 1)
    with torch.no_grad():
        one = native_ops.bmm_nt(a, b, bias)
        monkeypatch.setattr(nk, "_MIN_ROWS_PER_THREAD", 1)
        old = torch.get_num_threads()
        torch.set_num_threads(3)
        try:
            assert torch.equal(native_ops.bmm_nt(a, b, bias), one)  # items never depend on the split
        finally:
            torch.set_num_threads(old)
        with FlopCounterMode(display=False) as kernel:
            native_ops.bmm_nt(a, b, bias)
        with FlopCounterMode(display=False) as reference:
            native_ops.bmm_nt(a, b, bias, cpu_kernels="torch")
        assert kernel.get_total_flops() == reference.get_total_flops() == 2 * 50 * 4 * 16 * 64
        with pytest.raises(ValueError, match=r"expected b \(50, 'N', 64\) and bias \(50, 4, 1\)"):
            nk.small_bmm(a, b[:, :, :32], bias)
    w = a.clone().requires_grad_()
    out = native_ops.bmm_nt(w, b, bias)  # autograd: torch's baddbmm, whose gradient flows
    out.sum().backward()
    assert w.grad is not None and not nk.takes_small_bmm(w, b)
