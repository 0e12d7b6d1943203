"""The `training` and `inference` kinds: one FlowsModule per file (registered by `flows.module`)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import torch

from flows.checkpoint.errors import CheckpointError
from flows.checkpoint.kinds import Predictor, register_kind
from flows.checkpoint.reading import FIELD_REDESIGN, INFERENCE_FORMAT_VERSION, INFERENCE_KIND, TRAINING_KIND
from flows.checkpoint.strict import load_state_dict_strict

# hyper_parameters (model, loss, optim, inference, normalization) -> the module they describe
ModuleBuilder = Callable[[dict[str, Any]], torch.nn.Module]
_SECTIONS = {"model", "loss", "optim", "inference"}


def _with_prior_padding(hparams: dict[str, Any], path: Path) -> dict[str, Any]:
    """A prior saved before `model.prior.refiner_padding` existed was trained zero-padded: it keeps that, said in a warning."""
    prior = ((hparams.get("model") or {}).get("prior")) or {}
    if not prior or "refiner_padding" in prior or not prior.get("enabled", True):
        return hparams
    warnings.warn(f"{path}: written before model.prior.refiner_padding existed; its prior keeps the zero padding "
                  f"it was trained with (today's default is replicate, docs/decisions.md)", stacklevel=3)
    model = {**hparams["model"], "prior": {**prior, "refiner_padding": "zeros"}}
    return {**hparams, "model": model}


def _module_from_hparams(hparams: dict[str, Any], path: Path, build: ModuleBuilder) -> torch.nn.Module:
    missing = _SECTIONS - set(hparams)
    if missing:
        raise CheckpointError(f"{path}: hyper_parameters lack {sorted(missing)}")
    return build(_with_prior_padding(hparams, path))


def _config_of(ckpt: dict[str, Any], hparams: dict[str, Any]) -> dict[str, Any]:
    config = dict((ckpt.get("flows") or {}).get("config") or ckpt.get("config") or {})
    if not config:
        # a checkpoint written without RunRecord: only the model sections are known
        config = {k: hparams.get(k) for k in ("model", "loss", "optim", "inference")}
    return config


def load_training(ckpt: dict[str, Any], path: Path, build: ModuleBuilder) -> Predictor:
    """A Lightning checkpoint of `flows fit` -> Predictor (training weights and EMA copy, strict)."""
    hparams = dict(ckpt.get("hyper_parameters") or {})
    if "model.trained_step_tokens" not in (ckpt.get("state_dict") or {}):
        raise CheckpointError(f"{path}: training checkpoint {FIELD_REDESIGN}")
    module = _module_from_hparams(hparams, path, build)
    load_state_dict_strict(module, ckpt["state_dict"], path)
    return Predictor(module, _config_of(ckpt, hparams), TRAINING_KIND, path, hparams.get("normalization"),
                     {"global_step": ckpt.get("global_step"), "epoch": ckpt.get("epoch")})


def load_inference(ckpt: dict[str, Any], path: Path, build: ModuleBuilder) -> Predictor:
    """An inference checkpoint -> Predictor (its evaluation weights as both the model and the EMA copy)."""
    version = ckpt.get("format_version")
    if version == 1:
        raise CheckpointError(f"{path}: inference checkpoint format_version 1, {FIELD_REDESIGN}")
    if version != INFERENCE_FORMAT_VERSION:
        raise CheckpointError(f"{path}: inference checkpoint format_version {version!r}, this code reads {INFERENCE_FORMAT_VERSION}")
    hparams = dict(ckpt["hyper_parameters"])
    module = _module_from_hparams(hparams, path, build)
    weights = ckpt["model_state_dict"]
    load_state_dict_strict(module.model, weights, path, what="model")
    module.ema_model.load_state_dict(weights, strict=True)
    meta = {k: ckpt.get(k) for k in ("global_step", "epoch", "weights", "data_schema_version", "created_by")}
    return Predictor(module, dict(ckpt.get("config") or {}), INFERENCE_KIND, path, hparams.get("normalization"), meta)


def register_model_kinds(build: ModuleBuilder) -> None:
    """Register the `training` and `inference` kinds, their modules made by `build(hyper_parameters)`."""
    register_kind(TRAINING_KIND, partial(load_training, build=build))
    register_kind(INFERENCE_KIND, partial(load_inference, build=build))
