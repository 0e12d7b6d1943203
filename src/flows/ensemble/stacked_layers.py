"""Leaf layers holding the weights of G models of one architecture, applied to G blocks of a member-folded batch.

Input and output keep the plain layer's shapes with a leading axis G times longer (block g for
member g, see flows.ensemble.weight_groups); parameter names stay those of the plain layer, with a
leading member axis. `STACKED_LAYERS` maps each plain leaf type to its stacked form: the model code
knows nothing of G; `flows.ensemble.stacked.StackedMembers` swaps its leaves from outside.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flows.ensemble.weight_groups import grouped_linear, grouped_product
from flows.model.displacement_field import KeyValueProjection
from flows.model.film import ModeFiLM
from flows.model.linear import Linear
from flows.model.local_attention import PoseProjection
from flows.model.polyline_encoder import PooledConcatLinear


def _stacked(tensors: list[torch.Tensor]) -> nn.Parameter:
    return nn.Parameter(torch.stack([t.detach() for t in tensors]), requires_grad=False)


class StackedLinear(nn.Module):
    """G nn.Linear layers: one batched matrix product over the G blocks."""

    def __init__(self, layers: list[nn.Linear]) -> None:
        super().__init__()
        self.weight = _stacked([m.weight for m in layers])  # [G, out, in]
        self.bias = None if layers[0].bias is None else _stacked([m.bias for m in layers])  # [G, out]
        # The product reads W^T: a contiguous copy runs ~15 % faster than the transposed view.
        self.register_buffer("weight_t", self.weight.detach().transpose(1, 2).contiguous(), persistent=False)  # [G, in, out]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [G * R, ..., in] -> [G * R, ..., out]."""
        return grouped_product(x, self.weight_t, self.bias)


