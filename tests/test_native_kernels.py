"""The C kernels of the local attention core (flows.model.native_kernels / native_attention) against the torch core."""

from __future__ import annotations

import warnings

import pytest
import torch
from kernel_threads import kernel_threads

from flows import c_library
from flows.model import local_attention, native_attention
from flows.model import native_kernels as nk
from flows.model.polyline_encoder import PolylineEncoder

pytestmark = pytest.mark.skipif(nk.library() is None, reason=f"C kernels unavailable: {nk.unavailable_reason()}")


def _core_inputs(n, k, H, dh, P, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, H, dh, generator=g, dtype=dtype)
    q_pose = torch.randn(n, H, P, generator=g, dtype=dtype)
    kv = torch.randn(n * 2 * H, dh, generator=g, dtype=dtype)
    pose = torch.randn(n, k, P, generator=g, dtype=dtype)
    flat = torch.randint(0, n, (n, k), generator=g)
    mask = torch.rand(n, k, generator=g) > 0.4
    mask[:, 0] |= ~mask.any(-1)  # every row with one allowed neighbour, as the layer builds it
    mask[3] = False
    mask[3, 0] = True  # a row that only sees slot 0
    return [q, q_pose, kv, pose], flat, mask


# k = 5, P = 6: the kernels' tails (4 neighbours and 16 pose features at a time); k = 8, P = 32: whole blocks only;
# k = 12, 4 heads of 16 and k = 16, 8 heads of 32 (P = 64): the shapes the kernels are compiled for as constants
# (the demo's and the paper's, SHAPE_DISPATCH in csrc/neighbour_kernels.c)
@pytest.mark.parametrize("shape", [(37, 5, 4, 8, 6), (300, 8, 2, 16, 32), (96, 12, 4, 16, 64), (64, 16, 8, 32, 64)])
@pytest.mark.parametrize("p", [0.0, 0.5])
@pytest.mark.parametrize("threads", [1, 3])
def test_native_core_equals_torch_core_values_and_gradients(shape, p, threads, monkeypatch):
    tensors, flat, mask = _core_inputs(*shape)
    n, k, H = shape[0], shape[1], shape[2]
    keep = (torch.rand(n, H, k, generator=torch.Generator().manual_seed(9)) > p).double() / (1 - p)
    fixed = lambda t, p_, training=True: t * keep if training and p_ > 0 else t  # noqa: E731 (same mask both ways)
    monkeypatch.setattr(native_attention, "dropout", fixed)
    monkeypatch.setattr(local_attention, "dropout", fixed)
    monkeypatch.setattr(local_attention, "_GATHER_CHUNK_ELEMENTS", 1 << 30)  # one chunk: the mask applies whole
    with kernel_threads(threads, monkeypatch):
        assert len(nk.thread_ranges(n)) == threads
        xs = [t.clone().requires_grad_(True) for t in tensors]
        ys = [t.clone().requires_grad_(True) for t in tensors]
        got = local_attention.neighbour_mix(*xs, flat, mask, p, cpu_kernels="native")
        want = local_attention.neighbour_mix(*ys, flat, mask, p, cpu_kernels="torch")
        weights = [torch.randn_like(t) for t in want]
        g_got = torch.autograd.grad(sum((a * w).sum() for a, w in zip(got, weights, strict=True)), xs)
        g_want = torch.autograd.grad(sum((a * w).sum() for a, w in zip(want, weights, strict=True)), ys)
        with torch.no_grad():
            no_grad = local_attention.neighbour_mix(*tensors, flat, mask, p, p > 0, cpu_kernels="native")
    for a, b in zip([*got, *g_got, *no_grad], [*want, *g_want, *want], strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-12)


