"""nn.Linear whose float32 CPU products can run through oneDNN instead of the BLAS (the same fp32 arithmetic).

PyTorch's CPU `F.linear` calls the BLAS it was built with (MKL). On some CPUs MKL picks a slow
code path: on the AMD EPYC of docs/decisions.md ("oneDNN GEMMs") a 1024^3 fp32 product ran at
85 GFLOP/s through MKL and ~195 GFLOP/s through oneDNN's `mkldnn::_linear_pointwise`, the op
inductor itself emits for CPU linears. Both are float32 products with float32 accumulation; only
the summation order differs (rounding-level differences, as between two BLAS builds).

`cpu_gemm` selects per layer: "onednn" (the default where this torch has oneDNN) or "blas"
(`F.linear`). Anything but a float32 CPU tensor, autocast, torch.compile tracing, empty inputs and
products under `ONEDNN_MIN_FLOPS` take `F.linear` whatever the setting.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

CPU_GEMMS = ("onednn", "blas")
# oneDNN's call costs ~17 us more than MKL's before any arithmetic (with the plain weight):
# products under ~4 MFLOP ran faster through F.linear (1 thread; 8 x 256 x 1024 and
# 512 x 64 x 64 were the first to gain), so smaller layers keep the BLAS whatever `cpu_gemm` says.
ONEDNN_MIN_FLOPS = 1 << 22
# Without autograd a Linear hands oneDNN its weight reordered once into oneDNN's blocked layout for products of
# many rows (`torch.ops.mkldnn._reorder_linear_weight`, what inductor's frozen graphs pass): each call otherwise
# reorders the weight first. 3-7 % off the encoder's products at 2048 rows (up to 25 % for the FFN's first), the
# same values bit for bit from 2 rows on; a single row takes another kernel with the packed layout (another
# summation order), so it keeps the plain weight.
PACKED_ROWS = 2048  # the row count oneDNN is told to lay the weight out for
PACKED_MIN_ROWS = 2


def onednn_available() -> bool:
    """Whether this torch build has the oneDNN linear op (x86-64 and aarch64 CPU wheels do)."""
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


_ONEDNN = onednn_available()
_REORDER = _ONEDNN and hasattr(torch.ops.mkldnn, "_reorder_linear_weight")


def _linear_pointwise_flops(x_shape, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of oneDNN's x [..., in] @ w [out, in]^T, counted as torch's flop counter counts mm.

    Both overloads: the plain one (x, w, b, ...) and `.binary` (x, other, w, b, attr), whose second
    argument is the summand [..., out]; the product's out is read from its output."""
    rows = 1
    for size in x_shape[:-1]:
        rows *= size
    out = out_shape[-1] if out_shape is not None else args[0][0]
    return 2 * rows * x_shape[-1] * out


if _ONEDNN:
    from torch.utils.flop_counter import flop_registry, register_flop_formula

    # FlopCounterMode knows aten's products only: without this the layers' FLOPs would vanish from counts
    if torch.ops.mkldnn._linear_pointwise not in flop_registry:
        register_flop_formula(torch.ops.mkldnn._linear_pointwise)(_linear_pointwise_flops)


def _dense(m: torch.Tensor) -> torch.Tensor:
    """m [r, c] as it lies when row- or column-major dense (or a packed oneDNN weight), else a contiguous copy."""
    if m.is_mkldnn:
        return m
    # oneDNN reads both dense layouts at full speed; any other strides (a column slice of a wider
    # weight) take its reference kernel, orders of magnitude slower (docs/decisions.md).
    return m if m.is_contiguous() or m.t().is_contiguous() else m.contiguous()


def _product(
    x2d: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, post_op: str = "none",
    add: torch.Tensor | None = None,
) -> torch.Tensor:
    """x2d [R, in] @ weight [out, in]^T + bias -> [R, out] by oneDNN, `post_op` ("none", "relu") applied on the way
    out, or with `add` [R, out] the sum add + (x2d W^T + b) (the same float additions as after the call)."""
    if add is not None:
        return torch.ops.mkldnn._linear_pointwise.binary(_dense(x2d), add.contiguous(), _dense(weight), bias, "add")
    return torch.ops.mkldnn._linear_pointwise(_dense(x2d), _dense(weight), bias, post_op, [], "")


class _OneDNNLinear(torch.autograd.Function):
    """y = x W^T + b with the three products of forward and backward by oneDNN."""

    @staticmethod
    def forward(ctx, x, weight, bias):  # noqa: D102 (autograd.Function API)
        # x [R, in] -> [R, out]; 2-D in and out: a reshape inside would make the output a view,
        # which autograd forbids modifying in place (the ReLU(inplace=True) after a layer)
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return _product(x, weight, bias)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):  # noqa: D102 (autograd.Function API)
        x, weight = ctx.saved_tensors
        g = grad.contiguous()  # [R, out] (g.t() below is then column-major dense)
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = _product(g, weight.t(), None)  # g W
        if ctx.needs_input_grad[1]:
            # oneDNN copies its (transposed) first operand to row-major: transpose the narrower of g, x
            if x.shape[1] < g.shape[1]:
                grad_w = _product(x.t(), g.t(), None).t().contiguous()  # (x^T g)^T = g^T x  [out, in]
            else:
                grad_w = _product(g.t(), x.t(), None)  # g^T x  [out, in]
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = g.sum(0)
        return grad_x, grad_w, grad_b


