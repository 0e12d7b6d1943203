"""The model's C kernels whose work is products, for CPU inference: a second library beside native_kernels'.

csrc/temporal_refiner* is the prior's temporal refiner (three convolutions and two GELUs per row, in L1);
csrc/polyline_mlp* the polyline encoders' point layers and pools (each polyline's elements in L1 through every
layer); csrc/small_products* batched products a b^T of small matrices; csrc/row_norm* an out-of-place LayerNorm;
csrc/small_attention* dense softmax attention over a few keys (docs/decisions.md, the sections from "The prior's
temporal refiner in one C kernel"). They share csrc/vec64.h, a 64-byte vector of 16 float32 or 8 float64 lanes.

Built like native_kernels' library (flows.c_library: the system compiler, cached, a warning and the torch ops where
none works) but with FMA contraction and, where torch runs its AVX-512 kernels, `-mavx512f`: products reach oneDNN's
rate only with 16-lane vectors. The other library keeps its flags, and so its values bit for bit. Every kernel here
runs without autograd only (training keeps torch's ops and their gradients); flows.model.native_ops holds the
operators that report their FLOPs.
"""

from __future__ import annotations

import ctypes
import platform
import threading

import torch

from flows.c_library import build, load_once
from flows.model import native_kernels as nk

SOURCES = ("temporal_refiner.c", "temporal_refiner_body.h", "polyline_mlp.c", "polyline_mlp_body.h",
           "small_products.c", "small_products_body.h", "row_norm.c", "row_norm_body.h", "small_attention.c",
           "small_attention_body.h", "vec64.h", "norm_rows.h", "exp_le0.h")
LANES = {torch.float32: 16, torch.float64: 8}  # csrc/vec64.h's vector of each dtype

_P, _I = ctypes.c_void_p, ctypes.c_int64
_SIGNATURES = {
    # coarse, shift, w_in, b_in, w_mid, b_mid, w_out, b_out, out, r0, r1, T, C, K (returns 0, -1 out of memory, -2 a
    # shape it does not take)
    "temporal_refiner": [_P] * 9 + [_I] * 5,
    # feat, valid, params, in_dims, eps, L, concat, out, s0, s1, P, F, H (returns as temporal_refiner)
    "polyline_mlp": [_P] * 5 + [_I] * 2 + [_P] + [_I] * 5,
    # a, b, bias, out, c0, c1, M, N, K (returns 0)
    "small_bmm_nt": [_P] * 4 + [_I] * 5,
    # x, weight, bias, out, r0, r1, C, eps (returns 0)
    "layer_norm_rows": [_P] * 4 + [_I] * 3 + [ctypes.c_double],
    # q, k, v, mask, out, r0, r1, H, Lq, Lk, dh, strides, scale (returns 0, -2 a shape it does not take)
    "small_attention": [_P] * 5 + [_I] * 6 + [_P, ctypes.c_double],
}

_lock = threading.Lock()
_state: dict = {"tried": False, "lib": None, "reason": None}


def compile_flags() -> list[str]:
    """Flags of the build: native_kernels.compile_flags() with FMA contraction, and AVX-512F where torch runs its
    AVX-512 kernels."""
    flags = [*nk.compile_flags(), "-ffp-contract=fast"]
    if platform.machine().lower() in ("x86_64", "amd64") and torch.backends.cpu.get_cpu_capability() == "AVX512":
        flags.append("-mavx512f")
    return flags


def _load(lib: ctypes.CDLL) -> ctypes.CDLL:
    for name, argtypes in _SIGNATURES.items():
        for suffix in nk.DTYPES.values():
            fn = getattr(lib, f"{name}_{suffix}")
            fn.argtypes, fn.restype = argtypes, ctypes.c_int
    return lib


def library() -> ctypes.CDLL | None:
    """The product kernels (built and cached on first call), or None where they cannot be built (warned once)."""
    return load_once(_state, _lock, lambda: _load(build("flows_products", nk.SOURCE_DIR, SOURCES, compile_flags())),
                     "flows: the C product kernels are unavailable ({}); the prior's refiner, the polyline encoders' "
                     "point layers and the other product kernels' layers run on torch ops instead (same values, "
                     "slower on CPU)")


def unavailable_reason() -> str | None:
    """Why `library()` returned None (None when it built or was not tried)."""
    return _state["reason"]


