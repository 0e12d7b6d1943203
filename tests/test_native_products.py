"""The small batched products' C kernel (csrc/small_products*, native_ops.bmm_nt) against torch's baddbmm, and the
out-of-place LayerNorm kernel (csrc/row_norm*, native_kernels.layer_norm) against nn.LayerNorm."""

from __future__ import annotations

import pytest
import torch
from kernel_threads import kernel_threads
from torch.utils.flop_counter import FlopCounterMode

from flows.model import native_ops
from flows.model import product_kernels as pk

pytestmark = pytest.mark.skipif(pk.library() is None,
                                reason=f"C product kernels unavailable: {pk.unavailable_reason()}")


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
        with kernel_threads(3, monkeypatch):
            assert torch.equal(native_ops.bmm_nt(a, b, bias), one)  # items never depend on the split
        with FlopCounterMode(display=False) as kernel:
            native_ops.bmm_nt(a, b, bias)
        with FlopCounterMode(display=False) as reference:
            native_ops.bmm_nt(a, b, bias, cpu_kernels="torch")
        assert kernel.get_total_flops() == reference.get_total_flops() == 2 * 50 * 4 * 16 * 64
        with pytest.raises(ValueError, match=r"expected b \(50, 'N', 64\) and bias \(50, 4, 1\)"):
            pk.small_bmm(a, b[:, :, :32], bias)
    w = a.clone().requires_grad_()
    out = native_ops.bmm_nt(w, b, bias)  # autograd: torch's baddbmm, whose gradient flows
    out.sum().backward()
    assert w.grad is not None and not pk.takes_small_bmm(w, b)


# 64: the encoder's and the field's width (a constant in the kernel); 32 and 48: the general path; 8: float64 only
@pytest.mark.parametrize("C", [64, 32, 48, 8])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_layer_norm_kernel_equals_torch(C, dtype):
    g = torch.Generator().manual_seed(3)
    norm = torch.nn.LayerNorm(C).to(dtype)
    with torch.no_grad():
        norm.weight.normal_(generator=g)
        norm.bias.normal_(generator=g)
    x = torch.randn(3, 7, C, generator=g, dtype=dtype) * 4 + 2  # 21 rows: blocks of 4 and a tail
    with torch.no_grad():
        expected = norm(x)
        applies = pk.takes_layer_norm_rows(norm, x)
        got = pk.layer_norm(norm, x)
    assert applies == (C % pk.LANES[dtype] == 0)
    assert got.shape == x.shape and got.data_ptr() != x.data_ptr()
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(got, expected, rtol=tol, atol=tol)


def test_layer_norm_leaves_autograd_and_other_norms_to_torch():
    norm = torch.nn.LayerNorm(64)
    x = torch.randn(5, 64)
    with torch.no_grad():
        assert pk.takes_layer_norm_rows(norm, x)
        assert not pk.takes_layer_norm_rows(torch.nn.LayerNorm(64, elementwise_affine=False), x)
        assert not pk.takes_layer_norm_rows(norm, x.double())  # the weight's dtype differs
        assert torch.equal(pk.layer_norm(norm, x, cpu_kernels="torch"), norm(x))
    assert not pk.takes_layer_norm_rows(norm, x)  # autograd on: the module's own LayerNorm records the graph
    out = pk.layer_norm(norm, x)
    out.sum().backward()
    assert norm.weight.grad is not None
    with pytest.raises(ValueError, match="plain affine LayerNorm"):
        pk.layer_norm_rows(x, norm)  # autograd on: refused