def test_native_core_float32_matches_float64():
    tensors, flat, mask = _core_inputs(200, 16, 8, 32, 64, seed=1)
    with torch.no_grad():
        out32, mix32 = native_attention.mix_forward(*[t.float() for t in tensors], flat, mask, 0.0, False)
        out64, mix64 = local_attention.neighbour_mix(*tensors, flat, mask, cpu_kernels="torch")
    torch.testing.assert_close(out32.double(), out64, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(mix32.double(), mix64, atol=1e-4, rtol=1e-4)


# dh = 13, P = 11, k = 7: float32's vector sums (8 lanes) with tails of every kind (channels, pose features,
# neighbours past the last four); dh = 32, P = 64, k = 16: whole vectors only (the paper config)
@pytest.mark.parametrize("shape", [(45, 7, 3, 13, 11), (64, 16, 8, 32, 64)])
def test_native_core_float32_with_tails_matches_float64(shape):
    tensors, flat, mask = _core_inputs(*shape, seed=2)
    with torch.no_grad():
        out32, mix32 = native_attention.mix_forward(*[t.float() for t in tensors], flat, mask, 0.0, False)
        out64, mix64 = local_attention.neighbour_mix(*[t.float().double() for t in tensors], flat, mask,
                                                     cpu_kernels="torch")
    torch.testing.assert_close(out32.double(), out64, atol=2e-5, rtol=2e-5)
    torch.testing.assert_close(mix32.double(), mix64, atol=2e-5, rtol=2e-5)


def test_kernels_built_without_avx_equal_the_torch_core(fresh_build_state, monkeypatch):
    # the portable C of every kernel (no -mavx2: the vector sums reduce without AVX's horizontal adds), which
    # machines without AVX2 build; this machine's own build is tested above
    flags = [f for f in nk.compile_flags() if f not in ("-mavx2", "-mfma")]
    monkeypatch.setattr(nk, "compile_flags", lambda: flags)
    assert nk.library() is not None
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 2e-5)):
        tensors, flat, mask = _core_inputs(45, 7, 3, 13, 11, seed=3, dtype=dtype)
        with torch.no_grad():
            got = native_attention.mix_forward(*tensors, flat, mask, 0.0, False)
            want = local_attention.neighbour_mix(*[t.double() for t in tensors], flat, mask, cpu_kernels="torch")
        for a, b in zip(got, want, strict=True):
            torch.testing.assert_close(a.double(), b, atol=tol, rtol=tol)


def test_neighbour_rows_outside_the_table_are_refused():
    tensors, flat, mask = _core_inputs(20, 4, 2, 8, 6)
    flat[5, 2] = 20  # one past the last token
    with torch.no_grad(), pytest.raises(ValueError, match=r"neighbour rows must lie in \[0, 20\)"):
        native_attention.mix_forward(*tensors, flat, mask, 0.0, False)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_pose_rows_and_a_transposed_q_pose_read_in_place_equal_their_copies(dtype):
    """The encoder's later layers pass the shared pose features with each query's row (pose_rows) and W_k^T q
    as einsum's [H, n, P] product seen as [n, H, P]: the kernels read both where they lie, the same values as
    from the gathered, contiguous copies."""
    n, k, H, dh, P = 50, 7, 3, 13, 11
    (q, q_pose, kv, _), flat, mask = _core_inputs(n, k, H, dh, P, seed=4, dtype=dtype)
    g = torch.Generator().manual_seed(5)
    shared = torch.randn(80, k, P, generator=g, dtype=dtype)  # u = 80 rows, read by the n queries
    rows = torch.randint(0, 80, (n,), generator=g)
    transposed = q_pose.transpose(0, 1).contiguous().transpose(0, 1)  # [n, H, P] with strides (P, n P, 1)
    assert not transposed.is_contiguous()
    with torch.no_grad():
        got = local_attention.neighbour_mix(q, transposed, kv, shared, flat, mask, pose_rows=rows)
        want = native_attention.mix_forward(q, q_pose, kv, shared[rows], flat, mask, 0.0, False)
        torch_core = local_attention.neighbour_mix(q, q_pose, kv, shared, flat, mask, cpu_kernels="torch",
                                                   pose_rows=rows)
    tol = 2e-5 if dtype == torch.float32 else 1e-12
    for a, b, c in zip(got, want, torch_core, strict=True):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, c, atol=tol, rtol=tol)
    bad = rows.clone()
    bad[7] = 80
    with torch.no_grad(), pytest.raises(ValueError, match=r"pose rows must lie in \[0, 80\)"):
        local_attention.neighbour_mix(q, q_pose, kv, shared, flat, mask, pose_rows=bad)


