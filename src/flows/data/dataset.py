"""Map-style Dataset over one prepared split (memory-mapped shards, O(1) per scene)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from data_prep.shards import SplitReader, open_split, read_manifest
from flows.data.features import scene_to_sample


class SceneDataset(Dataset):
    """Scenes of `split_dir` as `scene_to_sample` outputs (keep the `max_agents`/`max_map` nearest tokens).

    With `verify`, every shard's sha256 is checked against the manifest once, here in the
    constructor (a mismatch raises `data_prep.shards.ShardError` naming the shard). The split
    reader is opened lazily and dropped on pickling, so a DataLoader worker receives only the
    path and re-maps the shards itself (without re-hashing them).
    """

    def __init__(self, split_dir: str | os.PathLike, max_agents: int, max_map: int, verify: bool = True) -> None:
        if max_agents < 1 or max_map < 1:
            raise ValueError(f"max_agents and max_map must be >= 1, got {max_agents}, {max_map}")
        self.split_dir = Path(split_dir)
        self.max_agents = int(max_agents)
        self.max_map = int(max_map)
        self._reader: SplitReader | None = open_split(self.split_dir, verify=True) if verify else None
        self.manifest: dict[str, Any] = self._reader.manifest if self._reader else read_manifest(self.split_dir)
        self._len = int(self.manifest["num_scenes"])

    @property
    def reader(self) -> SplitReader:
        """The split's shard reader, opened on first use in this process."""
        if self._reader is None:
            self._reader = open_split(self.split_dir, verify=False)
        return self._reader

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, index: int) -> dict[str, Any]:
        return scene_to_sample(self.reader[index], self.max_agents, self.max_map)

    def scene(self, index: int) -> dict[str, Any]:
        """The raw scene record (contracts section 2) at `index`."""
        return self.reader[index]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_reader"] = None
        return state
