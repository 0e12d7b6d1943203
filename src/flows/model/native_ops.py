"""The attention and refiner kernels of native_kernels as torch operators (torch.library), with their FLOPs for the flop counter.

As operators they pass through torch's dispatcher, so `torch.utils.flop_counter.FlopCounterMode`
sees them and counts their products as it counts the batched products they replace (2 FLOPs per
multiply-add; bench/ reports FLOPs per scene and the fraction of the matmul rate from that count).
Each allocates its outputs and splits the queries between torch's threads (native_kernels.run).
Inputs must be C-contiguous; no autograd of their own (native_attention.NativeNeighbourMix holds it).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import register_flop_formula

from flows.model import native_kernels as nk
from flows.model import product_kernels as pk


def _head_rows(b: torch.Tensor, op: str) -> tuple[int, int, int]:
    """b [n, H, >= P] with any strides of its first two axes -> (address, token stride, head stride)."""
    if b.stride(-1) != 1:
        raise ValueError(f"{op}: b's last axis must be contiguous, got strides {b.stride()}")
    return b.data_ptr(), b.stride(0), b.stride(1)


@torch.library.custom_op("flows::neighbour_scores", mutates_args=())
def neighbour_scores(a: torch.Tensor, b: torch.Tensor, table: torch.Tensor, pose: torch.Tensor, flat: torch.Tensor,
                     part: int, mask: torch.Tensor | None = None, pose_rows: torch.Tensor | None = None) -> torch.Tensor:
    """a [n, H, dh], b [n, H, >= P] (any strides of its first two axes), table [T, 2, H, dh], pose [n, k, P]
    (with pose_rows [n]: [u, k, P], query c's features row pose_rows[c]), flat [n, k], mask [n, k] bool or None
    -> [n, H, k]: a[c, h] . table[flat[c, j], part, h] + b[c, h, :P] . pose[c, j], -inf where mask is False."""
    n, H, dh = a.shape
    k, P = flat.shape[1], pose.shape[-1]
    out = a.new_empty(n, H, k)
    nk.run("neighbour_scores", a.dtype, nk.thread_ranges(n), nk.ptr(a), *_head_rows(b, "neighbour_scores"),
           nk.ptr(table), nk.ptr(pose), None if pose_rows is None else nk.ptr(pose_rows), nk.ptr(flat),
           None if mask is None else nk.ptr(mask), nk.ptr(out), after=(k, H, dh, P, part))
    return out


@torch.library.custom_op("flows::neighbour_mix", mutates_args=())
def neighbour_mix(w: torch.Tensor, table: torch.Tensor, pose: torch.Tensor, flat: torch.Tensor, part: int,
                  with_sum: bool, pose_rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """w [n, H, k] -> (sum_j w_j table[flat[c, j], part] [n, H, dh], sum_j w_j pose[c, j] [n, H, P], with
    sum_j w_j appended [n, H, P + 1] when with_sum); pose_rows as for neighbour_scores."""
    n, H, k = w.shape
    dh, P = table.shape[-1], pose.shape[-1]
    out = w.new_empty(n, H, dh)
    mix = w.new_empty(n, H, P + int(with_sum))
    nk.run("neighbour_mix", w.dtype, nk.thread_ranges(n), nk.ptr(w), nk.ptr(table), nk.ptr(pose),
           None if pose_rows is None else nk.ptr(pose_rows), nk.ptr(flat), nk.ptr(out), nk.ptr(mix), mix.shape[-1],
           after=(k, H, dh, P, part))
    return out, mix


@torch.library.custom_op("flows::neighbour_attend", mutates_args=())
def neighbour_attend(a: torch.Tensor, b: torch.Tensor, table: torch.Tensor, pose: torch.Tensor, flat: torch.Tensor,
                     mask: torch.Tensor, pose_rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """neighbour_scores (keys), the softmax over the allowed neighbours and neighbour_mix (values) in one pass per
    query (inference without dropout): the inputs of neighbour_scores -> (sum_j w_j v_j [n, H, dh],
    sum_j w_j p_j [n, H, P])."""
    n, H, dh = a.shape
    k, P = flat.shape[1], pose.shape[-1]
    out, mix = a.new_empty(n, H, dh), a.new_empty(n, H, P)
    nk.run("neighbour_attend", a.dtype, nk.thread_ranges(n), nk.ptr(a), *_head_rows(b, "neighbour_attend"),
           nk.ptr(table), nk.ptr(pose), None if pose_rows is None else nk.ptr(pose_rows), nk.ptr(flat), nk.ptr(mask),
           nk.ptr(out), nk.ptr(mix), after=(k, H, dh, P))
    return out, mix


@torch.library.custom_op("flows::neighbour_pose_grad", mutates_args=())
def neighbour_pose_grad(w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor, P: int) -> torch.Tensor:
    """w1, w2 [n, H, k], b1, b2 [n, H, >= P] -> [n, k, P]: sum_h w1[c, h, j] b1[c, h, :P] + w2[c, h, j] b2[c, h, :P]."""
    n, H, k = w1.shape
    out = w1.new_empty(n, k, P)
    nk.run("neighbour_pose_grad", w1.dtype, nk.thread_ranges(n), nk.ptr(w1), nk.ptr(b1), b1.shape[-1], nk.ptr(w2),
           nk.ptr(b2), b2.shape[-1], nk.ptr(out), after=(k, H, P))
    return out


@torch.library.custom_op("flows::neighbour_scatter", mutates_args=())
def neighbour_scatter(w_key: torch.Tensor, a_key: torch.Tensor, w_value: torch.Tensor, a_value: torch.Tensor,
                      flat: torch.Tensor, num_tokens: int) -> torch.Tensor:
    """-> table [num_tokens, 2, H, dh]: table[flat[c, j], 0, h] += w_key[c, h, j] a_key[c, h], and the values
    (part 1) alike, over every query's neighbours."""
    n, H, dh = a_key.shape
    k = flat.shape[1]
    ranges = nk.thread_ranges(n)
    # threads scatter into tables of their own (two queries may share a neighbour), summed after
    tables = a_key.new_zeros(len(ranges), num_tokens, 2, H, dh)

    def scatter(i: int) -> None:
        for w, a, part in ((w_key, a_key, 0), (w_value, a_value, 1)):
            nk.run("neighbour_scatter", a.dtype, ranges[i:i + 1], nk.ptr(w), nk.ptr(a), nk.ptr(flat), nk.ptr(tables[i]),
                   after=(k, H, dh, part))

    nk.parallel(scatter, len(ranges))
    return tables[0] if len(ranges) == 1 else tables.sum(0)


@torch.library.custom_op("flows::temporal_refiner", mutates_args=())
def temporal_refiner(coarse: torch.Tensor, shift: torch.Tensor, w_in: torch.Tensor, b_in: torch.Tensor,
                     w_mid: torch.Tensor, b_mid: torch.Tensor, w_out: torch.Tensor, b_out: torch.Tensor) -> torch.Tensor:
    """The prior's TemporalRefiner by its C kernel (product_kernels.temporal_refiner: its arguments) -> [R, T, 2]."""
    return pk.temporal_refiner(coarse, shift, w_in, b_in, w_mid, b_mid, w_out, b_out)


@register_flop_formula(torch.ops.flows.temporal_refiner)
def _refiner_flops(coarse_shape, shift_shape, w_in_shape, b_in_shape, w_mid_shape, *args, out_shape=None, **kwargs) -> int:
    R, T, _ = coarse_shape
    K, C = w_mid_shape[0], w_mid_shape[2]
    # as the torch path's three convolutions count: conv_in over the path's 2 channels, conv_mid, conv_out's 2 outputs
    return 2 * R * T * C * K * (2 + C + 2)


@torch.library.custom_op("flows::polyline_mlp", mutates_args=())
def polyline_mlp(features: torch.Tensor, valid: torch.Tensor, params: torch.Tensor, in_dims: list[int],
                 eps: list[float], concat: int, hidden: int) -> torch.Tensor:
    """PolylineEncoder's point layers and pools by their C kernel (product_kernels.polyline_mlp: its arguments) -> [S, H]."""
    return pk.polyline_mlp(features, valid, params, in_dims, eps, concat, hidden)


@register_flop_formula(torch.ops.flows.polyline_mlp)
def _polyline_flops(features_shape, valid_shape, params_shape, in_dims, eps, concat, hidden, *args, out_shape=None,
                    **kwargs) -> int:
    S, P, _ = features_shape
    # as the torch path's products count: each layer over every element, the concat layer's pooled half per polyline
    return 2 * S * P * hidden * sum(in_dims) + (2 * S * hidden * hidden if concat >= 0 else 0)


@torch.library.custom_op("flows::small_bmm", mutates_args=())
def small_bmm(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """Batched products a b^T of small matrices by their C kernel (product_kernels.small_bmm: its arguments) -> [n, M, N]."""
    return pk.small_bmm(a, b, bias)


@register_flop_formula(torch.ops.flows.small_bmm)
def _small_bmm_flops(a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
    n, M, K = a_shape
    return 2 * n * M * K * b_shape[1]  # as torch's bmm counts


def bmm_nt(a: torch.Tensor, b: torch.Tensor, bias: torch.Tensor | None = None, cpu_kernels: str = "native") -> torch.Tensor:
    """(bias +) a b^T for a [n, M, K], b [n, N, K], bias [n, M, 1]: by the small-product kernel on CPU without autograd
    where `cpu_kernels` is "native", else torch's bmm / baddbmm (~1 us per item of a few rows)."""
    if cpu_kernels == "native" and pk.takes_small_bmm(a, b, *(() if bias is None else (bias,))):
        return small_bmm(a, b, bias)
    return torch.bmm(a, b.transpose(1, 2)) if bias is None else torch.baddbmm(bias, a, b.transpose(1, 2))


@torch.library.custom_op("flows::small_attention", mutates_args=())
def small_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Dense softmax attention over a few keys by its C kernel (product_kernels.small_attention: its arguments)
    -> [R, Lq, H, dh]."""
    return pk.small_attention(q, k, v, mask)


@register_flop_formula(torch.ops.flows.small_attention)
def _small_attention_flops(q_shape, k_shape, *args, out_shape=None, **kwargs) -> int:
    R, H, Lq, dh = q_shape
    return 4 * R * H * Lq * k_shape[2] * dh  # as torch's scaled_dot_product_attention counts: q k^T and the weights' v


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None,
              cpu_kernels: str = "native") -> torch.Tensor:
    """softmax(q k^T / sqrt(dh) over the keys mask [R, Lk] allows) v for q [R, H, Lq, dh], k, v [R, H, Lk, dh] ->
    [R, Lq, H, dh] (heads after the queries, contiguous): by the small-attention kernel on CPU without autograd where
    `cpu_kernels` is "native" and it takes the shapes, else torch's scaled_dot_product_attention (~2 us per (row,
    head) at a few keys). No dropout (inference)."""
    if cpu_kernels == "native" and pk.takes_small_attention(q, k, v):
        return small_attention(q, k, v, mask)
    attn_mask = None if mask is None else mask[:, None, None, :]
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask).transpose(1, 2)


@register_flop_formula(torch.ops.flows.neighbour_scores)
def _scores_flops(a_shape, b_shape, table_shape, pose_shape, flat_shape, *args, out_shape=None, **kwargs) -> int:
    n, H, dh = a_shape
    return 2 * n * H * flat_shape[1] * (dh + pose_shape[-1])


@register_flop_formula(torch.ops.flows.neighbour_mix)
def _mix_flops(w_shape, table_shape, pose_shape, *args, out_shape=None, **kwargs) -> int:
    n, H, k = w_shape
    return 2 * n * H * k * (table_shape[-1] + pose_shape[-1])


@register_flop_formula(torch.ops.flows.neighbour_attend)
def _attend_flops(a_shape, b_shape, table_shape, pose_shape, flat_shape, *args, out_shape=None, **kwargs) -> int:
    n, H, dh = a_shape
    return 2 * 2 * n * H * flat_shape[1] * (dh + pose_shape[-1])  # the scores' products and the weighted sums'


@register_flop_formula(torch.ops.flows.neighbour_pose_grad)
def _pose_grad_flops(w1_shape, b1_shape, w2_shape, b2_shape, P, *args, out_shape=None, **kwargs) -> int:
    n, H, k = w1_shape
    return 4 * n * H * k * P


@register_flop_formula(torch.ops.flows.neighbour_scatter)
def _scatter_flops(w_key_shape, a_key_shape, *args, out_shape=None, **kwargs) -> int:
    n, H, k = w_key_shape
    return 2 * 2 * n * H * k * a_key_shape[-1]


__all__ = ["neighbour_attend", "neighbour_mix", "neighbour_pose_grad", "neighbour_scatter", "neighbour_scores",
           "attention", "bmm_nt", "polyline_mlp", "small_attention", "small_bmm", "temporal_refiner"]
