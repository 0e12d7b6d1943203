"""Build a run from a config: DataModule, FlowsModule, callbacks, loggers, Trainer; fit and finetune.

Every run writes into `run.dir`: `config.yaml` (resolved), `checkpoints/last.ckpt` (periodically,
at the end of fit, on SIGTERM/SIGUSR1/SIGINT and at the first non-finite loss),
`checkpoints/best.ckpt` (on `callbacks.checkpoint.monitor`), `export/flows.ckpt` (inference
checkpoint, end of fit) and `export/best.ckpt` (on each new best), `plots/`, `logs/` (CSV, one
`version_i` per launch), `tensorboard/` (with `logger.tensorboard.enabled`) and `wandb/`.

A run directory is never silently reused: a fit into a `run.dir` that already holds a run (any
checkpoint or export) needs
`--resume` (continue it) or `overwrite=True` (`--overwrite`: its checkpoints, exports and config
are deleted first); `--resume last` continues only run.dir's own last.ckpt, except when run.dir is
named per launch (`${now:...}`, the default), where it takes the newest sibling run's. One fit at a
time per run.dir (`.fit.lock`). Checkpoints are written by `AtomicCheckpointIO` (temp file in the
checkpoint's directory, fsync, rename): a full disk never leaves a truncated checkpoint.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import secrets
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, Logger
from lightning.pytorch.utilities.rank_zero import rank_zero_info, rank_zero_only
from omegaconf import DictConfig

from flows.checkpoint.locations import CHECKPOINTS, EXPORT_DIR
from flows.checkpoint.strict import mismatch_summary
from flows.config import ConfigError, save_config, to_dict

LAST = "last.ckpt"
BEST = "best.ckpt"
EXPORT_FINAL = "flows.ckpt"
EXPORT_BEST = "best.ckpt"
LOCK_NAME = ".fit.lock"
WANDB_ID_FILE = "wandb_id.txt"
# Trainer arguments whose value 1.0 is Lightning's default for "not given"
LIGHTNING_UNSET = ("limit_train_batches", "limit_val_batches", "val_check_interval")
# Lightning's warning about modules in eval mode at the start of training: the EMA teacher is kept in
# eval mode on purpose (it never uses dropout); `check_eval_modules` warns about any other module instead
EVAL_MODE_WARNING = r"Found \d+ module\(s\) in eval mode at the start of training"
# Lightning's advice for epochs shorter than log_every_n_steps: LastStepLog logs the final step anyway, and
# epoch-level values are logged at each epoch's end whatever the interval
SHORT_EPOCH_WARNING = r"The number of training batches \(\d+\) is smaller than the logging interval"
TENSORBOARD_DIR = "tensorboard"


class RunError(RuntimeError):
    """A fit that must not start or go on (run directory in use or already holding a run, bad resume ...)."""


@dataclass
class RunResult:
    """What a fit produced (paths exist when the corresponding step ran)."""

    run_dir: Path
    last: Path
    best: Path | None
    export: Path | None
    interrupted: bool
    global_step: int
    signal: int | None = None  # the signal that interrupted the run (SIGTERM, SIGUSR1, SIGINT), if any
    monitor: str | None = None  # callbacks.checkpoint.monitor, when best.ckpt is kept
    best_score: float | None = None  # its best value (the one best.ckpt holds)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoints written to a temp file in their own directory, fsynced, then renamed.

    (Lightning's default writes through a temp file in $TMPDIR moved across file systems: a full
    disk there leaves a truncated checkpoint under the final name.)
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        """torch.save into `path` atomically, with the integrity trailer of `flows.io.checksum`."""
        from flows.io.checksum import save_with_checksum

        if storage_options is not None:
            raise TypeError(f"AtomicCheckpointIO takes no storage_options, got {storage_options!r}")
        save_with_checksum(checkpoint, path)

    def load_checkpoint(self, path: Any, map_location: Any | None = None, weights_only: bool | None = None) -> dict[str, Any]:
        """Refuse a checkpoint whose checksum does not match (a flipped byte), then load it as Lightning does."""
        from flows.io.checksum import ChecksumError, verify_checksum

        try:
            verify_checksum(path)
        except ChecksumError as e:
            raise RunError(str(e)) from e
        return super().load_checkpoint(path, map_location=map_location, weights_only=weights_only)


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
    """CSV (always safe), TensorBoard, and wandb (offline unless WANDB_MODE or logger.wandb.mode says otherwise)."""
    loggers: list[Logger] = []
    if cfg.logger.csv.enabled:
        loggers.append(CSVLogger(save_dir=str(run_dir), name="logs"))
    if cfg.logger.tensorboard.enabled:
        from lightning.pytorch.loggers import TensorBoardLogger

        # no hp_metric placeholder scalar: the hyperparameters are in config.yaml
        loggers.append(TensorBoardLogger(save_dir=str(run_dir), name=TENSORBOARD_DIR, default_hp_metric=False))
    if cfg.logger.wandb.enabled:
        loggers.append(_wandb_logger(cfg, run_dir, resume=resume_wandb))
    return loggers


def _wandb_logger(cfg: DictConfig, run_dir: Path, resume: bool) -> Logger:
    from lightning.pytorch.loggers import WandbLogger

    w = cfg.logger.wandb
    # the user's WANDB_MODE wins; otherwise the config's mode (offline by default: no network needed)
    os.environ.setdefault("WANDB_MODE", str(w.mode))
    id_file = run_dir / WANDB_ID_FILE
    run_id = id_file.read_text().strip() if (resume and id_file.is_file()) else ""
    resumed = bool(run_id)
    if not run_id:
        # our own id, known before the wandb run exists (the logger's `version` is None until then):
        # a resumed fit continues the same wandb run with it
        run_id = secrets.token_hex(4)
    logger = WandbLogger(
        project=w.project, entity=w.entity, group=w.group, name=w.name or run_dir.name, tags=list(w.tags),
        save_dir=str(run_dir), id=run_id, resume="allow" if resumed else None, log_model=w.log_model,
        offline=os.environ["WANDB_MODE"] == "offline",
    )
    if rank_zero_only.rank == 0 and not resumed:
        from flows.io.atomic import atomic_write_text

        try:
            atomic_write_text(id_file, run_id + "\n")
        except OSError:
            pass  # the id only lets a resumed run continue the same wandb run
    return logger


def build_callbacks(cfg: DictConfig, run_dir: Path, with_validation: bool = True) -> list[Callback]:
    """The run's callbacks, as configured (ModelCheckpoints go last; Lightning orders them so anyway)."""
    from flows.callbacks.export import InferenceExport
    from flows.callbacks.grad_norm import GradNormLogger
    from flows.callbacks.last_checkpoint import FinalStepCheckpoint
    from flows.callbacks.last_step_log import LastStepLog
    from flows.callbacks.preemption import PreemptionCheckpoint
    from flows.callbacks.run_record import RunRecord
    from flows.callbacks.step_seed import StepSeed
    from flows.callbacks.wall_clock import WallClock

    cb = cfg.callbacks
    paths = run_paths(run_dir)
    from flows.callbacks.finite_loss import FiniteLossGuard

    callbacks: list[Callback] = [RunRecord(to_dict(cfg)), StepSeed(int(cfg.seed)), FinalStepCheckpoint(paths["last"]),
                                 FiniteLossGuard(paths["last"]), LastStepLog(), WallClock()]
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
                                         every_n_epochs=cb.plots.every_n_epochs, max_panels=cb.plots.max_panels))
    if cb.grad_norm:
        callbacks.append(GradNormLogger())
    if cb.lr_monitor and (cfg.logger.csv.enabled or cfg.logger.wandb.enabled or cfg.logger.tensorboard.enabled):
        callbacks.append(LearningRateMonitor(logging_interval="step"))
    if cb.progress_bar:
        callbacks.append(TQDMProgressBar(refresh_rate=cb.progress_refresh_rate))
    if cb.preemption.enabled:
        # Ctrl-C too: Lightning would exit without last.ckpt (a second Ctrl-C still aborts at once)
        signals = list(cb.preemption.signals) + (["SIGINT"] if "SIGINT" not in cb.preemption.signals else [])
        callbacks.append(PreemptionCheckpoint(paths["last"], signals=signals, requeue=cb.preemption.requeue))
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
    for key in LIGHTNING_UNSET:
        # Lightning's own default given explicitly: it only prints "Trainer(key=1.0) was configured so ..."
        if key in kwargs and isinstance(kwargs[key], float) and kwargs[key] == 1.0:
            kwargs.pop(key)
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
        # Lightning's summary counts the EMA copy as a second model and prints "0 Total Flops" on CPU:
        # `parameter_summary` says what is trained instead
        enable_model_summary=False,
        use_distributed_sampler=False,
        plugins=[*_plugins(), AtomicCheckpointIO()],
    )


