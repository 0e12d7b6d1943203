"""Typed schema of a FlowS config (OmegaConf structured dataclasses).

The sections this package owns (`run`, `data`, `trainer`, `callbacks`, `logger`, `finetune`) are
written out below. The model sections (`model`, `loss`, `optim`, `inference`) mirror the model's
constructor arguments, which live in `configs/model/`; their schema is inferred from the reference
model config (`configs/model/flows.yaml`) by `infer_schema`, so a key misspelt in an experiment or
on the command line is refused there too, and a value of the wrong type names its key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Optional

from flows.data.limits import MAX_AGENTS, MAX_MAP

SCHEMA_VERSION = 1
MODEL_SECTIONS = ("model", "loss", "optim", "inference")


@dataclass
class RunConfig:
    """Where a run writes (config.yaml, checkpoints/, export/, plots/, logs/)."""

    name: str = "flows"
    dir: str = "runs/${run.name}/${now:%Y%m%d-%H%M%S}"


@dataclass
class DataConfig:
    """Arguments of `flows.data.datamodule.FlowsDataModule` (its `seed` comes from the top-level `seed`)."""

    root: str = "data/womd"
    batch_size: int = 30
    eval_batch_size: int = 30
    num_workers: int = 4
    max_agents: int = MAX_AGENTS
    max_map: int = MAX_MAP
    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"
    pin_memory: bool = False
    persistent_workers: bool | None = None
    drop_last: bool = False
    verify: bool = True


@dataclass
class TrainerConfig:
    """Arguments of `lightning.Trainer`, plus `compile` (torch.compile of the model's forward)."""

    accelerator: str = "auto"
    devices: Any = 1  # int, "auto", or a list of device ids
    num_nodes: int = 1
    strategy: str = "auto"
    precision: str = "32-true"  # "bf16-mixed" for bf16 autocast
    max_epochs: int = 40
    max_steps: int = -1
    max_time: str | None = None  # "DD:HH:MM:SS"
    gradient_clip_val: float | None = 1.0
    gradient_clip_algorithm: str = "norm"
    accumulate_grad_batches: int = 1
    val_check_interval: Any = 1.0  # fraction of an epoch (float) or a number of batches (int)
    check_val_every_n_epoch: int | None = 1
    limit_train_batches: Any = 1.0
    limit_val_batches: Any = 1.0
    num_sanity_val_steps: int = 0
    log_every_n_steps: int = 50
    fast_dev_run: Any = False
    deterministic: bool = False
    benchmark: bool = False
    detect_anomaly: bool = False
    compile: bool = False


@dataclass
class CheckpointConfig:
    """ModelCheckpoint on the validation metric (`best.ckpt`) and the periodic `last.ckpt`."""

    monitor: str = "val/mAP"
    mode: str = "max"
    every_n_train_steps: int = 0  # > 0: also write last.ckpt every n optimizer steps
    train_time_interval_min: float = 0.0  # > 0: also write last.ckpt every so many minutes


@dataclass
class LatencyConfig:
    """Latency profiler run after each validation (ms/scene, ms/agent, FPS)."""

    enabled: bool = True
    num_batches: int = 2
    warmup: int = 2
    repeats: int = 3


@dataclass
class ExportConfig:
    """Inference checkpoint export (EMA weights + config + normalisation, no optimizer)."""

    enabled: bool = True
    on_best: bool = True


@dataclass
class PlotsConfig:
    """Panels (one per target) of fixed validation scenes with their predictions, each validation epoch."""

    enabled: bool = True
    num_scenes: int = 4
    every_n_epochs: int = 1
    max_panels: int = 8  # targets drawn at most (the first scenes' targets, in order)


@dataclass
class PreemptionConfig:
    """Save last.ckpt and stop cleanly on these signals (SLURM pre-emption sends SIGUSR1 or SIGTERM)."""

    enabled: bool = True
    signals: list[str] = field(default_factory=lambda: ["SIGTERM", "SIGUSR1"])
    requeue: bool = False  # `scontrol requeue $SLURM_JOB_ID` after saving (SLURM only)


@dataclass
class CallbacksConfig:
    """Which callbacks run, and their settings."""

    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    latency: LatencyConfig = field(default_factory=LatencyConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    plots: PlotsConfig = field(default_factory=PlotsConfig)
    preemption: PreemptionConfig = field(default_factory=PreemptionConfig)
    metrics: bool = True
    lr_monitor: bool = True
    grad_norm: bool = True
    progress_bar: bool = True
    progress_refresh_rate: int = 10


@dataclass
class WandbConfig:
    """Weights & Biases logger; offline unless `mode` or the WANDB_MODE environment variable says otherwise."""

    enabled: bool = True
    project: str = "flows"
    entity: str | None = None
    group: str | None = None
    name: str | None = None
    mode: str = "offline"
    tags: list[str] = field(default_factory=list)
    log_model: bool = False


@dataclass
class CSVConfig:
    """CSV logger (the dependency-free fallback; always safe)."""

    enabled: bool = True


@dataclass
class TensorBoardConfig:
    """TensorBoard logger: event files under run.dir/tensorboard/version_i (`tensorboard --logdir run.dir`)."""

    enabled: bool = False


@dataclass
class LoggerConfig:
    """Loggers of a run."""

    wandb: WandbConfig = field(default_factory=WandbConfig)
    csv: CSVConfig = field(default_factory=CSVConfig)
    tensorboard: TensorBoardConfig = field(default_factory=TensorBoardConfig)


@dataclass
class FinetuneConfig:
    """`flows finetune`: which parts of the model stay frozen (top-level children of FlowsModel)."""

    freeze: list[str] = field(default_factory=list)
    source: str | None = None  # the checkpoint the weights came from (set by `flows finetune --from`)


@dataclass
class ProvenanceConfig:
    """How the run was launched; stamped by `flows fit` / `flows finetune` (flows.config.provenance), not set by hand."""

    config_file: str | None = None
    overrides: list[str] = field(default_factory=list)
    git_commit: str | None = None  # of the checkout holding the flows source (None: an installed package)
    git_dirty: bool | None = None  # tracked files changed since that commit
    versions: dict[str, str] = field(default_factory=dict)  # torch, lightning, torchmetrics, numpy


@dataclass
class FlowsConfigBase:
    """Top level of a config; the model sections are added by `build_schema`."""

    seed: int = 0
    run: RunConfig = field(default_factory=RunConfig)
    data: DataConfig = field(default_factory=DataConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    callbacks: CallbacksConfig = field(default_factory=CallbacksConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    provenance: ProvenanceConfig = field(default_factory=ProvenanceConfig)


def _annotation_of(value: Any) -> Any:
    if isinstance(value, bool):
        return bool
    if isinstance(value, int):
        return int
    if isinstance(value, float):
        return float
    if isinstance(value, str):
        return str
    if isinstance(value, list):
        return list[Any]
    return Any


def infer_schema(name: str, node: Any) -> type:
    """A dataclass whose fields, types and defaults are those of the plain dict `node` (nested dicts nest)."""
    fields = []
    for key, value in node.items():
        if not isinstance(key, str) or not key.isidentifier():
            raise ValueError(f"config key {key!r} under '{name}' is not a valid identifier")
        if isinstance(value, dict):
            sub = infer_schema(f"{name}.{key}", value)
            fields.append((key, sub, field(default_factory=sub)))
        elif value is None:
            # a key documented as "none by default" takes any value
            fields.append((key, Optional[Any], field(default=None)))  # noqa: UP045
        elif isinstance(value, list):
            fields.append((key, list[Any], field(default_factory=lambda v=list(value): list(v))))
        else:
            fields.append((key, _annotation_of(value), field(default=value)))
    cls_name = "".join(part.capitalize() for part in name.replace(".", "_").split("_")) + "Schema"
    return dataclasses.make_dataclass(cls_name, fields)


def build_schema(model_reference: dict[str, Any] | None) -> type:
    """The full top-level schema: `FlowsConfigBase` plus the model sections inferred from `model_reference`."""
    fields = []
    for section in MODEL_SECTIONS:
        ref = (model_reference or {}).get(section)
        if isinstance(ref, dict):
            sub = infer_schema(section, ref)
            fields.append((section, sub, field(default_factory=sub)))
        else:
            fields.append((section, dict[str, Any], field(default_factory=dict)))
    return dataclasses.make_dataclass("FlowsConfig", fields, bases=(FlowsConfigBase,))
