"""Prior objective (paper eqs. 10-12): min_k NLL_k, KL(pi_hat || pi), negative entropy, hinge diversity."""

from __future__ import annotations

import math

import torch

from flows.losses.masking import per_step_mean, squared_norm

_HALF_LOG_2PI_E = 0.5 * math.log(2 * math.pi * math.e)


def mode_nll(mu: torch.Tensor, log_sigma: torch.Tensor, y: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-mode Gaussian NLL of eq. 10, averaged over valid (step, coordinate) elements.

    mu, log_sigma [B, N, K, T, 2], y [B, N, T, 2], valid [B, N, T] -> [B, N, K].
    Eq. 10 sums; dividing by the element count keeps the scale independent of how many
    steps are valid (the argmin over k is unchanged; tau_mix applies to this scale).
    """
    z = (y[:, :, None] - mu) * torch.exp(-log_sigma)
    return per_step_mean(0.5 * z**2 + log_sigma, valid[:, :, None].expand(-1, -1, mu.shape[2], -1))


def responsibilities(nll: torch.Tensor, tau_mix: float) -> torch.Tensor:
    """pi_hat = softmax(-NLL / tau_mix), detached (a target, not a path for gradients). [B, N, K]."""
    return torch.softmax(-nll.detach() / tau_mix, dim=-1)


def mixture_kl(nll: torch.Tensor, logits: torch.Tensor, tau_mix: float) -> torch.Tensor:
    """KL(pi_hat || pi) per target [B, N]."""
    pi_hat = responsibilities(nll, tau_mix)
    log_pi = torch.log_softmax(logits, dim=-1)
    return (pi_hat * (torch.log(pi_hat.clamp(min=1e-12)) - log_pi)).sum(-1)


def negative_entropy(log_sigma: torch.Tensor, valid: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Negative differential entropy per (step, coordinate), weighted over modes by pi_hat. [B, N].

    Weighting by the detached responsibilities keeps the push on sigma where the data are;
    an unweighted penalty would inflate the sigma of modes the data never visit without bound.
    """
    entropy = per_step_mean(_HALF_LOG_2PI_E + log_sigma, valid[:, :, None].expand(-1, -1, log_sigma.shape[2], -1))
    return -(weights * entropy).sum(-1)


def diversity_hinge(mu_metres: torch.Tensor, margin: float) -> torch.Tensor:
    """Bounded hinge repulsion between mode means: mean over pairs of relu(m - ADE_ij) / m, in [0, 1]. [B, N].

    mu_metres [B, N, K, T, 2]; ADE_ij is the mean per-step distance between modes i and j in metres.
    """
    K = mu_metres.shape[2]
    if K < 2:
        return mu_metres.new_zeros(mu_metres.shape[:2])
    diff = mu_metres[:, :, :, None] - mu_metres[:, :, None, :]  # [B, N, K, K, T, 2]
    dist = (squared_norm(diff) + 1e-9).sqrt().mean(-1)  # [B, N, K, K]
    hinge = torch.relu(margin - dist) / margin
    off_diag = ~torch.eye(K, dtype=torch.bool, device=mu_metres.device)
    return (hinge * off_diag).sum((-1, -2)) / (K * (K - 1))


def mean_roughness(mu_metres: torch.Tensor, mask: torch.Tensor, power: int = 1) -> torch.Tensor:
    """Mean |second difference|^power of the mode means (power 1: `flows analyze smoothness`'s m per step^2). [B, N].

    mu_metres [B, N, K, T, 2], mask [B, N]; padded targets give 0. Power 2 weighs a kink by its
    size: it flattens the sharp corners far more than the gentle curvature of a real turn.
    """
    second = mu_metres[..., 2:, :] - 2 * mu_metres[..., 1:-1, :] + mu_metres[..., :-2, :]  # [B, N, K, T-2, 2]
    sq = squared_norm(second)
    rough = (sq + 1e-12).sqrt() if power == 1 else sq
    return rough.mean((-1, -2)) * mask.to(rough.dtype)