def maybe_compile(module: pl.LightningModule, enabled: bool) -> None:
    """torch.compile (inductor) each part of the model in place (state-dict keys unchanged); a no-op when disabled."""
    if not enabled:
        return
    from flows.model.compile import compile_model

    for name in compile_model(module.model):
        rank_zero_info(f"torch.compile: model.{name}")


def resolve_resume(resume: str | None, cfg: DictConfig, per_launch_dir: bool = True) -> str | None:
    """`last` -> run.dir/checkpoints/last.ckpt (or, when run.dir is named per launch, the newest last.ckpt
    among sibling runs); a path -> itself."""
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
    if not per_launch_dir:
        # an explicit run.dir names the run to continue: never another one (it would be overwritten
        # with this config)
        raise FileNotFoundError(f"--resume last: no {own} (run.dir={cfg.run.dir} is the run to continue); "
                                f"pass --resume PATH to start from another run's checkpoint")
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


def existing_run_files(run_dir: Path) -> list[Path]:
    """The checkpoints and exports of a previous run in `run_dir` (what a new fit would overwrite)."""
    found: list[Path] = []
    for sub in (CHECKPOINTS, EXPORT_DIR):
        if (run_dir / sub).is_dir():
            found.extend(sorted((run_dir / sub).glob("*.ckpt")))
    return found


