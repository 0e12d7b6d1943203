"""collate_scenes: padding to the batch maxima, masks, and the exact batch format of contracts section 4."""

from __future__ import annotations

import numpy as np
import torch
from batch_factory import random_batch
from data_scene_factory import random_scene

from flows.data.collate import collate_scenes
from flows.data.features import scene_to_sample


def _samples() -> list[dict]:
    scenes = [
        random_scene(num_agents=9, num_targets=2, num_map=14, seed=10),
        random_scene(num_agents=15, num_targets=4, num_map=8, seed=11),
        random_scene(num_agents=6, num_targets=1, num_map=20, seed=12),
    ]
    return [scene_to_sample(s, max_agents=12, max_map=16) for s in scenes]


def test_padding_and_masks() -> None:
    samples = _samples()
    batch = collate_scenes(samples)
    counts_a = [len(s["agent_pose"]) for s in samples]  # 9, 12, 6
    counts_m = [len(s["map_pose"]) for s in samples]  # 14, 8, 16
    counts_n = [len(s["target_index"]) for s in samples]  # 2, 4, 1
    assert counts_a == [9, 12, 6] and counts_m == [14, 8, 16] and counts_n == [2, 4, 1]
    assert batch["agent_features"].shape == (3, 12, 11, 21)
    assert batch["map_features"].shape == (3, 16, 20, 11)
    assert batch["target_future"].shape == (3, 4, 80, 2)
    assert batch["gt"]["box_future"].shape == (3, 15, 16, 5)
    for b, s in enumerate(samples):
        a, m, n = counts_a[b], counts_m[b], counts_n[b]
        assert batch["agent_mask"][b].tolist() == [True] * a + [False] * (12 - a)
        assert batch["map_mask"][b].tolist() == [True] * m + [False] * (16 - m)
        assert batch["target_mask"][b].tolist() == [True] * n + [False] * (4 - n)
        np.testing.assert_array_equal(batch["agent_features"][b, :a].numpy(), s["agent_features"])
        np.testing.assert_array_equal(batch["map_features"][b, :m].numpy(), s["map_features"])
        np.testing.assert_array_equal(batch["target_future"][b, :n].numpy(), s["target_future"])
        np.testing.assert_array_equal(batch["gt"]["box_future"][b, : len(s["gt"]["box_future"])].numpy(), s["gt"]["box_future"])
        # padding is zeros / False
        assert not batch["agent_features"][b, a:].any() and not batch["agent_valid"][b, a:].any()
        assert not batch["map_point_valid"][b, m:].any() and not batch["map_pose"][b, m:].any()
        assert not batch["target_future_valid"][b, n:].any() and not batch["gt"]["target_future_valid"][b, n:].any()
        assert not batch["gt"]["box_current_valid"][b, len(s["gt"]["box_current_valid"]) :].any()
        # target_index points at the target's own agent row
        rows = batch["target_index"][b, :n]
        assert batch["agent_features"][b, rows, :, 17][batch["agent_valid"][b, rows]].eq(1).all()
    assert batch["scenario_id"] == [s["scenario_id"] for s in samples]
    assert batch["origin"].dtype == torch.float64 and batch["origin"].shape == (3, 3)


def test_batch_matches_shared_batch_factory_format() -> None:
    """Real batches carry the keys, dtypes and ranks of tests/batch_factory.py (plus `gt`)."""
    real = collate_scenes(_samples())
    fake = random_batch(batch_size=3)
    assert set(real) - {"gt"} == set(fake), set(real) ^ set(fake)
    for key, ref in fake.items():
        got = real[key]
        if isinstance(ref, torch.Tensor):
            assert isinstance(got, torch.Tensor), key
            assert got.dtype == ref.dtype, (key, got.dtype, ref.dtype)
            assert got.dim() == ref.dim(), (key, got.shape, ref.shape)
            assert got.shape[0] == 3
            # fixed trailing dims (features, steps, coordinates) agree
            fixed = {"agent_features": 2, "agent_valid": 2, "map_features": 3, "target_future": 2,
                     "target_future_valid": 2, "agent_pose": 2, "map_pose": 2}
            if key in fixed:
                assert got.shape[fixed[key]:] == ref.shape[fixed[key]:], key
        else:
            assert type(got) is type(ref), key
    gt = real["gt"]
    want = {
        "target_future": (torch.float32, 4), "target_future_valid": (torch.bool, 3),
        "target_current": (torch.float32, 3), "target_current_valid": (torch.bool, 2),
        "box_future": (torch.float32, 4), "box_future_valid": (torch.bool, 3),
        "box_current_valid": (torch.bool, 2), "target_row": (torch.int64, 2),
    }
    assert set(gt) == set(want)
    for key, (dtype, rank) in want.items():
        assert gt[key].dtype == dtype and gt[key].dim() == rank, key
    assert gt["target_current"].shape[-1] == 7 and gt["box_future"].shape[-2:] == (16, 5)