def _onednn_applies(x: torch.Tensor, weight: torch.Tensor) -> bool:
    return (_ONEDNN and x.device.type == "cpu" and x.dtype == torch.float32 and weight.dtype == torch.float32
            and x.numel() > 0 and x.dim() >= 1 and not torch.is_autocast_enabled("cpu")
            and not torch.compiler.is_compiling())


def _after(y: torch.Tensor, relu: bool, add: torch.Tensor | None) -> torch.Tensor:
    """The unfused tail of `linear`: relu(y), add + y, or y."""
    if relu:
        return torch.relu(y)
    return y if add is None else add + y


def linear(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, cpu_gemm: str = "onednn", relu: bool = False,
    add: torch.Tensor | None = None, packed: Callable[[], torch.Tensor | None] | None = None,
) -> torch.Tensor:
    """F.linear(x, weight, bias) (relu: then ReLU; add [..., out]: add + it) for x [..., in], weight [out, in] ->
    [..., out], by oneDNN where `cpu_gemm` says and it applies; without autograd the ReLU or the sum is fused into
    oneDNN's product, and `packed()` (if given) may give weight in oneDNN's own layout (`Linear.packed_weight`)."""
    if relu and add is not None:
        raise ValueError("linear: relu and add are separate post-ops, pass one")
    # the size test first: most of a small model's calls end there, at F.linear's own cost
    if 2 * x.numel() * weight.shape[0] < ONEDNN_MIN_FLOPS or cpu_gemm != "onednn" or not _onednn_applies(x, weight):
        return _after(F.linear(x, weight, bias), relu, add)
    x2d = x.reshape(-1, x.shape[-1])
    out_shape = (*x.shape[:-1], weight.shape[0])
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or (bias is not None and bias.requires_grad)
                                    or (add is not None and add.requires_grad)):
        return _after(_OneDNNLinear.apply(x2d, weight, bias).reshape(out_shape), relu, add)
    if add is not None and (add.shape != out_shape or add.dtype != x.dtype or add.device != x.device):
        return _after(_product(x2d, weight, bias).reshape(out_shape), relu, add)  # a broadcast sum: after the product
    # a fused ReLU or sum saves a pass over the output and its fresh allocation (page faults on a large one)
    w = packed() if packed is not None and x2d.shape[0] >= PACKED_MIN_ROWS else None
    y = _product(x2d, weight if w is None else w, bias, "relu" if relu else "none",
                 None if add is None else add.reshape(x2d.shape[0], -1))
    return y.reshape(out_shape)


class Linear(nn.Linear):
    """nn.Linear (same parameters and state dict) whose CPU float32 product follows `cpu_gemm` (see `linear`)."""

    cpu_gemm: str = "onednn"  # per instance through set_cpu_gemm; the class default applies otherwise

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [..., in] -> [..., out]."""
        if 2 * x.numel() * self.out_features < ONEDNN_MIN_FLOPS:
            return F.linear(x, self.weight, self.bias)  # small: no further tests (a call of nn.Linear's cost)
        return linear(x, self.weight, self.bias, self.cpu_gemm, packed=self.packed_weight)

    def forward_relu(self, x: torch.Tensor) -> torch.Tensor:
        """relu(self(x)) [..., out], the ReLU fused into the oneDNN product where one runs without autograd."""
        return linear(x, self.weight, self.bias, self.cpu_gemm, relu=True, packed=self.packed_weight)

    def forward_add(self, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """other + self(x) [..., out], the sum fused into the oneDNN product where one runs without autograd."""
        return linear(x, self.weight, self.bias, self.cpu_gemm, add=other, packed=self.packed_weight)

    def packed_weight(self) -> torch.Tensor | None:
        """The weight in oneDNN's blocked layout for products without autograd (PACKED_ROWS), made on first use and
        again whenever the weight has changed (an optimizer step, a loaded state dict, a move: its version or its
        storage differ); None where this torch cannot reorder weights."""
        w = self.weight
        key = (w.data_ptr(), w._version, tuple(w.shape))
        cached = self.__dict__.get("_packed")
        if cached is not None and cached[0] == key:
            return cached[1]
        if not _REORDER:
            return None
        packed = torch.ops.mkldnn._reorder_linear_weight(w.detach(), PACKED_ROWS)
        self.__dict__["_packed"] = (key, packed)
        return packed

    def __getstate__(self) -> dict:
        """nn.Module's state without the packed weight (an opaque oneDNN tensor: no copy, no pickle; remade on use)."""
        state = super().__getstate__()
        state.pop("_packed", None)
        return state


def linear_relu(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """relu(layer(x)): fused where `layer` is a Linear, plain for any other layer (a stacked ensemble's)."""
    return layer.forward_relu(x) if isinstance(layer, Linear) else torch.relu(layer(x))


def linear_add(layer: nn.Module, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """other + layer(x) (a residual sum): fused where `layer` is a Linear, plain for any other layer."""
    return layer.forward_add(x, other) if isinstance(layer, Linear) else other + layer(x)


def set_cpu_gemm(model: nn.Module, cpu_gemm: str) -> int:
    """Set `cpu_gemm` on every Linear of `model` -> how many layers it set."""
    if cpu_gemm not in CPU_GEMMS:
        raise ValueError(f"model.cpu_gemm: expected one of {CPU_GEMMS}, got {cpu_gemm!r}")
    layers = [m for m in model.modules() if isinstance(m, Linear)]
    for m in layers:
        m.cpu_gemm = cpu_gemm
    return len(layers)


__all__ = ["CPU_GEMMS", "ONEDNN_MIN_FLOPS", "Linear", "linear", "linear_add", "linear_relu", "onednn_available",
           "set_cpu_gemm"]