def _takes(*tensors: torch.Tensor) -> bool:
    """What every kernel here needs of its tensors: on the CPU, one dtype of float32 / float64, no autograd to record,
    not under torch.compile, and the library built."""
    first = tensors[0]
    return (first.dtype in LANES and all(t.device.type == "cpu" and t.dtype == first.dtype for t in tensors)
            and not torch.compiler.is_compiling()
            and not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)) and library() is not None)


def _run(name: str, dtype: torch.dtype, count: int, *before: int | None, after: tuple = ()) -> list:
    """Kernel `name` over items [0, count) split between torch's threads (native_kernels.run) -> their statuses."""
    return nk.run(name, dtype, nk.thread_ranges(count), *before, after=after, lib=library())


def _raise_for(status: list, name: str, buffers: str, shape: str) -> None:
    """The kernels' statuses as errors: -1 (a buffer could not be allocated), -2 (a shape the kernel refused)."""
    if any(s == -1 for s in status):
        raise MemoryError(f"product_kernels.{name}: no memory for {buffers}")
    if any(status):
        raise ValueError(f"product_kernels.{name}: the kernel refused {shape}")


def takes_refiner(channels: int, kernel_size: int, x: torch.Tensor) -> bool:
    """Whether `temporal_refiner` can run a refiner of `channels` and an odd `kernel_size` on x."""
    lanes = LANES.get(x.dtype, 0)
    return bool(lanes) and channels % lanes == 0 and channels // lanes <= 16 and kernel_size % 2 == 1 and _takes(x)


def temporal_refiner(coarse: torch.Tensor, shift: torch.Tensor, w_in: torch.Tensor, b_in: torch.Tensor,
                     w_mid: torch.Tensor, b_mid: torch.Tensor, w_out: torch.Tensor, b_out: torch.Tensor) -> torch.Tensor:
    """The prior's TemporalRefiner with replicate padding (csrc/temporal_refiner_body.h) for coarse [R, T, 2] and the
    condition's share of conv_in shift [R, C] -> coarse + its refinement [R, T, 2]. Weights in the kernel's layout:
    w_in [K, 2, C], w_mid [K, C, C] (tap, input, output channel), w_out [2, K, C]; biases b_in, b_mid [C], b_out [2].
    `takes_refiner` must hold."""
    R, T, _ = coarse.shape
    K, C = w_mid.shape[0], w_mid.shape[2]
    tensors = (coarse, shift, w_in, b_in, w_mid, b_mid, w_out, b_out)
    shapes = ((R, T, 2), (R, C), (K, 2, C), (C,), (K, C, C), (C,), (2, K, C), (2,))
    if any(tuple(t.shape) != sh or t.dtype != coarse.dtype for t, sh in zip(tensors, shapes, strict=True)):
        raise ValueError("product_kernels.temporal_refiner: expected " + ", ".join(
            f"{coarse.dtype}{sh}" for sh in shapes) + ", got " + ", ".join(f"{t.dtype}{tuple(t.shape)}" for t in tensors))
    if not takes_refiner(C, K, coarse):
        raise ValueError(f"product_kernels.temporal_refiner: cannot take {C} channels, kernel {K}, {coarse.dtype} on "
                         f"{coarse.device} (takes_refiner)")
    tensors = tuple(t.contiguous() for t in tensors)  # held: the kernel reads them after this line
    out = torch.empty_like(tensors[0])
    status = _run("temporal_refiner", coarse.dtype, R, *(nk.ptr(t) for t in tensors), nk.ptr(out), after=(T, C, K))
    _raise_for(status, "temporal_refiner", f"a row's buffers ({T + K - 1} x {C} x 2)", f"T {T}, C {C}, kernel {K}")
    return out


def takes_polyline_mlp(hidden: int, x: torch.Tensor) -> bool:
    """Whether `polyline_mlp` can run point layers `hidden` wide on x."""
    lanes = LANES.get(x.dtype, 0)
    return bool(lanes) and hidden % lanes == 0 and hidden // lanes <= 64 and _takes(x)


