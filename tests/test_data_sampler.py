"""Distributed samplers: disjoint equal training parts, exact-once evaluation, determinism, resume."""

from __future__ import annotations

import numpy as np
import pytest

from flows.data.sampler import EvalSampler, TrainSampler


@pytest.mark.parametrize("world", [2, 3])
@pytest.mark.parametrize("n", [0, 1, 10, 11, 31])
def test_eval_sampler_every_scene_exactly_once(world: int, n: int) -> None:
    parts = [list(EvalSampler(n, world, r)) for r in range(world)]
    flat = [i for p in parts for i in p]
    assert sorted(flat) == list(range(n))  # each once, none repeated
    assert [len(EvalSampler(n, world, r)) for r in range(world)] == [len(p) for p in parts]
    assert max(map(len, parts)) - min(map(len, parts)) <= 1


@pytest.mark.parametrize("world", [2, 3])
@pytest.mark.parametrize("n", [12, 31])
def test_train_sampler_disjoint_equal_and_covering(world: int, n: int) -> None:
    parts = [list(TrainSampler(n, world, r, seed=7, epoch=2)) for r in range(world)]
    lengths = {len(p) for p in parts}
    assert lengths == {-(-n // world)}  # equal, ceil(n / world)
    flat = [i for p in parts for i in p]
    assert set(flat) == set(range(n))  # covers all
    repeats = len(flat) - n
    assert 0 <= repeats < world  # only the wrap-around padding repeats
    dropped = [list(TrainSampler(n, world, r, seed=7, epoch=2, drop_last=True)) for r in range(world)]
    flat_d = [i for p in dropped for i in p]
    assert len(flat_d) == len(set(flat_d)) == (n // world) * world  # disjoint, no repeats
    assert {len(p) for p in dropped} == {n // world}


def test_train_sampler_deterministic_in_seed_and_epoch() -> None:
    a = TrainSampler(50, 2, 0, seed=3)
    b = TrainSampler(50, 2, 0, seed=3)
    a.set_epoch(4)
    b.set_epoch(4)
    assert list(a) == list(b)
    b.set_epoch(5)
    assert list(a) != list(b)
    assert list(TrainSampler(50, 2, 0, seed=4, epoch=4)) != list(a)
    assert sorted(list(TrainSampler(50, 1, 0, seed=3, epoch=4))) == list(range(50))
    # rank parts come from one shared epoch order
    order = [i for pair in zip(*(TrainSampler(50, 2, r, seed=3, epoch=4) for r in range(2)), strict=True) for i in pair]
    assert sorted(order) == list(range(50))


def test_train_sampler_resume_from_offset() -> None:
    s = TrainSampler(40, 3, 1, seed=9, epoch=6)
    full = list(s)
    s.set_start_index(5)
    assert list(s) == full[5:]
    assert len(s) == len(full)  # Lightning counts the restored batches itself
    s.set_epoch(7)  # the offset belongs to epoch 6 only
    assert len(list(s)) == len(full)
    s.set_epoch(6)
    assert list(s) == full[5:]
    with pytest.raises(ValueError):
        s.set_start_index(-1)


def test_bad_rank_is_rejected() -> None:
    with pytest.raises(ValueError, match="rank"):
        TrainSampler(10, 2, 2)
    with pytest.raises(ValueError, match="rank"):
        EvalSampler(10, 0, 0)
    assert np.array_equal(TrainSampler(5, 1, 0, shuffle=False).indices(), np.arange(5))