# 12 and 16 keys of 16 channels: the scoring head's self- and cross-attention (strided views of its projections); 1 key;
# 32 channels in two vectors
@pytest.mark.parametrize("Lq,Lk,dh", [(12, 12, 16), (12, 16, 16), (5, 1, 16), (3, 7, 32)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("with_mask", [True, False])
def test_small_attention_equals_torch_sdpa(Lq, Lk, dh, dtype, with_mask):
    g = torch.Generator().manual_seed(4)
    lanes = pk.LANES[dtype]
    q = torch.randn(6, Lq, 4, dh, generator=g, dtype=dtype).transpose(1, 2)  # [R, H, Lq, dh], heads strided
    kv = torch.randn(6, Lk, 2, 4, dh, generator=g, dtype=dtype).permute(2, 0, 3, 1, 4)
    k, v = kv[0] * 3, kv[1]
    mask = torch.rand(6, Lk, generator=g) > 0.3 if with_mask else None
    if mask is not None:
        mask[:, 0] = True
    with torch.no_grad():
        got = native_ops.attention(q, k, v, mask)
        expected = native_ops.attention(q, k, v, mask, cpu_kernels="torch")
    assert pk.takes_small_attention(q, k, v) == (Lk <= lanes and dh % lanes == 0)
    assert got.shape == (6, Lq, 4, dh)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(got, expected, rtol=tol, atol=tol)


def test_small_attention_flops_nan_rows_and_autograd():
    q, k, v = torch.randn(3, 4, 12, 16), torch.randn(3, 4, 12, 16), torch.randn(3, 4, 12, 16)
    mask = torch.ones(3, 12, dtype=torch.bool)
    mask[1] = False  # a row without an allowed key: NaN, as torch's softmax gives
    with torch.no_grad():
        out = native_ops.attention(q, k, v, mask)
        assert torch.isnan(out[1]).all() and not torch.isnan(out[0]).any() and not torch.isnan(out[2]).any()
        with FlopCounterMode(display=False) as kernel:
            native_ops.attention(q, k, v, mask)
        # torch's counter has no formula for CPU SDPA (it counts 0 there): the reference is the two products themselves
        with FlopCounterMode(display=False) as reference:
            torch.matmul(torch.matmul(q, k.transpose(-1, -2)).softmax(-1), v)
        assert kernel.get_total_flops() == reference.get_total_flops() == 4 * 3 * 4 * 12 * 12 * 16
        with pytest.raises(ValueError, match="mask bool"):
            pk.small_attention(q, k, v, mask[:, :5])
    w = q.clone().requires_grad_()
    native_ops.attention(w, k, v, mask).nan_to_num().sum().backward()  # autograd: torch's SDPA
    assert w.grad is not None and not pk.takes_small_attention(w, k, v)


def test_without_a_compiler_every_product_kernel_falls_back_to_torch(monkeypatch, tmp_path):
    """No product library (no compiler): one warning, and the refiner, the polyline encoder, the small products, the
    LayerNorm and the attention give the torch paths' values."""
    from flows import c_library
    from flows.model.polyline_encoder import PolylineEncoder
    from flows.model.prior import TemporalRefiner

    monkeypatch.setattr(pk, "_state", {"tried": False, "lib": None, "reason": None})
    monkeypatch.setenv(c_library.CACHE_ENV, str(tmp_path / "kernels"))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.warns(RuntimeWarning, match="C product kernels are unavailable"):
        assert pk.library() is None
    torch.manual_seed(0)
    ref, enc, norm = TemporalRefiner(16, 32).eval(), PolylineEncoder(5, 32, 16, 3).eval(), torch.nn.LayerNorm(64)
    coarse, z = torch.randn(3, 20, 2), torch.randn(3, 16)
    feats, valid = torch.randn(2, 4, 6, 5), torch.rand(2, 4, 6) > 0.3
    q, x = torch.randn(3, 4, 5, 16), torch.randn(7, 64)
    with torch.no_grad():
        assert not (pk.takes_refiner(32, 5, coarse) or pk.takes_polyline_mlp(32, feats) or pk.takes_small_bmm(q, q)
                    or pk.takes_layer_norm_rows(norm, x) or pk.takes_small_attention(q, q, q))
        got = (ref(coarse, z), enc(feats, valid), native_ops.bmm_nt(q[0], q[1]), pk.layer_norm(norm, x),
               native_ops.attention(q, q, q))
        for module in (ref, enc):
            module.cpu_kernels = "torch"
        want = (ref(coarse, z), enc(feats, valid), native_ops.bmm_nt(q[0], q[1], cpu_kernels="torch"), norm(x),
                native_ops.attention(q, q, q, cpu_kernels="torch"))
    for i, (a, b) in enumerate(zip(got, want, strict=True)):
        # the encoder's native path without the product library is the LayerNorm kernel of the other library, whose
        # sums may round apart from torch's; every other part falls back to the torch path itself
        tol = 1e-6 if i == 1 else 0.0
        torch.testing.assert_close(a, b, atol=tol, rtol=tol)
