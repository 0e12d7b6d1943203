"""SceneEncoder: shapes, rigid-transform invariance, padding invariance, neighbour selection, robustness."""

from __future__ import annotations

import math

import pytest
import torch
from batch_factory import random_batch

from flows.model.encoder import SceneEncoder
from flows.model.local_attention import nearest_valid, neighbour_attention
from flows.model.relative_pose import relative_pose

TINY = dict(d_model=32, num_layers=2, num_heads=4, ffn_dim=48, dropout=0.0, num_neighbors=6, memory_size=8,
            map_polyline_dim=16, pose_hidden_dim=16)  # fmt: skip


def _encoder(**kw) -> SceneEncoder:
    torch.manual_seed(0)
    return SceneEncoder(**{**TINY, **kw}).eval()


def _to_double(batch: dict) -> dict:
    return {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in batch.items()}


def _rigid(pose: torch.Tensor, angle: float, shift: tuple[float, float]) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    x, y, h = pose.unbind(-1)
    return torch.stack([c * x - s * y + shift[0], s * x + c * y + shift[1], h + angle], -1)


def test_output_shapes_and_masks():
    B, A, M, P, N = 2, 12, 20, 20, 3
    batch = random_batch(B, A, M, P, N)
    enc = _encoder()
    ctx = enc(batch)
    D = TINY["d_model"]
    assert ctx.tokens.shape == (B, A + M, D)
    assert ctx.token_pose.shape == (B, A + M, 3)
    assert ctx.token_mask.shape == (B, A + M)
    assert ctx.target_context.shape == (B, N, D)
    assert ctx.memory.shape == (B, N, TINY["memory_size"], D)
    assert ctx.memory_mask.shape == (B, N, TINY["memory_size"])
    assert torch.equal(ctx.token_mask, torch.cat([batch["agent_mask"], batch["map_mask"]], 1))
    # The target context is the target's own agent token.
    for b in range(B):
        for n in range(N):
            if batch["target_mask"][b, n]:
                assert torch.equal(ctx.target_context[b, n], ctx.tokens[b, batch["target_index"][b, n]])
            else:
                assert not ctx.memory_mask[b, n].any()
                assert torch.all(ctx.target_context[b, n] == 0)
    assert torch.all(ctx.tokens[~ctx.token_mask] == 0)
    for v in (ctx.tokens, ctx.target_context, ctx.memory):
        assert torch.isfinite(v).all()


def test_rigid_transform_invariance_float64():
    batch = _to_double(random_batch(seed=3))
    enc = _encoder().double()
    ref = enc(batch)
    moved = dict(batch)
    angle, shift = 1.234, (317.5, -842.25)
    moved["agent_pose"] = _rigid(batch["agent_pose"], angle, shift) * batch["agent_mask"][..., None]
    moved["map_pose"] = _rigid(batch["map_pose"], angle, shift) * batch["map_mask"][..., None]
    out = enc(moved)
    assert torch.equal(out.memory_mask, ref.memory_mask)
    torch.testing.assert_close(out.target_context, ref.target_context, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.memory, ref.memory, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.tokens, ref.tokens, atol=1e-5, rtol=0)
    # The check is not vacuous: a non-rigid change of poses does move the outputs.
    warped = dict(batch)
    warped["map_pose"] = batch["map_pose"] * torch.tensor([1.5, 1.0, 1.0], dtype=torch.float64)
    assert (enc(warped).target_context - ref.target_context).abs().max() > 1e-3


def test_rigid_transform_invariance_float32():
    batch = random_batch(seed=4)
    enc = _encoder()
    ref = enc(batch)
    moved = dict(batch)
    moved["agent_pose"] = _rigid(batch["agent_pose"], -2.5, (40.0, 25.0)) * batch["agent_mask"][..., None]
    moved["map_pose"] = _rigid(batch["map_pose"], -2.5, (40.0, 25.0)) * batch["map_mask"][..., None]
    out = enc(moved)
    torch.testing.assert_close(out.target_context, ref.target_context, atol=1e-4, rtol=0)
    torch.testing.assert_close(out.memory, ref.memory, atol=1e-4, rtol=0)


