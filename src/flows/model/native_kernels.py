"""The model's C kernels for CPU (csrc/), built on first use; `model.cpu_kernels` says whether layers use them.

On CPU the local attention's core spent most of its time outside arithmetic: gathering
[2, c * H, k, dh] blocks of neighbour keys and values by index_select, then 1-row batched products
over them (docs/decisions.md, "C kernels for the neighbour attention"). The kernels in
csrc/neighbour_kernels* read each neighbour's key and value rows where they lie, in one pass per
product; csrc/layer_norm* is the polyline encoders' inference LayerNorm + ReLU in place (torch's
LayerNorm over 64 channels ran at a tenth of an elementwise op's speed); csrc/nearest_valid* is the
scene geometry's k-nearest-neighbour search without the [B, Lq, Lk] distance tensors; csrc/relative_pose* its
relative poses of gathered tokens in one pass (torch's cos, sin and sqrt kept); csrc/temporal_refiner* the prior's
temporal refiner (three convolutions and two GELUs per row, in L1) and csrc/polyline_mlp* the polyline encoders'
point layers and pools (each polyline's elements in L1 through every layer), csrc/small_products* batched products
of small matrices, csrc/row_norm* an out-of-place LayerNorm and csrc/small_attention* dense attention over a few
keys: a second library, of products, with FMA contraction and AVX-512 where the CPU has it. float32 and float64.

They are compiled with the system's C compiler (`$CC`, else cc / gcc / clang) into a shared
library cached under `$FLOWS_KERNEL_CACHE` (default `~/.cache/flows/kernels`) by `flows.c_library`.
Where no compiler or cache directory works, `library()` returns None (with one warning naming why) and the
layers keep their torch ops: the same function, slower. Plain C with no torch headers, so a
build takes well under a second.
"""

from __future__ import annotations

import ctypes
import os
import platform
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from flows.c_library import build, load_once

SOURCE_DIR = Path(__file__).with_name("csrc")
SOURCES = ("neighbour_kernels.c", "neighbour_kernels_body.h", "layer_norm.c", "layer_norm_body.h", "nearest_valid.c",
           "nearest_valid_body.h", "relative_pose.c", "relative_pose_body.h")
# "native": the C kernels where they build and apply (torch ops otherwise); "torch": torch ops. The same functions.
CPU_KERNELS = ("native", "torch")
DTYPES = {torch.float32: "f32", torch.float64: "f64"}
# queries per thread below which a split across threads costs more than it saves
_MIN_ROWS_PER_THREAD = 256

_P, _I = ctypes.c_void_p, ctypes.c_int64
_SIGNATURES = {
    # a, b, b_token, b_head, table, pose, pose_rows, flat, mask, out, c0, c1, k, H, dh, P, part
    "neighbour_scores": [_P, _P, _I, _I, _P, _P, _P, _P, _P, _P, _I, _I, _I, _I, _I, _I, _I],
    # w, table, pose, pose_rows, flat, out, mix, mix_stride, c0, c1, k, H, dh, P, part
    "neighbour_mix": [_P, _P, _P, _P, _P, _P, _P, _I, _I, _I, _I, _I, _I, _I, _I],
    # a, b, b_token, b_head, table, pose, pose_rows, flat, mask, out, mix, c0, c1, k, H, dh, P
    "neighbour_attend": [_P, _P, _I, _I, _P, _P, _P, _P, _P, _P, _P, _I, _I, _I, _I, _I, _I],
    # w1, b1, b1_stride, w2, b2, b2_stride, grad_pose, c0, c1, k, H, P
    "neighbour_pose_grad": [_P, _P, _I, _P, _P, _I, _P, _I, _I, _I, _I, _I],
    # w, a, flat, table, c0, c1, k, H, dh, part
    "neighbour_scatter": [_P, _P, _P, _P, _I, _I, _I, _I, _I, _I],
    # x, weight, bias, r0, r1, C, eps, relu
    "layer_norm_relu": [_P, _P, _P, _I, _I, _I, ctypes.c_double, ctypes.c_int],
    # x, shift, weight, bias, valid, pooled, s0, s1, P, C, eps, relu
    "polyline_norm_relu": [_P, _P, _P, _P, _P, _P, _I, _I, _I, _I, ctypes.c_double, ctypes.c_int],
    # query, key, mask, index, valid, r0, r1, Lq, Lk, k (returns 0, or -1 when out of memory)
    "nearest_valid": [_P, _P, _P, _P, _P, _I, _I, _I, _I, _I],
    # pose, query, cos_q, sin_q, index, out, dtheta, dist2, r0, r1, Lq, L, k (returns 0, or -1 for an index out of range)
    "relative_pose_gather": [_P, _P, _P, _P, _P, _P, _P, _P, _I, _I, _I, _I, _I],
}
_RETURNS_STATUS = ("nearest_valid", "relative_pose_gather")
# The prior's temporal refiner and the polyline encoders' point layers are a library of their own (csrc/temporal_refiner*,
# csrc/polyline_mlp*): their work is products, built with FMA contraction and, where the CPU has it, AVX-512 (16-lane
# vectors: oneDNN's own speed for them). The other kernels keep their flags, and so their values bit for bit.
REFINER_SOURCES = ("temporal_refiner.c", "temporal_refiner_body.h", "polyline_mlp.c", "polyline_mlp_body.h",
                   "small_products.c", "small_products_body.h", "row_norm.c", "row_norm_body.h", "small_attention.c",
                   "small_attention_body.h", "vec64.h")
