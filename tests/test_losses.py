"""Each loss term against an independent brute-force computation on small tensors."""

from __future__ import annotations

import itertools
import math

import torch
from batch_factory import random_batch
from tiny_model import activate_field, student_and_teacher, tiny_config

from flows.losses.flow_matching import consistency_target, interpolant, sample_steps, velocity_target
from flows.losses.objective import LOSS_NAMES, FlowsObjective
from flows.losses.prior_losses import (
    diversity_hinge,
    mean_roughness,
    mixture_kl,
    mode_nll,
    negative_entropy,
    responsibilities,
)
from flows.losses.ranking import confidence_loss, plackett_luce_nll
from flows.model.flows_model import FlowsModel
from flows.model.trajectory_basis import basis_projection, bspline_basis

torch.set_default_dtype(torch.float32)


def _prior_tensors(seed=0, B=2, N=2, K=3, T=5):
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(B, N, K, T, 2, generator=g, dtype=torch.float64)
    log_sigma = 0.3 * torch.randn(B, N, K, T, 2, generator=g, dtype=torch.float64)
    y = torch.randn(B, N, T, 2, generator=g, dtype=torch.float64)
    valid = torch.rand(B, N, T, generator=g) > 0.3
    valid[0, 0] = True
    return mu, log_sigma, y, valid


def test_mode_nll_matches_elementwise_sum_over_valid_steps():
    mu, log_sigma, y, valid = _prior_tensors()
    got = mode_nll(mu, log_sigma, y, valid)
    B, N, K, T, _ = mu.shape
    for b, n, k in itertools.product(range(B), range(N), range(K)):
        total, count = 0.0, 0
        for s in range(T):
            if not valid[b, n, s]:
                continue
            for j in range(2):
                sig = math.exp(log_sigma[b, n, k, s, j].item())
                total += 0.5 * ((y[b, n, s, j].item() - mu[b, n, k, s, j].item()) / sig) ** 2 + math.log(sig)
                count += 1
        assert abs(got[b, n, k].item() - total / count) < 1e-9


def test_mixture_kl_matches_definition():
    g = torch.Generator().manual_seed(1)
    nll = torch.randn(3, 2, 4, generator=g, dtype=torch.float64) * 2
    logits = torch.randn(3, 2, 4, generator=g, dtype=torch.float64)
    tau = 0.7
    got = mixture_kl(nll, logits, tau)
    for b, n in itertools.product(range(3), range(2)):
        e = [math.exp(-nll[b, n, k].item() / tau) for k in range(4)]
        pi_hat = [x / sum(e) for x in e]
        z = [math.exp(logits[b, n, k].item()) for k in range(4)]
        pi = [x / sum(z) for x in z]
        kl = sum(p * math.log(p / q) for p, q in zip(pi_hat, pi, strict=True))
        assert abs(got[b, n].item() - kl) < 1e-9
    # pi_hat is a detached target: no gradient reaches the NLL through the KL
    nll.requires_grad_(True)
    logits.requires_grad_(True)
    mixture_kl(nll, logits, tau).sum().backward()
    assert nll.grad is None or float(nll.grad.abs().max()) == 0.0


def test_negative_entropy_matches_gaussian_entropy():
    mu, log_sigma, y, valid = _prior_tensors(seed=2)
    w = responsibilities(mode_nll(mu, log_sigma, y, valid), 1.0)
    got = negative_entropy(log_sigma, valid, w)
    ent = torch.distributions.Normal(torch.zeros_like(log_sigma), log_sigma.exp()).entropy()  # [B, N, K, T, 2]
    B, N, K, T, _ = mu.shape
    for b, n in itertools.product(range(B), range(N)):
        per_mode = [ent[b, n, k][valid[b, n]].mean().item() for k in range(K)]
        expected = -sum(w[b, n, k].item() * per_mode[k] for k in range(K))
        assert abs(got[b, n].item() - expected) < 1e-9


def test_diversity_hinge_is_bounded_and_matches_pairwise_loop():
    g = torch.Generator().manual_seed(3)
    mu = torch.randn(1, 2, 3, 4, 2, generator=g, dtype=torch.float64) * 2
    margin = 3.0
    got = diversity_hinge(mu, margin)
    for n in range(2):
        vals = []
        for i, j in itertools.permutations(range(3), 2):
            dist = sum(math.dist(mu[0, n, i, s].tolist(), mu[0, n, j, s].tolist()) for s in range(4)) / 4
            vals.append(max(0.0, margin - dist) / margin)
        assert abs(got[0, n].item() - sum(vals) / len(vals)) < 1e-6
    same = torch.zeros(1, 1, 3, 4, 2)
    assert abs(diversity_hinge(same, margin).item() - 1.0) < 1e-4  # the bound: all modes on top of each other
    far = torch.arange(3.0).reshape(1, 1, 3, 1, 1).expand(1, 1, 3, 4, 2) * 100
    assert diversity_hinge(far, margin).item() == 0.0