def test_pose_rows_with_autograd_take_the_gathered_rows():
    (q, q_pose, kv, _), flat, mask = _core_inputs(30, 5, 2, 8, 6, seed=6)
    shared = torch.randn(40, 5, 6, dtype=torch.float64, requires_grad=True)
    rows = torch.randint(0, 40, (30,), generator=torch.Generator().manual_seed(7))
    out, mix = local_attention.neighbour_mix(q, q_pose, kv, shared, flat, mask, pose_rows=rows)
    (grad,) = torch.autograd.grad(out.sum() + mix.sum(), shared)
    picked = shared.detach()[rows].requires_grad_(True)
    out2, mix2 = local_attention.neighbour_mix(q, q_pose, kv, picked, flat, mask)
    (grad2,) = torch.autograd.grad(out2.sum() + mix2.sum(), picked)
    assert torch.equal(out, out2) and torch.equal(mix, mix2)
    torch.testing.assert_close(grad, torch.zeros_like(grad).index_add_(0, rows, grad2), atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("k", [16, 12, 5])  # whole vectors of exp, and tails of one
def test_the_one_pass_kernel_weighs_by_the_softmax_of_the_scores(dtype, k):
    """Inference runs scores, softmax and weighted sums in one kernel (neighbour_attend) with its own exp: with
    value rows that are unit vectors (token j's value e_j in every head) its output is the weights themselves,
    which must be torch's softmax of the scores kernel's scores to a few ulp, 0 where the mask forbids, over
    scores spread wide enough to underflow exp."""
    from flows.model import native_ops

    n, H, P = 64, 3, 8
    g = torch.Generator().manual_seed(11)
    q = (torch.randn(n, H, k, generator=g) * 6).to(dtype)  # dh = k
    q_pose = torch.randn(n, H, P, generator=g).to(dtype)
    table = torch.zeros(k, 2, H, k, dtype=dtype)
    table[:, 0] = torch.randn(k, H, k, generator=g).to(dtype) * 4  # keys
    table[:, 1] = torch.eye(k, dtype=dtype)[:, None, :]  # values: token j's is e_j
    pose = torch.randn(n, k, P, generator=g).to(dtype)
    flat = torch.arange(k).expand(n, k).contiguous()
    mask = torch.rand(n, k, generator=g) > 0.3
    mask[:, 0] = True
    mask[5] = False  # no allowed neighbour: NaN weights, as torch's softmax gives, in that query's heads alone
    with torch.no_grad():
        scores = native_ops.neighbour_scores(q, q_pose, table, pose, flat, 0, mask)
        want = torch.softmax(scores, dim=-1)  # [n, H, k]: the same roundings of score - max
        out, mix = native_ops.neighbour_attend(q, q_pose, table, pose, flat, mask)
    assert float(scores.masked_fill(~mask[:, None], 0).abs().max()) > 90  # exp's range, underflow included
    forbidden = ~mask[:, None] & mask.any(-1)[:, None, None]
    assert torch.equal(out.masked_select(forbidden), torch.zeros_like(out.masked_select(forbidden)))
    assert bool(out[5].isnan().all()) and not bool(out[torch.arange(n) != 5].isnan().any())
    tol = dict(atol=1e-37, rtol=1e-6) if dtype == torch.float32 else dict(atol=1e-300, rtol=1e-14)  # ~8 ulp
    torch.testing.assert_close(out, want, equal_nan=True, **tol)
    torch.testing.assert_close(mix, torch.einsum("nhj,njp->nhp", want, pose), atol=1e-5 if dtype == torch.float32
                               else 1e-12, rtol=1e-5, equal_nan=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("threads", [1, 2])
def test_polyline_norm_relu_adds_the_shift_normalises_and_pools_the_valid_elements(dtype, threads, monkeypatch):
    g = torch.Generator().manual_seed(8)
    C = 24
    norm = torch.nn.LayerNorm(C).to(dtype)
    with torch.no_grad():
        norm.weight.copy_(torch.randn(C, generator=g)), norm.bias.copy_(torch.randn(C, generator=g))
    x = (torch.randn(2, 9, 7, C, generator=g) * 2).to(dtype)  # [B, S, P, C], P = 7: rows past the last four
    shift = torch.randn(2, 9, C, generator=g).to(dtype)
    valid = torch.rand(2, 9, 7, generator=g) > 0.5
    valid[0, 1] = False  # a polyline without a valid element pools to 0
    valid[1, 2] = True
    x[0, 3, 2, 5] = float("nan")
    valid[0, 3, 2] = True  # a NaN in a valid element stays in the pool, as amax keeps it
    want = torch.relu(norm(x + shift[..., None, :]))
    want_pool = (want * valid[..., None]).amax(dim=-2)
    with kernel_threads(threads, monkeypatch), torch.no_grad():
        got = x.clone()
        pooled = nk.polyline_norm_relu_(got, norm, shift, valid)
        plain = x.clone()
        assert nk.polyline_norm_relu_(plain, norm) is None
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got, want.detach(), atol=tol, rtol=tol, equal_nan=True)
    torch.testing.assert_close(pooled, want_pool.detach(), atol=tol, rtol=tol, equal_nan=True)
    assert torch.isnan(pooled[0, 3, 5]) and torch.equal(pooled[0, 1], torch.zeros(C, dtype=dtype))
    torch.testing.assert_close(plain, torch.relu(norm(x)).detach(), atol=tol, rtol=tol, equal_nan=True)
    with pytest.raises(ValueError, match="shift must be"):
        nk.polyline_norm_relu_(x.clone(), norm, shift[:, :3])
    with pytest.raises(ValueError, match="valid must be bool"):
        nk.polyline_norm_relu_(x.clone(), norm, None, valid.to(dtype))


@pytest.fixture
def fresh_build_state(monkeypatch, tmp_path):
    """native_kernels as before its first build, with its cache in tmp_path; the real state comes back after."""
    monkeypatch.setattr(nk, "_state", {**nk._state, "tried": False, "lib": None, "reason": None})
    monkeypatch.setenv(c_library.CACHE_ENV, str(tmp_path / "kernels"))
    return tmp_path / "kernels"


def test_build_is_cached_and_leaves_no_temp_files(fresh_build_state):
    assert nk.library() is not None
    built = sorted(fresh_build_state.iterdir())
    assert [p.suffix for p in built] == [".so"] and not any(p.name.startswith(".") for p in built)
    mtime = built[0].stat().st_mtime_ns
    nk._state.update(tried=False, lib=None)
    assert nk.library() is not None and built[0].stat().st_mtime_ns == mtime  # loaded, not rebuilt


def test_without_a_compiler_the_layer_falls_back_to_torch_ops(fresh_build_state, monkeypatch):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.warns(RuntimeWarning, match="C kernels are unavailable"):
        assert nk.library() is None
    assert "nonexistent" in nk.unavailable_reason()
    tensors, flat, mask = _core_inputs(30, 5, 2, 8, 6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        assert not nk.applies(*tensors)
        with torch.no_grad():
            got = local_attention.neighbour_mix(*tensors, flat, mask, cpu_kernels="native")
        xy, keep = tensors[0][:2, :, :2].reshape(2, -1, 2), torch.ones(2, tensors[0].shape[1], dtype=torch.bool)
        neighbours = local_attention.nearest_valid(xy, xy, keep, 3, "native")  # the neighbour search falls back too
    with torch.no_grad():
        want = local_attention._mix_forward(*tensors, flat, mask, 0.0, keep_weights=False)[:2]
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, atol=0.0, rtol=0.0)
    for a, b in zip(neighbours, local_attention.nearest_valid(xy, xy, keep, 3, "torch"), strict=True):
        assert torch.equal(a, b)


def test_cpu_kernels_is_set_on_every_layer_that_has_it_and_validated():
    enc = torch.nn.ModuleDict({"attn": local_attention.LocalAttentionLayer(16, 4, 24, 0.0, 6),
                               "poly": PolylineEncoder(7, 12, 10), "other": torch.nn.Linear(2, 2)})
    assert nk.set_cpu_kernels(enc, "torch") == 2
    assert enc["attn"].cpu_kernels == enc["poly"].cpu_kernels == "torch"
    with pytest.raises(ValueError, match="model.cpu_kernels"):
        nk.set_cpu_kernels(enc, "cuda")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("relu", [True, False])
@pytest.mark.parametrize("threads", [1, 2])
def test_layer_norm_relu_equals_torch(dtype, relu, threads, monkeypatch):
    g = torch.Generator().manual_seed(3)
    norm = torch.nn.LayerNorm(64).to(dtype)
    with torch.no_grad():
        norm.weight.copy_(torch.randn(64, generator=g)), norm.bias.copy_(torch.randn(64, generator=g))
    x = (torch.randn(5, 301, 64, generator=g) * 3 + 1).to(dtype)
    x[0, 0] = 7.0  # a constant row: variance 0, the output is the bias
    want = torch.relu(norm(x)) if relu else norm(x)
    with kernel_threads(threads, monkeypatch), torch.no_grad():
        got = nk.layer_norm_relu_(x, norm, relu)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got, want.detach(), atol=tol, rtol=tol)
    assert got.data_ptr() == x.data_ptr()