def _pad_with_garbage(batch: dict, extra_agents: int, extra_map: int, seed: int = 11) -> dict:
    g = torch.Generator().manual_seed(seed)
    out = dict(batch)
    B = batch["agent_mask"].shape[0]

    def cat(key: str, extra: int, fill_mask: bool = False) -> None:
        v = batch[key]
        shape = (B, extra, *v.shape[2:])
        if v.dtype == torch.bool:
            new = torch.full(shape, fill_mask)
        elif v.is_floating_point():
            new = torch.randn(shape, generator=g, dtype=v.dtype) * 50
        else:
            new = torch.randint(0, 4, shape, generator=g)
        out[key] = torch.cat([v, new], dim=1)

    for key in ("agent_pose", "agent_features", "agent_type", "agent_mask"):
        cat(key, extra_agents)
    # Garbage validity inside padded agents/segments: only agent_mask/map_mask say they are padding.
    cat("agent_valid", extra_agents, fill_mask=True)
    for key in ("map_pose", "map_features", "map_type", "map_mask"):
        cat(key, extra_map)
    cat("map_point_valid", extra_map, fill_mask=True)
    return out


def test_padding_invariance():
    batch = random_batch(seed=5)
    # Garbage in the already-padded rows as well.
    pad_a = ~batch["agent_mask"]
    batch["agent_features"] = torch.where(pad_a[..., None, None], torch.randn_like(batch["agent_features"]) * 9,
                                          batch["agent_features"])  # fmt: skip
    enc = _encoder()
    ref = enc(batch)
    A, M = batch["agent_mask"].shape[1], batch["map_mask"].shape[1]
    padded = _pad_with_garbage(batch, extra_agents=5, extra_map=7)
    out = enc(padded)
    torch.testing.assert_close(out.target_context, ref.target_context, atol=1e-6, rtol=0)
    torch.testing.assert_close(out.memory, ref.memory, atol=1e-6, rtol=0)
    assert torch.equal(out.memory_mask, ref.memory_mask)
    tok = torch.cat([out.tokens[:, :A], out.tokens[:, A + 5 : A + 5 + M]], 1)
    torch.testing.assert_close(tok, ref.tokens, atol=1e-6, rtol=0)


def _brute_knn(q, keys, mask, k):
    """Sorted list of the k nearest valid key indices by a plain Python loop."""
    res = []
    for i in range(q.shape[0]):
        cand = [(float(((q[i] - keys[j]) ** 2).sum()), j) for j in range(keys.shape[0]) if mask[j]]
        cand.sort()
        res.append([j for _, j in cand[:k]])
    return res


@pytest.mark.parametrize("cpu_kernels", ["native", "torch"])
@pytest.mark.parametrize("k", [1, 5, 40])
def test_nearest_valid_matches_brute_force(k, cpu_kernels):
    g = torch.Generator().manual_seed(k)
    B, Lq, Lk = 3, 9, 25
    q = torch.randn(B, Lq, 2, generator=g, dtype=torch.float64) * 10
    keys = torch.randn(B, Lk, 2, generator=g, dtype=torch.float64) * 10
    mask = torch.rand(B, Lk, generator=g) > 0.4
    mask[2] = False
    mask[2, 3] = True  # a scene with a single valid key
    index, valid = nearest_valid(q, keys, mask, k, cpu_kernels)
    assert index.shape == (B, Lq, k) and valid.shape == (B, Lq, k)
    for b in range(B):
        expect = _brute_knn(q[b], keys[b], mask[b], k)
        for i in range(Lq):
            n = len(expect[i])
            assert valid[b, i].tolist() == [True] * n + [False] * (k - n)
            assert index[b, i, :n].tolist() == expect[i]
            assert mask[b][index[b, i][valid[b, i]]].all()  # padding is never picked


def test_neighbour_backends_agree_and_empty_rows_are_zero():
    g = torch.Generator().manual_seed(0)
    B, L, n, H, dh = 2, 5, 4, 2, 3
    q = torch.randn(B, L, H, dh, generator=g)
    k = torch.randn(B, L, n, H, dh, generator=g)
    v = torch.randn(B, L, n, H, dh, generator=g)
    valid = torch.rand(B, L, n, generator=g) > 0.3
    valid[0, 1] = False
    a = neighbour_attention(q, k, v, valid, backend="sdpa")
    b = neighbour_attention(q, k, v, valid, backend="math")
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert torch.all(a[0, 1] == 0) and torch.isfinite(a).all()
    # Independent reference for one row: softmax over the valid neighbours only.
    bi, li, hi = 1, 2, 1
    m = valid[bi, li]
    if m.any():
        s = (k[bi, li, m, hi] @ q[bi, li, hi]) / math.sqrt(dh)
        ref = torch.softmax(s, 0) @ v[bi, li, m, hi]
        torch.testing.assert_close(a[bi, li, hi * dh : (hi + 1) * dh], ref, atol=1e-5, rtol=1e-5)


