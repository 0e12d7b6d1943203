"""The neighbour search: the C kernel (native_kernels.nearest_valid) and the torch path against a sort by (distance, index)."""

from __future__ import annotations

import math

import pytest
import torch

from data_prep.prep import run_prep
from flows.data.collate import collate_scenes
from flows.data.dataset import SceneDataset
from flows.model import native_kernels as nk
from flows.model.local_attention import nearest_valid
from flows.model.scene_geometry import scene_geometry

pytestmark = pytest.mark.skipif(nk.library() is None, reason=f"C kernels unavailable: {nk.unavailable_reason()}")


def _by_distance_then_index(q, keys, mask, k):
    """The k smallest (d2, key index) pairs with torch's float arithmetic, by a stable sort: (index, valid)."""
    dx = q[:, :, None, 0] - keys[:, None, :, 0]
    dy = q[:, :, None, 1] - keys[:, None, :, 1]
    d2 = (dx * dx + dy * dy).masked_fill(~mask[:, None, :], math.inf)
    d2 = torch.where(torch.isfinite(d2), d2, math.inf)  # NaN is no key either
    order = torch.sort(d2, dim=-1, stable=True).indices[..., :k]  # equal distances: lower index first
    dist = d2.gather(-1, order)
    if order.shape[-1] < k:
        pad = k - order.shape[-1]
        order = torch.nn.functional.pad(order, (0, pad))
        dist = torch.nn.functional.pad(dist, (0, pad), value=math.inf)
    valid = torch.isfinite(dist)
    return torch.where(valid, order, 0), valid


def _distances(q, keys, index):
    """Squared distances [B, Lq, k] of the keys at index [B, Lq, k] from the queries."""
    B, Lq, k = index.shape
    picked = keys.gather(1, index.reshape(B, -1, 1).expand(-1, -1, 2)).reshape(B, Lq, k, 2)
    return ((q[:, :, None] - picked) ** 2).sum(-1)


def _scenes(B, Lq, Lk, dtype, seed, coherent):
    g = torch.Generator().manual_seed(seed)
    keys = torch.randn(B, Lk, 2, generator=g, dtype=dtype) * 30
    if coherent:  # polylines: each query a small step from the last, as consecutive segments are
        q = torch.cumsum(torch.randn(B, Lq, 2, generator=g, dtype=dtype), dim=1)
    else:
        q = torch.randn(B, Lq, 2, generator=g, dtype=dtype) * 30
    mask = torch.rand(B, Lk, generator=g) > 0.3
    return q, keys, mask


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("coherent", [False, True])
@pytest.mark.parametrize("threads", [1, 3])
def test_kernel_equals_the_torch_path_on_random_scenes(dtype, coherent, threads, monkeypatch):
    monkeypatch.setattr(nk, "_MIN_ROWS_PER_THREAD", 1)
    q, keys, mask = _scenes(4, 70, 90, dtype, seed=1, coherent=coherent)
    mask[1] = False  # a scene without keys
    mask[2, :] = False
    mask[2, 5] = True  # one valid key, fewer than k
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for k in (1, 7, 16, 100):  # 100 > Lk: the slots past the keys are invalid
            got = nearest_valid(q, keys, mask, k, "native")
            want = nearest_valid(q, keys, mask, k, "torch")
            assert got[0].dtype == torch.int64 and got[1].dtype == torch.bool
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), k
    finally:
        torch.set_num_threads(old)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("cpu_kernels", ["native", "torch"])