@pytest.mark.parametrize("cpu_kernels", ["native", "torch"])
@pytest.mark.parametrize("num_layers", [1, 2, 3, 4])  # no post layers, the pooled concat alone, one or two after it
def test_polyline_encoder_inference_with_c_layer_norm_equals_the_autograd_path(cpu_kernels, num_layers):
    torch.manual_seed(0)
    enc = PolylineEncoder(7, 64, 10, num_layers=num_layers)
    enc.cpu_kernels = cpu_kernels
    g = torch.Generator().manual_seed(2)
    feats = torch.randn(3, 9, 6, 7, generator=g)
    valid = torch.rand(3, 9, 6, generator=g) > 0.4
    valid[0, 1] = False
    expect = enc(feats, valid)
    with torch.no_grad():
        got = enc(feats, valid)
    torch.testing.assert_close(got, expect.detach(), atol=1e-5, rtol=1e-5)
    if cpu_kernels == "torch":
        assert torch.equal(got, expect.detach())  # torch's own LayerNorm both ways


def test_flop_counter_counts_the_native_core_as_the_torch_core(monkeypatch):
    """The C kernels run as torch operators with FLOP formulas: the forward counts what the torch core's
    batched products count; the backward adds the key / value gradient scatter (elementwise ops there)."""
    from torch.utils.flop_counter import FlopCounterMode

    monkeypatch.setattr(local_attention, "_BMM_SCALAR_LOOP_BELOW", 0)  # torch's weighted sums by bmm (counted)
    n, k, H, dh, P = 40, 5, 2, 8, 6
    tensors, flat, mask = _core_inputs(n, k, H, dh, P, dtype=torch.float32)
    counts = {}
    for impl in ("native", "torch"):
        xs = [t.clone().requires_grad_(True) for t in tensors]
        with FlopCounterMode(display=False) as forward:
            out, mix = local_attention.neighbour_mix(*xs, flat, mask, cpu_kernels=impl)
        with FlopCounterMode(display=False) as backward:
            (out.sum() + mix.sum()).backward()
        counts[impl] = forward.get_total_flops(), backward.get_total_flops()
    products = 2 * n * H * k * (dh + P)  # the scores, and the weighted sums of values and poses
    assert counts["torch"][0] == counts["native"][0] == 2 * products
    with torch.no_grad(), FlopCounterMode(display=False) as one_pass:  # inference's one kernel (neighbour_attend)
        local_attention.neighbour_mix(*tensors, flat, mask, cpu_kernels="native")
    assert one_pass.get_total_flops() == 2 * products
    assert counts["native"][1] == counts["torch"][1] + 2 * 2 * n * H * k * dh


