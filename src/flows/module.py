"""FlowsModule: the LightningModule of contracts §10 (objective, optimiser + schedule, EMA teacher)."""

from __future__ import annotations

import math

import lightning as L
import torch

from flows.checkpoint.model_kinds import register_model_kinds
from flows.losses.objective import LOSS_NAMES, FlowsObjective
from flows.model.ema import ema_update, make_ema, warmup_decay
from flows.model.flows_model import FlowsModel
from flows.model.predictor import PredictionSteps

OPTIMIZERS = ("adamw", "adam")
SCHEDULES = ("cosine", "multistep", "constant")
_OPTIM_DEFAULTS = {
    "name": "adamw", "lr": 1e-4, "weight_decay": 0.01, "betas": (0.9, 0.999), "schedule": "cosine",
    "warmup_steps": 1000, "milestones": (22, 24, 26, 28), "gamma": 0.5, "min_lr_ratio": 0.01,
    "total_steps": None, "ema_decay": 0.999, "ema_warmup": True,
}
_INFERENCE_DEFAULTS = {"steps": 1, "tau": 0.0, "use_ema": True, "compile": False, "compile_encoder": "auto"}


def _with_defaults(section: str, given: dict | None, defaults: dict) -> dict:
    given = dict(given or {})
    unknown = set(given) - set(defaults)
    if unknown:
        raise ValueError(f"{section}: unknown keys {sorted(unknown)} (expected a subset of {sorted(defaults)})")
    return {**defaults, **given}


class FlowsModule(PredictionSteps, L.LightningModule):
    """Trains FlowsModel with the full objective; EMA weights teach consistency and evaluate."""

    def __init__(self, model: dict, loss: dict, optim: dict, inference: dict, normalization: dict | None = None) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.optim_cfg = _with_defaults("optim", optim, _OPTIM_DEFAULTS)
        self.inference_cfg = _with_defaults("inference", inference, _INFERENCE_DEFAULTS)
        if self.optim_cfg["name"] not in OPTIMIZERS:
            raise ValueError(f"optim.name: expected one of {OPTIMIZERS}, got {self.optim_cfg['name']!r}")
        if self.optim_cfg["schedule"] not in SCHEDULES:
            raise ValueError(f"optim.schedule: expected one of {SCHEDULES}, got {self.optim_cfg['schedule']!r}")
        self.model = FlowsModel.build(dict(model), normalization)
        self.objective = FlowsObjective.from_config(loss, model)
        # The field is queried only on the step tokens its objective trains (saved in the weights).
        if self.model.field_enabled:
            self.model.set_step_tokens(self.objective.trained_step_tokens())
        self.ema_model = make_ema(self.model)
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))

    @classmethod
    def from_hyper_parameters(cls, hparams: dict) -> FlowsModule:
        """The module a checkpoint's `hyper_parameters` describe (model, loss, optim, inference, normalization)."""
        return cls(model=dict(hparams["model"]), loss=dict(hparams["loss"]), optim=dict(hparams["optim"]),
                   inference=dict(hparams["inference"]), normalization=hparams.get("normalization"))

    # ---------------------------------------------------------------- training
    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        """Every loss term logged as loss/<name>; returns loss/total."""
        self.ema_model.eval()  # the teacher never uses dropout
        losses = self.objective(self.model, batch, teacher=self.ema_model, tau=float(self.inference_cfg["tau"]))
        bs = int(batch["target_mask"].shape[0])
        for name in (*LOSS_NAMES, "total"):
            self.log(f"loss/{name}", losses[name].detach(), batch_size=bs, on_step=True, on_epoch=False,
                     prog_bar=name == "total")
        return losses["total"]

    def optimizer_step(self, *args, **kwargs) -> None:
        """Optimiser step, then the EMA update (once per optimiser step)."""
        super().optimizer_step(*args, **kwargs)
        decay = float(self.optim_cfg["ema_decay"])
        if self.optim_cfg["ema_warmup"]:
            decay = warmup_decay(decay, int(self.ema_updates))
        ema_update(self.ema_model, self.model, decay)
        self.ema_updates += 1

    def configure_optimizers(self):
        """AdamW/Adam and a per-step LambdaLR: linear warm-up then cosine / multistep halving / constant."""
        cfg = self.optim_cfg
        params = [p for p in self.model.parameters() if p.requires_grad]
        cls = torch.optim.AdamW if cfg["name"] == "adamw" else torch.optim.Adam
        opt = cls(params, lr=float(cfg["lr"]), weight_decay=float(cfg["weight_decay"]), betas=tuple(cfg["betas"]))
        total, per_epoch = self._schedule_lengths()
        lr_lambda = make_lr_lambda(cfg["schedule"], int(cfg["warmup_steps"]), total, per_epoch,
                                   tuple(cfg["milestones"]), float(cfg["gamma"]), float(cfg["min_lr_ratio"]))
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def _schedule_lengths(self) -> tuple[int, int]:
        if self.optim_cfg["total_steps"] is not None:
            total = int(self.optim_cfg["total_steps"])
            epochs = getattr(getattr(self, "_trainer", None), "max_epochs", None) or 1
        else:
            trainer = self._trainer
            if trainer is None:
                raise ValueError("optim.total_steps must be set when configuring optimisers without a Trainer")
            total = int(trainer.estimated_stepping_batches)
            epochs = trainer.max_epochs if trainer.max_epochs and trainer.max_epochs > 0 else 1
        return max(total, 1), max(total // max(epochs, 1), 1)

    # ---------------------------------------------------------------- evaluation
    def eval_model(self) -> FlowsModel:
        """EMA weights when inference.use_ema, else the raw weights (torch.compile'd on first use when inference.compile,
        the encoder as inference.compile_encoder says: `flows.model.compile.inference_skip`)."""
        model = self.ema_model if self.inference_cfg["use_ema"] else self.model
        if self.inference_cfg["compile"]:
            from flows.model.compile import compile_model, inference_skip, is_compiled

            if not is_compiled(model):
                compile_model(model, skip=inference_skip(model, self.inference_cfg["compile_encoder"]))
        return model


def make_lr_lambda(
    schedule: str, warmup_steps: int, total_steps: int, steps_per_epoch: int,
    milestones: tuple[int, ...], gamma: float, min_lr_ratio: float,
):
    """Multiplier of the base lr at optimiser step s (milestones are epochs)."""

    def lr_lambda(step: int) -> float:
        warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
        if schedule == "constant":
            return warm
        if schedule == "multistep":
            epoch = step // steps_per_epoch
            return warm * gamma ** sum(epoch >= m for m in milestones)
        progress = min(1.0, max(0.0, (step - warmup_steps) / max(total_steps - warmup_steps, 1)))
        return warm * (min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress)))

    return lr_lambda


register_model_kinds(FlowsModule.from_hyper_parameters)  # the `training` and `inference` checkpoint kinds