def _pl_prob(scores, perm):
    p, rest = 1.0, list(perm)
    for i in perm:
        p *= math.exp(scores[i]) / sum(math.exp(scores[j]) for j in rest)
        rest.remove(i)
    return p


def test_plackett_luce_matches_explicit_permutation_likelihood():
    g = torch.Generator().manual_seed(4)
    Q = 4
    scores = torch.randn(3, Q, generator=g, dtype=torch.float64)
    dist = torch.rand(3, Q, generator=g, dtype=torch.float64)
    got_full = plackett_luce_nll(scores, dist)
    got_top2 = plackett_luce_nll(scores, dist, top_m=2)
    for r in range(3):
        s = scores[r].tolist()
        perms = list(itertools.permutations(range(Q)))
        assert abs(sum(_pl_prob(s, p) for p in perms) - 1.0) < 1e-9  # a distribution over orderings
        order = tuple(dist[r].argsort().tolist())
        assert abs(got_full[r].item() + math.log(_pl_prob(s, order))) < 1e-9
        # top-2 truncation = probability that the first two places are the two nearest, summed over the rest
        p_prefix = sum(_pl_prob(s, p) for p in perms if p[:2] == order[:2])
        assert abs(got_top2[r].item() + math.log(p_prefix)) < 1e-9


def test_confidence_loss_selects_nearest_candidate():
    scores = torch.tensor([[0.5, 2.0, -1.0]], dtype=torch.float64)
    dist = torch.tensor([[3.0, 1.0, 0.2]], dtype=torch.float64)
    expected = -(scores[0, 2] - torch.logsumexp(scores[0], 0))
    assert torch.allclose(confidence_loss(scores, dist)[0], expected)


def test_flow_interpolant_and_velocity_target():
    g = torch.Generator().manual_seed(5)
    a, y = torch.randn(2, 3, 5, 2, generator=g), torch.randn(2, 3, 5, 2, generator=g)
    t = torch.rand(2, 3, generator=g) * 0.9
    assert torch.allclose(interpolant(a, y, torch.zeros(2, 3)), a)
    assert torch.allclose(interpolant(a, y, torch.ones(2, 3)), y)
    h = 1e-3
    fd = (interpolant(a, y, t + h) - interpolant(a, y, t)) / h  # d X_t / dt
    assert torch.allclose(fd, velocity_target(a, y), atol=1e-2)
    assert torch.allclose(velocity_target(a, y), y - a)


def test_consistency_target_on_closed_form_fields():
    g = torch.Generator().manual_seed(6)
    x = torch.randn(4, 5, 2, generator=g, dtype=torch.float64)
    t = torch.rand(4, generator=g, dtype=torch.float64) * 0.5
    d = torch.tensor([0.5, 0.25, 0.125, 0.0625], dtype=torch.float64)
    lam = -0.8

    def exact_linear(x, t, d):  # exact finite-step displacement of dx/dt = lam x, per unit of d
        return ((torch.exp(lam * d) - 1) / d)[:, None, None] * x

    # The exact flow map is self-consistent: the two-half-step target equals the 2d step.
    assert torch.allclose(consistency_target(exact_linear, x, t, d), exact_linear(x, t, 2 * d))

    def exact_time(x, t, d):  # dx/dt = t, displacement over [t, t + d] per unit: t + d / 2
        return (t + d / 2)[:, None, None].expand_as(x)

    assert torch.allclose(consistency_target(exact_time, x, t, d), exact_time(x, t, 2 * d))

    def euler(x, t, d):  # a non-consistent field: s = (1 + d) x + t
        return (1 + d)[:, None, None] * x + t[:, None, None]

    s1 = (1 + d)[:, None, None] * x + t[:, None, None]
    x_mid = x + d[:, None, None] * s1
    s2 = (1 + d)[:, None, None] * x_mid + (t + d)[:, None, None]
    assert torch.allclose(consistency_target(euler, x, t, d), 0.5 * (s1 + s2))


def test_step_sampler_ranges():
    s = sample_steps((4000,), 0.3, 3, torch.device("cpu"), torch.Generator().manual_seed(7))
    cons = s.is_consistency
    assert abs(cons.float().mean().item() - 0.3) < 0.03
    assert set(s.d_half[cons].unique().tolist()) == {0.5, 0.25, 0.125}
    assert torch.equal(s.d_student[cons], 2 * s.d_half[cons])
    assert bool((s.t[cons] <= 1 - 2 * s.d_half[cons] + 1e-7).all()) and bool((s.t >= 0).all())
    assert bool((s.d_student[~cons] == 0).all()) and bool((s.t[~cons] <= 1).all())