def test_layer_norm_kernel_takes_plain_layer_norms_of_their_own_dtype_only():
    norm = torch.nn.LayerNorm(8)
    x = torch.randn(4, 8)
    assert nk.takes_layer_norm(norm, x)
    assert not nk.takes_layer_norm(norm, x.bfloat16())  # autocast's outputs: torch's LayerNorm
    assert not nk.takes_layer_norm(norm, torch.randn(8, 4).t())  # not contiguous
    assert not nk.takes_layer_norm(torch.nn.LayerNorm(8, elementwise_affine=False), x)

    class PerMember(torch.nn.LayerNorm):  # a stacked ensemble's norm has other weights and its own forward
        pass

    assert not nk.takes_layer_norm(PerMember(8), x)
    with pytest.raises(ValueError, match="plain affine LayerNorm"):
        nk.layer_norm_relu_(x.bfloat16(), norm)


def test_a_larger_thread_pool_replaces_the_smaller_one(monkeypatch):
    monkeypatch.setattr(nk, "_state", {**nk._state, "pool": None, "pool_pid": None, "pool_size": 0})
    small = nk._pool(2)
    assert nk._pool(2) is small
    large = nk._pool(3)
    assert large is not small and small._shutdown and nk._pool(2) is large
    large.shutdown()
