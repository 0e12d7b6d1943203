"""Build a run from a config: DataModule, FlowsModule, callbacks, loggers, Trainer; fit and finetune.

Every run writes into `run.dir`: `config.yaml` (resolved), `checkpoints/last.ckpt` (periodically,
at the end of fit and on SIGTERM/SIGUSR1), `checkpoints/best.ckpt` (on `callbacks.checkpoint.monitor`),
`export/flows.ckpt` (inference checkpoint, end of fit) and `export/best.ckpt` (on each new best),
`plots/`, `logs/` (CSV, one `version_i` per launch) and `wandb/`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, Logger
from lightning.pytorch.utilities.rank_zero import rank_zero_info, rank_zero_only
from omegaconf import DictConfig

from flows.config import ConfigError, save_config, to_dict

CHECKPOINTS = "checkpoints"
LAST = "last.ckpt"
BEST = "best.ckpt"
EXPORT_DIR = "export"
EXPORT_FINAL = "flows.ckpt"
EXPORT_BEST = "best.ckpt"


@dataclass
class RunResult:
    """What a fit produced (paths exist when the corresponding step ran)."""

    run_dir: Path
    last: Path
    best: Path | None
    export: Path | None
    interrupted: bool
    global_step: int


def run_paths(run_dir: str | os.PathLike) -> dict[str, Path]:
    """The fixed layout of a run directory."""
    run = Path(run_dir)
    return {
        "config": run / "config.yaml",
        "last": run / CHECKPOINTS / LAST,
        "best": run / CHECKPOINTS / BEST,
        "export": run / EXPORT_DIR / EXPORT_FINAL,
        "export_best": run / EXPORT_DIR / EXPORT_BEST,
        "plots": run / "plots",
        "logs": run / "logs",
    }


def build_datamodule(cfg: DictConfig) -> pl.LightningDataModule:
    """`FlowsDataModule(**cfg.data, seed=cfg.seed)`."""
    from flows.data.datamodule import FlowsDataModule

    return FlowsDataModule(**to_dict(cfg.data), seed=int(cfg.seed))


def build_module(cfg: DictConfig, normalization: dict | None) -> pl.LightningModule:
    """`FlowsModule(model, loss, optim, inference, normalization)` from the config's model sections."""
    from flows.module import FlowsModule

    return FlowsModule(
        model=to_dict(cfg.model), loss=to_dict(cfg.loss), optim=to_dict(cfg.optim),
        inference=to_dict(cfg.inference), normalization=normalization,
    )


def build_loggers(cfg: DictConfig, run_dir: Path, resume_wandb: bool = False) -> list[Logger]:
    """CSV (always safe) and wandb (offline unless WANDB_MODE or logger.wandb.mode says otherwise)."""
    loggers: list[Logger] = []
    if cfg.logger.csv.enabled:
        loggers.append(CSVLogger(save_dir=str(run_dir), name="logs"))
    if cfg.logger.wandb.enabled:
        loggers.append(_wandb_logger(cfg, run_dir, resume=resume_wandb))
    return loggers


def _wandb_logger(cfg: DictConfig, run_dir: Path, resume: bool) -> Logger:
    from lightning.pytorch.loggers import WandbLogger

    w = cfg.logger.wandb
    # the user's WANDB_MODE wins; otherwise the config's mode (offline by default: no network needed)
    os.environ.setdefault("WANDB_MODE", str(w.mode))
    id_file = run_dir / "wandb_id.txt"
    run_id = id_file.read_text().strip() if (resume and id_file.is_file()) else None
    logger = WandbLogger(
        project=w.project, entity=w.entity, group=w.group, name=w.name or run_dir.name, tags=list(w.tags),
        save_dir=str(run_dir), id=run_id, resume="allow" if run_id else None, log_model=w.log_model,
        offline=os.environ["WANDB_MODE"] == "offline",
    )
    if rank_zero_only.rank == 0 and run_id is None:
        try:
            id_file.write_text(str(logger.version or ""))
        except OSError:
            pass  # the id only lets a resumed run continue the same wandb run
    return logger


