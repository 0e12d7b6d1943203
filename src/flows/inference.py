"""Checkpoint files -> ready predictors; one loader for every command (dispatch on the file's `kind`).

Kinds:
- `training`: a Lightning checkpoint written by `flows fit` (optimizer state, loops, callbacks,
  `hyper_parameters` = FlowsModule arguments, `flows.config` = resolved run config).
- `inference`: written by `export_inference_checkpoint` (EMA weights as the model's weights,
  resolved config, normalisation statistics, schema versions; no optimizer).
Other kinds (e.g. `ensemble`) register a loader with `register_kind`.

Checkpoints are trusted local files (like Lightning's own loading, `torch.load(weights_only=False)`).
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

import flows
from flows.config.schema import SCHEMA_VERSION
from flows.io.checksum import ChecksumError, save_with_checksum, verify_checksum

INFERENCE_KIND = "inference"
TRAINING_KIND = "training"
INFERENCE_FORMAT_VERSION = 2
# Version 1 files were written before the displacement field's redesign (issue 17: candidate query
# identity, spline output, path memory, the trained step tokens saved with the weights).
_FIELD_REDESIGN = ("written before the displacement field's redesign (candidate query identity, smooth spline "
                   "output, trained step tokens saved with the weights): its weights do not fit this code and its "
                   "field was queried on untrained step sizes; retrain it (same config) with this version")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (names the file and what is wrong)."""