@contextlib.contextmanager
def run_dir_lock(run_dir: Path) -> Iterator[None]:
    """Hold `run_dir/.fit.lock` (flock) on rank zero for the fit: a second fit into the same run.dir is refused."""
    if rank_zero_only.rank != 0:
        yield
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    handle = open(run_dir / LOCK_NAME, "a+")
    try:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunError(f"run.dir={run_dir}: another `flows fit` is writing this run ({run_dir / LOCK_NAME} is "
                           "locked); wait for it, or choose another run.dir") from None
        yield
    finally:
        handle.close()


def claim_run_dir(run_dir: Path, resuming: bool, overwrite: bool) -> None:
    """Refuse a run.dir holding another run unless resuming it or told to overwrite (then clear its files)."""
    if rank_zero_only.rank != 0 or resuming:
        return  # DDP workers re-run the command after rank zero wrote the directory
    found = existing_run_files(run_dir)
    if not found:
        return  # nothing saved yet (e.g. a job killed before its first checkpoint): take the directory over
    if not overwrite:
        listed = ", ".join(str(p.relative_to(run_dir)) for p in found[:4]) + (" ..." if len(found) > 4 else "")
        raise RunError(f"run.dir={run_dir} already holds a run ({listed}): continue it with --resume last, "
                       "choose another run.dir, or pass --overwrite to replace it")
    for path in [*found, run_paths(run_dir)["config"], run_dir / WANDB_ID_FILE]:
        path.unlink(missing_ok=True)  # nothing of the old run may be taken for the new one's


def check_resume_checkpoint(path: str, module: pl.LightningModule) -> None:
    """RunError in one line when the checkpoint cannot be read or its weights do not fit `module`."""
    import pickle

    from flows.io.checksum import ChecksumError, verify_checksum

    try:
        verify_checksum(path)
    except ChecksumError as e:
        raise RunError(f"--resume {e}") from e
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise RunError(f"--resume {path}: cannot be read as a checkpoint (truncated or damaged?): {first}") from e
    state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise RunError(f"--resume {path}: not a training checkpoint (no state_dict)")
    summary = mismatch_summary(module.state_dict(), state)
    if summary:
        raise RunError(f"--resume {path}: its weights do not fit the model of this config ({summary}); "
                       "resume with the config it was trained with")


@rank_zero_only
def _prepare_run_dir(cfg: DictConfig, run_dir: Path) -> None:
    for sub in (CHECKPOINTS, EXPORT_DIR, "plots", "logs"):
        (run_dir / sub).mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir / "config.yaml")


def fit(cfg: DictConfig, resume: str | None = None, module: pl.LightningModule | None = None,
        overwrite: bool = False, per_launch_dir: bool = True) -> RunResult:
    """Train as configured; `resume` = checkpoint path or 'last' (exact continuation); `module` = a pre-built one (finetune).

    `overwrite` replaces a run already in run.dir; `per_launch_dir` (run.dir named per launch) lets
    `--resume last` continue the newest sibling run. Raises RunError / NonFiniteLossError.
    """
    # stored absolute: a run directory (or a checkpoint) used from elsewhere still finds its data and itself
    cfg.data.root = os.path.abspath(str(cfg.data.root))
    cfg.run.dir = os.path.abspath(str(cfg.run.dir))
    ckpt_path = resolve_resume(resume, cfg, per_launch_dir)
    if ckpt_path is not None and resume == "last":
        # `last` continues that run in its own directory
        found = resume_run_dir(ckpt_path)
        if found is not None and Path(cfg.run.dir).resolve() != found:
            cfg.run.dir = str(found)
    run_dir = Path(cfg.run.dir)
    with run_dir_lock(run_dir):
        claim_run_dir(run_dir, resuming=ckpt_path is not None, overwrite=overwrite)
        return _fit_locked(cfg, run_dir, ckpt_path, module)


