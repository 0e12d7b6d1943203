"""Finetuning: a new run that starts from another checkpoint's weights (not its optimizer or schedule)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

import flows.module  # noqa: F401  (registers the training and inference kinds finetuning starts from)
from flows.checkpoint.errors import CheckpointError
from flows.checkpoint.export import evaluation_weights
from flows.checkpoint.kinds import Predictor, load_predictor
from flows.checkpoint.reading import INFERENCE_KIND, TRAINING_KIND, checkpoint_kind, read_checkpoint
from flows.checkpoint.strict import load_state_dict_strict
from flows.config import ConfigError, config_from_dict, load_config
from flows.config.compose import explain_error, resolve


def finetune_config(source_config: dict[str, Any], config_path: str | None, overrides: list[str]) -> DictConfig:
    """`config_path` composed with `overrides`, or else the source run's stored config with `overrides`."""
    if config_path is not None:
        cfg = load_config(config_path, overrides)
        explicit_dir = any(o.startswith("run.dir=") for o in overrides)
    else:
        if not source_config:
            raise ConfigError("the source checkpoint stores no run config: pass --config")
        cfg = config_from_dict(source_config)
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override '{item}': expected key=value")
            try:
                cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([item]))
            except OmegaConfBaseException as e:
                raise explain_error(e, cfg, f"override '{item}'") from e
        cfg = resolve(cfg)
        explicit_dir = any(o.startswith("run.dir=") for o in overrides)
    if not explicit_dir:
        old = Path(str(source_config.get("run", {}).get("dir") or cfg.run.dir))
        cfg.run.dir = str(old.parent / f"{old.name}-finetune-{time.strftime('%Y%m%d-%H%M%S')}")
    return cfg


def freeze_parts(module: Any, parts: list[str]) -> list[str]:
    """requires_grad = False for the named children of module.model (and its EMA copy); returns the frozen names."""
    children = dict(module.model.named_children())
    unknown = [p for p in parts if p not in children]
    if unknown:
        raise ConfigError(f"finetune.freeze: unknown part(s) {unknown}; the model's parts: {', '.join(children)}")
    for name in parts:
        if children[name] is None:
            raise ConfigError(f"finetune.freeze: part '{name}' is disabled in this model")
        children[name].requires_grad_(False)
    return list(parts)


def source_predictor(source: str | os.PathLike) -> Predictor:
    """The checkpoint a finetune starts from: a training or inference kind (one model), else a CheckpointError."""
    kind = checkpoint_kind(read_checkpoint(source), source)
    if kind not in (TRAINING_KIND, INFERENCE_KIND):
        raise CheckpointError(f"{source}: a {kind} checkpoint cannot be finetuned (no single model)")
    return load_predictor(source)


def build_finetune_module(source: str | os.PathLike, cfg: DictConfig):
    """A FlowsModule built from `cfg` holding the source checkpoint's evaluation weights (strict), parts frozen."""
    from flows.train import build_module

    src = source_predictor(source)
    module = build_module(cfg, src.normalization)
    weights = evaluation_weights(src.module)
    load_state_dict_strict(module.model, weights, source, what="model of the finetune config")
    module.ema_model.load_state_dict(weights, strict=True)
    freeze_parts(module, list(cfg.finetune.freeze))
    return module, src


def finetune_run_config(source: str | os.PathLike, config_path: str | None, overrides: list[str]) -> DictConfig:
    """The finetune's resolved config: `finetune_config`, its source, and this launch's provenance."""
    from flows.config.provenance import stamp

    cfg = finetune_config(source_predictor(source).config, config_path, overrides)
    cfg.finetune.source = str(source)
    return stamp(cfg, config_path, overrides)


def finetune(source: str | os.PathLike, config_path: str | None, overrides: list[str], overwrite: bool = False):
    """Run a finetune (new optimizer and schedule) and return the RunResult (`overwrite`: see `flows.train.fit`)."""
    from flows.train import check_config_for_fit, fit

    cfg = finetune_run_config(source, config_path, overrides)
    check_config_for_fit(cfg)
    module, _ = build_finetune_module(source, cfg)
    return fit(cfg, module=module, overwrite=overwrite)
