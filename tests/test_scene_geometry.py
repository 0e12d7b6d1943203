"""The weight-free scene geometry: shared by models of equal neighbourhood sizes, computed once per ensemble batch."""

from __future__ import annotations

import pytest
import torch
from batch_factory import random_batch
from test_ensemble import _module

from flows.data.collate import select_scenes
from flows.ensemble.ensemble_model import EnsembleModel
from flows.model import encoder
from flows.model.scene_geometry import scene_geometry


@pytest.fixture(scope="module")
def batch() -> dict:
    return random_batch(batch_size=3, num_agents=10, num_map=14, num_targets=3, seed=21)


def test_given_geometry_gives_the_same_encoding(batch):
    model = _module(60).ema_model.eval()
    with torch.no_grad():
        own = model.encode(batch)
        shared = model.encode(batch, model.geometry(batch))
    for name in ("tokens", "target_context", "memory", "memory_mask", "token_mask"):
        assert torch.equal(getattr(own, name), getattr(shared, name)), name


def test_select_scenes_is_the_geometry_of_the_sub_batch(batch):
    full = scene_geometry(batch, 6, 8)
    scenes = torch.tensor([0, 2])
    sub = full.select_scenes(scenes)
    ref = scene_geometry(select_scenes(batch, scenes, 3), 6, 8)
    for name in ("nbr_index", "nbr_valid", "nbr_rel_pose", "mem_index", "mem_valid", "mem_rel_pose", "target_pose"):
        assert torch.equal(getattr(sub, name), getattr(ref, name)), name


def test_geometry_of_other_sizes_or_another_batch_is_refused(batch):
    model = _module(61).ema_model.eval()
    k, km, *_ = model.geometry_key
    with pytest.raises(ValueError, match="num_neighbors"):
        model.encode(batch, scene_geometry(batch, k + 1, km))
    other = random_batch(batch_size=2, num_agents=10, num_map=14, num_targets=3, seed=22)
    with pytest.raises(ValueError, match="geometry is of a batch"):
        model.encode(batch, scene_geometry(other, *model.geometry_key))


def test_ensemble_computes_the_geometry_once_per_neighbourhood_size(batch, monkeypatch):
    a, b = _module(62).ema_model, _module(63).ema_model
    c = _module(64, encoder={"num_neighbors": 4}).ema_model
    calls = []

    def counted(batch, *key, **options):
        calls.append(tuple(key))
        return scene_geometry(batch, *key, **options)

    # the ensemble builds the shared geometry through a member (FlowsModel.geometry), so every search,
    # shared or a member's own, shows here
    monkeypatch.setattr(encoder, "scene_geometry", counted)
    ens = EnsembleModel([a, b, c], groups=[[0], [1], [2]], stacking="never").eval()
    ens.predict(batch)
    assert sorted(calls) == sorted([a.geometry_key, c.geometry_key])  # a and b share one


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_relative_pose_kernel_has_the_torch_bits(dtype):
    """The C gather + relative pose equals relative_pose of gathered poses bit for bit: headings past 2 pi, poses
    hundreds of metres out, a NaN pose (NaN where it enters, as in torch), and queries other than the keys."""
    from flows.model import native_kernels
    from flows.model.scene_geometry import gathered_relative_pose

    if native_kernels.library() is None:
        pytest.skip(f"C kernels unavailable: {native_kernels.unavailable_reason()}")
    g = torch.Generator().manual_seed(3)
    B, L, k = 3, 97, 7
    pose = (torch.randn(B, L, 3, generator=g, dtype=torch.float64) * torch.tensor([300.0, 300.0, 9.0], dtype=torch.float64)).to(dtype)
    pose[1, 4] = float("nan")
    index = torch.randint(0, L, (B, L, k), generator=g)
    index[1, :, 0] = 4  # every token of scene 1 sees the NaN pose
    targets = pose[:, 10:15].clone()
    for query, idx in ((pose, index), (targets, index[:, :5])):
        native = gathered_relative_pose(pose, query, idx, "native")
        reference = gathered_relative_pose(pose, query, idx, "torch")
        assert native.shape == (B, query.shape[1], idx.shape[-1], 5) and native.dtype == dtype
        assert torch.equal(native.isnan(), reference.isnan()) and bool(native[1, :, 0].isnan().any())
        assert torch.equal(native.nan_to_num(7.0), reference.nan_to_num(7.0))


def test_relative_pose_kernel_refuses_an_index_out_of_range_and_leaves_autograd_to_torch():
    """An index past the tokens is an IndexError naming the token count (torch's gather raises too); with poses that
    need a gradient the torch ops run, and the gradient reaches the poses."""
    from flows.model import native_kernels
    from flows.model.scene_geometry import gathered_relative_pose

    if native_kernels.library() is None:
        pytest.skip(f"C kernels unavailable: {native_kernels.unavailable_reason()}")
    pose = torch.randn(2, 6, 3)
    index = torch.zeros(2, 6, 3, dtype=torch.long)
    index[1, 2, 1] = 6
    with pytest.raises(IndexError, match=r"outside \[0, 6\)"):
        native_kernels.relative_pose_gather(pose, pose, index)
    index[1, 2, 1] = -1
    with pytest.raises(IndexError, match=r"outside \[0, 6\)"):
        native_kernels.relative_pose_gather(pose, pose, index)
    # every token's neighbours are other tokens (a distance of 0 has no gradient)
    index = ((torch.arange(6)[:, None] + torch.arange(1, 4)) % 6).expand(2, 6, 3)
    leaf = pose.clone().requires_grad_(True)
    gathered_relative_pose(leaf, leaf, index, "native").sum().backward()
    assert leaf.grad is not None and bool(leaf.grad.isfinite().all()) and bool(leaf.grad.abs().sum() > 0)