def _fit_locked(cfg: DictConfig, run_dir: Path, ckpt_path: str | None, module: pl.LightningModule | None) -> RunResult:
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    pl.seed_everything(int(cfg.seed), workers=True, verbose=False)
    datamodule = build_datamodule(cfg)
    if module is None:
        module = build_module(cfg, datamodule.normalization)
    if ckpt_path is not None:
        check_resume_checkpoint(ckpt_path, module)
    _prepare_run_dir(cfg, run_dir)
    maybe_compile(module, bool(cfg.trainer.compile))
    callbacks = build_callbacks(cfg, run_dir)
    loggers = build_loggers(cfg, run_dir, resume_wandb=ckpt_path is not None)
    trainer = build_trainer(cfg, run_dir, callbacks, loggers)
    paths = run_paths(run_dir)
    interrupted = False
    signum: int | None = None
    rank_zero_info(parameter_summary(module))
    check_eval_modules(module)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=EVAL_MODE_WARNING)
            warnings.filterwarnings("ignore", message=SHORT_EPOCH_WARNING)
            trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    except SIGTERMException:
        import signal

        interrupted, signum = True, int(signal.SIGTERM)
    from flows.callbacks.last_checkpoint import FinalStepCheckpoint
    from flows.callbacks.preemption import PreemptionCheckpoint

    preempted = [c for c in callbacks if isinstance(c, PreemptionCheckpoint) and c.saved]
    final_saved = any(isinstance(c, FinalStepCheckpoint) and c.saved for c in callbacks)
    if preempted:
        interrupted, signum = True, preempted[0].received
    if not interrupted and not final_saved and not trainer.fast_dev_run:
        # the state right after fit: resuming from it with a larger max_steps/max_epochs continues exactly
        trainer.save_checkpoint(str(paths["last"]))
    if interrupted:
        rank_zero_info(f"pre-empted: checkpoint saved to {paths['last']}; continue with --resume {paths['last']}")
    best = paths["best"] if paths["best"].is_file() else None
    export = paths["export"] if paths["export"].is_file() else None
    monitored = [c for c in callbacks if isinstance(c, ModelCheckpoint) and c.monitor and c.best_model_score is not None]
    score = float(monitored[0].best_model_score) if monitored else None
    return RunResult(run_dir, paths["last"], best, export, interrupted, int(trainer.global_step), signum,
                     monitor=monitored[0].monitor if monitored else None, best_score=score)


def check_config_for_fit(cfg: DictConfig) -> None:
    """Refuse settings that cannot work before anything starts (clear message naming the key)."""
    from data_prep.shards import read_manifest

    root = Path(cfg.data.root)
    for split in (cfg.data.train_split, cfg.data.val_split):
        if not (root / split / "manifest.json").is_file():
            raise ConfigError(f"data.root={root}: no prepared split '{split}' ({root / split / 'manifest.json'} missing; run `flows prep`)")
    train = root / cfg.data.train_split
    if int(read_manifest(train).get("num_scenes", 0)) == 0:
        raise ConfigError(f"data.root={root}: the train split {train / 'manifest.json'} holds 0 scenes "
                          "(every input record was skipped?): nothing to train on")


def _count(module: torch.nn.Module | None, trainable: bool = False) -> int:
    if module is None:
        return 0
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable)


def parameter_summary(module: pl.LightningModule) -> str:
    """One line: the trained parameters per part of the model, and the EMA copy apart (it is not trained)."""
    model = getattr(module, "model", module)
    parts = ", ".join(f"{name} {_count(child):,}" for name, child in model.named_children() if _count(child))
    line = f"model: {_count(model, trainable=True):,} trainable of {_count(model):,} parameters ({parts})"
    ema = getattr(module, "ema_model", None)
    if ema is not None:
        line += f"; EMA teacher: a copy of {_count(ema):,} (updated by averaging, not by the optimiser)"
    return line


def check_eval_modules(module: pl.LightningModule) -> None:
    """Warn about modules in eval mode at the start of fit other than the EMA teacher (kept in eval mode on purpose)."""
    ema = getattr(module, "ema_model", None)
    skip = {id(m) for m in ema.modules()} if ema is not None else set()
    stray = [name for name, m in module.named_modules() if not m.training and id(m) not in skip]
    if stray:
        warnings.warn(f"{len(stray)} module(s) in eval mode at the start of training (dropout and the like "
                      f"off while training): {', '.join(stray[:8])}", stacklevel=2)