def _objective_run(batch, pairing="wta", seed=0):
    model, teacher = student_and_teacher(pairing)
    obj = FlowsObjective(consistency_fraction=0.5, pairing=pairing)
    torch.manual_seed(seed)
    return obj(model, batch, teacher=teacher)


def test_invalid_future_steps_change_no_loss_term():
    batch = random_batch(seed=3)
    ref = _objective_run(batch)
    bad = dict(batch)
    fut = batch["target_future"].clone()
    fut[~batch["target_future_valid"]] = 1e4  # garbage where the future is invalid
    bad["target_future"] = fut
    for pairing in ("wta", "posterior", "uniform"):
        ref = _objective_run(batch, pairing)
        got = _objective_run(bad, pairing)
        for name in (*LOSS_NAMES, "total"):
            assert torch.allclose(ref[name], got[name], rtol=1e-5, atol=1e-6), (pairing, name)
    assert all(torch.isfinite(v) for v in ref.values())
    assert ref["cons"].item() > 0 and ref["flow"].item() > 0


def _pairing_case():
    from flows.model.flows_model import BaseSample
    from flows.model.prior import PriorOutput

    K, S, T = 3, 2, 4
    a = torch.arange(K * S, dtype=torch.float32).reshape(1, 1, K * S, 1, 1).expand(1, 1, K * S, T, 2).clone()
    mode = torch.arange(K).repeat_interleave(S).reshape(1, 1, K * S)
    prior = PriorOutput(torch.zeros(1, 1, K, T, 2), torch.zeros(1, 1, K, T, 2), torch.zeros(1, 1, K))
    slot = torch.arange(K * S).expand(1, 1, K * S)
    base = BaseSample(a, mode, slot, torch.zeros(1, 1, K * S), prior)
    nll = torch.tensor([[[5.0, 1.0, 3.0]]])  # mode 1 wins by NLL
    dist = torch.tensor([[[0.1, 0.2, 4.0, 3.0, 0.05, 7.0]]])  # its nearer sample is candidate 3
    return base, nll, dist


def test_pairing_choices():
    base, nll, dist = _pairing_case()
    model = FlowsModel.build(tiny_config()["model"])
    obj = FlowsObjective(pairing="wta")
    pa, pm, ps = obj._pair(model, base, nll, dist, None, None)
    assert pm.tolist() == [[[1]]] and ps.tolist() == [[[3]]] and torch.equal(pa[0, 0, 0], base.anchors[0, 0, 3])  # wta: winner mode, nearest sample
    obj = FlowsObjective(pairing="uniform")
    pa, pm, ps = obj._pair(model, base, nll, dist, None, None)
    assert torch.equal(pa, base.anchors) and torch.equal(pm, base.mode) and torch.equal(ps, base.slot)
    obj = FlowsObjective(pairing="posterior", tau_pair=1.0)
    g = torch.Generator().manual_seed(0)
    counts = torch.zeros(6)
    for _ in range(3000):
        pa, _, _ = obj._pair(model, base, nll, dist, None, g)
        counts[int(pa[0, 0, 0, 0, 0])] += 1
    assert torch.allclose(counts / 3000, torch.softmax(-dist[0, 0], 0), atol=0.03)


def test_student_teacher_context_gives_same_terms_when_teacher_is_student():
    batch = random_batch(seed=4)
    torch.manual_seed(0)
    model = FlowsModel.build(tiny_config()["model"])
    activate_field(model)
    model.eval()
    out = {}
    for mode in ("ema", "student"):
        torch.manual_seed(1)
        out[mode] = FlowsObjective(consistency_fraction=0.5, teacher_context=mode)(model, batch, teacher=model)
    for name in (*LOSS_NAMES, "total"):
        assert torch.allclose(out["ema"][name], out["student"][name], atol=1e-6), name
    assert out["ema"]["cons"].item() > 0


def test_consistency_target_token_override():
    x = torch.randn(3, 4, 2, dtype=torch.float64)
    t = torch.tensor([0.0, 0.2, 0.5], dtype=torch.float64)
    d = torch.tensor([0.125, 0.25, 0.125], dtype=torch.float64)
    tok = torch.tensor([0.0, 0.25, 0.0], dtype=torch.float64)

    def f(x, t, dd):  # the token changes the output; the update size must stay d
        return (1 + 3 * dd + t)[:, None, None] * x

    s1 = (1 + 3 * tok + t)[:, None, None] * x
    x_mid = x + d[:, None, None] * s1
    s2 = (1 + 3 * tok + t + d)[:, None, None] * x_mid
    assert torch.allclose(consistency_target(f, x, t, d, tok), 0.5 * (s1 + s2))


