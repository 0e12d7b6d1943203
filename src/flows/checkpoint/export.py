"""The inference checkpoint (`kind: inference`): evaluation weights, hparams, config; no optimizer."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

import flows
from flows.checkpoint.reading import INFERENCE_FORMAT_VERSION, INFERENCE_KIND
from flows.config.schema import SCHEMA_VERSION
from flows.io.checksum import save_with_checksum


def uses_ema(module: torch.nn.Module) -> bool:
    """Whether the module evaluates with its EMA weights (`inference.use_ema`; true for modules without the key)."""
    return bool(getattr(module, "inference_cfg", {}).get("use_ema", True))


def evaluation_weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """State dict of FlowsModel holding the weights evaluation uses (EMA when inference.use_ema)."""
    source = module.eval_model() if hasattr(module, "eval_model") else module.model
    return {k: v.detach().clone().cpu() for k, v in source.state_dict().items()}


def inference_payload(module: torch.nn.Module, config: dict[str, Any], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The dict of an inference checkpoint for `module` (evaluation weights, hparams, config; no optimizer)."""
    hparams = {k: v for k, v in dict(module.hparams).items()}
    payload = {
        "kind": INFERENCE_KIND,
        "format_version": INFERENCE_FORMAT_VERSION,
        "config_schema_version": SCHEMA_VERSION,
        "hyper_parameters": hparams,
        "normalization": hparams.get("normalization"),
        "config": config,
        "model_state_dict": evaluation_weights(module),
        "weights": "ema" if uses_ema(module) else "raw",
        "created_by": f"flows {getattr(flows, '__version__', '?')}",
    }
    payload.update(extra or {})
    return payload


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """torch.save to a temp name in the same directory with the sha256 trailer (flows.io.checksum), then rename."""
    return save_with_checksum(obj, path)  # issue 13: with the integrity trailer


def export_inference_checkpoint(path: str | os.PathLike, module: torch.nn.Module, config: dict[str, Any],
                                extra: dict[str, Any] | None = None) -> Path:
    """Write an inference checkpoint of `module` to `path` (atomically)."""
    return save_atomic(inference_payload(module, config, extra), path)