def test_fewer_valid_tokens_than_k_gives_no_nan():
    batch = random_batch(batch_size=2, num_agents=4, num_map=3, num_targets=1, seed=6)
    batch["target_index"][:] = 0
    batch["target_mask"][:] = True
    batch["agent_mask"][1, 1:] = False
    batch["agent_valid"][1, 1:] = False
    batch["map_mask"][1] = False
    batch["map_point_valid"][1] = False
    enc = _encoder(num_neighbors=16, memory_size=32)
    ctx = enc(batch)
    for v in (ctx.tokens, ctx.target_context, ctx.memory):
        assert torch.isfinite(v).all()
    assert ctx.memory.shape[2] == 32
    assert ctx.memory_mask[0, 0].sum() == 7 and ctx.memory_mask[1, 0].sum() == 1
    assert torch.all(ctx.memory[~ctx.memory_mask] == 0)


def test_single_target_and_nothing_else():
    batch = random_batch(batch_size=1, num_agents=4, num_map=1, num_targets=1, seed=7)
    for key in ("agent_pose", "agent_features", "agent_valid", "agent_mask", "agent_type"):
        batch[key] = batch[key][:, :1].clone()
    batch["target_index"][:] = 0
    batch["target_mask"][:] = True
    batch["agent_mask"][:] = True
    batch["agent_valid"][..., -1] = True
    batch["map_mask"][:] = False
    batch["map_point_valid"][:] = False
    enc = _encoder()
    ctx = enc(batch)
    assert torch.isfinite(ctx.target_context).all() and ctx.target_context.abs().sum() > 0
    assert ctx.memory_mask[0, 0].tolist() == [True] + [False] * (TINY["memory_size"] - 1)
    # A scene with no map axis at all works too.
    nomap = dict(batch)
    for key in ("map_pose", "map_features", "map_point_valid", "map_mask", "map_type"):
        nomap[key] = batch[key][:, :0]
    torch.testing.assert_close(enc(nomap).target_context, ctx.target_context, atol=1e-6, rtol=0)


def test_gradient_reaches_every_parameter():
    batch = random_batch(seed=8)
    batch["agent_type"] = torch.where(batch["agent_mask"], torch.arange(12).remainder(5).expand(2, 12), 0)
    enc = _encoder(dropout=0.1).train()
    ctx = enc(batch)
    loss = ctx.target_context.pow(2).sum() + ctx.memory.pow(2).sum() + ctx.tokens.pow(2).mean()
    loss.backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_bf16_autocast_runs():
    batch = random_batch(seed=9)
    enc = _encoder()
    ref = enc(batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = enc(batch)
    assert torch.isfinite(out.target_context.float()).all()
    assert (out.target_context.float() - ref.target_context).abs().max() < 0.1


def test_relative_pose_known_case():
    q = torch.tensor([1.0, 2.0, math.pi / 2])
    k = torch.tensor([1.0, 5.0, math.pi])
    # 3 m along the query's heading; the key is turned 90 degrees left of it.
    torch.testing.assert_close(relative_pose(q, k), torch.tensor([3.0, 0.0, 0.0, 1.0, 3.0]), atol=1e-6, rtol=0)


def test_bad_input_is_reported():
    enc = _encoder()
    batch = random_batch()
    bad = dict(batch, map_type=batch["map_type"] + 30)
    with pytest.raises(ValueError, match="map_type"):
        enc(bad)
    bad = dict(batch, agent_pose=batch["agent_pose"][..., :2])
    with pytest.raises(ValueError, match="agent_pose"):
        enc(bad)


def test_permuting_map_segments_permutes_tokens_only():
    batch = random_batch(seed=12)
    enc = _encoder()
    ref = enc(batch)
    A, M = batch["agent_mask"].shape[1], batch["map_mask"].shape[1]
    perm = torch.randperm(M, generator=torch.Generator().manual_seed(1))
    shuffled = dict(batch)
    for key in ("map_pose", "map_features", "map_point_valid", "map_mask", "map_type"):
        shuffled[key] = batch[key][:, perm]
    out = enc(shuffled)
    torch.testing.assert_close(out.target_context, ref.target_context, atol=1e-5, rtol=0)
    torch.testing.assert_close(out.tokens[:, A:], ref.tokens[:, A:][:, perm], atol=1e-5, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    batch = random_batch(seed=13)
    enc = _encoder()
    ref = enc(batch)
    dev = torch.device("cuda")
    out = enc.to(dev)({k: (v.to(dev) if torch.is_tensor(v) else v) for k, v in batch.items()})
    torch.testing.assert_close(out.target_context.cpu(), ref.target_context, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out.memory.cpu(), ref.memory, atol=1e-4, rtol=1e-4)