def build_callbacks(cfg: DictConfig, run_dir: Path, with_validation: bool = True) -> list[Callback]:
    """The run's callbacks, as configured (ModelCheckpoints go last; Lightning orders them so anyway)."""
    from flows.callbacks.export import InferenceExport
    from flows.callbacks.grad_norm import GradNormLogger
    from flows.callbacks.last_checkpoint import FinalStepCheckpoint
    from flows.callbacks.preemption import PreemptionCheckpoint
    from flows.callbacks.run_record import RunRecord
    from flows.callbacks.step_seed import StepSeed

    cb = cfg.callbacks
    paths = run_paths(run_dir)
    callbacks: list[Callback] = [RunRecord(to_dict(cfg)), StepSeed(int(cfg.seed)), FinalStepCheckpoint(paths["last"])]
    if cb.metrics and with_validation:
        from flows.callbacks.validation_metrics import ValidationMetrics

        callbacks.append(ValidationMetrics())
    if cb.latency.enabled and with_validation:
        from flows.callbacks.latency import LatencyProfiler

        callbacks.append(LatencyProfiler(num_batches=cb.latency.num_batches, warmup=cb.latency.warmup,
                                         repeats=cb.latency.repeats))
    if cb.plots.enabled and with_validation:
        from flows.callbacks.plots import PredictionPlots

        callbacks.append(PredictionPlots(paths["plots"], num_scenes=cb.plots.num_scenes,
                                         every_n_epochs=cb.plots.every_n_epochs))
    if cb.grad_norm:
        callbacks.append(GradNormLogger())
    if cb.lr_monitor and (cfg.logger.csv.enabled or cfg.logger.wandb.enabled):
        callbacks.append(LearningRateMonitor(logging_interval="step"))
    if cb.progress_bar:
        callbacks.append(TQDMProgressBar(refresh_rate=cb.progress_refresh_rate))
    if cb.preemption.enabled:
        callbacks.append(PreemptionCheckpoint(paths["last"], signals=list(cb.preemption.signals),
                                              requeue=cb.preemption.requeue))
    monitor = cb.checkpoint.monitor
    best_enabled = bool(monitor) and cb.metrics and with_validation
    if cb.export.enabled:
        callbacks.append(InferenceExport(final_path=paths["export"],
                                         best_path=paths["export_best"] if (cb.export.on_best and best_enabled) else None,
                                         monitor=monitor, mode=cb.checkpoint.mode))
    if best_enabled:
        callbacks.append(ModelCheckpoint(dirpath=str(paths["best"].parent), filename=paths["best"].stem,
                                         monitor=monitor, mode=cb.checkpoint.mode, save_top_k=1,
                                         auto_insert_metric_name=False, enable_version_counter=False))
    every = int(cb.checkpoint.every_n_train_steps)
    minutes = float(cb.checkpoint.train_time_interval_min)
    if every > 0 or minutes > 0:
        from datetime import timedelta

        callbacks.append(ModelCheckpoint(dirpath=str(paths["last"].parent), filename=paths["last"].stem,
                                         monitor=None, save_top_k=1, enable_version_counter=False,
                                         every_n_train_steps=every if every > 0 else None,
                                         train_time_interval=timedelta(minutes=minutes) if every <= 0 else None,
                                         save_on_train_epoch_end=False))
    return callbacks


def _plugins() -> list[Any]:
    from lightning.fabric.plugins.environments import SLURMEnvironment

    # Our PreemptionCheckpoint owns SIGUSR1/SIGTERM under SLURM (save last.ckpt, stop, optional requeue).
    return [SLURMEnvironment(auto_requeue=False)] if SLURMEnvironment.detect() else []


def build_trainer(cfg: DictConfig, run_dir: Path, callbacks: list[Callback], loggers: list[Logger]) -> pl.Trainer:
    """`lightning.Trainer(**cfg.trainer)` with the run's callbacks and loggers (compile is handled apart)."""
    kwargs = to_dict(cfg.trainer)
    kwargs.pop("compile")
    if kwargs.get("max_time") is None:
        kwargs.pop("max_time", None)
    strategy = kwargs.get("strategy")
    if strategy == "ddp" and kwargs.get("accelerator") == "cpu":
        from lightning.pytorch.strategies import DDPStrategy

        kwargs["strategy"] = DDPStrategy(process_group_backend="gloo")
    return pl.Trainer(
        **kwargs,
        default_root_dir=str(run_dir),
        callbacks=callbacks,
        logger=loggers or False,
        # no ModelCheckpoint configured -> none at all (Lightning would add a default one under logs/)
        enable_checkpointing=any(isinstance(c, ModelCheckpoint) for c in callbacks),
        enable_progress_bar=bool(cfg.callbacks.progress_bar),
        use_distributed_sampler=False,
        plugins=_plugins(),
    )