def polyline_mlp(features: torch.Tensor, valid: torch.Tensor, params: torch.Tensor, in_dims: list[int],
                 eps: list[float], concat: int, hidden: int) -> torch.Tensor:
    """PolylineEncoder's point layers and pools (csrc/polyline_mlp_body.h) for features [S, P, F] and valid [S, P] bool
    -> the max over each polyline's valid elements of its last layer [S, hidden] (0 where none is valid). params: the
    layers' W^T [in, hidden], b, LayerNorm weight and bias, and after layer `concat`'s (-1: none) its pooled half's
    W_p^T [hidden, hidden], flat, in order; in_dims and eps per layer. `takes_polyline_mlp` must hold."""
    S, P, F = features.shape
    L, H = len(in_dims), hidden
    size = sum(i * H + 3 * H for i in in_dims) + (H * H if concat >= 0 else 0)
    if (valid.shape != (S, P) or valid.dtype != torch.bool or params.dtype != features.dtype or params.dim() != 1
            or params.numel() != size or len(eps) != L or not in_dims or in_dims[0] != F
            or any(i != H for i in in_dims[1:]) or not (concat == -1 or 0 < concat < L)):
        raise ValueError(f"product_kernels.polyline_mlp: expected valid bool{(S, P)}, {features.dtype} params of "
                         f"{size}, in_dims [{F}, {H}, ...] with one eps each and concat -1 or in [1, {L}), got valid "
                         f"{valid.dtype}{tuple(valid.shape)}, params {params.dtype}{tuple(params.shape)}, in_dims "
                         f"{in_dims}, {len(eps)} eps, concat {concat}")
    if not takes_polyline_mlp(H, features):
        raise ValueError(f"product_kernels.polyline_mlp: cannot take {H} channels of {features.dtype} on "
                         f"{features.device} (takes_polyline_mlp)")
    features, valid, params = features.contiguous(), valid.contiguous(), params.contiguous()
    dims = torch.tensor(in_dims, dtype=torch.int64)
    epsilons = torch.tensor(eps, dtype=torch.float64)
    out = features.new_empty(S, H)
    status = _run("polyline_mlp", features.dtype, S, nk.ptr(features), nk.ptr(valid), nk.ptr(params), nk.ptr(dims),
                  nk.ptr(epsilons), L, concat, nk.ptr(out), after=(P, F, H))
    _raise_for(status, "polyline_mlp", f"a polyline's buffers ({P} x {max(F, H)} x 2)",
               f"P {P}, F {F}, H {H}, in_dims {in_dims}")
    return out


def takes_small_bmm(*tensors: torch.Tensor) -> bool:
    """Whether `small_bmm` can take these tensors."""
    return _takes(*tensors)


