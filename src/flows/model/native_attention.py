"""The factored attention core (local_attention.neighbour_mix) on the C kernels of native_kernels.

Same function as the torch version, without gathered blocks: the kernels read each neighbour's
key and value rows in place. The softmax weights are kept for the backward (as the torch
version keeps them); the dropout of the weights runs in torch between the two forward kernels,
so it draws from torch's generator as everything else does.
"""

from __future__ import annotations

import torch

from flows.model import native_kernels as nk
from flows.model.dropout import dropout

KEYS, VALUES = 0, 1  # parts of a token's kv row [2, H, dh]


def _check_index(flat: torch.Tensor, num_tokens: int) -> None:
    # the kernels index the table with these rows unchecked: one bad index would read outside it
    if flat.numel() and (int(flat.min()) < 0 or int(flat.max()) >= num_tokens):
        raise ValueError(f"neighbour_mix: neighbour rows must lie in [0, {num_tokens}), got "
                         f"[{int(flat.min())}, {int(flat.max())}]")


def _weights(q, q_pose, kv, pose, flat, mask, ranges) -> torch.Tensor:
    """softmax_j(q . k_j + q_pose . p_j) over the allowed neighbours (mask [n, k]): [n, H, k]."""
    n, H, dh = q.shape
    k, P = flat.shape[1], pose.shape[-1]
    scores = q.new_empty(n, H, k)
    nk.run("neighbour_scores", q.dtype, ranges, nk.ptr(q), nk.ptr(q_pose), P, nk.ptr(kv), nk.ptr(pose), nk.ptr(flat),
           nk.ptr(scores), after=(k, H, dh, P, KEYS))
    # torch's softmax: vectorised exp (a C loop of expf ran it at a third of the speed)
    return torch.softmax(scores.masked_fill_(~mask[:, None, :], float("-inf")), dim=-1)


def _mixed(w, kv, pose, flat, with_sum: bool, ranges, part: int = VALUES) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum_j w_j table_j [n, H, dh], sum_j w_j p_j [n, H, P], with sum_j w_j appended when with_sum)."""
    n, H, k = w.shape
    dh, P = kv.shape[-1], pose.shape[-1]
    out = w.new_empty(n, H, dh)
    mix = w.new_empty(n, H, P + int(with_sum))
    nk.run("neighbour_mix", w.dtype, ranges, nk.ptr(w), nk.ptr(kv), nk.ptr(pose), nk.ptr(flat), nk.ptr(out),
           nk.ptr(mix), mix.shape[-1], after=(k, H, dh, P, part))
    return out, mix


def _prepare(q, q_pose, kv, pose, flat, mask):
    n, H, dh = q.shape
    tensors = [t.contiguous() for t in (q, q_pose, kv.reshape(-1, 2, H, dh), pose)]
    flat = flat.contiguous()
    _check_index(flat, tensors[2].shape[0])
    return (*tensors, flat, mask)


def mix_forward(q, q_pose, kv, pose, flat, mask, dropout_p: float, train: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """neighbour_mix's values without autograd (see local_attention.neighbour_mix for the shapes)."""
    q, q_pose, kv, pose, flat, mask = _prepare(q, q_pose, kv, pose, flat, mask)
    ranges = nk.thread_ranges(q.shape[0])
    dropped = dropout(_weights(q, q_pose, kv, pose, flat, mask, ranges), dropout_p, train)
    return _mixed(dropped.contiguous(), kv, pose, flat, train, ranges)


class NativeNeighbourMix(torch.autograd.Function):
    """neighbour_mix with autograd: forward and backward on the C kernels, saving the [n, H, k] weights only."""

    @staticmethod
    def forward(ctx, q, q_pose, kv, pose, flat, mask, dropout_p: float):  # noqa: D102 (autograd.Function API)
        shape = kv.shape
        q, q_pose, kv, pose, flat, mask = _prepare(q, q_pose, kv, pose, flat, mask)
        ranges = nk.thread_ranges(q.shape[0])
        weights = _weights(q, q_pose, kv, pose, flat, mask, ranges)
        train = dropout_p > 0.0
        dropped = dropout(weights, dropout_p, train).contiguous() if train else weights
        out, mix = _mixed(dropped, kv, pose, flat, train, ranges)
        ctx.save_for_backward(q, q_pose, kv, pose, flat, weights, dropped)
        ctx.dropout, ctx.kv_shape = train, shape
        ctx.mark_non_differentiable(flat, mask)
        return out, mix

    @staticmethod
    def backward(ctx, grad_out, grad_mix):  # noqa: D102 (autograd.Function API)
        q, q_pose, kv, pose, flat, w, wd = ctx.saved_tensors
        n, H, dh = q.shape
        k, P = flat.shape[1], pose.shape[-1]
        ranges = nk.thread_ranges(n)
        g_out, g_mix = grad_out.contiguous(), grad_mix.contiguous()
        # d(dropped weights) from out = sum_j w'_j v_j and mix = sum_j w'_j p_j (and sum_j w'_j)
        g_wd = w.new_empty(n, H, k)
        nk.run("neighbour_scores", w.dtype, ranges, nk.ptr(g_out), nk.ptr(g_mix), g_mix.shape[-1], nk.ptr(kv),
               nk.ptr(pose), nk.ptr(flat), nk.ptr(g_wd), after=(k, H, dh, P, VALUES))
        if ctx.dropout:
            g_wd = g_wd + g_mix[..., P:]
            # the dropout mask as a factor per weight (0 where dropped; w = 0 gives no gradient anyway)
            g_w = g_wd * torch.where(w > 0, wd / torch.where(w > 0, w, 1.0), 0.0)
        else:
            g_w = g_wd
        g_s = (w * (g_w - (w * g_w).sum(dim=-1, keepdim=True))).contiguous()  # softmax backward [n, H, k]
        grad_q, grad_q_pose = _mixed(g_s, kv, pose, flat, False, ranges, part=KEYS)
        grad_pose = pose.new_empty(n, k, P)
        nk.run("neighbour_pose_grad", w.dtype, ranges, nk.ptr(g_s), nk.ptr(q_pose), P, nk.ptr(wd), nk.ptr(g_mix),
               g_mix.shape[-1], nk.ptr(grad_pose), after=(k, H, P))
        grad_kv = _scatter(g_s, q, wd, g_out, flat, kv.shape[0], ranges)
        return grad_q, grad_q_pose, grad_kv.reshape(ctx.kv_shape), grad_pose, None, None, None


def _scatter(g_s, q, wd, g_out, flat, num_tokens: int, ranges) -> torch.Tensor:
    """d table [num_tokens, 2, H, dh]: d key_j += g_s_j q, d value_j += w'_j d out, over every query's neighbours."""
    n, H, dh = q.shape
    k = flat.shape[1]
    # threads scatter into tables of their own (two queries may share a neighbour), summed after
    tables = q.new_zeros(len(ranges), num_tokens, 2, H, dh)

    def scatter(i: int) -> None:
        for w, a, part in ((g_s, q, KEYS), (wd, g_out, VALUES)):
            nk.run("neighbour_scatter", q.dtype, ranges[i:i + 1], nk.ptr(w), nk.ptr(a), nk.ptr(flat), nk.ptr(tables[i]),
                   after=(k, H, dh, part))

    nk.parallel(scatter, len(ranges))
    return tables[0] if len(ranges) == 1 else tables.sum(0)


__all__ = ["NativeNeighbourMix", "mix_forward"]
