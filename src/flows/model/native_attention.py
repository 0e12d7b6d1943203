"""The factored attention core (local_attention.neighbour_mix) on the C kernels of native_kernels (as native_ops).

Same function as the torch version, without gathered blocks: the kernels read each neighbour's
key and value rows in place. The softmax weights are kept for the backward (as the torch
version keeps them); the dropout of the weights runs in torch between the two forward kernels,
so it draws from torch's generator as everything else does.
"""

from __future__ import annotations

import torch

from flows.model import native_ops as ops
from flows.model.dropout import dropout
from flows.model.softmax import softmax_lastdim

KEYS, VALUES = 0, 1  # parts of a token's kv row [2, H, dh]


def _check_rows(rows: torch.Tensor, num_rows: int, what: str) -> None:
    # the kernels index with these rows unchecked: one bad index would read outside the tensor
    if rows.numel() == 0:
        return
    low, high = (int(v) for v in torch.aminmax(rows))
    if low < 0 or high >= num_rows:
        raise ValueError(f"neighbour_mix: {what} must lie in [0, {num_rows}), got [{low}, {high}]")


def _weights(q, q_pose, kv, pose, flat, mask, pose_rows=None) -> torch.Tensor:
    """softmax_j(q . k_j + q_pose . p_j) over the allowed neighbours (mask [n, k]): [n, H, k]."""
    scores = ops.neighbour_scores(q, q_pose, kv, pose, flat, KEYS, mask, pose_rows)  # -inf where not allowed
    # torch's softmax: vectorised exp (a C loop of expf ran it at a third of the speed); contiguous for the kernels
    return softmax_lastdim(scores).contiguous()


def _prepare(q, q_pose, kv, pose, flat, mask, pose_rows=None, strided_q_pose: bool = False):
    n, H, dh = q.shape
    # q_pose of torch.einsum is a [H, n, P] product seen as [n, H, P]: the scores kernel reads it so (strided_q_pose)
    q_pose = q_pose if strided_q_pose and q_pose.stride(-1) == 1 else q_pose.contiguous()
    q, kv, pose = q.contiguous(), kv.reshape(-1, 2, H, dh).contiguous(), pose.contiguous()
    flat, mask = flat.contiguous(), mask.contiguous()
    _check_rows(flat, kv.shape[0], "neighbour rows")
    if pose_rows is not None:
        pose_rows = pose_rows.contiguous()
        _check_rows(pose_rows, pose.shape[0], "pose rows")
    return q, q_pose, kv, pose, flat, mask, pose_rows


def mix_forward(q, q_pose, kv, pose, flat, mask, dropout_p: float, train: bool,
                pose_rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """neighbour_mix's values without autograd (see local_attention.neighbour_mix for the shapes)."""
    q, q_pose, kv, pose, flat, mask, pose_rows = _prepare(q, q_pose, kv, pose, flat, mask, pose_rows, True)
    if not train:  # no dropout between: scores, softmax and weighted sums in one pass per query
        return ops.neighbour_attend(q, q_pose, kv, pose, flat, mask, pose_rows)
    dropped = dropout(_weights(q, q_pose, kv, pose, flat, mask, pose_rows), dropout_p, train)
    return ops.neighbour_mix(dropped.contiguous(), kv, pose, flat, VALUES, train, pose_rows)


class NativeNeighbourMix(torch.autograd.Function):
    """neighbour_mix with autograd: forward and backward on the C kernels, saving the [n, H, k] weights only."""

    @staticmethod
    def forward(ctx, q, q_pose, kv, pose, flat, mask, dropout_p: float):  # noqa: D102 (autograd.Function API)
        shape = kv.shape
        q, q_pose, kv, pose, flat, mask, _ = _prepare(q, q_pose, kv, pose, flat, mask)
        weights = _weights(q, q_pose, kv, pose, flat, mask)
        train = dropout_p > 0.0
        dropped = dropout(weights, dropout_p, train).contiguous() if train else weights
        out, mix = ops.neighbour_mix(dropped, kv, pose, flat, VALUES, train)
        ctx.save_for_backward(q, q_pose, kv, pose, flat, weights, dropped)
        ctx.dropout, ctx.kv_shape = train, shape
        ctx.mark_non_differentiable(flat, mask)
        return out, mix

    @staticmethod
    def backward(ctx, grad_out, grad_mix):  # noqa: D102 (autograd.Function API)
        q, q_pose, kv, pose, flat, w, wd = ctx.saved_tensors
        P = pose.shape[-1]
        g_out, g_mix = grad_out.contiguous(), grad_mix.contiguous()
        # d(dropped weights) from out = sum_j w'_j v_j and mix = sum_j w'_j p_j (and sum_j w'_j)
        g_wd = ops.neighbour_scores(g_out, g_mix, kv, pose, flat, VALUES)
        if ctx.dropout:
            g_wd = g_wd + g_mix[..., P:]
            # the dropout mask as a factor per weight (0 where dropped; w = 0 gives no gradient anyway)
            g_w = g_wd * torch.where(w > 0, wd / torch.where(w > 0, w, 1.0), 0.0)
        else:
            g_w = g_wd
        g_s = (w * (g_w - (w * g_w).sum(dim=-1, keepdim=True))).contiguous()  # softmax backward [n, H, k]
        grad_q, grad_q_pose = ops.neighbour_mix(g_s, kv, pose, flat, KEYS, False)
        grad_pose = ops.neighbour_pose_grad(g_s, q_pose, wd, g_mix, P)
        # d key_j += g_s_j q, d value_j += w'_j d out, over every query's neighbours
        grad_kv = ops.neighbour_scatter(g_s, q, wd, g_out, flat, kv.shape[0])
        return grad_q, grad_q_pose, grad_kv.reshape(ctx.kv_shape), grad_pose, None, None, None


__all__ = ["NativeNeighbourMix", "mix_forward"]