def test_equal_distances_keep_the_lower_key_index_first(dtype, cpu_kernels):
    # integer grid positions, keys repeated: many exactly equal distances, inside the k kept and across the k-th
    g = torch.Generator().manual_seed(3)
    keys = torch.randint(-4, 5, (3, 60, 2), generator=g).to(dtype)
    keys[:, 30:] = keys[:, :30]  # every position twice
    q = torch.cumsum(torch.randint(-1, 2, (3, 50, 2), generator=g), dim=1).to(dtype)
    mask = torch.rand(3, 60, generator=g) > 0.2
    for k in (4, 9, 16, 70):
        got = nearest_valid(q, keys, mask, k, cpu_kernels)
        want = _by_distance_then_index(q, keys, mask, k)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), k
        # the tied keys are really at one distance: the ranking, not the distances, decided between them
        assert torch.equal(_distances(q, keys, got[0])[got[1]], _distances(q, keys, want[0])[want[1]])
    assert (_distances(q, keys, got[0])[..., :-1] == _distances(q, keys, got[0])[..., 1:]).any()


def test_nan_and_infinite_positions_give_no_neighbour():
    q, keys, mask = _scenes(2, 12, 20, torch.float32, seed=5, coherent=True)
    q[0, 4] = math.nan  # a garbage padded query: every slot invalid
    keys[1, 3] = math.inf  # a key at infinity: never a neighbour
    keys[1, 6, 0] = math.nan
    mask[1, 3] = mask[1, 6] = True
    want = _by_distance_then_index(q, keys, mask, 5)
    for cpu_kernels in ("native", "torch"):
        got = nearest_valid(q, keys, mask, 5, cpu_kernels)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
        assert not got[1][0, 4].any() and (got[0][0, 4] == 0).all()
        assert not ((got[0][1] == 3) | (got[0][1] == 6))[got[1][1]].any()


def test_empty_inputs_and_bad_arguments():
    for B, Lq, Lk in ((2, 0, 5), (2, 4, 0), (0, 3, 3)):
        q, keys, mask = _scenes(B, Lq, Lk, torch.float32, seed=0, coherent=False)
        index, valid = nearest_valid(q, keys, mask, 3, "native")
        assert index.shape == valid.shape == (B, Lq, 3) and not valid.any()
    q, keys, mask = _scenes(1, 4, 6, torch.float32, seed=0, coherent=False)
    with pytest.raises(ValueError, match="cpu_kernels"):
        nearest_valid(q, keys, mask, 3, "cuda")
    with pytest.raises(ValueError, match="bool mask"):
        nk.nearest_valid(q, keys, mask.float(), 3)
    with pytest.raises(ValueError, match="one dtype"):
        nk.nearest_valid(q.double(), keys, mask, 3)


@pytest.fixture(scope="module")
def real_batch(womd_sample_file, tmp_path_factory) -> dict:
    """The real WOMD scenario as prepared and collated (its map segments share end points: equal distances)."""
    out = tmp_path_factory.mktemp("real") / "train"
    run_prep(str(womd_sample_file), out, "train", progress=False)
    return collate_scenes([SceneDataset(out, 128, 1024)[0]])


def test_scene_geometry_of_the_real_scene_is_the_sorted_search(real_batch):
    batch = real_batch
    key = (16, 32, 64, 30.0)
    native = scene_geometry(batch, *key, cpu_kernels="native")
    reference = scene_geometry(batch, *key, cpu_kernels="torch")
    pose = native.token_pose[..., :2]
    for name, query in (("nbr", pose), ("mem", native.target_pose[..., :2])):
        index, valid = getattr(native, f"{name}_index"), getattr(native, f"{name}_valid")
        want_index, want_valid = _by_distance_then_index(query, pose, native.token_mask, index.shape[-1])
        if name == "mem":
            want_valid = want_valid & batch["target_mask"][..., None]
        assert torch.equal(valid, want_valid) and torch.equal(index[valid], want_index[valid])
    for name in ("nbr", "mem", "pool"):  # both paths, bit for bit
        for part in ("index", "valid", "rel_pose"):
            assert torch.equal(getattr(native, f"{name}_{part}"), getattr(reference, f"{name}_{part}")), (name, part)
    # the scene has equal distances (its map segments share end points), so the tie rule was exercised
    d = _distances(pose, pose, native.nbr_index)
    assert ((d[..., :-1] == d[..., 1:]) & native.nbr_valid[..., 1:]).any()
