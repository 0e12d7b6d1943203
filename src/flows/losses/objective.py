"""The full FlowS objective L = L_prior + L_step + lambda_rank L_PL + lambda_conf L_conf (paper eqs. 12 and 18)."""

from __future__ import annotations

import torch

from flows.data.collate import select_scenes
from flows.losses.flow_matching import (
    consistency_step_tokens,
    consistency_target,
    interpolant,
    sample_steps,
    velocity_target,
)
from flows.losses.masking import ade, masked_mean, per_step_mean
from flows.losses.prior_losses import (
    diversity_hinge,
    mean_roughness,
    mixture_kl,
    mode_nll,
    negative_entropy,
    responsibilities,
)
from flows.losses.ranking import confidence_loss, plackett_luce_nll
from flows.model.context import SceneContext
from flows.model.flows_model import OBJECTIVE_FIELD_KEYS, FlowsModel
from flows.model.prior import smooth_noise
from flows.model.scene_geometry import SceneGeometry

PAIRINGS = ("wta", "posterior", "uniform")
LOSS_NAMES = ("nll", "mix", "ent", "div", "smooth", "flow", "cons", "jump", "rank", "conf")


def _detached(ctx: SceneContext) -> SceneContext:
    return ctx.map(torch.Tensor.detach)


class FlowsObjective:
    """Computes every loss term on a batch; the weights are the `loss` config section."""

    def __init__(
        self,
        lambda_nll: float = 1.0,
        lambda_mix: float = 1.0,
        lambda_ent: float = 0.01,
        lambda_div: float = 0.1,
        lambda_smooth: float = 0.3,
        smooth_power: int = 2,
        lambda_flow: float = 1.0,
        lambda_cons: float = 1.0,
        lambda_jump: float = 0.0,
        lambda_rank: float = 0.1,
        lambda_conf: float = 1.0,
        tau_mix: float = 1.0,
        div_margin: float = 3.0,
        consistency_fraction: float = 0.25,
        consistency_levels: int = 5,
        rank_top_m: int | None = None,
        teacher_context: str = "ema",
        consistency_base: str = "velocity",
        field_context_grad: bool = True,
        consistency: bool = True,
        pairing: str = "posterior",
        tau_pair: float = 1.0,
        anchor_tau: float = 0.0,
        anchor_noise_control_points: int = 8,
    ) -> None:
        if consistency_base not in ("velocity", "field"):
            raise ValueError(f"loss.consistency_base: expected 'velocity' or 'field', got {consistency_base!r}")
        if teacher_context not in ("ema", "student"):
            raise ValueError(f"loss.teacher_context: expected 'ema' or 'student', got {teacher_context!r}")
        if pairing not in PAIRINGS:
            raise ValueError(f"model.field.pairing: expected one of {PAIRINGS}, got {pairing!r}")
        # Training-only switches (config keys model.field.consistency / pairing / tau_pair): which
        # anchor a ground truth trains (docs/decisions.md, pairing) and whether L_cons is on.
        self.consistency, self.pairing, self.tau_pair = bool(consistency), pairing, float(tau_pair)
        if tau_mix <= 0 or div_margin <= 0:
            raise ValueError(f"loss: tau_mix ({tau_mix}) and div_margin ({div_margin}) must be > 0")
        if smooth_power not in (1, 2):
            raise ValueError(f"loss.smooth_power: expected 1 or 2, got {smooth_power}")
        self.smooth_power = int(smooth_power)
        if anchor_tau < 0 or (anchor_tau > 0 and 0 < anchor_noise_control_points < 4):
            raise ValueError(f"loss: anchor_tau must be >= 0 (got {anchor_tau}) and anchor_noise_control_points 0 "
                             f"(white noise) or >= 4 (cubic B-spline), got {anchor_noise_control_points}")
        # Training-only temperature of the paired starts: the field learns from starts off the prior's
        # mean (smooth in time with num_control > 0), while candidates and scorer see inference's tau.
        self.anchor_tau, self.anchor_noise_control_points = float(anchor_tau), int(anchor_noise_control_points)
        self.weights = {
            "nll": lambda_nll, "mix": lambda_mix, "ent": lambda_ent, "div": lambda_div, "smooth": lambda_smooth,
            "flow": lambda_flow, "cons": lambda_cons, "jump": lambda_jump, "rank": lambda_rank, "conf": lambda_conf,
        }
        self.tau_mix, self.div_margin = tau_mix, div_margin
        self.consistency_fraction, self.consistency_levels = consistency_fraction, consistency_levels
        self.rank_top_m = rank_top_m
        # 'ema': the teacher is the whole EMA network (its own encoder pass); 'student': the EMA
        # field on the student's (detached) context, which saves one encoder pass per step.
        self.teacher_context = teacher_context
        # 'velocity': at the smallest level d = 1/2^m the teacher is queried with the d = 0 token
        # (two Euler steps of v), so the bootstrap rests on the flow-matched field; 'field': eq. 17
        # literally, s(., d) at every level (the smallest d is then never trained directly).
        self.consistency_base = consistency_base
        # False: L_flow / L_cons train the field only, not the shared encoder through its context.
        self.field_context_grad = field_context_grad

    @classmethod
    def from_config(cls, loss: dict | None, model: dict | None) -> FlowsObjective:
        """The objective of a run: the `loss` section plus the training-only keys of `model.field`."""
        field = dict((model or {}).get("field") or {})
        return cls(**dict(loss or {}), **{k: field[k] for k in OBJECTIVE_FIELD_KEYS if k in field})

    def trained_step_tokens(self) -> tuple[float, ...]:
        """Every step token the field is trained on: 0 (L_flow) and, with L_cons, the student's jumps 2d."""
        return (0.0, *consistency_step_tokens(self.consistency_levels)) if self.consistency else (0.0,)

    def _pair(self, model: FlowsModel, base, nll, dist_m, cand_dist_m, generator):
        """Which starts carry L_flow / L_cons (docs/decisions.md, pairing) -> (starts [B, N, P, T, 2], mode, slot [B, N, P])."""
        a, mode, slot = base.anchors.detach(), base.mode, base.slot
        B, N, Q, T, _ = a.shape
        if base.prior is None:
            # Gaussian CFM with query identity (eqs. 1-3 and the decoder's N_q queries, eq. 20): each
            # target draws one N(0, I) start per candidate slot (`base`); the slot whose current
            # one-step prediction lands nearest the ground truth is trained on it (winner-take-all, as
            # multi-shot decoders assign queries), so slots specialise and one step gives Q hypotheses.
            idx = cand_dist_m.argmin(-1, keepdim=True)  # [B, N, 1]
        elif self.pairing == "uniform":
            idx = None
        elif self.pairing == "wta":
            # Winner mode by NLL, then its sample nearest the ground truth.
            k_star = nll.argmin(-1)  # [B, N]
            score = dist_m.masked_fill(mode != k_star[..., None], float("inf"))
            idx = score.argmin(-1, keepdim=True)
        else:  # posterior: anchor drawn with probability softmax(-dist / tau_pair)
            probs = torch.softmax(-dist_m / self.tau_pair, -1).reshape(B * N, Q)
            idx = torch.multinomial(probs, 1, generator=generator).reshape(B, N, 1)
        if idx is None:
            pa, pmode, pslot = a, mode, slot
        else:
            pa = torch.gather(a, 2, idx[..., None, None].expand(-1, -1, -1, T, 2))
            pmode, pslot = torch.gather(mode, 2, idx), torch.gather(slot, 2, idx)
        if self.anchor_tau > 0 and base.prior is not None:
            gather = pmode[..., None, None].expand(-1, -1, -1, T, 2)
            sigma = torch.gather(base.prior.log_sigma.detach().exp(), 2, gather)  # [B, N, P, T, 2]
            if self.anchor_noise_control_points > 0:
                eps = smooth_noise(pa.shape, self.anchor_noise_control_points, generator, pa.device, pa.dtype)
            else:
                eps = torch.randn(pa.shape, generator=generator, device=pa.device, dtype=pa.dtype)
            pa = pa + self.anchor_tau * sigma * eps
        return pa, pmode, pslot

    @torch.no_grad()
    def consistency_target(
        self,
        teacher: FlowsModel,
        batch: dict,
        ctx: SceneContext,
        x_t: torch.Tensor,
        steps,
        pslot: torch.Tensor,
        start: torch.Tensor,
        cons_pairs: torch.Tensor,
        s: torch.Tensor,
        geometry: SceneGeometry | None = None,
    ) -> torch.Tensor:
        """Eq. 17 target by the teacher, computed only where L_cons reads it -> [B, N, P, T, 2].

        Only the pairs in cons_pairs [B, N, P] go through the teacher's field, and (teacher_context
        'ema') only the scenes holding one go through its encoder: scenes are encoded independently
        and candidates never see each other, so this equals the full pass restricted to those
        pairs. Elsewhere the target is the student's own (detached) output: zero error, and the
        loss masks it out anyway. Selecting the pairs costs one host sync. `geometry`, the batch's
        weight-free neighbourhoods as the student used them, saves the teacher recomputing them.
        """
        target = s.detach().clone()
        b, n, q = cons_pairs.nonzero(as_tuple=True)  # [R] each
        if b.numel() == 0:
            return target
        if self.teacher_context == "ema":
            B = cons_pairs.shape[0]
            scenes = torch.unique(b)  # sorted
            if scenes.numel() < B:
                sub_geometry = None if geometry is None else geometry.select_scenes(scenes)
                tctx = teacher.encode(select_scenes(batch, scenes, B), sub_geometry)
                b_ctx = torch.searchsorted(scenes, b)  # row of each pair's scene in the sub-batch
            else:
                tctx, b_ctx = teacher.encode(batch, geometry), b
        else:
            tctx, b_ctx = _detached(ctx), b
        # One row per pair: B' = R scenes of one target with one candidate each.
        if self.teacher_context == "ema":
            tctx.traj_mean, tctx.traj_std = ctx.traj_mean, ctx.traj_std  # per target: the same for both
        pair_ctx = tctx.per_target(lambda x: x[b_ctx, n][:, None])  # [R, 1, ...]
        d_half = steps.d_half[b, n, q][:, None, None]  # [R, 1, 1]
        d_token = d_half
        if self.consistency_base == "velocity":
            smallest = 0.5**self.consistency_levels
            d_token = torch.where(d_half <= smallest, torch.zeros_like(d_token), d_token)
        slot = pslot[b, n, q][:, None, None]
        pair_start = start[b, n, q][:, None, None]  # [R, 1, 1, T, 2]
        pair_target = consistency_target(
            lambda x, t, d: teacher.field(x, t, d, slot, pair_ctx, pair_start),
            x_t[b, n, q][:, None, None],  # [R, 1, 1, T, 2]
            steps.t[b, n, q][:, None, None],
            d_half,
            d_token,
        )
        target[b, n, q] = pair_target[:, 0, 0]
        return target

    def __call__(
        self,
        model: FlowsModel,
        batch: dict,
        teacher: FlowsModel | None = None,
        tau: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Returns every term by name (LOSS_NAMES, unweighted) and 'total' (weighted sum)."""
        target_type = batch["target_type"]
        y_m = batch["target_future"]  # [B, N, T, 2] metres, target frame
        valid = batch["target_future_valid"] & batch["target_mask"][..., None]  # [B, N, T]
        sup = valid.any(-1)  # [B, N] targets that supervise anything
        y = model.normalizer.normalize(y_m, target_type)
        geometry = model.geometry(batch)  # weight-free: shared with the teacher below
        ctx = model.encode(batch, geometry)
        base = model.base(ctx, tau, generator)
        zero = y.new_zeros(())
        losses = dict.fromkeys(LOSS_NAMES, zero)
        q_valid = valid[:, :, None].expand(-1, -1, base.anchors.shape[2], -1)
        dist_anchor = ade(model.normalizer.denormalize(base.anchors.detach(), target_type), y_m[:, :, None], q_valid)

        nll = None
        if base.prior is not None:
            p = base.prior
            nll = mode_nll(p.mu, p.log_sigma, y, valid)  # [B, N, K]
            losses["nll"] = masked_mean(nll.min(-1).values, sup)
            losses["mix"] = masked_mean(mixture_kl(nll, p.logits, self.tau_mix), sup)
            losses["ent"] = masked_mean(negative_entropy(p.log_sigma, valid, responsibilities(nll, self.tau_mix)), sup)
            mu_m = model.normalizer.denormalize(p.mu, target_type)
            losses["div"] = masked_mean(diversity_hinge(mu_m, self.div_margin), batch["target_mask"])
            losses["smooth"] = masked_mean(mean_roughness(mu_m, batch["target_mask"], self.smooth_power), batch["target_mask"])

        # The candidates exactly as one-step inference builds them (d = 1, no gradient): they train
        # the scorer below and pick the trained slot of a Gaussian base.
        with torch.no_grad():
            cand = model.refine(base.anchors.detach(), base.slot, ctx, steps=1)
        dist = ade(model.normalizer.denormalize(cand, target_type), y_m[:, :, None], q_valid)  # [B, N, Q]

        if model.field is not None:
            pa, pmode, pslot = self._pair(model, base, nll, dist_anchor, dist, generator)
            P = pa.shape[2]
            p_valid = valid[:, :, None].expand(-1, -1, P, -1)
            y_fill = torch.where(p_valid[..., None], y[:, :, None], pa)  # invalid steps stay on the anchor
            use_cons = self.consistency and teacher is not None and self.weights["cons"] > 0
            steps = sample_steps(pa.shape[:3], self.consistency_fraction if use_cons else 0.0,
                                 self.consistency_levels, y.device, generator)
            x_t = interpolant(pa, y_fill, steps.t)
            fctx = ctx if self.field_context_grad else _detached(ctx)
            s = model.field(x_t, steps.t, steps.d_student, pslot, fctx, pa)  # [B, N, P, T, 2]
            pair_sup = sup[..., None].expand(-1, -1, P)
            # An endpoint field's errors are weighted into errors of its predicted end (1 - t)^2 (s - u)^2.
            weight = model.field.loss_weight(steps.t)  # [B, N, P]
            flow_err = weight * per_step_mean((s - velocity_target(pa, y_fill)) ** 2, p_valid)
            losses["flow"] = masked_mean(flow_err, pair_sup & ~steps.is_consistency)
            if use_cons:
                cons_pairs = pair_sup & steps.is_consistency  # [B, N, P]
                with torch.no_grad():
                    shared = geometry if teacher.geometry_key == model.geometry_key else None
                    target = self.consistency_target(teacher, batch, ctx, x_t, steps, pslot, pa, cons_pairs, s, shared)
                cons_err = weight * per_step_mean((s - target) ** 2, p_valid)
                losses["cons"] = masked_mean(cons_err, cons_pairs)
                # The conditional path is straight, so its exact displacement over any jump is Y - A:
                # regressing the jumps on it too grounds every level at once, where the bootstrap
                # alone reaches d = 1 only through m EMA-teacher levels (a lag of m EMA horizons).
                losses["jump"] = masked_mean(flow_err, cons_pairs)

        conf, selection = model.score(cand, base.init_logit.detach(), ctx)
        losses["rank"] = masked_mean(plackett_luce_nll(selection, dist, self.rank_top_m), sup)
        losses["conf"] = masked_mean(confidence_loss(conf, dist), sup)
        losses["total"] = sum(self.weights[k] * losses[k] for k in LOSS_NAMES)
        return losses
