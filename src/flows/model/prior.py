"""Learned scene-conditioned prior (paper 3.3, eqs. 6-7): K FiLM-modulated modes with mu, sigma, pi."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from flows.model import native_ops, product_kernels
from flows.model.embeddings import ResidualMLP
from flows.model.film import ModeFiLM
from flows.model.linear import Linear
from flows.model.trajectory_basis import bspline_basis


@dataclass
class PriorOutput:
    """Mixture parameters, all in normalised space."""

    mu: torch.Tensor  # [B, N, K, T, 2]
    log_sigma: torch.Tensor  # [B, N, K, T, 2]
    logits: torch.Tensor  # [B, N, K]  (log pi up to a constant)


class TemporalRefiner(nn.Module):
    """Small 1D temporal conv decoder refining interpolated coarse waypoints over the T steps."""

    cpu_kernels: str = "native"  # native_kernels.CPU_KERNELS: inference with replicate padding by the C kernel or torch

    def __init__(self, cond_dim: int, channels: int, kernel_size: int = 5, padding_mode: str = "zeros") -> None:
        super().__init__()
        if padding_mode not in ("zeros", "replicate"):
            raise ValueError(f"prior.refiner_padding: expected 'zeros' or 'replicate', got {padding_mode!r}")
        pad = kernel_size // 2
        self.cond = Linear(cond_dim, channels)
        # 'zeros' pads the curve with 0 beyond both ends: a step at the horizon's end that the
        # convolutions turn into a kink there (docs/decisions.md, smoothness); 'replicate' repeats the ends.
        conv = dict(padding=pad, padding_mode=padding_mode)
        self.conv_in = nn.Conv1d(2 + channels, channels, kernel_size, **conv)
        self.conv_mid = nn.Conv1d(channels, channels, kernel_size, **conv)
        self.conv_out = nn.Conv1d(channels, 2, kernel_size, **conv)
        # Zero-initialised output: at the start the refiner passes the waypoint curve through.
        nn.init.zeros_(self.conv_out.weight)
        nn.init.zeros_(self.conv_out.bias)

    def _conv(
        self, h: torch.Tensor, conv: nn.Conv1d, weight: torch.Tensor | None = None, shift: torch.Tensor | None = None
    ) -> torch.Tensor:
        """h [R, 1, T, C_in] -> conv(h) (+ shift [R, C_out] at every step) [R, 1, T, C_out], both time-major
        (channels last in memory)."""
        weight = conv.weight if weight is None else weight  # [C_out, C_in, kernel]
        pad = conv.kernel_size[0] // 2
        if conv.padding_mode == "replicate":
            h = torch.cat([h[:, :, :1].expand(-1, -1, pad, -1), h, h[:, :, -1:].expand(-1, -1, pad, -1)], dim=2)
            padding: tuple[int, int] = (0, 0)
        else:
            padding = (0, pad)
        # A 2D convolution over [R, C, 1, T] in channels-last memory reads and writes the time-major
        # layout directly; Conv1d's [R, C, T] makes oneDNN reorder every input and output (~2x slower).
        out = F.conv2d(h.permute(0, 3, 1, 2), weight[:, :, None].contiguous(memory_format=torch.channels_last),
                       conv.bias, padding=padding)  # [R, C_out, 1, T]
        if shift is not None:
            out = out.add_(shift[..., None, None])  # in place: no backward reads a convolution's output
        return out.permute(0, 2, 3, 1)

    def _narrow_conv(self, h: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
        """conv(h) for h [R, 1, T, C] time-major -> [R, T', C_out], for a convolution with few output channels.

        oneDNN's direct convolution ran at ~10 GFLOP/s with 2 output channels (the refiner's last). Here
        one product gives every tap's output for all rows and steps, channel-major [kernel, C_out, R, T],
        and the output is their sum shifted by the tap's offset: the padding of h becomes that of the
        taps' outputs (the product is per step), and the shifted slices are contiguous runs of steps.
        """
        R, _, T, C = h.shape
        weight = conv.weight  # [C_out, C, kernel]
        c_out, _, kernel = weight.shape
        pad = conv.kernel_size[0] // 2
        taps = torch.mm(weight.permute(2, 0, 1).reshape(kernel * c_out, C), h.reshape(R * T, C).t())
        taps = taps.reshape(kernel, c_out, R, T)
        if conv.padding_mode == "replicate":
            taps = torch.cat([taps[..., :1].expand(-1, -1, -1, pad), taps, taps[..., -1:].expand(-1, -1, -1, pad)], dim=-1)
        else:
            taps = F.pad(taps, (pad, pad))
        steps = T + 2 * pad - kernel + 1
        out = taps[0, :, :, :steps] + (0.0 if conv.bias is None else conv.bias[:, None, None])  # a fresh tensor
        for j in range(1, kernel):
            out = out.add_(taps[j, :, :, j:j + steps])
        return out.permute(1, 2, 0)  # [R, T', C_out]

    def forward(self, coarse: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """coarse [R, T, 2], z [R, H] -> refined [R, T, 2]."""
        steps = coarse.shape[1]
        x = coarse[:, None]  # [R, 1, T, 2]
        cond = self.cond(z)  # [R, C]
        if self.conv_in.padding_mode == "replicate":
            # cond is constant over time, and so is its replicate padding: its part of conv_in is
            # (sum over the kernel of its weights) cond at every step, one [C, C] product per row
            # instead of a C-channel convolution over T steps (the same sum, in another order)
            w = self.conv_in.weight  # [C, 2 + C, kernel]
            shift = F.linear(cond, w[:, 2:].sum(dim=-1))  # [R, C]
            if (self.cpu_kernels == "native" and not torch.is_grad_enabled()
                    and product_kernels.takes_refiner(w.shape[0], w.shape[2], coarse)):
                return self._native(coarse, shift)
            h = self._conv(x, self.conv_in, w[:, :2], shift=shift)
        else:
            h = self._conv(torch.cat([x, cond[:, None, None].expand(-1, 1, steps, -1)], dim=-1), self.conv_in)
        h = F.gelu(h)  # [R, 1, T, C]
        h = F.gelu(self._conv(h, self.conv_mid)).add_(h)  # in place: no backward reads a GELU's output
        return coarse + self._narrow_conv(h, self.conv_out)

    def _native(self, coarse: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """forward's value by the C kernel (replicate padding, no autograd): coarse [R, T, 2], shift [R, C] -> [R, T, 2].

        Each row's [T, C] activations stay in L1 through the three convolutions and two GELUs; the torch path
        writes five [R, T, C] tensors and the padded copies of two (docs/decisions.md)."""
        w_in, w_mid, w_out = self.conv_in.weight, self.conv_mid.weight, self.conv_out.weight  # [C_out, C_in, kernel]
        return native_ops.temporal_refiner(  # an operator: the flop counter counts its convolutions
            coarse, shift, w_in[:, :2].permute(2, 1, 0), self.conv_in.bias, w_mid.permute(2, 1, 0), self.conv_mid.bias,
            w_out.permute(0, 2, 1), self.conv_out.bias)


@torch.compiler.disable
def _refine_eagerly(refiner: TemporalRefiner, coarse: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """refiner(coarse, z) outside any compiled graph, where it can take its C kernel (opaque to the compiler)."""
    return refiner(coarse, z)


class LearnedPrior(nn.Module):
    """h(c) residual MLP -> z_k = gamma_k * h + beta_k -> heads for mu_k, sigma_k, pi_k."""

    def __init__(
        self,
        context_dim: int = 256,
        hidden_dim: int = 128,
        num_layers: int = 2,
        dropout: float = 0.15,
        num_modes: int = 6,
        future_steps: int = 80,
        num_waypoints: int = 16,
        decoder_channels: int = 64,
        init_log_sigma: float = -0.5,
        log_sigma_rise: float = 0.5,
        sigma_min: float = 0.0,
        waypoint_basis: str = "bspline",
        refiner_padding: str = "replicate",
    ) -> None:
        super().__init__()
        if num_waypoints < 2 or num_waypoints > future_steps:
            raise ValueError(f"prior.num_waypoints must be in [2, future_steps], got {num_waypoints}")
        self.num_modes, self.future_steps, self.num_waypoints = num_modes, future_steps, num_waypoints
        self.sigma_min = float(sigma_min)
        if waypoint_basis not in ("linear", "bspline"):
            raise ValueError(f"prior.waypoint_basis: expected 'linear' or 'bspline', got {waypoint_basis!r}")
        # 'bspline': the waypoints are control points of a cubic B-spline (C^2-smooth means);
        # 'linear': piecewise-linear interpolation between them.
        self.register_buffer("waypoint_basis", bspline_basis(num_waypoints, future_steps) if waypoint_basis == "bspline"
                             else torch.zeros(0), persistent=False)
        self.input = Linear(context_dim, hidden_dim)
        self.h = ResidualMLP(hidden_dim, num_layers, hidden_dim, dropout)
        self.h_norm = nn.LayerNorm(hidden_dim)
        # Mode queries q_k; FiLM parameters gamma_k, beta_k are produced from them.
        self.mode_queries = nn.Parameter(torch.randn(num_modes, hidden_dim))
        self.film = ModeFiLM(hidden_dim, 2 * hidden_dim)
        self.waypoint_head = nn.Sequential(Linear(hidden_dim, hidden_dim), nn.GELU(), Linear(hidden_dim, num_waypoints * 2))
        self.refiner = TemporalRefiner(hidden_dim, decoder_channels, padding_mode=refiner_padding) if decoder_channels > 0 else None
        self.sigma_head = Linear(hidden_dim, future_steps * 2)
        self.logit_head = Linear(hidden_dim, 1)
        # sigma starts at exp(init_log_sigma) at the first step rising linearly by log_sigma_rise.
        base = init_log_sigma + log_sigma_rise * torch.linspace(0.0, 1.0, future_steps)
        self.register_buffer("log_sigma_base", base[:, None].expand(future_steps, 2).clone())  # [T, 2]
        nn.init.zeros_(self.sigma_head.weight)
        nn.init.zeros_(self.sigma_head.bias)

    def forward(self, c: torch.Tensor) -> PriorOutput:
        """c [B, N, D] -> PriorOutput."""
        B, N, _ = c.shape
        K, T, W = self.num_modes, self.future_steps, self.num_waypoints
        h = self.h_norm(self.h(self.input(c)))  # [B, N, H]
        z = self.film.modulate(h, self.mode_queries)  # [B, N, K, H]
        waypoints = self.waypoint_head(z).reshape(B * N * K, W, 2)
        if self.waypoint_basis.numel():
            coarse = torch.einsum("rwj,wt->rtj", waypoints, self.waypoint_basis.to(waypoints.dtype))
        else:
            coarse = F.interpolate(waypoints.transpose(1, 2), size=T, mode="linear", align_corners=True).transpose(1, 2)
        if self.refiner is not None:
            z_rows = z.reshape(B * N * K, -1)
            if (torch.compiler.is_compiling() and not torch.is_grad_enabled() and self.refiner.cpu_kernels == "native"
                    and coarse.device.type == "cpu"):
                coarse = _refine_eagerly(self.refiner, coarse, z_rows)  # a graph break: the C kernel runs in eager
            else:
                coarse = self.refiner(coarse, z_rows)
        mu = coarse.reshape(B, N, K, T, 2)
        raw = self.sigma_head(z).reshape(B, N, K, T, 2) + self.log_sigma_base
        if self.sigma_min > 0:
            log_sigma = torch.logaddexp(raw, torch.full_like(raw, math.log(self.sigma_min)))
        else:
            log_sigma = raw
        logits = self.logit_head(z).squeeze(-1)  # [B, N, K]
        return PriorOutput(mu=mu, log_sigma=log_sigma, logits=logits)


def anchors(
    prior_out: PriorOutput, tau: float, samples: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """A_k = mu_k + tau sigma_k eps (eq. 7), S samples per mode, mode-major -> ([B, N, K*S, T, 2], mode [B, N, K*S])."""
    mu, log_sigma = prior_out.mu, prior_out.log_sigma
    B, N, K, T, _ = mu.shape
    mu_s = mu[:, :, :, None].expand(B, N, K, samples, T, 2)
    if tau > 0:
        eps = torch.randn(mu_s.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        a = mu_s + tau * log_sigma.exp()[:, :, :, None] * eps
    else:
        a = mu_s
    mode = torch.arange(K, device=mu.device).repeat_interleave(samples).expand(B, N, K * samples)
    return a.reshape(B, N, K * samples, T, 2), mode


def smooth_noise(shape: torch.Size, num_control: int, generator: torch.Generator | None = None,
                 device: torch.device | None = None, dtype: torch.dtype | None = None) -> torch.Tensor:
    """N(0, 1)-per-step noise [..., T, 2] that is a cubic B-spline in time (num_control control points).

    Unit variance at every step: the spline of i.i.d. N(0, 1) control points divided by the basis'
    per-step norm, so `tau sigma eps` keeps eq. 7's per-step scale while being smooth in time.
    """
    *lead, steps, coords = shape
    basis = _unit_variance_basis(num_control, steps).to(device=device, dtype=dtype)  # [C, T]
    z = torch.randn((*lead, num_control, coords), generator=generator, device=device, dtype=dtype)
    return torch.einsum("...cj,ct->...tj", z, basis)


@functools.lru_cache(maxsize=8)
def _unit_variance_basis(num_control: int, steps: int) -> torch.Tensor:
    """The B-spline basis [C, T] with every step's column scaled to unit norm (built once per shape: it runs per training step)."""
    basis = bspline_basis(num_control, steps)
    return basis / basis.pow(2).sum(0).sqrt()