def small_bmm(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """Batched products of small matrices a b^T (+ bias on each row; csrc/small_products_body.h): a [n, M, K], b [n, N,
    K], bias [n, M, 1] or None -> [n, M, N]. `takes_small_bmm` must hold."""
    n, M, K = a.shape
    N = b.shape[1]
    if b.dim() != 3 or tuple(b.shape) != (n, N, K) or (bias is not None and tuple(bias.shape) != (n, M, 1)):
        raise ValueError(f"product_kernels.small_bmm: expected b {(n, 'N', K)} and bias {(n, M, 1)} or None for a "
                         f"{tuple(a.shape)}, got b {tuple(b.shape)}, bias {None if bias is None else tuple(bias.shape)}")
    if not takes_small_bmm(a, b, *(() if bias is None else (bias,))):
        raise ValueError(f"product_kernels.small_bmm: cannot take {a.dtype} on {a.device} (takes_small_bmm)")
    a, b = a.contiguous(), b.contiguous()
    bias = None if bias is None else bias.contiguous()
    out = a.new_empty(n, M, N)
    _run("small_bmm_nt", a.dtype, n, nk.ptr(a), nk.ptr(b), None if bias is None else nk.ptr(bias), nk.ptr(out),
         after=(M, N, K))
    return out


def takes_layer_norm_rows(norm: torch.nn.Module, x: torch.Tensor) -> bool:
    """Whether `layer_norm_rows` can run `norm` on x: a plain affine nn.LayerNorm (native_kernels.is_plain_layer_norm)
    over x's last axis, its width a multiple of the vector's lanes."""
    lanes = LANES.get(x.dtype, 0)
    C = x.shape[-1] if x.dim() else 0
    return (bool(lanes) and C > 0 and C % lanes == 0 and nk.is_plain_layer_norm(norm, C)
            and _takes(x, norm.weight, norm.bias))


def layer_norm_rows(x: torch.Tensor, norm: torch.nn.LayerNorm) -> torch.Tensor:
    """norm(x) for x [..., C] into a new tensor (csrc/row_norm_body.h); `takes_layer_norm_rows` must hold."""
    if not takes_layer_norm_rows(norm, x):
        raise ValueError(f"product_kernels.layer_norm_rows: needs a plain affine LayerNorm over the last axis of a CPU "
                         f"float tensor, {LANES.get(x.dtype, 16)} channels a vector, no autograd, got {norm} for "
                         f"{x.dtype}{tuple(x.shape)}")
    C = x.shape[-1]
    x = x.contiguous()
    weight, bias = norm.weight.detach().contiguous(), norm.bias.detach().contiguous()
    out = torch.empty_like(x)
    _run("layer_norm_rows", x.dtype, x.numel() // C, nk.ptr(x), nk.ptr(weight), nk.ptr(bias), nk.ptr(out),
         after=(C, float(norm.eps)))
    return out


def layer_norm(norm: torch.nn.Module, x: torch.Tensor, cpu_kernels: str = "native") -> torch.Tensor:
    """norm(x) [..., C]: by `layer_norm_rows` where `cpu_kernels` is "native" and it takes them (2.2-2.4x torch's
    LayerNorm over 64 channels at 2048-9216 rows), else by the module itself."""
    if cpu_kernels == "native" and takes_layer_norm_rows(norm, x):
        return layer_norm_rows(x, norm)
    return norm(x)


def takes_small_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> bool:
    """Whether `small_attention` can take q [R, H, Lq, dh], k and v [R, H, Lk, dh]: channels contiguous, at most a
    vector's lanes of keys and 1-4 vectors of channels."""
    lanes = LANES.get(q.dtype, 0)
    if not lanes or q.dim() != 4 or k.dim() != 4 or k.shape != v.shape:
        return False
    R, H, _, dh = q.shape
    return (k.shape[0] == R and k.shape[1] == H and k.shape[3] == dh and 1 <= k.shape[2] <= lanes and dh % lanes == 0
            and dh <= 4 * lanes and all(t.stride(-1) == 1 for t in (q, k, v)) and _takes(q, k, v))


def small_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """softmax(q k^T / sqrt(dh), -inf where mask [R, Lk] is False) v for q [R, H, Lq, dh], k, v [R, H, Lk, dh] (any
    strides but the channels') -> [R, Lq, H, dh] contiguous (csrc/small_attention_body.h). `takes_small_attention`
    must hold."""
    R, H, Lq, dh = q.shape
    Lk = k.shape[2]
    if not takes_small_attention(q, k, v) or (mask is not None and (tuple(mask.shape) != (R, Lk)
                                                                    or mask.dtype != torch.bool)):
        raise ValueError(f"product_kernels.small_attention: expected q [R, H, Lq, dh], k and v [R, H, Lk, dh] with Lk "
                         f"<= {LANES.get(q.dtype)} and mask bool [R, Lk] or None, got {tuple(q.shape)}, "
                         f"{tuple(k.shape)}, {tuple(v.shape)}, {None if mask is None else (mask.dtype, tuple(mask.shape))}")
    strides = torch.tensor([*q.stride()[:3], *k.stride()[:3], *v.stride()[:3]], dtype=torch.int64)
    mask = None if mask is None else mask.contiguous()
    out = q.new_empty(R, Lq, H, dh)
    status = _run("small_attention", q.dtype, R, q.data_ptr(), k.data_ptr(), v.data_ptr(),
                  None if mask is None else nk.ptr(mask), nk.ptr(out), after=(H, Lq, Lk, dh, nk.ptr(strides), dh ** -0.5))
    _raise_for(status, "small_attention", "nothing", f"Lk {Lk}, dh {dh}")
    return out


__all__ = ["LANES", "SOURCES", "compile_flags", "layer_norm", "layer_norm_rows", "library", "polyline_mlp",
           "small_attention", "small_bmm", "takes_layer_norm_rows", "takes_polyline_mlp", "takes_refiner",
           "takes_small_attention", "takes_small_bmm", "temporal_refiner", "unavailable_reason"]
