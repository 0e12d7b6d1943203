"""FlowsModel: encoder -> prior anchors (or N(0, I)) -> displacement field steps -> scoring -> NMS."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from flows.model.context import SceneContext
from flows.model.displacement_field import DisplacementField
from flows.model.linear import set_cpu_gemm
from flows.model.native_kernels import set_cpu_kernels
from flows.model.nms import nms
from flows.model.normalizer import TrajectoryNormalizer
from flows.model.prior import LearnedPrior, PriorOutput, anchors
from flows.model.scene_geometry import SceneGeometry
from flows.model.scoring import ScoringHead

# Keys of `model.field` that configure training, not the network: read by the objective
# (FlowsObjective.from_config), skipped when building the model. Config keys users write stay valid.
OBJECTIVE_FIELD_KEYS = ("consistency", "pairing", "tau_pair")
# Step tokens of a field trained by flow matching only: the velocity v = s(., 0) (eqs. 2-4).
VELOCITY_TOKENS = (0.0,)
MAX_STEP_TOKENS = 16  # capacity of the saved trained-token set (padded with -1)


@dataclass
class BaseSample:
    """Starting points of the flow for every candidate, in normalised space."""

    anchors: torch.Tensor  # [B, N, Q, T, 2]
    mode: torch.Tensor  # [B, N, Q] int, -1 for the Gaussian base
    slot: torch.Tensor  # [B, N, Q] int: the candidate's query identity q in [0, Q)
    init_logit: torch.Tensor  # [B, N, Q] log pi_k of the candidate's mode (0 for the Gaussian base)
    prior: PriorOutput | None


class FlowsModel(nn.Module):
    """The whole predictor; `predict` is the inference path of contracts §5."""

    def __init__(
        self,
        encoder: nn.Module,
        prior: LearnedPrior | None,
        field: DisplacementField | None,
        scoring: ScoringHead,
        normalizer: TrajectoryNormalizer,
        num_modes: int = 6,
        future_steps: int = 80,
        samples: int = 1,
        nms_args: dict | None = None,
        step_tokens: tuple[float, ...] | list[float] | None = None,
        cpu_gemm: str = "onednn",
        cpu_kernels: str = "native",
    ) -> None:
        super().__init__()
        # A disabled part is None (no unused parameters under DDP).
        prior_enabled, field_enabled = prior is not None, field is not None
        if not (prior_enabled or field_enabled):
            raise ValueError("model: prior.enabled and field.enabled cannot both be false (nothing would predict)")
        if samples < 1:
            raise ValueError(f"model.prior.samples must be >= 1, got {samples}")
        self.encoder, self.prior, self.field, self.scoring = encoder, prior, field, scoring
        self.normalizer = normalizer
        self.samples, self.num_modes, self.future_steps = samples, num_modes, future_steps
        self.prior_enabled, self.field_enabled = prior_enabled, field_enabled
        self.nms_args = dict(nms_args or {})
        # The step tokens d the field was trained on, saved with the weights so that inference and
        # analyses never query an untrained token (issue 17). Set by the training module from its
        # objective (FlowsModule); a bare model assumes velocity only.
        self.register_buffer("trained_step_tokens", torch.full((MAX_STEP_TOKENS,), -1.0))
        self.set_step_tokens(VELOCITY_TOKENS if step_tokens is None else step_tokens)
        # float32 CPU products by oneDNN or the BLAS (flows.model.linear; held by the layers, not in the state dict)
        set_cpu_gemm(self, cpu_gemm)
        # C kernels or torch ops on CPU (flows.model.native_kernels; also not in the state dict)
        set_cpu_kernels(self, cpu_kernels)

    def set_step_tokens(self, tokens) -> None:
        """Record the step tokens the field is trained on (0 = velocity; d > 0 = a step-consistent jump)."""
        tokens = sorted({float(t) for t in tokens})
        if not tokens or tokens[0] != 0.0 or len(tokens) > MAX_STEP_TOKENS or any(t < 0 or t > 1 for t in tokens):
            raise ValueError(f"step tokens must include 0, lie in [0, 1] and number <= {MAX_STEP_TOKENS}; got {tokens}")
        buf = torch.full((MAX_STEP_TOKENS,), -1.0)
        buf[: len(tokens)] = torch.tensor(tokens)
        self.trained_step_tokens.copy_(buf)

    @property
    def step_tokens(self) -> tuple[float, ...]:
        """The trained step tokens, ascending (always 0 first)."""
        return tuple(float(t) for t in self.trained_step_tokens.tolist() if t >= 0)

    @property
    def step_consistent(self) -> bool:
        """True when the field was trained on jumps d > 0 (L_cons), False for a velocity-only (flow-matching) field."""
        return len(self.step_tokens) > 1

    def step_token(self, d: float) -> float:
        """The token a jump of size d is queried with: d itself for a step-consistent field, 0 for a velocity field.

        Raises ValueError naming the trained set when d is a jump the field never learnt.
        """
        if not self.step_consistent:
            return 0.0
        for tok in self.step_tokens:
            if abs(tok - d) <= 1e-6:
                return tok
        raise ValueError(
            f"step size d = {d:g} was never trained: this field knows jumps {[t for t in self.step_tokens if t > 0]} "
            f"(and the velocity d = 0); use inference.steps in {self._jump_counts()} or retrain with more "
            f"loss.consistency_levels")

    def _jump_counts(self) -> list[int]:
        """The inference.steps values a step-consistent field answers with trained jumps 1/n."""
        return sorted(round(1 / t) for t in self.step_tokens if t > 0 and abs(1 / t - round(1 / t)) < 1e-6)

    def step_field(self, x: torch.Tensor, t: torch.Tensor, d: float, slot: torch.Tensor, ctx: SceneContext,
                   start: torch.Tensor | None = None) -> torch.Tensor:
        """s(x, t, token(d)) [B, N, Q, T, 2]: the displacement per unit step for a jump of size d (trained tokens only);
        `start` is the path's start X_0 (the anchor), which a start-conditioned field reads."""
        tok = self.step_token(float(d))
        return self.field(x, t, torch.full_like(t, tok), slot, ctx, start)

    @property
    def num_candidates(self) -> int:
        """Q = K * S."""
        return self.num_modes * self.samples

    @classmethod
    def build(cls, model: dict, normalization: dict | None = None) -> FlowsModel:
        """Builds from the `model` config section (keys = constructor arguments, see configs/model/flows.yaml)."""
        from flows.model.encoder import SceneEncoder

        cfg = {k: dict(model.get(k) or {}) for k in ("encoder", "prior", "field", "scoring", "nms", "normalizer")}
        unknown = set(model) - set(cfg) - {"cpu_gemm", "cpu_kernels"}
        if unknown:
            raise ValueError(f"model: unknown keys {sorted(unknown)} (expected {sorted([*cfg, 'cpu_gemm', 'cpu_kernels'])})")
        encoder = SceneEncoder(**cfg["encoder"])
        d = encoder.d_model
        prior_cfg, field_cfg = cfg["prior"], cfg["field"]
        prior_enabled = bool(prior_cfg.pop("enabled", True))
        samples = int(prior_cfg.pop("samples", 1))
        field_enabled = bool(field_cfg.pop("enabled", True))
        for key in OBJECTIVE_FIELD_KEYS:
            field_cfg.pop(key, None)
        future_steps = int(prior_cfg.get("future_steps", 80))
        num_modes = int(prior_cfg.get("num_modes", 6))
        prior = LearnedPrior(context_dim=d, **prior_cfg) if prior_enabled else None
        if field_enabled and int(field_cfg.get("path_neighbors", 0)) > 0 and encoder.pool_size == 0:
            raise ValueError("model.field.path_neighbors > 0 needs model.encoder.pool_size > 0 (the tokens it searches)")
        field = (
            DisplacementField(context_dim=d, num_candidates=num_modes * samples, future_steps=future_steps, **field_cfg)
            if field_enabled
            else None
        )
        scoring = ScoringHead(context_dim=d, future_steps=future_steps, **cfg["scoring"])
        return cls(
            encoder, prior, field, scoring, TrajectoryNormalizer.from_manifest(normalization, future_steps, **cfg["normalizer"]),
            num_modes=num_modes, future_steps=future_steps, samples=samples,
            nms_args=cfg["nms"], cpu_gemm=str(model.get("cpu_gemm", "onednn")),
            cpu_kernels=str(model.get("cpu_kernels", "native")),
        )

    def geometry(self, batch: dict) -> SceneGeometry:
        """The encoder's weight-free neighbourhoods of a batch (shareable: `geometry_key`)."""
        return self.encoder.geometry(batch)

    @property
    def geometry_key(self) -> tuple:
        """Models with equal keys can share one `geometry(batch)` (SceneEncoder.geometry_key)."""
        return self.encoder.geometry_key

    @property
    def geometry_kernels(self) -> str:
        """Which neighbour search `geometry(batch)` runs on CPU: the encoder's `cpu_kernels` (same values either way)."""
        return self.encoder.cpu_kernels

    def encode(self, batch: dict, geometry: SceneGeometry | None = None) -> SceneContext:
        """Scene encoder pass (+ each target's trajectory normalisation); `geometry` is computed here when None."""
        if geometry is None:
            # outside the encoder's forward, so that a compiled encoder has one graph for training (which passes
            # the geometry it shares with the teacher) and prediction, and the search runs its CPU kernels
            geometry = self.geometry(batch)
        ctx = self.encoder(batch, geometry)
        ctx.traj_mean, ctx.traj_std = self.normalizer.stats(batch["target_type"])  # [B, N, T, 2] each
        return ctx

    def base(self, ctx: SceneContext, tau: float, generator: torch.Generator | None = None) -> BaseSample:
        """Anchors from the prior (eq. 7), or K*S samples of N(0, I) when the prior is disabled."""
        c = ctx.target_context
        B, N, _ = c.shape
        Q, T = self.num_candidates, self.future_steps
        slot = torch.arange(Q, device=c.device).expand(B, N, Q)
        if not self.prior_enabled:
            z = torch.randn((B, N, Q, T, 2), generator=generator, device=c.device, dtype=c.dtype)
            mode = torch.full((B, N, Q), -1, dtype=torch.long, device=c.device)
            return BaseSample(z, mode, slot, torch.zeros(B, N, Q, device=c.device, dtype=c.dtype), None)
        out = self.prior(c)
        a, mode = anchors(out, tau, self.samples, generator)
        init = torch.gather(torch.log_softmax(out.logits, -1), 2, mode)
        return BaseSample(a, mode, slot, init, out)

    def refine(self, x: torch.Tensor, slot: torch.Tensor, ctx: SceneContext, steps: int = 1) -> torch.Tensor:
        """n equal steps X <- X + (1/n) s(X, i/n, token) [B, N, Q, T, 2] (eq. 19 for n = 1: Y = A + s(A, 0, 1)).

        token = 1/n for a step-consistent field, 0 (Euler steps of the velocity v, eqs. 2-4) for a
        field trained by flow matching only; a jump never trained is an error (`step_token`).
        """
        if not self.field_enabled:
            return x
        if steps < 1:
            raise ValueError(f"inference.steps must be >= 1, got {steps}")
        h = 1.0 / steps
        self.step_token(h)  # fail before any work
        start = x
        for i in range(steps):
            t = torch.full(x.shape[:3], i * h, device=x.device, dtype=x.dtype)
            x = x + h * self.step_field(x, t, h, slot, ctx, start)
        return x

    def score(self, candidates: torch.Tensor, init_logit: torch.Tensor, ctx: SceneContext) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (conf_logit, selection logit = initial log pi + rank residual), both [B, N, Q]."""
        conf, rank = self.scoring(candidates, init_logit, ctx)
        return conf, init_logit + rank

    def select(self, candidates_m: torch.Tensor, conf: torch.Tensor, selection: torch.Tensor) -> dict:
        """NMS ordered by the selection logit; probabilities from the confidence head over the kept 6."""
        traj, _, index = nms(candidates_m, selection, **self.nms_args)
        prob = torch.gather(conf, 2, index).softmax(-1)
        return {"trajectory": traj, "score": prob, "index": index}

    def candidates(
        self,
        batch: dict,
        steps: int = 1,
        tau: float = 0.0,
        generator: torch.Generator | None = None,
        geometry: SceneGeometry | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Scored candidates: (candidates [B, N, Q, T, 2] metres, target frame; conf_logit [B, N, Q]; selection logit [B, N, Q]).

        Only valid targets go through the prior, the field and the scorer (each target is its own
        row: they never see each other); padded targets get zeros. One host sync per call.
        """
        ctx = self.encode(batch, geometry)
        mask = batch["target_mask"]  # [B, N]
        B, N = mask.shape
        rows = mask.reshape(-1).nonzero().squeeze(1)  # [R] valid (scene, target) pairs, scene-major
        if rows.numel() == 0:  # nothing to predict (a batch of padding only)
            zeros = ctx.target_context.new_zeros(B, N, self.num_candidates)
            return zeros.new_zeros(B, N, self.num_candidates, self.future_steps, 2), zeros, zeros.clone()

        def per_target(x: torch.Tensor) -> torch.Tensor:
            return x.reshape(B * N, 1, *x.shape[2:])[rows]  # [R, 1, ...]

        def scattered(x: torch.Tensor) -> torch.Tensor:
            full = x.new_zeros(B * N, *x.shape[2:])
            full[rows] = x[:, 0]
            return full.reshape(B, N, *x.shape[2:])

        packed = ctx.per_target(per_target)  # [R, 1, ...] per-target parts only
        base = self.base(packed, tau, generator)
        cand = self.refine(base.anchors, base.slot, packed, steps)
        conf, selection = self.score(cand, base.init_logit, packed)
        cand_m = self.normalizer.denormalize(cand, batch["target_type"].reshape(B * N, 1)[rows])  # [R, 1, Q, T, 2]
        return scattered(cand_m), scattered(conf), scattered(selection)

    @torch.no_grad()
    def predict(self, batch: dict, steps: int = 1, tau: float = 0.0, generator: torch.Generator | None = None) -> dict:
        """Contracts §5: trajectory [B, N, 6, T, 2] metres (target frame), score [B, N, 6], candidates, candidate_score."""
        cand_m, conf, selection = self.candidates(batch, steps, tau, generator)
        out = self.select(cand_m, conf, selection)
        out.update(candidates=cand_m, candidate_score=selection, candidate_conf=conf)
        return out