class StackedPooledConcatLinear(StackedLinear):
    """G PooledConcatLinear layers: Linear(cat[x, pooled]) per block without the concat."""

    def forward_pooled(self, x: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
        """x [G * R, ..., P, H], pooled [G * R, ..., H] -> [G * R, ..., P, out]."""
        elements, shift = self.pooled_parts(x, pooled)
        return elements + shift[..., None, :]

    def pooled_parts(self, x: torch.Tensor, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """W_x x [G * R, ..., P, out] and W_p pooled + b [G * R, ..., out], as PooledConcatLinear.pooled_parts."""
        hidden = x.shape[-1]
        w = self.weight  # [G, out, 2H]
        return grouped_linear(x, w[..., :hidden]), grouped_linear(pooled, w[..., hidden:], self.bias)


class StackedPoseProjection(StackedLinear):
    """G PoseProjection layers: the factored attention's W_k^T q and W_v mix per block."""

    def query_pose(self, q: torch.Tensor) -> torch.Tensor:
        """q [G * n', H, dh] -> [G * n', H, P]."""
        G = self.weight.shape[0]
        n, H, dh = q.shape
        w_key = self.weight[:, : H * dh].reshape(G, H, dh, -1)
        return torch.einsum("gnhd,ghdp->gnhp", q.reshape(G, -1, H, dh), w_key).reshape(n, H, -1)

    def pose_value(self, mix: torch.Tensor, weight_sum: torch.Tensor | None = None) -> torch.Tensor:
        """mix [G * n', H, P], weight_sum [G * n', H, 1] or None -> [G * n', H, dh]."""
        G = self.weight.shape[0]
        n, H, P = mix.shape
        D = self.weight.shape[1] // 2
        w_value = self.weight[:, D:].reshape(G, H, D // H, P)
        b_value = self.bias[:, D:].reshape(G, 1, H, D // H)
        value = torch.einsum("gnhp,ghdp->gnhd", mix.reshape(G, -1, H, P), w_value)
        value = value + (b_value if weight_sum is None else weight_sum.reshape(G, -1, H, 1) * b_value)
        return value.reshape(n, H, -1)

    def add_pose_value_(self, out: torch.Tensor, mix: torch.Tensor) -> torch.Tensor:
        """out + pose_value(mix) written into out [G * n', H, dh], as PoseProjection.add_pose_value_."""
        return out.add_(self.pose_value(mix))


class StackedKeyValueProjection(StackedPoseProjection):
    """G KeyValueProjection layers: StackedPoseProjection's products and the key bias term q . b_k per block."""

    def key_bias(self, q: torch.Tensor) -> torch.Tensor:
        """q [G * n', h, dh] -> [G * n', h, 1]."""
        G = self.weight.shape[0]
        n, h, dh = q.shape
        qg = q.reshape(G, -1, h, dh)
        return (qg * self.bias[:, : h * dh].reshape(G, 1, h, dh)).sum(-1, keepdim=True).reshape(n, h, 1)


class StackedModeFiLM(StackedLinear):
    """G ModeFiLM layers: block g of h modulated by member g's (gamma_k, beta_k)."""

    def modulate(self, h: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """h [G * B', N, H], stacked mode queries [G, K, H] -> z [G * B', N, K, H]."""
        G, K = queries.shape[:2]
        B, N, H = h.shape
        gamma, beta = self(queries).reshape(G, K, 2 * H).chunk(2, dim=-1)  # [G, K, H] each
        hg = h.reshape(G, -1, N, 1, H)  # [G, B', N, 1, H]
        return ((1.0 + gamma)[:, None, None] * hg + beta[:, None, None]).reshape(B, N, K, H)


class StackedLayerNorm(nn.Module):
    """G nn.LayerNorm layers: shared normalisation, then each block's own affine."""

    def __init__(self, layers: list[nn.LayerNorm]) -> None:
        super().__init__()
        self.normalized_shape = tuple(layers[0].normalized_shape)
        self.eps = layers[0].eps
        affine = layers[0].weight is not None
        self.weight = _stacked([m.weight for m in layers]) if affine else None  # [G, D]
        self.bias = _stacked([m.bias for m in layers]) if affine and layers[0].bias is not None else None
        if affine:
            self.register_buffer("unit_weight", torch.ones(self.normalized_shape), persistent=False)
            self.register_buffer("zero_bias", torch.zeros(self.normalized_shape), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [G * R, ..., D] -> same shape."""
        if self.weight is None:
            return F.layer_norm(x, self.normalized_shape, None, None, self.eps)
        # The fused kernel with a unit affine, then each block's affine in place: on CPU the
        # kernel without affine runs ~2x slower, and per-block calls joined by torch.cat pay
        # for the copy (up to 4x the single call).
        y = F.layer_norm(x, self.normalized_shape, self.unit_weight, self.zero_bias, self.eps)
        G = self.weight.shape[0]
        yg = y.view(G, -1, *self.normalized_shape)
        yg.mul_(self.weight.reshape(G, 1, *self.normalized_shape))
        if self.bias is not None:
            yg.add_(self.bias.reshape(G, 1, *self.normalized_shape))
        return y


class StackedEmbedding(nn.Module):
    """G nn.Embedding tables as one table of G * V rows, looked up with each block's offset."""

    def __init__(self, layers: list[nn.Embedding]) -> None:
        super().__init__()
        if layers[0].padding_idx is not None or layers[0].max_norm is not None:
            raise ValueError("StackedEmbedding: embeddings with padding_idx or max_norm are not stacked")
        self.weight = _stacked([m.weight for m in layers])  # [G, V, D]

    def forward(self, index: torch.Tensor) -> torch.Tensor:
        """index [G * R, ...] -> [G * R, ..., D]."""
        G, V, D = self.weight.shape
        offset = torch.arange(G, device=index.device, dtype=index.dtype).reshape(G, 1) * V
        flat = (index.reshape(G, -1) + offset).reshape(-1)
        return F.embedding(flat, self.weight.reshape(G * V, D)).reshape(*index.shape, D)


class StackedConv1d(nn.Module):
    """G nn.Conv1d layers, one call per block (a grouped convolution would need two layout copies)."""

    def __init__(self, layers: list[nn.Conv1d]) -> None:
        super().__init__()
        first = layers[0]
        if first.groups != 1 or first.padding_mode != "zeros":
            raise ValueError("StackedConv1d: only groups=1, zero-padded convolutions are stacked")
        self.stride, self.padding, self.dilation = first.stride, first.padding, first.dilation
        self.weight = _stacked([m.weight for m in layers])  # [G, out, in, k]
        self.bias = None if first.bias is None else _stacked([m.bias for m in layers])  # [G, out]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [G * R, in, T] -> [G * R, out, T']."""
        G = self.weight.shape[0]
        blocks = x.chunk(G, dim=0)
        return torch.cat([
            F.conv1d(xb, self.weight[g], None if self.bias is None else self.bias[g], self.stride, self.padding, self.dilation)
            for g, xb in enumerate(blocks)
        ], dim=0)


class PerMember(nn.Module):
    """G copies of a submodule, each run on its own block (for parts whose activations are large
    next to their op count, where one pass over the folded batch gains nothing)."""

    def __init__(self, modules: list[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(modules)

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        """Every tensor argument [G * R, ...] -> [G * R, ...] (block g through member g)."""
        G = len(self.members)
        blocks = [a.chunk(G, dim=0) for a in args]
        return torch.cat([m(*(b[g] for b in blocks)) for g, m in enumerate(self.members)], dim=0)


STACKED_LAYERS: dict[type, type] = {
    nn.Linear: StackedLinear,
    Linear: StackedLinear,
    PooledConcatLinear: StackedPooledConcatLinear,
    PoseProjection: StackedPoseProjection,
    KeyValueProjection: StackedKeyValueProjection,
    ModeFiLM: StackedModeFiLM,
    nn.LayerNorm: StackedLayerNorm,
    nn.Embedding: StackedEmbedding,
    nn.Conv1d: StackedConv1d,
}