_REFINER_SIGNATURES = {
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
_state: dict = {"tried": False, "lib": None, "reason": None, "pool": None, "pool_pid": None, "pool_size": 0}
_refiner_lock = threading.Lock()
_refiner_state: dict = {"tried": False, "lib": None, "reason": None}


def compile_flags() -> list[str]:
    """Flags of the build: -O3 with OpenMP's simd pragmas; AVX2 + FMA where torch itself runs its AVX2 kernels."""
    flags = ["-O3", "-std=c11", "-fopenmp-simd", "-fno-math-errno", "-fPIC", "-shared", "-Wall"]
    # only where the CPU has them (torch's own dispatch reports what it uses); not -march=native, so a
    # cache shared by several machines never holds code one of them cannot run
    if platform.machine().lower() in ("x86_64", "amd64") and torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
        flags += ["-mavx2", "-mfma"]
    return flags


def refiner_flags() -> list[str]:
    """Flags of the refiner's build: compile_flags() with FMA contraction, and AVX-512F where torch runs its AVX-512
    kernels (its products then take 16-lane vectors)."""
    flags = [*compile_flags(), "-ffp-contract=fast"]
    if platform.machine().lower() in ("x86_64", "amd64") and torch.backends.cpu.get_cpu_capability() == "AVX512":
        flags.append("-mavx512f")
    return flags


def _load(lib: ctypes.CDLL) -> ctypes.CDLL:
    for name, argtypes in _SIGNATURES.items():
        for suffix in DTYPES.values():
            fn = getattr(lib, f"{name}_{suffix}")
            fn.argtypes, fn.restype = argtypes, (ctypes.c_int if name in _RETURNS_STATUS else None)
    return lib


def library() -> ctypes.CDLL | None:
    """The built kernels (built and cached on first call), or None where they cannot be built (warned once)."""
    return load_once(_state, _lock, lambda: _load(build("flows_kernels", SOURCE_DIR, SOURCES, compile_flags())),
                     "flows: the C kernels are unavailable ({}); the layers run on torch ops instead "
                     "(same values, slower on CPU)")


def _load_refiner(lib: ctypes.CDLL) -> ctypes.CDLL:
    for name, argtypes in _REFINER_SIGNATURES.items():
        for suffix in DTYPES.values():
            fn = getattr(lib, f"{name}_{suffix}")
            fn.argtypes, fn.restype = argtypes, ctypes.c_int
    return lib


def refiner_library() -> ctypes.CDLL | None:
    """The product kernels' library, the refiner's and the polyline encoders' (built and cached on first call), or None
    where it cannot be built (warned once)."""
    return load_once(_refiner_state, _refiner_lock,
                     lambda: _load_refiner(build("flows_refiner", SOURCE_DIR, REFINER_SOURCES, refiner_flags())),
                     "flows: the C product kernels are unavailable ({}); the prior's refiner and the polyline "
                     "encoders' point layers run on torch ops instead (same values, slower on CPU)")


def unavailable_reason() -> str | None:
    """Why `library()` returned None (None when it built or was not tried)."""
    return _state["reason"]


def applies(*tensors: torch.Tensor) -> bool:
    """Whether the kernels can take these tensors: CPU, one dtype of float32 / float64, not under torch.compile."""
    first = tensors[0]
    return (first.device.type == "cpu" and first.dtype in DTYPES and not torch.compiler.is_compiling()
            and all(t.device.type == "cpu" and t.dtype == first.dtype for t in tensors)
            and library() is not None)


def _pool(threads: int) -> ThreadPoolExecutor:
    # a pool made before a fork (DataLoader workers) has no threads in the child: make another there
    if _state["pool"] is None or _state["pool_pid"] != os.getpid() or _state["pool_size"] < threads:
        if _state["pool"] is not None and _state["pool_pid"] == os.getpid():
            _state["pool"].shutdown(wait=False)  # a larger one replaces it: its idle threads would stay for good
        _state["pool"] = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="flows-kernels")
        _state["pool_pid"], _state["pool_size"] = os.getpid(), threads
    return _state["pool"]


