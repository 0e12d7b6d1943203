"""Learned prior: shapes, sigma initialisation, anchors (eq. 9), the Gaussian base, normalisation."""

from __future__ import annotations

import math

import pytest
import torch
from batch_factory import random_batch
from tiny_model import tiny_config

from flows.model.flows_model import FlowsModel
from flows.model.normalizer import TrajectoryNormalizer
from flows.model.prior import LearnedPrior, anchors


def _prior(**kw):
    torch.manual_seed(0)
    return LearnedPrior(context_dim=16, hidden_dim=32, num_modes=4, future_steps=20, num_waypoints=5, decoder_channels=8, **kw).eval()


def test_prior_shapes_and_sigma_initialisation():
    prior = _prior()
    out = prior(torch.randn(2, 3, 16))
    assert out.mu.shape == (2, 3, 4, 20, 2) and out.log_sigma.shape == (2, 3, 4, 20, 2) and out.logits.shape == (2, 3, 4)
    ls = out.log_sigma
    assert torch.allclose(ls[..., 0, :], torch.full_like(ls[..., 0, :], -0.5))  # initial log sigma -0.5 ...
    assert bool((ls[..., 1:, :] > ls[..., :-1, :]).all())  # ... rising with the step
    assert torch.allclose(ls[..., -1, :], torch.zeros_like(ls[..., -1, :]))
    assert not torch.allclose(out.mu[:, :, 0], out.mu[:, :, 1])  # FiLM'd modes differ


def test_sigma_min_is_a_floor():
    prior = _prior(sigma_min=0.5, init_log_sigma=-5.0, log_sigma_rise=0.0)
    out = prior(torch.randn(2, 3, 16))
    assert bool((out.log_sigma >= math.log(0.5)).all())
    assert torch.allclose(out.log_sigma.exp(), torch.full_like(out.log_sigma, 0.5 + math.exp(-5.0)), atol=1e-6)


def test_anchors_follow_reparameterisation():
    prior = _prior()
    out = prior(torch.randn(1, 2, 16))
    a0, mode = anchors(out, 0.0, 3)
    assert a0.shape == (1, 2, 12, 20, 2) and mode[0, 0].tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert torch.equal(a0[:, :, 3], out.mu[:, :, 1])  # tau = 0: anchors are the means
    tau, S = 0.7, 4000
    a, mode = anchors(out, tau, S, torch.Generator().manual_seed(0))
    eps = (a.reshape(1, 2, 4, S, 20, 2) - out.mu[:, :, :, None]) / (tau * out.log_sigma.exp()[:, :, :, None])
    assert abs(eps.mean().item()) < 0.01 and abs(eps.std().item() - 1.0) < 0.01


def test_disabled_prior_gives_standard_normal_base():
    cfg = tiny_config(prior={"enabled": False, "samples": 50})
    model = FlowsModel.build(cfg["model"]).eval()
    assert model.prior is None
    ctx = model.encode(random_batch())
    base = model.base(ctx, tau=0.3, generator=torch.Generator().manual_seed(0))
    z = base.anchors  # [B, N, 300, 80, 2]
    assert z.shape[2] == 300 and bool((base.mode == -1).all()) and bool((base.init_logit == 0).all())
    assert abs(z.mean().item()) < 0.01 and abs(z.std().item() - 1.0) < 0.01
    per_dim_std = z.reshape(-1, 160).std(0)
    assert float((per_dim_std - 1).abs().max()) < 0.1


def test_normalizer_round_trip_and_errors():
    g = torch.Generator().manual_seed(0)
    mean, std = torch.randn(3, 80, 2, generator=g), torch.rand(3, 80, 2, generator=g) + 0.5
    manifest = {"types": ["VEHICLE", "PEDESTRIAN", "CYCLIST"], "mean": mean.tolist(), "std": std.tolist(), "count": [1, 1, 1]}
    norm = TrajectoryNormalizer.from_manifest(manifest, smooth_control_points=0)  # the raw statistics
    traj = torch.randn(2, 3, 6, 80, 2, generator=g)
    types = torch.tensor([[1, 2, 3], [3, 0, 1]])
    z = norm.normalize(traj, types)
    assert torch.allclose(z[0, 1], (traj[0, 1] - mean[1]) / std[1], atol=1e-6)  # PEDESTRIAN row
    assert torch.allclose(z[1, 0], (traj[1, 0] - mean[2]) / std[2], atol=1e-6)  # CYCLIST row
    assert torch.allclose(norm.denormalize(z, types), traj, atol=1e-5)
    with pytest.raises(ValueError, match="std"):
        TrajectoryNormalizer.from_manifest({"types": ["VEHICLE", "PEDESTRIAN", "CYCLIST"], "mean": mean.tolist()})


