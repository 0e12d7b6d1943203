"""The model's C kernels for CPU (csrc/), built on first use; `model.cpu_kernels` says whether layers use them.

On CPU the local attention's core spent most of its time outside arithmetic: gathering
[2, c * H, k, dh] blocks of neighbour keys and values by index_select, then 1-row batched products
over them (docs/decisions.md, "C kernels for the neighbour attention"). The kernels in
csrc/neighbour_kernels* read each neighbour's key and value rows where they lie, in one pass per
product; csrc/layer_norm* is the polyline encoders' inference LayerNorm + ReLU in place (torch's
LayerNorm over 64 channels ran at a tenth of an elementwise op's speed); csrc/nearest_valid* is the
scene geometry's k-nearest-neighbour search without the [B, Lq, Lk] distance tensors; csrc/relative_pose* its
relative poses of gathered tokens in one pass (torch's cos, sin and sqrt kept). float32 and float64. The kernels whose
work is products are a second library, with other flags: flows.model.product_kernels.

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
SOURCES = ("neighbour_kernels.c", "neighbour_kernels_body.h", "exp_le0.h", "layer_norm.c", "layer_norm_body.h",
           "nearest_valid.c", "nearest_valid_body.h", "relative_pose.c", "relative_pose_body.h")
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

_lock = threading.Lock()
_state: dict = {"tried": False, "lib": None, "reason": None, "pool": None, "pool_pid": None, "pool_size": 0}


def compile_flags() -> list[str]:
    """Flags of the build: -O3 with OpenMP's simd pragmas; AVX2 + FMA where torch itself runs its AVX2 kernels."""
    flags = ["-O3", "-std=c11", "-fopenmp-simd", "-fno-math-errno", "-fPIC", "-shared", "-Wall"]
    # only where the CPU has them (torch's own dispatch reports what it uses); not -march=native, so a
    # cache shared by several machines never holds code one of them cannot run
    if platform.machine().lower() in ("x86_64", "amd64") and torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512"):
        flags += ["-mavx2", "-mfma"]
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
        after: tuple[int, ...] = (), lib: ctypes.CDLL | None = None) -> list:
    """Call kernel `name` of `lib` (default: `library()`) once per query range [c0, c1): fn(*before, c0, c1, *after),
    the ranges on threads -> their return values (None for the kernels without a status)."""
    fn: Callable = getattr(lib if lib is not None else library(), f"{name}_{DTYPES[dtype]}")
    return parallel(lambda i: fn(*before, *ranges[i], *after), len(ranges))


def set_cpu_kernels(model: torch.nn.Module, cpu_kernels: str) -> int:
    """Set `cpu_kernels` on every module of `model` that has the attribute (CPU_KERNELS) -> how many it set."""
    if cpu_kernels not in CPU_KERNELS:
        raise ValueError(f"model.cpu_kernels: expected one of {CPU_KERNELS}, got {cpu_kernels!r}")
    modules = [m for m in model.modules() if hasattr(type(m), "cpu_kernels")]
    for m in modules:
        m.cpu_kernels = cpu_kernels
    return len(modules)


def is_plain_layer_norm(norm: torch.nn.Module, channels: int) -> bool:
    """Whether `norm` is a plain affine nn.LayerNorm over `channels` (not a stacked ensemble's, nor a subclass)."""
    return (type(norm) is torch.nn.LayerNorm and norm.weight is not None and norm.bias is not None
            and tuple(norm.weight.shape) == (channels,) and tuple(norm.bias.shape) == (channels,))


def takes_layer_norm(norm: torch.nn.Module, x: torch.Tensor) -> bool:
    """Whether `layer_norm_relu_` / `polyline_norm_relu_` can run `norm` on x: a plain affine nn.LayerNorm over x's
    last axis, with x contiguous and of its dtype (not under autocast), and the kernels built."""
    return is_plain_layer_norm(norm, x.shape[-1]) and x.is_contiguous() and applies(x, norm.weight, norm.bias)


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


def ptr(t: torch.Tensor) -> int:
    """The address of a C-contiguous tensor's first element (ValueError for any other layout)."""
    if not t.is_contiguous():
        raise ValueError(f"native_kernels: expected a contiguous tensor, got strides {t.stride()} for {tuple(t.shape)}")
    return t.data_ptr()


__all__ = ["CPU_KERNELS", "DTYPES", "applies", "compile_flags", "is_plain_layer_norm", "layer_norm_relu_", "library",
           "nearest_valid", "parallel", "polyline_norm_relu_", "ptr", "relative_pose_gather", "run", "set_cpu_kernels",
           "takes_layer_norm", "thread_ranges", "unavailable_reason"]