def thread_ranges(n: int) -> list[tuple[int, int]]:
    """[c0, c1) ranges splitting n queries between torch's intra-op threads (one range when small)."""
    parts = max(1, min(torch.get_num_threads(), n // _MIN_ROWS_PER_THREAD))
    bounds = [n * i // parts for i in range(parts + 1)]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def parallel(fn: Callable[[int], object], count: int) -> list:
    """[fn(0), ..., fn(count - 1)], on threads when count > 1 (the kernels' ctypes calls free the GIL)."""
    if count == 1:
        return [fn(0)]
    return [f.result() for f in [_pool(count).submit(fn, i) for i in range(count)]]


def run(name: str, dtype: torch.dtype, ranges: list[tuple[int, int]], *before: int | None,
        after: tuple[int, ...] = ()) -> list:
    """Call kernel `name` once per query range [c0, c1): fn(*before, c0, c1, *after), the ranges on threads -> their
    return values (None for the kernels without a status)."""
    fn: Callable = getattr(library(), f"{name}_{DTYPES[dtype]}")
    return parallel(lambda i: fn(*before, *ranges[i], *after), len(ranges))


def set_cpu_kernels(model: torch.nn.Module, cpu_kernels: str) -> int:
    """Set `cpu_kernels` on every module of `model` that has the attribute (CPU_KERNELS) -> how many it set."""
    if cpu_kernels not in CPU_KERNELS:
        raise ValueError(f"model.cpu_kernels: expected one of {CPU_KERNELS}, got {cpu_kernels!r}")
    modules = [m for m in model.modules() if hasattr(type(m), "cpu_kernels")]
    for m in modules:
        m.cpu_kernels = cpu_kernels
    return len(modules)


def takes_layer_norm(norm: torch.nn.Module, x: torch.Tensor) -> bool:
    """Whether `layer_norm_relu_` / `polyline_norm_relu_` can run `norm` on x: a plain affine nn.LayerNorm over x's
    last axis, with x contiguous and of its dtype (not a stacked ensemble's, not under autocast), and the kernels
    built."""
    C = x.shape[-1]
    return (type(norm) is torch.nn.LayerNorm and norm.weight is not None and norm.bias is not None
            and tuple(norm.weight.shape) == (C,) and tuple(norm.bias.shape) == (C,) and x.is_contiguous()
            and applies(x, norm.weight, norm.bias))


def _norm_parameters(name: str, norm: torch.nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """norm's weight and bias as contiguous tensors for a kernel `name` on x (ValueError unless `takes_layer_norm`)."""
    if not takes_layer_norm(norm, x):
        raise ValueError(f"{name}: needs a plain affine LayerNorm over the last axis ({x.shape[-1]}) of a contiguous "
                         f"CPU tensor of its dtype, got {norm} for {x.dtype}{tuple(x.shape)}")
    return norm.weight.detach().contiguous(), norm.bias.detach().contiguous()


def layer_norm_relu_(x: torch.Tensor, norm: torch.nn.LayerNorm, relu: bool = True) -> torch.Tensor:
    """relu(norm(x)) (relu: else norm(x)) written into x [..., C] (no autograd; `takes_layer_norm` must hold): x."""
    C = x.shape[-1]
    weight, bias = _norm_parameters("layer_norm_relu_", norm, x)
    run("layer_norm_relu", x.dtype, thread_ranges(x.numel() // C), ptr(x), ptr(weight), ptr(bias),
        after=(C, float(norm.eps), int(relu)))
    return x


def polyline_norm_relu_(x: torch.Tensor, norm: torch.nn.LayerNorm, shift: torch.Tensor | None = None,
                        valid: torch.Tensor | None = None) -> torch.Tensor | None:
    """relu(norm(x + shift[..., None, :])) written into x [..., S, P, C] (no autograd; `takes_layer_norm` must hold;
    shift [..., S, C] or None) -> with valid [..., S, P], the max over each polyline's valid elements [..., S, C]
    (0 where none is: the polyline encoders' pool after a ReLU), else None."""
    S, P, C = x.shape[-3:]
    # held in names: a pointer into a temporary freed before the call would be read after its free
    weight, bias = _norm_parameters("polyline_norm_relu_", norm, x)
    if shift is not None and (shift.shape != (*x.shape[:-2], C) or shift.dtype != x.dtype):
        raise ValueError(f"polyline_norm_relu_: shift must be {x.dtype}{(*x.shape[:-2], C)}, got "
                         f"{shift.dtype}{tuple(shift.shape)}")
    if valid is not None and (valid.shape != x.shape[:-1] or valid.dtype != torch.bool):
        raise ValueError(f"polyline_norm_relu_: valid must be bool{tuple(x.shape[:-1])}, got {valid.dtype}{tuple(valid.shape)}")
    polylines = x.numel() // (P * C) if C and P else 0
    pooled = None if valid is None else x.new_empty(*x.shape[:-2], C)
    shift = None if shift is None else shift.contiguous()
    valid = None if valid is None else valid.contiguous()
    run("polyline_norm_relu", x.dtype, thread_ranges(polylines), ptr(x), None if shift is None else ptr(shift),
        ptr(weight), ptr(bias), None if valid is None else ptr(valid), None if pooled is None else ptr(pooled),
        after=(P, C, float(norm.eps), 1))
    return pooled


def nearest_valid(query_xy: torch.Tensor, key_xy: torch.Tensor, key_mask: torch.Tensor,
                  k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """local_attention.nearest_valid by the C kernel (`applies(query_xy, key_xy)` must hold): (index, valid).

    The same neighbours as the torch path (distances, ranking keys, topk), without the [B, Lq, Lk]
    tensors: the k smallest (distance², key index) pairs, so equal distances in key order.
    """
    if not applies(query_xy, key_xy) or key_mask.dtype != torch.bool or key_mask.device.type != "cpu":
        raise ValueError(f"native_kernels.nearest_valid: needs CPU float32 / float64 positions of one dtype and a bool "
                         f"mask, got {query_xy.dtype} {query_xy.device}, {key_xy.dtype} {key_xy.device}, "
                         f"{key_mask.dtype} {key_mask.device}")
    B, Lq, Lk = query_xy.shape[0], query_xy.shape[1], key_xy.shape[1]
    query, key, mask = query_xy.contiguous(), key_xy.contiguous(), key_mask.contiguous()
    index = torch.empty(B, Lq, k, dtype=torch.int64)
    valid = torch.empty(B, Lq, k, dtype=torch.bool)
    status = run("nearest_valid", query.dtype, thread_ranges(B * Lq), ptr(query), ptr(key), ptr(mask), ptr(index),
                 ptr(valid), after=(Lq, Lk, k))
    if any(status):
        raise MemoryError(f"native_kernels.nearest_valid: no memory for a scratch row of {Lk} distances")
    return index, valid


def relative_pose_gather(pose: torch.Tensor, query: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """relative_pose(query[:, :, None], gather_tokens(pose, index)) by the C kernel: pose [B, L, 3], query [B, Lq, 3]
    (`applies(pose, query)` must hold), index [B, Lq, k] int64 into L -> [B, Lq, k, 5], with torch's bits (its cos and
    sin and sqrt, the kernel the same elementwise roundings)."""
    B, L = pose.shape[:2]
    Lq, k = index.shape[1], index.shape[2]
    if (not applies(pose, query) or pose.shape[-1] != 3 or tuple(query.shape) != (B, Lq, 3)
            or index.dtype != torch.int64 or index.shape[0] != B):
        raise ValueError(f"native_kernels.relative_pose_gather: needs CPU float32 / float64 poses [B, L, 3] and "
                         f"[B, Lq, 3] of one dtype and an int64 index [B, Lq, k], got {pose.dtype}{tuple(pose.shape)}, "
                         f"{query.dtype}{tuple(query.shape)}, {index.dtype}{tuple(index.shape)}")
    heading = query[:, :, None, 2]  # [B, Lq, 1]: the view relative_pose takes cos and sin of (torch's bits for it)
    cos_q, sin_q = torch.cos(heading).contiguous(), torch.sin(heading).contiguous()
    pose, query, index = pose.contiguous(), query.contiguous(), index.contiguous()
    out = pose.new_empty(B, Lq, k, 5)
    dtheta, dist2 = pose.new_empty(2, B, Lq, k).unbind(0)
    status = run("relative_pose_gather", pose.dtype, thread_ranges(B * Lq), ptr(pose), ptr(query), ptr(cos_q),
                 ptr(sin_q), ptr(index), ptr(out), ptr(dtheta), ptr(dist2), after=(Lq, L, k))
    if any(status):
        raise IndexError(f"native_kernels.relative_pose_gather: an index lies outside [0, {L}) (the {L} tokens of pose)")
    # of contiguous tensors, as relative_pose's are: torch's vector paths (a strided one may round otherwise)
    out[..., 2] = torch.cos(dtheta)
    out[..., 3] = torch.sin(dtheta)
    out[..., 4] = torch.sqrt(dist2)
    return out


REFINER_LANES = {torch.float32: 16, torch.float64: 8}  # the kernel's vector: C is a multiple, at most 16 of them


def takes_refiner(channels: int, kernel_size: int, x: torch.Tensor) -> bool:
    """Whether `temporal_refiner` can run a refiner of `channels` and an odd `kernel_size` on x (CPU float32 / float64,
    not under torch.compile, the kernel built)."""
    lanes = REFINER_LANES.get(x.dtype)
    return (lanes is not None and channels % lanes == 0 and channels // lanes <= 16 and kernel_size % 2 == 1
            and x.device.type == "cpu" and not torch.compiler.is_compiling() and refiner_library() is not None)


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
        raise ValueError("native_kernels.temporal_refiner: expected " + ", ".join(
            f"{coarse.dtype}{sh}" for sh in shapes) + ", got " + ", ".join(f"{t.dtype}{tuple(t.shape)}" for t in tensors))
    if not takes_refiner(C, K, coarse):
        raise ValueError(f"native_kernels.temporal_refiner: cannot take {C} channels, kernel {K}, {coarse.dtype} on "
                         f"{coarse.device} (takes_refiner)")
    tensors = tuple(t.contiguous() for t in tensors)  # held: the kernel reads them after this line
    out = torch.empty_like(tensors[0])
    fn = getattr(refiner_library(), f"temporal_refiner_{DTYPES[coarse.dtype]}")
    ranges = thread_ranges(R)
    status = parallel(lambda i: fn(*(ptr(t) for t in tensors), ptr(out), *ranges[i], T, C, K), len(ranges))
    if any(s == -1 for s in status):
        raise MemoryError(f"native_kernels.temporal_refiner: no memory for a row's buffers ({T + K - 1} x {C} x 2)")
    if any(status):
        raise ValueError(f"native_kernels.temporal_refiner: the kernel refused T {T}, C {C}, kernel {K}")
    return out


def takes_polyline_mlp(hidden: int, x: torch.Tensor) -> bool:
    """Whether `polyline_mlp` can run point layers `hidden` wide on x (CPU float32 / float64, not under torch.compile,
    the kernel built)."""
    lanes = REFINER_LANES.get(x.dtype)
    return (lanes is not None and hidden % lanes == 0 and hidden // lanes <= 64 and x.device.type == "cpu"
            and not torch.compiler.is_compiling() and refiner_library() is not None)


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
        raise ValueError(f"native_kernels.polyline_mlp: expected valid bool{(S, P)}, {features.dtype} params of {size}, "
                         f"in_dims [{F}, {H}, ...] with one eps each and concat -1 or in [1, {L}), got valid "
                         f"{valid.dtype}{tuple(valid.shape)}, params {params.dtype}{tuple(params.shape)}, in_dims "
                         f"{in_dims}, {len(eps)} eps, concat {concat}")
    if not takes_polyline_mlp(H, features):
        raise ValueError(f"native_kernels.polyline_mlp: cannot take {H} channels of {features.dtype} on "
                         f"{features.device} (takes_polyline_mlp)")
    features, valid, params = features.contiguous(), valid.contiguous(), params.contiguous()
    dims = torch.tensor(in_dims, dtype=torch.int64)
    epsilons = torch.tensor(eps, dtype=torch.float64)
    out = features.new_empty(S, H)
    fn = getattr(refiner_library(), f"polyline_mlp_{DTYPES[features.dtype]}")
    ranges = thread_ranges(S)
    status = parallel(lambda i: fn(ptr(features), ptr(valid), ptr(params), ptr(dims), ptr(epsilons), L, concat,
                                   ptr(out), *ranges[i], P, F, H), len(ranges))
    if any(s == -1 for s in status):
        raise MemoryError(f"native_kernels.polyline_mlp: no memory for a polyline's buffers ({P} x {max(F, H)} x 2)")
    if any(status):
        raise ValueError(f"native_kernels.polyline_mlp: the kernel refused P {P}, F {F}, H {H}, in_dims {in_dims}")
    return out


def takes_small_bmm(*tensors: torch.Tensor) -> bool:
    """Whether `small_bmm` can take these tensors (CPU, one dtype of float32 / float64, not under torch.compile, no
    autograd to record, the kernels built)."""
    first = tensors[0]
    return (first.device.type == "cpu" and first.dtype in DTYPES and not torch.compiler.is_compiling()
            and not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors))
            and all(t.device.type == "cpu" and t.dtype == first.dtype for t in tensors) and refiner_library() is not None)


def small_bmm(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """Batched products of small matrices a b^T (+ bias on each row; csrc/small_products_body.h): a [n, M, K], b [n, N,
    K], bias [n, M, 1] or None -> [n, M, N]. `takes_small_bmm` must hold."""
    n, M, K = a.shape
    N = b.shape[1]
    if b.dim() != 3 or tuple(b.shape) != (n, N, K) or (bias is not None and tuple(bias.shape) != (n, M, 1)):
        raise ValueError(f"native_kernels.small_bmm: expected b {(n, 'N', K)} and bias {(n, M, 1)} or None for a "
                         f"{tuple(a.shape)}, got b {tuple(b.shape)}, bias {None if bias is None else tuple(bias.shape)}")
    if not takes_small_bmm(a, b, *(() if bias is None else (bias,))):
        raise ValueError(f"native_kernels.small_bmm: cannot take {a.dtype} on {a.device} (takes_small_bmm)")
    a, b = a.contiguous(), b.contiguous()
    bias = None if bias is None else bias.contiguous()
    out = a.new_empty(n, M, N)
    fn, ranges = getattr(refiner_library(), f"small_bmm_nt_{DTYPES[a.dtype]}"), thread_ranges(n)
    parallel(lambda i: fn(ptr(a), ptr(b), None if bias is None else ptr(bias), ptr(out), *ranges[i], M, N, K),
             len(ranges))
    return out


def takes_layer_norm_rows(norm: torch.nn.Module, x: torch.Tensor) -> bool:
    """Whether `layer_norm_rows` can run `norm` on x: a plain affine nn.LayerNorm over x's last axis, its width a
    multiple of the vector's lanes, x on the CPU in its dtype, no autograd to record, not under torch.compile, the
    kernels built."""
    lanes = REFINER_LANES.get(x.dtype)
    C = x.shape[-1] if x.dim() else 0
    return (lanes is not None and C % lanes == 0 and C > 0 and type(norm) is torch.nn.LayerNorm
            and norm.weight is not None and norm.bias is not None and tuple(norm.weight.shape) == (C,)
            and norm.weight.dtype == x.dtype and x.device.type == "cpu" and not torch.compiler.is_compiling()
            and not (torch.is_grad_enabled() and (x.requires_grad or norm.weight.requires_grad))
            and refiner_library() is not None)


def layer_norm_rows(x: torch.Tensor, norm: torch.nn.LayerNorm) -> torch.Tensor:
    """norm(x) for x [..., C] into a new tensor (csrc/row_norm_body.h); `takes_layer_norm_rows` must hold."""
    if not takes_layer_norm_rows(norm, x):
        raise ValueError(f"native_kernels.layer_norm_rows: needs a plain affine LayerNorm over the last axis of a CPU "
                         f"float tensor, {REFINER_LANES.get(x.dtype, 16)} channels a vector, no autograd, got {norm} for "
                         f"{x.dtype}{tuple(x.shape)}")
    C = x.shape[-1]
    x = x.contiguous()
    weight, bias = norm.weight.detach().contiguous(), norm.bias.detach().contiguous()
    out = torch.empty_like(x)
    fn, ranges = getattr(refiner_library(), f"layer_norm_rows_{DTYPES[x.dtype]}"), thread_ranges(x.numel() // C)
    parallel(lambda i: fn(ptr(x), ptr(weight), ptr(bias), ptr(out), *ranges[i], C, float(norm.eps)), len(ranges))
    return out


def takes_small_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> bool:
    """Whether `small_attention` can take q [R, H, Lq, dh], k and v [R, H, Lk, dh]: CPU float32 / float64 of one dtype,
    channels contiguous, at most a vector's lanes of keys and 1-4 vectors of channels, no autograd to record, not under
    torch.compile, the kernels built."""
    lanes = REFINER_LANES.get(q.dtype)
    if lanes is None or q.dim() != 4 or k.shape != v.shape or k.dim() != 4:
        return False
    R, H, _, dh = q.shape
    return (k.shape[0] == R and k.shape[1] == H and k.shape[3] == dh and 1 <= k.shape[2] <= lanes and dh % lanes == 0
            and dh <= 4 * lanes and all(t.stride(-1) == 1 and t.device.type == "cpu" and t.dtype == q.dtype
                                        for t in (q, k, v))
            and not torch.compiler.is_compiling() and not (torch.is_grad_enabled() and any(
                t.requires_grad for t in (q, k, v))) and refiner_library() is not None)


def small_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """softmax(q k^T / sqrt(dh), -inf where mask [R, Lk] is False) v for q [R, H, Lq, dh], k, v [R, H, Lk, dh] (any
    strides but the channels') -> [R, Lq, H, dh] contiguous (csrc/small_attention_body.h). `takes_small_attention`
    must hold."""
    R, H, Lq, dh = q.shape
    Lk = k.shape[2]
    if not takes_small_attention(q, k, v) or (mask is not None and (tuple(mask.shape) != (R, Lk)
                                                                    or mask.dtype != torch.bool)):
        raise ValueError(f"native_kernels.small_attention: expected q [R, H, Lq, dh], k and v [R, H, Lk, dh] with Lk <= "
                         f"{REFINER_LANES.get(q.dtype)} and mask bool [R, Lk] or None, got {tuple(q.shape)}, "
                         f"{tuple(k.shape)}, {tuple(v.shape)}, {None if mask is None else (mask.dtype, tuple(mask.shape))}")
    strides = torch.tensor([*q.stride()[:3], *k.stride()[:3], *v.stride()[:3]], dtype=torch.int64)
    mask = None if mask is None else mask.contiguous()
    out = q.new_empty(R, Lq, H, dh)
    fn, ranges = getattr(refiner_library(), f"small_attention_{DTYPES[q.dtype]}"), thread_ranges(R)
    parallel(lambda i: fn(q.data_ptr(), k.data_ptr(), v.data_ptr(), None if mask is None else ptr(mask), ptr(out),
                          *ranges[i], H, Lq, Lk, dh, ptr(strides), dh ** -0.5), len(ranges))
    return out


def layer_norm(norm: torch.nn.Module, x: torch.Tensor, cpu_kernels: str = "native") -> torch.Tensor:
    """norm(x) [..., C]: by `layer_norm_rows` where `cpu_kernels` is "native" and it takes them (2.2-2.4x torch's
    LayerNorm over 64 channels at 2048-9216 rows), else by the module itself."""
    if cpu_kernels == "native" and takes_layer_norm_rows(norm, x):
        return layer_norm_rows(x, norm)
    return norm(x)


def ptr(t: torch.Tensor) -> int:
    """The address of a C-contiguous tensor's first element (ValueError for any other layout)."""
    if not t.is_contiguous():
        raise ValueError(f"native_kernels: expected a contiguous tensor, got strides {t.stride()} for {tuple(t.shape)}")
    return t.data_ptr()


__all__ = ["CPU_KERNELS", "DTYPES", "applies", "compile_flags", "layer_norm", "layer_norm_relu_", "layer_norm_rows", "library", "nearest_valid", "parallel",
           "polyline_mlp", "polyline_norm_relu_", "ptr", "refiner_flags", "refiner_library", "relative_pose_gather",
           "run", "small_attention", "small_bmm", "takes_polyline_mlp", "takes_layer_norm_rows", "takes_refiner", "takes_small_attention", "takes_small_bmm", "temporal_refiner", "set_cpu_kernels", "takes_layer_norm", "thread_ranges", "unavailable_reason"]