def maybe_compile(module: pl.LightningModule, enabled: bool) -> None:
    """torch.compile each part of the model in place (state-dict keys unchanged); a no-op when disabled."""
    if not enabled:
        return
    for name, child in module.model.named_children():
        if isinstance(child, torch.nn.Module) and any(True for _ in child.parameters()):
            rank_zero_info(f"torch.compile: model.{name}")
            child.compile(dynamic=True)


def resolve_resume(resume: str | None, cfg: DictConfig) -> str | None:
    """`last` -> run.dir/checkpoints/last.ckpt (or the newest last.ckpt among sibling runs); a path -> itself."""
    if resume is None:
        return None
    if resume != "last":
        path = Path(resume)
        if not path.is_file():
            raise FileNotFoundError(f"--resume {resume}: no such checkpoint file")
        return str(path)
    own = run_paths(cfg.run.dir)["last"]
    if own.is_file():
        return str(own)
    siblings = sorted(Path(cfg.run.dir).parent.glob(f"*/{CHECKPOINTS}/{LAST}"), key=lambda p: p.stat().st_mtime)
    if not siblings:
        raise FileNotFoundError(f"--resume last: no {own} and no */{CHECKPOINTS}/{LAST} under {Path(cfg.run.dir).parent}")
    return str(siblings[-1])


def resume_run_dir(ckpt_path: str) -> Path | None:
    """The run directory a last.ckpt belongs to (its grandparent), when it has the run layout."""
    path = Path(ckpt_path).resolve()
    if path.parent.name == CHECKPOINTS and (path.parent.parent / "config.yaml").is_file():
        return path.parent.parent
    return None


@rank_zero_only
def _prepare_run_dir(cfg: DictConfig, run_dir: Path) -> None:
    for sub in (CHECKPOINTS, EXPORT_DIR, "plots", "logs"):
        (run_dir / sub).mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir / "config.yaml")


def fit(cfg: DictConfig, resume: str | None = None, module: pl.LightningModule | None = None) -> RunResult:
    """Train as configured; `resume` = checkpoint path or 'last' (exact continuation); `module` = a pre-built one (finetune)."""
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    ckpt_path = resolve_resume(resume, cfg)
    if ckpt_path is not None and resume == "last":
        # `last` continues that run in its own directory
        found = resume_run_dir(ckpt_path)
        if found is not None and Path(cfg.run.dir).resolve() != found:
            cfg.run.dir = str(found)
    run_dir = Path(cfg.run.dir)
    pl.seed_everything(int(cfg.seed), workers=True, verbose=False)
    _prepare_run_dir(cfg, run_dir)
    datamodule = build_datamodule(cfg)
    if module is None:
        module = build_module(cfg, datamodule.normalization)
    maybe_compile(module, bool(cfg.trainer.compile))
    callbacks = build_callbacks(cfg, run_dir)
    loggers = build_loggers(cfg, run_dir, resume_wandb=ckpt_path is not None)
    trainer = build_trainer(cfg, run_dir, callbacks, loggers)
    paths = run_paths(run_dir)
    interrupted = False
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    except SIGTERMException:
        interrupted = True
    from flows.callbacks.last_checkpoint import FinalStepCheckpoint
    from flows.callbacks.preemption import PreemptionCheckpoint

    preempted = any(isinstance(c, PreemptionCheckpoint) and c.saved for c in callbacks)
    final_saved = any(isinstance(c, FinalStepCheckpoint) and c.saved for c in callbacks)
    interrupted = interrupted or preempted
    if not interrupted and not final_saved and not trainer.fast_dev_run:
        # the state right after fit: resuming from it with a larger max_steps/max_epochs continues exactly
        trainer.save_checkpoint(str(paths["last"]))
    if interrupted:
        rank_zero_info(f"pre-empted: checkpoint saved to {paths['last']}; continue with --resume {paths['last']}")
    best = paths["best"] if paths["best"].is_file() else None
    export = paths["export"] if paths["export"].is_file() else None
    return RunResult(run_dir, paths["last"], best, export, interrupted, int(trainer.global_step))


def check_config_for_fit(cfg: DictConfig) -> None:
    """Refuse settings that cannot work before anything starts (clear message naming the key)."""
    root = Path(cfg.data.root)
    for split in (cfg.data.train_split, cfg.data.val_split):
        if not (root / split / "manifest.json").is_file():
            raise ConfigError(f"data.root={root}: no prepared split '{split}' ({root / split / 'manifest.json'} missing; run `flows prep`)")
