"""PointNet-style polyline encoder: per-element MLP, max-pool over the valid elements only."""

from __future__ import annotations

import torch
from torch import nn

from flows.model import native_kernels, native_ops, product_kernels
from flows.model.linear import Linear, linear, linear_relu


def _masked_pool(x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """x with padding at the dtype's minimum [..., P, C], its max over P [..., C], and valid.any [..., 1]."""
    filled = x.masked_fill(~valid[..., None], torch.finfo(x.dtype).min)
    return filled, filled.amax(dim=-2), valid.any(dim=-1, keepdim=True)


class _MaskedMax(torch.autograd.Function):
    """masked_max with a backward of three passes over x (amax's spent ~5 there, with a slow bool sum)."""

    @staticmethod
    def forward(ctx, x, valid):  # noqa: D102 (autograd.Function API)
        filled, pooled, any_valid = _masked_pool(x, valid)
        ctx.save_for_backward(filled, pooled, any_valid)
        return torch.where(any_valid, pooled, 0.0)

    @staticmethod
    def backward(ctx, grad):  # noqa: D102 (autograd.Function API)
        filled, pooled, any_valid = ctx.saved_tensors
        # amax's gradient: split evenly over the elements equal to the max (padding never is,
        # unless a polyline has no valid element, whose output and gradient are 0)
        at_max = torch.eq(filled, pooled[..., None, :], out=torch.empty_like(filled))  # [..., P, C]
        share = torch.where(any_valid, grad, 0.0) / at_max.sum(dim=-2)  # [..., C]
        return at_max.mul_(share[..., None, :]), None


def masked_max(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Max over dim -2 of x [..., P, C] using only elements with valid [..., P]; 0 where none is valid."""
    if torch.compiler.is_compiling():
        _, pooled, any_valid = _masked_pool(x, valid)  # plain ops: the compiler differentiates them itself
        return torch.where(any_valid, pooled, 0.0)
    return _MaskedMax.apply(x, valid)


class PooledConcatLinear(Linear):
    """nn.Linear over cat[x, pooled] (in_dim = 2 H) that never builds the concat.

    Linear(cat[x, pooled]) = W_x x + (W_p pooled + b): the pooled half is projected once per
    polyline instead of once per element, and the [B, S, P, 2H] concat is never built.
    """

    def forward_pooled(self, x: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
        """x [..., P, H], pooled [..., H] -> [..., P, out]."""
        elements, shift = self.pooled_parts(x, pooled)
        return elements + shift[..., None, :]

    def pooled_parts(self, x: torch.Tensor, pooled: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The two terms of forward_pooled, W_x x [..., P, out] and W_p pooled + b [..., out], not yet summed."""
        hidden = x.shape[-1]
        w = self.weight
        return linear(x, w[:, :hidden], None, self.cpu_gemm), linear(pooled, w[:, hidden:], self.bias, self.cpu_gemm)


def _point_layer(in_dim: int, out_dim: int, linear: type[Linear] = Linear) -> nn.Module:
    # LayerNorm (not BatchNorm as in MTR): per-element statistics keep padding from
    # influencing valid polylines.
    return nn.Sequential(linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.ReLU())


class PolylineEncoder(nn.Module):
    """Encode polylines [B, S, P, F] with element mask [B, S, P] into tokens [B, S, out_dim].

    The first half of the point layers sees each element alone; their max-pooled feature is
    then appended to every element for the remaining layers (PointNet segmentation style), and a
    final max-pool over valid elements plus an MLP gives the token.
    """

    cpu_kernels: str = "native"  # native_kernels.CPU_KERNELS: inference's point layers and pools by C kernels or torch

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, num_layers: int = 3) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"PolylineEncoder: num_layers must be >= 1, got {num_layers}")
        num_pre = max(1, num_layers // 2)
        num_post = num_layers - num_pre
        pre = [_point_layer(in_dim, hidden_dim)] + [_point_layer(hidden_dim, hidden_dim) for _ in range(num_pre - 1)]
        self.pre = nn.Sequential(*pre)
        post = [_point_layer(2 * hidden_dim, hidden_dim, PooledConcatLinear) if i == 0 else _point_layer(hidden_dim, hidden_dim)
                for i in range(num_post)]
        self.post = nn.Sequential(*post)
        self.out = nn.Sequential(Linear(hidden_dim, out_dim), nn.ReLU(), Linear(out_dim, out_dim))
        self.in_dim, self.hidden_dim = in_dim, hidden_dim

    def forward(self, features: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """features [B, S, P, F], valid [B, S, P] -> tokens [B, S, out_dim] (zeros where no element is valid)."""
        if features.shape[-1] != self.in_dim:
            raise ValueError(f"PolylineEncoder: expected feature dim {self.in_dim}, got shape {tuple(features.shape)}")
        if valid.shape != features.shape[:-1]:
            raise ValueError(
                f"PolylineEncoder: valid mask shape {tuple(valid.shape)} does not match features {tuple(features.shape)}"
            )
        x = features.to(self.pre[0][0].weight.dtype)
        if not torch.is_grad_enabled() and not torch.compiler.is_compiling() and self._fused_applies(x, valid):
            return self._infer_fused(x, valid)
        # Garbage in invalid elements must not reach anything: zero them before the MLP.
        x = x.masked_fill(~valid[..., None], 0.0)
        if not torch.is_grad_enabled() and not torch.compiler.is_compiling():
            return self._infer(x, valid)
        x = self.pre(x)  # [B, S, P, H]
        if len(self.post) > 0:
            pooled = masked_max(x, valid)  # [B, S, H]
            first = self.post[0]
            x = first[0].forward_pooled(x, pooled)  # Linear(cat[x, pooled]) [B, S, P, H]
            x = self.post[1:](first[1:](x))
        token = self.out(masked_max(x, valid))  # [B, S, out_dim]
        return token * valid.any(dim=-1, keepdim=True).to(token.dtype)

    def _fused_applies(self, x: torch.Tensor, valid: torch.Tensor) -> bool:
        """Whether the point layers and pools can run as one C kernel (product_kernels.polyline_mlp) on x: plain Linear
        + affine LayerNorm + ReLU layers (not a stacked ensemble's), the kernel built and taking their width."""
        if self.cpu_kernels != "native" or valid.device.type != "cpu":
            return False
        H = self.hidden_dim
        for layer in (*self.pre, *self.post):
            product, norm, act = layer
            if not (isinstance(product, Linear) and product.bias is not None
                    and native_kernels.is_plain_layer_norm(norm, H) and type(act) is nn.ReLU
                    and product.weight.dtype == x.dtype):
                return False
        return product_kernels.takes_polyline_mlp(H, x)

    def _infer_fused(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """forward's values by one C kernel per call (no autograd): each polyline's elements stay in L1 through every
        point layer and pool, none of the [B, S, P, H] tensors of `_infer` is written (docs/decisions.md)."""
        H = self.hidden_dim
        S, P, F = x.shape[-3:]
        concat = len(self.pre) if len(self.post) > 0 else -1  # the PooledConcatLinear's layer
        parts, in_dims, eps = [], [], []
        for i, (product, norm, _) in enumerate((*self.pre, *self.post)):
            w = product.weight.detach()  # [H, in] (the concat layer: [H, 2 H], its element half first)
            parts += [w[:, :H].t().reshape(-1) if i == concat else w.t().reshape(-1), product.bias.detach(),
                      norm.weight.detach(), norm.bias.detach()]
            if i == concat:
                parts.append(w[:, H:].t().reshape(-1))
            in_dims.append(H if i == concat else w.shape[1])
            eps.append(float(norm.eps))
        pooled = native_ops.polyline_mlp(x.reshape(-1, P, F), valid.reshape(-1, P), torch.cat(parts), in_dims, eps,
                                         concat, H).reshape(*x.shape[:-2], H)  # [B, S, H]
        first, _, last = self.out  # Linear, ReLU, Linear
        token = last(linear_relu(first, pooled))  # [B, S, out_dim]
        return token.mul_(valid.any(dim=-1, keepdim=True).to(token.dtype))

    def _infer(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """forward's values without autograd, in place where nothing reads the overwritten tensor again."""
        native = self.cpu_kernels == "native"

        def norm_relu(norm: nn.Module, x: torch.Tensor, shift: torch.Tensor | None = None,
                      pool: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
            """relu(norm(x + shift[..., None, :])) [B, S, P, H], in x where it can, and with pool its max over the
            valid elements [B, S, H] (masked_max: every point layer ends in a ReLU, so with x >= 0 the padding at 0
            leaves the max over the valid elements, 0 where none is)."""
            if native and native_kernels.takes_layer_norm(norm, x):
                # the C kernel: the sum, the norm (torch's LayerNorm over 64 channels ran at ~1/10 of an
                # elementwise op) and the pool in one pass over each polyline, its rows still in cache
                return x, native_kernels.polyline_norm_relu_(x, norm, shift, valid if pool else None)
            if shift is not None:
                x = x.add_(shift[..., None, :])
            x = torch.relu_(norm(x))
            # mul_ by a 0/1 mask [B, S, P, 1] vectorises, a broadcast masked_fill does not (~10x slower on CPU)
            return x, x.mul_(valid[..., None].to(x.dtype)).amax(dim=-2) if pool else None

        def point_layers(layers: nn.Sequential, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
            pooled = None
            for i, (product, norm, _) in enumerate(layers):  # Linear, LayerNorm, ReLU (_point_layer)
                x, pooled = norm_relu(norm, product(x), pool=i == len(layers) - 1)
            return x, pooled

        x, pooled = point_layers(self.pre, x)  # [B, S, P, H], [B, S, H]
        if len(self.post) > 0:
            first = self.post[0]
            x, pooled = norm_relu(first[1], *first[0].pooled_parts(x, pooled), pool=len(self.post) == 1)
            if len(self.post) > 1:
                x, pooled = point_layers(self.post[1:], x)
        first, _, last = self.out  # Linear, ReLU, Linear
        token = last(linear_relu(first, pooled))  # [B, S, out_dim]
        return token.mul_(valid.any(dim=-1, keepdim=True).to(token.dtype))
