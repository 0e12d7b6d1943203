"""Distributed samplers: deterministic, resumable training shuffle and exact-once evaluation."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler


def epoch_permutation(num_samples: int, seed: int, epoch: int) -> np.ndarray:
    """The training order of one epoch: a permutation that depends only on (seed, epoch)."""
    rng = np.random.Generator(np.random.PCG64([int(seed), int(epoch)]))
    return rng.permutation(num_samples)


class TrainSampler(Sampler[int]):
    """Shuffled training indices of one rank; every rank gets the same count, disjoint within an epoch.

    The epoch order is `epoch_permutation(n, seed, epoch)`. With `drop_last=False` (default) it is
    padded by wrapping around to a multiple of `num_replicas` (at most `num_replicas - 1` scenes
    are seen twice in an epoch); with `drop_last=True` the tail is dropped instead. Rank r takes
    positions r, r + W, r + 2W ... of that order.

    Resume: `set_start_index(i, epoch)` makes the iteration of `epoch` start at this rank's i-th
    sample (skipping the ones already trained on); `len()` stays the full epoch length because
    Lightning counts the restored batches itself.
    """

    def __init__(
        self,
        num_samples: int,
        num_replicas: int = 1,
        rank: int = 0,
        seed: int = 0,
        shuffle: bool = True,
        drop_last: bool = False,
        epoch: int = 0,
    ) -> None:
        if num_replicas < 1 or not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is not in [0, num_replicas={num_replicas})")
        if num_samples < 0:
            raise ValueError(f"num_samples must be >= 0, got {num_samples}")
        self.num_samples = num_samples
        self.num_replicas = num_replicas
        self.rank = rank
        self.seed = seed
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.epoch = epoch
        self._start_index = 0
        self._start_epoch: int | None = None
        if drop_last:
            self.per_rank = num_samples // num_replicas
        else:
            self.per_rank = math.ceil(num_samples / num_replicas) if num_samples else 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose order the next iteration yields (Lightning calls this each epoch)."""
        self.epoch = int(epoch)

    def set_start_index(self, start_index: int, epoch: int | None = None) -> None:
        """Start the iteration of `epoch` (default: the current one) at this rank's `start_index`-th sample."""
        if start_index < 0:
            raise ValueError(f"start_index must be >= 0, got {start_index}")
        self._start_index = int(start_index)
        self._start_epoch = self.epoch if epoch is None else int(epoch)

    @property
    def start_index(self) -> int:
        """Samples of the current epoch skipped by the next iteration."""
        return self._start_index if self._start_epoch == self.epoch else 0

    def indices(self) -> np.ndarray:
        """All indices of this rank for the current epoch (ignoring the start index)."""
        n, world = self.num_samples, self.num_replicas
        order = epoch_permutation(n, self.seed, self.epoch) if self.shuffle else np.arange(n)
        total = self.per_rank * world
        if total > n:
            order = np.concatenate([order, np.resize(order, total - n)])
        else:
            order = order[:total]
        return order[self.rank :: world]

    def __iter__(self) -> Iterator[int]:
        mine = self.indices()[self.start_index :]
        return iter(mine.tolist())

    def __len__(self) -> int:
        return self.per_rank


class EvalSampler(Sampler[int]):
    """In-order evaluation indices of one rank: contiguous blocks, every scene exactly once overall.

    Ranks may get counts that differ by one (no padded repeats), so nothing may synchronise ranks
    per batch during evaluation (metrics sync once at epoch end).
    """

    def __init__(self, num_samples: int, num_replicas: int = 1, rank: int = 0) -> None:
        if num_replicas < 1 or not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is not in [0, num_replicas={num_replicas})")
        self.num_samples = num_samples
        self.num_replicas = num_replicas
        self.rank = rank
        self.start = rank * num_samples // num_replicas
        self.stop = (rank + 1) * num_samples // num_replicas

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.start, self.stop))

    def __len__(self) -> int:
        return self.stop - self.start