@dataclass
class Predictor:
    """A loaded model ready to run: `module.predict_step(batch)` / `module.validation_step(batch, i)` (contracts §10)."""

    module: torch.nn.Module  # a LightningModule in eval mode
    config: dict[str, Any]  # the resolved run config (data.* sizes the eval loaders)
    kind: str
    path: Path
    normalization: dict[str, Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def to(self, device: str | torch.device) -> Predictor:
        """Move the module to `device`."""
        self.module.to(device)
        return self

    @property
    def device(self) -> torch.device:
        """Device of the module's parameters."""
        return next(self.module.parameters()).device


Loader = Callable[[dict[str, Any], Path], Predictor]
_LOADERS: dict[str, Loader] = {}


def register_kind(kind: str, loader: Loader) -> None:
    """Make `load_predictor` accept files whose `kind` is `kind` (the loader gets the raw dict and the path)."""
    _LOADERS[kind] = loader


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dict, with a clear error when the file is missing or not a checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        verify_checksum(path)  # issue 13: a flipped byte is refused, never loaded
    except ChecksumError as e:
        raise CheckpointError(str(e)) from e
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as e:
        raise CheckpointError(f"{path}: cannot be read as a torch checkpoint ({e})") from e
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: expected a dict checkpoint, got {type(ckpt).__name__}")
    return ckpt


def checkpoint_kind(ckpt: dict[str, Any], path: Path | str = "?") -> str:
    """The file's `kind`; Lightning checkpoints without one count as `training`."""
    kind = ckpt.get("kind")
    if kind is None and "state_dict" in ckpt and "hyper_parameters" in ckpt:
        return TRAINING_KIND
    if kind is None:
        raise CheckpointError(f"{path}: no 'kind' field and not a Lightning checkpoint (keys: {sorted(ckpt)[:12]})")
    return str(kind)


def load_predictor(path: str | os.PathLike, device: str | torch.device = "cpu") -> Predictor:
    """Any checkpoint kind -> Predictor in eval mode on `device`."""
    path = Path(path)
    ckpt = read_checkpoint(path)
    kind = checkpoint_kind(ckpt, path)
    loader = _LOADERS.get(kind)
    if loader is None:
        raise CheckpointError(f"{path}: unknown checkpoint kind {kind!r}; known: {', '.join(sorted(_LOADERS))}")
    predictor = loader(ckpt, path)
    predictor.module.eval()
    return predictor.to(device)


def _module_from_hparams(hparams: dict[str, Any], path: Path) -> torch.nn.Module:
    from flows.module import FlowsModule

    missing = {"model", "loss", "optim", "inference"} - set(hparams)
    if missing:
        raise CheckpointError(f"{path}: hyper_parameters lack {sorted(missing)}")
    return FlowsModule(model=dict(hparams["model"]), loss=dict(hparams["loss"]), optim=dict(hparams["optim"]),
                       inference=dict(hparams["inference"]), normalization=hparams.get("normalization"))


def _config_of(ckpt: dict[str, Any], hparams: dict[str, Any]) -> dict[str, Any]:
    config = dict((ckpt.get("flows") or {}).get("config") or ckpt.get("config") or {})
    if not config:
        # a checkpoint written without RunRecord: only the model sections are known
        config = {k: hparams.get(k) for k in ("model", "loss", "optim", "inference")}
    return config


def _load_training(ckpt: dict[str, Any], path: Path) -> Predictor:
    hparams = dict(ckpt.get("hyper_parameters") or {})
    if "model.trained_step_tokens" not in (ckpt.get("state_dict") or {}):
        raise CheckpointError(f"{path}: training checkpoint {_FIELD_REDESIGN}")
    module = _module_from_hparams(hparams, path)
    load_state_dict_strict(module, ckpt["state_dict"], path)
    return Predictor(module, _config_of(ckpt, hparams), TRAINING_KIND, path, hparams.get("normalization"),
                     {"global_step": ckpt.get("global_step"), "epoch": ckpt.get("epoch")})


def _load_inference(ckpt: dict[str, Any], path: Path) -> Predictor:
    version = ckpt.get("format_version")
    if version == 1:
        raise CheckpointError(f"{path}: inference checkpoint format_version 1, {_FIELD_REDESIGN}")
    if version != INFERENCE_FORMAT_VERSION:
        raise CheckpointError(f"{path}: inference checkpoint format_version {version!r}, this code reads {INFERENCE_FORMAT_VERSION}")
    hparams = dict(ckpt["hyper_parameters"])
    module = _module_from_hparams(hparams, path)
    weights = ckpt["model_state_dict"]
    load_state_dict_strict(module.model, weights, path, what="model")
    module.ema_model.load_state_dict(weights, strict=True)
    meta = {k: ckpt.get(k) for k in ("global_step", "epoch", "weights", "data_schema_version", "created_by")}
    return Predictor(module, dict(ckpt.get("config") or {}), INFERENCE_KIND, path, hparams.get("normalization"), meta)


register_kind(TRAINING_KIND, _load_training)
register_kind(INFERENCE_KIND, _load_inference)


def _load_ensemble(ckpt: dict[str, Any], path: Path) -> Predictor:
    from flows.ensemble.io import predictor_from_ensemble  # late: flows.ensemble imports this module

    return predictor_from_ensemble(ckpt, path)


register_kind("ensemble", _load_ensemble)


def state_dict_mismatch(module: torch.nn.Module, state: dict[str, torch.Tensor]) -> str:
    """'' when `state` fits `module` exactly; else a listing of missing / unexpected keys and shape differences."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
              for k in sorted(set(own) & set(state)) if tuple(own[k].shape) != tuple(state[k].shape)]
    parts = []
    for title, items in (("missing keys", missing), ("unexpected keys", unexpected), ("shape differences", shapes)):
        if items:
            parts.append(f"{title} ({len(items)}):\n    " + "\n    ".join(items))
    return "\n  ".join(parts)


def load_state_dict_strict(module: torch.nn.Module, state: dict[str, torch.Tensor], path: Path | str, what: str = "module") -> None:
    """load_state_dict(strict) with one error listing every missing/unexpected key and shape difference."""
    problem = state_dict_mismatch(module, state)
    if problem:
        raise CheckpointError(f"{path}: weights do not fit the {what} built from its config:\n  {problem}")
    module.load_state_dict(state, strict=True)


def evaluation_weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """State dict of FlowsModel holding the weights evaluation uses (EMA when inference.use_ema)."""
    source = module.eval_model() if hasattr(module, "eval_model") else module.model
    return {k: v.detach().clone().cpu() for k, v in source.state_dict().items()}


def inference_payload(module: torch.nn.Module, config: dict[str, Any], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The dict of an inference checkpoint for `module` (evaluation weights, hparams, config; no optimizer)."""
    hparams = {k: v for k, v in dict(module.hparams).items()}
    use_ema = bool(getattr(module, "inference_cfg", {}).get("use_ema", True))
    payload = {
        "kind": INFERENCE_KIND,
        "format_version": INFERENCE_FORMAT_VERSION,
        "config_schema_version": SCHEMA_VERSION,
        "hyper_parameters": hparams,
        "normalization": hparams.get("normalization"),
        "config": config,
        "model_state_dict": evaluation_weights(module),
        "weights": "ema" if use_ema else "raw",
        "created_by": f"flows {getattr(flows, '__version__', '?')}",
    }
    payload.update(extra or {})
    return payload


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """torch.save to a temp name in the same directory, then rename."""
    return save_with_checksum(obj, path)  # issue 13: with the integrity trailer


def export_inference_checkpoint(path: str | os.PathLike, module: torch.nn.Module, config: dict[str, Any],
                                extra: dict[str, Any] | None = None) -> Path:
    """Write an inference checkpoint of `module` to `path` (atomically)."""
    return save_atomic(inference_payload(module, config, extra), path)


def export_from_checkpoint(ckpt_path: str | os.PathLike, out: str | os.PathLike) -> Path:
    """Training (or inference) checkpoint file -> inference checkpoint file."""
    p = load_predictor(ckpt_path)
    extra = {k: v for k, v in p.meta.items() if k in ("global_step", "epoch", "data_schema_version")}
    return export_inference_checkpoint(out, p.module, p.config, extra)


# ----------------------------------------------------------------------------- data
def eval_loader(predictor: Predictor, split_dir: str | os.PathLike, batch_size: int | None = None,
                num_workers: int | None = None, max_scenes: int | None = None):
    """In-order DataLoader over one prepared split directory, sized by the predictor's data config."""
    from flows.data.datamodule import FlowsDataModule

    split_dir = Path(split_dir)
    if not (split_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"--data {split_dir}: not a prepared split (no manifest.json); run `flows prep`")
    data = dict(predictor.config.get("data") or {})
    dm = FlowsDataModule(
        root=str(split_dir.parent), batch_size=int(batch_size or data.get("eval_batch_size") or 16),
        eval_batch_size=int(batch_size or data.get("eval_batch_size") or 16),
        num_workers=int(data.get("num_workers", 0) if num_workers is None else num_workers),
        max_agents=int(data.get("max_agents", 128)), max_map=int(data.get("max_map", 768)),
        predict_dir=str(split_dir), verify=bool(data.get("verify", True)),
    )
    loader = dm.predict_dataloader()
    if max_scenes is not None:
        from torch.utils.data import DataLoader, Subset

        dataset = Subset(loader.dataset, range(min(max_scenes, len(loader.dataset))))
        loader = DataLoader(dataset, batch_size=loader.batch_size, shuffle=False,
                            num_workers=loader.num_workers, collate_fn=loader.collate_fn)
    return loader


def to_device(batch: Any, device: torch.device) -> Any:
    """Tensors of a (nested) batch moved to `device`; everything else unchanged."""
    from lightning.fabric.utilities.apply_func import move_data_to_device

    return move_data_to_device(batch, device)


@torch.no_grad()
def predict_loader(predictor: Predictor, loader) -> dict[str, np.ndarray]:
    """Run predict_step over `loader` -> contracts §6 arrays (scenario_id, object_id, trajectory, score)."""
    module, device = predictor.module, predictor.device
    ids: list[str] = []
    objects, trajs, scores = [], [], []
    for i, batch in enumerate(loader):
        out = module.predict_step(to_device(batch, device), i)
        ids.extend(out["scenario_id"])
        objects.append(out["object_id"].cpu().numpy().astype(np.int64))
        trajs.append(out["trajectory"].cpu().numpy().astype(np.float32))
        scores.append(out["score"].cpu().numpy().astype(np.float32))
    if not objects:
        raise ValueError("no scenes to predict")
    return {
        "scenario_id": np.asarray(ids, dtype=str),
        "object_id": np.concatenate(objects),
        "trajectory": np.concatenate(trajs),
        "score": np.concatenate(scores),
    }


def predict_split(ckpt_path: str | os.PathLike, data_dir: str | os.PathLike, device: str | torch.device = "cpu",
                  batch_size: int | None = None, num_workers: int | None = None) -> dict[str, np.ndarray]:
    """Predictions of any checkpoint kind for every scene of a prepared split, global frame (contracts §6)."""
    predictor = load_predictor(ckpt_path, device=device)
    return predict_loader(predictor, eval_loader(predictor, data_dir, batch_size, num_workers))


@torch.no_grad()
def evaluate_loader(predictor: Predictor, loader) -> dict[str, Any]:
    """Official WOMD metrics of the predictor's validation_step outputs over `loader` (the metrics report dict)."""
    from flows.callbacks.validation_metrics import predictions_in_scene_frame
    from flows.metrics.ground_truth import from_batch
    from flows.metrics.motion_metrics import MotionMetrics

    module, device = predictor.module, predictor.device
    metric = MotionMetrics().to(device)
    seen = 0
    for i, batch in enumerate(loader):
        if "gt" not in batch:
            raise ValueError("the split has no ground truth (a test split?): use `flows predict` / `flows submit`")
        batch = to_device(batch, device)
        out = module.validation_step(batch, i)
        trajectory, score = predictions_in_scene_frame(out, batch)
        if trajectory.shape[0]:
            metric.update(trajectory, score, from_batch(batch))
            seen += int(trajectory.shape[0])
    if seen == 0:
        raise ValueError("no valid targets to evaluate")
    return metric.compute()


def evaluate_split(ckpt_path: str | os.PathLike, data_dir: str | os.PathLike, device: str | torch.device = "cpu",
                   batch_size: int | None = None, num_workers: int | None = None) -> dict[str, Any]:
    """Metrics report (breakdowns, by_object_type, by_horizon, average) of any checkpoint kind on a split."""
    predictor = load_predictor(ckpt_path, device=device)
    return evaluate_loader(predictor, eval_loader(predictor, data_dir, batch_size, num_workers))
