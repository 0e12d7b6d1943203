"""LightningDataModule over a prepared data root (`root/<split>/manifest.json` + shards).

The samplers here do the distributed split themselves, so the Trainer must be built with
`use_distributed_sampler=False` (otherwise Lightning would wrap them in a DistributedSampler).

Mid-epoch resume: `state_dict()` (saved by Lightning in every checkpoint) records the epoch and
the number of training batches this epoch already used (from the attached trainer's fit loop);
after `load_state_dict()` the next `train_dataloader()` starts that epoch's sampler at
`batches * batch_size`, so the resumed run sees exactly the batches the interrupted one had left.
The loader's `len()` stays the full epoch; Lightning restores its batch counter and stops at it.
Nothing else is needed on the trainer side: `trainer.fit(module, datamodule=dm, ckpt_path=...)`
with a fresh FlowsDataModule of the same root / batch_size / seed / world size (a different one
warns and restarts the epoch from its first batch). Lightning's warning "your dataloader is not
resumable" is expected: the position is restored through the datamodule, not the DataLoader
(tests/test_data_dataset.py checks a real resumed Trainer sees exactly the remaining batches).
Validation / test / predict give ranks counts that may differ by one (no padded repeats), so no
per-step cross-rank sync may run in those loops (e.g. `self.log(..., sync_dist=True)` per step);
metrics should sync once at epoch end.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader

from data_prep.shards import ShardError, read_manifest
from flows.data.collate import collate_scenes
from flows.data.dataset import SceneDataset
from flows.data.limits import MAX_AGENTS, MAX_MAP
from flows.data.sampler import EvalSampler, TrainSampler


class FlowsDataModule(pl.LightningDataModule):
    """Train/val/test/predict loaders over `root/{train,val,test}` with deterministic distributed samplers."""

    def __init__(
        self,
        root: str,
        batch_size: int,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        max_agents: int = MAX_AGENTS,
        max_map: int = MAX_MAP,
        seed: int = 0,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "test",
        predict_dir: str | None = None,
        pin_memory: bool = False,
        persistent_workers: bool | None = None,
        drop_last: bool = False,
        verify: bool = True,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.root = Path(root)
        self.batch_size = int(batch_size)
        self.eval_batch_size = int(eval_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.max_agents = int(max_agents)
        self.max_map = int(max_map)
        self.seed = int(seed)
        self.split_names = {"train": train_split, "val": val_split, "test": test_split}
        self.predict_dir = Path(predict_dir) if predict_dir is not None else None
        self.pin_memory = bool(pin_memory)
        self.persistent_workers = self.num_workers > 0 if persistent_workers is None else bool(persistent_workers)
        self.drop_last = bool(drop_last)
        self.verify = bool(verify)
        self._datasets: dict[str, SceneDataset] = {}
        self._resume: dict[str, int] | None = None
        self._last_train_sampler: TrainSampler | None = None
        self._normalization: dict[str, Any] | None = None

    # ----------------------------------------------------------------- splits
    def split_dir(self, stage: str) -> Path:
        """Directory of the split used for `stage` (train / val / test / predict)."""
        if stage == "predict":
            return self.predict_dir if self.predict_dir is not None else self.root / self.split_names["test"]
        return self.root / self.split_names[stage]

    def dataset(self, stage: str) -> SceneDataset:
        """The SceneDataset of a stage (opened, and verified, once)."""
        if stage not in self._datasets:
            self._datasets[stage] = SceneDataset(self.split_dir(stage), self.max_agents, self.max_map, verify=self.verify)
        return self._datasets[stage]

    @property
    def normalization(self) -> dict[str, Any]:
        """The train split manifest's `normalization` entry (contracts section 3), needed by the model."""
        if self._normalization is None:
            path = self.split_dir("train")
            manifest = read_manifest(path)
            if "normalization" not in manifest:
                raise ShardError(f"{path / 'manifest.json'} has no 'normalization' entry (re-run `flows prep`)")
            self._normalization = manifest["normalization"]
        return self._normalization

    def setup(self, stage: str | None = None) -> None:
        """Open the datasets a Lightning stage needs (fit: train + val)."""
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("predict",)}
        for name in wanted.get(stage, ()) if stage else ():
            self.dataset(name)

    # -------------------------------------------------------------- processes
    def _world(self) -> tuple[int, int]:
        """(rank, world size): from the attached trainer, else torch.distributed, else one process."""
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            return int(trainer.global_rank), int(trainer.world_size)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        return 0, 1

    def _loader(self, dataset: SceneDataset, sampler: Any, batch_size: int, drop_last: bool) -> DataLoader:
        return DataLoader(
            dataset,
            batch_size=batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=collate_scenes,
            pin_memory=self.pin_memory,
            drop_last=drop_last,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
        )

    # ------------------------------------------------------------ dataloaders
    def train_sampler(self) -> TrainSampler:
        """This rank's training sampler, positioned at a resumed epoch/offset when one was loaded."""
        rank, world = self._world()
        sampler = TrainSampler(len(self.dataset("train")), world, rank, seed=self.seed, drop_last=self.drop_last)
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            sampler.set_epoch(int(trainer.current_epoch))
        resume, self._resume = self._resume, None
        if resume is not None:
            if (resume["world_size"], resume["batch_size"], resume["seed"]) != (world, self.batch_size, self.seed):
                warnings.warn(
                    f"resumed data state was saved with world_size={resume['world_size']}, batch_size="
                    f"{resume['batch_size']}, seed={resume['seed']}; now {world}, {self.batch_size}, {self.seed}: "
                    f"epoch {resume['epoch']} restarts from its first batch",
                    stacklevel=2,
                )
                sampler.set_epoch(resume["epoch"])
            else:
                sampler.set_epoch(resume["epoch"])
                sampler.set_start_index(resume["batches"] * self.batch_size)
        self._last_train_sampler = sampler
        return sampler

    def train_dataloader(self) -> DataLoader:
        """Shuffled (seed, epoch) loader over this rank's disjoint part of the train split."""
        return self._loader(self.dataset("train"), self.train_sampler(), self.batch_size, self.drop_last)

    def _eval_loader(self, stage: str) -> DataLoader:
        rank, world = self._world()
        dataset = self.dataset(stage)
        return self._loader(dataset, EvalSampler(len(dataset), world, rank), self.eval_batch_size, False)

    def val_dataloader(self) -> DataLoader:
        """Every val scene exactly once across ranks, in order."""
        return self._eval_loader("val")

    def test_dataloader(self) -> DataLoader:
        """Every test scene exactly once across ranks, in order."""
        return self._eval_loader("test")

    def predict_dataloader(self) -> DataLoader:
        """Every scene of `predict_dir` (default: the test split) exactly once across ranks."""
        return self._eval_loader("predict")

    # ----------------------------------------------------------------- resume
    def state_dict(self) -> dict[str, Any]:
        """Epoch and training batches already used this epoch (from the trainer's fit loop when attached)."""
        rank, world = self._world()
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            progress = trainer.fit_loop.epoch_progress.current
            if progress.ready == progress.processed and progress.started == progress.processed:
                # Lightning's own test for "the last epoch is finished": resume at the next one's start
                # (e.g. a save after fit, where the batch counter still holds the finished epoch's count).
                epoch, batches = int(progress.processed), 0
            else:
                epoch = int(trainer.current_epoch)
                batches = int(trainer.fit_loop.epoch_loop.batch_progress.current.ready)
            total = trainer.num_training_batches
            if isinstance(total, int) and total > 0 and batches >= total:
                # the epoch is used up (saved at its last batch or after it ended): resume at the next one
                last = self._last_train_sampler.epoch if self._last_train_sampler is not None else epoch
                epoch, batches = max(epoch, last + 1), 0
        elif self._last_train_sampler is not None:
            epoch = self._last_train_sampler.epoch
            batches = self._last_train_sampler.start_index // self.batch_size
        else:
            epoch, batches = 0, 0
        return {"epoch": epoch, "batches": batches, "batch_size": self.batch_size, "world_size": world, "seed": self.seed}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Remember where to resume; applied by the next `train_dataloader()`."""
        missing = {"epoch", "batches", "batch_size", "world_size", "seed"} - set(state_dict)
        if missing:
            raise KeyError(f"FlowsDataModule state lacks {sorted(missing)}: {json.dumps(state_dict, default=str)}")
        self._resume = {k: int(state_dict[k]) for k in ("epoch", "batches", "batch_size", "world_size", "seed")}

    def __repr__(self) -> str:
        return f"FlowsDataModule(root={os.fspath(self.root)!r}, batch_size={self.batch_size})"
