"""Dropout whose CPU keep-mask costs a quarter of torch's Bernoulli draws, and ReLU + dropout in one step.

On CPU `F.dropout` draws one Bernoulli variate per element through mt19937: ~9 ns per element
here, 27 ms for one [3061, 1024] FFN activation, ~7 % of a paper-config training step. A keep
mask from 16-bit uniform integers, four per 64-bit draw, cost ~5 ms for the same tensor
(docs/decisions.md, "The training step's elementwise work"). The keep probability is then a multiple of 2^-16
(`keep_probability`: 0.899994 for p = 0.1) and the kept values are scaled by its inverse, so the
output is unbiased exactly as torch's is; the masks are other draws of the same law, from the
same seeded generator (`torch.manual_seed` makes them reproducible).

`relu_dropout` fuses the ReLU before a dropout (the encoder's FFN): its output, which the next
layer saves anyway, is all its backward needs (no mask is kept), where ReLU then dropout saved the
ReLU's output and a mask, and an in-place ReLU on a layer's output made autograd copy the whole
activation back in the backward. `dropout` saves its mask as floats (0 or the scale): one multiply
each way, where torch's bool mask costs a conversion and two multiplies on CPU.

CUDA (for `dropout`; `relu_dropout` runs as here for its memory), half-precision tensors (bf16-mixed
training), torch.compile tracing, p >= 1 and small tensors keep `F.dropout` (a fused kernel there,
saving a bool mask).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

_WORD_BITS = 16  # bits of uniform integer per element
_LEVELS = 1 << _WORD_BITS
# under this many elements the Bernoulli draws are cheap and F.dropout is kept (one call fewer)
MIN_ELEMENTS = 1 << 14


def keep_threshold(p: float) -> int:
    """How many of the 2^16 integer levels keep an element at dropout probability p."""
    return min(_LEVELS, max(0, round((1.0 - float(p)) * _LEVELS)))


def keep_probability(p: float) -> float:
    """The keep probability the masks have at dropout probability p (1 - p to the nearest 2^-16)."""
    return keep_threshold(p) / _LEVELS


def _uniform_levels(shape: torch.Size | tuple[int, ...], device: torch.device | str) -> torch.Tensor:
    """Independent uniform integers in [-2^15, 2^15) of `shape` (int16), four per 64-bit draw."""
    n = math.prod(shape)
    # full-range 64-bit words: random_ with from = int64 min and no upper bound
    words = torch.empty((n + 3) // 4, dtype=torch.int64, device=device).random_(-(1 << 63), None)
    return words.view(torch.int16)[:n].view(shape)


def keep_mask(shape: torch.Size | tuple[int, ...], p: float, device: torch.device | str = "cpu",
              dtype: torch.dtype = torch.bool) -> torch.Tensor:
    """A mask of `shape`, each element 1 (kept) with probability keep_probability(p), independently; as `dtype`."""
    levels = keep_threshold(p)
    if levels >= _LEVELS:
        return torch.ones(shape, dtype=dtype, device=device)
    # the comparison writes `dtype` directly (a float mask without a bool one first)
    return torch.lt(_uniform_levels(shape, device), levels - (_LEVELS >> 1),
                    out=torch.empty(shape, dtype=dtype, device=device))


def _fast_path(x: torch.Tensor, p: float, devices: tuple[str, ...] = ("cpu",)) -> bool:
    # float32/64 only: in bf16 or fp16 the scale itself would round (bf16: 1/0.9 by up to 0.4 %), a bias
    # torch's kernels avoid by scaling in float32
    return (x.device.type in devices and x.dtype in (torch.float32, torch.float64) and x.numel() >= MIN_ELEMENTS
            and 0.0 < p < 1.0 and not torch.compiler.is_compiling())


class _ReLUScaledMask(torch.autograd.Function):
    """y = relu(x * m) for a fixed mask m >= 0 taking the values 0 and `scale`, saving y only.

    y > 0 exactly where m = scale and x > 0, so dy/dx = scale * [y > 0]: y, which the next layer
    keeps as its input anyway, is all the backward needs."""

    @staticmethod
    def forward(ctx, x, mask, scale: float):  # noqa: D102 (autograd.Function API)
        y = torch.mul(x, mask).relu_()
        ctx.save_for_backward(y)
        ctx.scale = scale
        return y

    @staticmethod
    def backward(ctx, grad):  # noqa: D102 (autograd.Function API)
        (y,) = ctx.saved_tensors
        return torch.ops.aten.threshold_backward(grad, y, 0).mul_(ctx.scale), None, None


def _scaled_mask(x: torch.Tensor, p: float) -> tuple[torch.Tensor, float]:
    scale = 1.0 / keep_probability(p)
    return keep_mask(x.shape, p, x.device, x.dtype).mul_(scale), scale


def dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """F.dropout(x, p, training) with the cheaper CPU keep mask (see the module docstring); x any shape."""
    if not training or p == 0.0:
        return x
    if not _fast_path(x, p):
        return F.dropout(x, p, training=True)
    mask, _ = _scaled_mask(x, p)
    return x * mask  # autograd saves only the mask (x's gradient is grad * mask)


def relu_dropout(x: torch.Tensor, p: float, training: bool = True) -> torch.Tensor:
    """dropout(relu(x), p, training), saving only its output for the backward; x any shape.

    Without autograd and with no mask to draw (eval, p = 0) the ReLU runs in place: x is overwritten.
    """
    if not training or p == 0.0:
        # no mask to draw: an in-place ReLU where autograd does not need x (inference)
        return torch.relu_(x) if not torch.is_grad_enabled() else torch.relu(x)
    # on CUDA too: there the draws are cheap either way, but ReLU then dropout saves two more tensors
    if not _fast_path(x, p, ("cpu", "cuda")):
        return F.dropout(torch.relu(x), p, training=True)
    mask, scale = _scaled_mask(x, p)
    return _ReLUScaledMask.apply(x, mask, scale)


class Dropout(nn.Dropout):
    """nn.Dropout (same arguments, no parameters) using `dropout`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [...] -> [...]."""
        if self.inplace:
            return F.dropout(x, self.p, self.training, inplace=True)
        return dropout(x, self.p, self.training)


class ReLUDropout(nn.Module):
    """ReLU then dropout as one module (`relu_dropout`)."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"dropout probability must be in [0, 1], got {p}")
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [...] -> [...]."""
        return relu_dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        """The probability, as nn.Dropout shows it."""
        return f"p={self.p}"


__all__ = ["MIN_ELEMENTS", "Dropout", "ReLUDropout", "dropout", "keep_mask", "keep_probability", "keep_threshold",
           "relu_dropout"]
