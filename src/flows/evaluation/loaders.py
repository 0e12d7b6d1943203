"""In-order evaluation loaders over one prepared split, sized by a predictor's data config."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.apply_func import move_data_to_device
from torch.utils.data import DataLoader, Subset

from flows.checkpoint.kinds import Predictor
from flows.data.datamodule import FlowsDataModule
from flows.data.limits import MAX_AGENTS, MAX_MAP

# A checkpoint whose config has no `data` section: these sizes (in-process loading, 16 scenes a batch).
EVAL_DATA_FALLBACK = {"eval_batch_size": 16, "num_workers": 0, "max_agents": MAX_AGENTS, "max_map": MAX_MAP, "verify": True}


def eval_loader(predictor: Predictor, split_dir: str | os.PathLike, batch_size: int | None = None,
                num_workers: int | None = None, max_scenes: int | None = None) -> DataLoader:
    """In-order DataLoader over one prepared split directory, sized by the predictor's data config."""
    split_dir = Path(split_dir)
    if not (split_dir / "manifest.json").is_file():
        raise FileNotFoundError(f"--data {split_dir}: not a prepared split (no manifest.json); run `flows prep`")
    data = {**EVAL_DATA_FALLBACK, **dict(predictor.config.get("data") or {})}
    size = int(batch_size or data["eval_batch_size"] or EVAL_DATA_FALLBACK["eval_batch_size"])
    dm = FlowsDataModule(
        root=str(split_dir.parent), batch_size=size, eval_batch_size=size,
        num_workers=int(data["num_workers"] if num_workers is None else num_workers),
        max_agents=int(data["max_agents"]), max_map=int(data["max_map"]),
        predict_dir=str(split_dir), verify=bool(data["verify"]),
    )
    loader = dm.predict_dataloader()
    if max_scenes is not None:
        dataset = Subset(loader.dataset, range(min(max_scenes, len(loader.dataset))))
        loader = DataLoader(dataset, batch_size=loader.batch_size, shuffle=False,
                            num_workers=loader.num_workers, collate_fn=loader.collate_fn)
    return loader


def to_device(batch: Any, device: torch.device) -> Any:
    """Tensors of a (nested) batch moved to `device`; everything else unchanged."""
    return move_data_to_device(batch, device)