def test_smoothed_normalizer_is_a_spline_projection():
    from flows.analysis.smoothness import second_difference
    from flows.model.trajectory_basis import bspline_basis

    g = torch.Generator().manual_seed(1)
    basis = bspline_basis(12, 80)  # [12, 80]
    smooth_mean = torch.einsum("rcj,ct->rtj", torch.randn(3, 12, 2, generator=g), basis)
    smooth_std = torch.einsum("rcj,ct->rtj", torch.rand(3, 12, 2, generator=g) + 1.0, basis)
    wobble = 0.05 * torch.randn(3, 80, 2, generator=g)
    manifest = {"types": ["VEHICLE", "PEDESTRIAN", "CYCLIST"], "count": [1, 1, 1]}
    # statistics already in the spline space are kept exactly (a projection leaves its range alone)
    norm = TrajectoryNormalizer.from_manifest({**manifest, "mean": smooth_mean.tolist(), "std": smooth_std.tolist()},
                                              smooth_control_points=12)
    assert torch.allclose(norm.mean, smooth_mean, atol=1e-4) and torch.allclose(norm.std, smooth_std, atol=1e-4)
    # a step-to-step wobble on top is removed: the result is smoother than the input, and positive
    noisy = TrajectoryNormalizer.from_manifest({**manifest, "mean": (smooth_mean + wobble).tolist(),
                                                "std": (smooth_std + wobble.abs()).tolist()}, smooth_control_points=12)
    assert float(second_difference(noisy.mean)[0].max()) < 0.5 * float(second_difference(smooth_mean + wobble)[0].min())
    assert bool((noisy.std > 0).all())
    traj = torch.randn(1, 3, 80, 2, generator=g)
    types = torch.tensor([[1, 2, 3]])
    assert torch.allclose(noisy.denormalize(noisy.normalize(traj, types), types), traj, atol=1e-5)


def test_smooth_noise_has_unit_variance_per_step_and_is_seeded():
    from flows.model.prior import smooth_noise

    eps = smooth_noise(torch.Size([20000, 30, 2]), 6, torch.Generator().manual_seed(1))
    var = eps.var(0)  # [30, 2]
    assert torch.allclose(var, torch.ones_like(var), atol=0.05)
    again = smooth_noise(torch.Size([20000, 30, 2]), 6, torch.Generator().manual_seed(1))
    assert torch.equal(eps, again)
    # smooth in time: neighbouring steps are strongly correlated, unlike white noise
    corr = (eps[:, 1:] * eps[:, :-1]).mean()
    assert corr > 0.8


def test_replicate_padding_keeps_a_constant_curve_constant_to_the_ends():
    from flows.model.prior import TemporalRefiner

    torch.manual_seed(0)
    coarse = torch.full((3, 20, 2), 1.5)  # a constant curve, e.g. a target standing still in normalised space
    z = torch.randn(3, 8)
    outs = {}
    for mode in ("zeros", "replicate"):
        torch.manual_seed(1)
        refiner = TemporalRefiner(8, 6, padding_mode=mode)
        torch.nn.init.normal_(refiner.conv_out.weight)  # a trained-like (non-zero) output layer
        outs[mode] = refiner(coarse, z)
    # every step of a replicated constant sees the same neighbourhood: the output is constant in time
    rep = outs["replicate"]
    assert torch.allclose(rep, rep[:, :1].expand_as(rep), atol=1e-5)
    # zero padding makes the ends differ from the interior (the kink the switch removes)
    zer = outs["zeros"]
    assert (zer[:, 0] - zer[:, 10]).abs().max() > 1e-2 and torch.allclose(zer[:, 6:14], rep[:, 6:14], atol=1e-5)  # 3 convs of width 5 reach 6 steps
    with pytest.raises(ValueError, match="refiner_padding"):
        TemporalRefiner(8, 6, padding_mode="reflect")


@pytest.mark.parametrize("steps", [20, 5, 4, 2])  # > 2 pad: replicate ends as corrections; else a padded copy
@pytest.mark.parametrize("mode", ["zeros", "replicate"])
def test_refiner_equals_its_convolution_over_the_concatenated_condition(mode, steps):
    """TemporalRefiner (which projects the constant condition once per row under replicate padding)
    equals conv_in over cat[curve, condition expanded over time], values and gradients."""
    import torch.nn.functional as F

    from flows.model.prior import TemporalRefiner

    torch.manual_seed(0)
    refiner = TemporalRefiner(8, 6, padding_mode=mode).double()
    torch.nn.init.normal_(refiner.conv_out.weight)
    coarse = torch.randn(4, steps, 2, dtype=torch.float64, requires_grad=True)
    z = torch.randn(4, 8, dtype=torch.float64, requires_grad=True)

    def reference(coarse, z):
        x = coarse.transpose(1, 2)
        cond = refiner.cond(z)[..., None].expand(-1, -1, coarse.shape[1])
        h = F.gelu(refiner.conv_in(torch.cat([x, cond], dim=1)))
        h = h + F.gelu(refiner.conv_mid(h))
        return (x + refiner.conv_out(h)).transpose(1, 2)

    out, ref = refiner(coarse, z), reference(coarse, z)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    w = torch.randn_like(out)
    got = torch.autograd.grad((out * w).sum(), [coarse, z, *refiner.parameters()])
    expect = torch.autograd.grad((ref * w).sum(), [coarse, z, *refiner.parameters()])
    for a, b in zip(got, expect, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