def test_mean_roughness_known_curves():
    t = torch.arange(10, dtype=torch.float64)
    mu = torch.zeros(1, 2, 2, 10, 2, dtype=torch.float64)
    mu[0, 0, 0, :, 0] = 3.0 * t + 1.0  # a straight line: no second difference
    mu[0, 0, 1, :, 0] = 0.5 * t**2  # second difference 1 at every step
    mu[0, 0, 1, :, 1] = torch.cos(math.pi * t)  # alternating +-1: second difference +-4
    mu[0, 1] = 7.0  # a padded target (mask False) contributes 0
    mask = torch.tensor([[True, False]])
    got = mean_roughness(mu, mask, power=1)
    expected_mode_1 = math.sqrt(1.0 + 16.0)
    assert torch.allclose(got, torch.tensor([[expected_mode_1 / 2, 0.0]], dtype=torch.float64), atol=1e-6)
    squared = mean_roughness(mu, mask, power=2)
    assert torch.allclose(squared, torch.tensor([[17.0 / 2, 0.0]], dtype=torch.float64), atol=1e-9)


def test_anchor_tau_moves_paired_starts_by_smooth_scaled_noise():
    from flows.model.flows_model import BaseSample
    from flows.model.prior import PriorOutput

    base, nll, dist = _pairing_case()
    K, T = 3, 40
    a = base.anchors[..., :1, :].expand(-1, -1, -1, T, -1).clone()
    log_sigma = torch.linspace(-1.0, 0.5, K)[None, None, :, None, None].expand(1, 1, K, T, 2).clone()
    prior = PriorOutput(torch.zeros(1, 1, K, T, 2), log_sigma, torch.zeros(1, 1, K))
    base = BaseSample(a, base.mode, base.slot, base.init_logit, prior)
    model = FlowsModel.build(tiny_config()["model"])
    pa0, pm0, ps0 = FlowsObjective(pairing="wta")._pair(model, base, nll, dist, None, None)
    obj = FlowsObjective(pairing="wta", anchor_tau=2.0, anchor_noise_control_points=8)
    pa, pm, ps = obj._pair(model, base, nll, dist, None, torch.Generator().manual_seed(0))
    assert torch.equal(pm, pm0) and torch.equal(ps, ps0)  # the noise changes the start, not the pairing
    eps = (pa - pa0) / (2.0 * math.exp(log_sigma[0, 0, 1, 0, 0].item()))  # winner mode 1's sigma
    assert eps.abs().max() > 0.1
    # eps * (the basis' per-step norm) is a cubic B-spline with 8 control points: its own projection.
    b = bspline_basis(8, T)
    curve = (eps * b.pow(2).sum(0).sqrt()[:, None])[0, 0, 0].T  # [2, T]
    torch.testing.assert_close(curve @ basis_projection(b), curve, atol=1e-4, rtol=0)
    white = FlowsObjective(pairing="uniform", anchor_tau=1.0, anchor_noise_control_points=0)
    pa_w, _, _ = white._pair(model, base, nll, dist, None, torch.Generator().manual_seed(0))
    assert pa_w.shape == base.anchors.shape and not torch.equal(pa_w, base.anchors)


def test_ade_is_the_mean_distance_over_valid_steps_in_any_layout_and_keeps_its_gradient():
    """ade against a per-element loop; the same values for a coordinate-major tensor (as the field emits) and with
    autograd, where d = 0 has a zero gradient."""
    from flows.losses.masking import ade

    torch.manual_seed(0)
    a = torch.randn(2, 3, 4, 7, 2, dtype=torch.float64) * 10
    b = torch.randn(2, 3, 1, 7, 2, dtype=torch.float64) * 10
    valid = torch.rand(2, 3, 1, 7) > 0.3
    valid[0, 0] = False  # no valid step: 0
    want = torch.zeros(2, 3, 4, dtype=torch.float64)
    for i, j, q in itertools.product(range(2), range(3), range(4)):
        steps = [t for t in range(7) if valid[i, j, 0, t]]
        if steps:
            want[i, j, q] = sum(math.hypot(*(a[i, j, q, t] - b[i, j, 0, t]).tolist()) for t in steps) / len(steps)
    torch.testing.assert_close(ade(a, b, valid), want, rtol=1e-12, atol=1e-12)
    coordinate_major = a.transpose(-1, -2).contiguous().transpose(-1, -2)
    assert not coordinate_major.is_contiguous()
    torch.testing.assert_close(ade(coordinate_major, b, valid), want, rtol=1e-12, atol=1e-12)
    x = a.clone().requires_grad_(True)
    with torch.no_grad():
        x[1, 1, 0] = b[1, 1, 0]  # distance 0 at every step of one candidate
    out = ade(x, b, valid)
    torch.testing.assert_close(out.detach(), ade(x.detach(), b, valid), rtol=1e-12, atol=1e-12)
    (grad,) = torch.autograd.grad(out.sum(), x)
    assert torch.isfinite(grad).all() and (grad[1, 1, 0] == 0).all()
