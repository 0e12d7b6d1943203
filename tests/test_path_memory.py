"""PathMemory: the k valid pool tokens nearest each waypoint, found by brute force, and never a padded one."""

from __future__ import annotations

import torch

from flows.model.path_memory import PathMemory


def test_path_memory_gathers_the_nearest_valid_pool_tokens():
    torch.manual_seed(0)
    B, N, Q, T, P, D, k = 2, 2, 3, 12, 9, 8, 3
    steps = [3, 7, 11]
    mem = PathMemory(D, steps, k, pose_hidden_dim=8).eval()
    traj = torch.randn(B, N, Q, T, 2) * 10
    pool = torch.randn(B, N, P, D)
    pool_pose = torch.cat([torch.randn(B, N, P, 2) * 10, torch.randn(B, N, P, 3)], -1)
    pool_mask = torch.rand(B, N, P) > 0.3
    pool_mask[1, 1] = False
    pool_mask[1, 1, :2] = True  # fewer valid tokens than k: the rest must come out invalid
    pool[~pool_mask] = 1e4  # finite garbage (the encoder zeroes padding): never in a valid slot
    with torch.no_grad():
        out, valid = mem(traj, pool, pool_pose, pool_mask)  # [B, N, Q, W*k, D], [B, N, Q, W*k]
    assert out.shape == (B, N, Q, len(steps) * k, D) and torch.isfinite(out).all()
    for b in range(B):
        for n in range(N):
            keys = pool_mask[b, n].nonzero().squeeze(1)
            for q in range(Q):
                for w, step in enumerate(steps):
                    d = (traj[b, n, q, step] - pool_pose[b, n, keys, :2]).norm(dim=-1)
                    want = min(k, keys.numel())
                    nearest = keys[d.argsort()[:want]]
                    got = valid[b, n, q, w * k:(w + 1) * k]
                    assert got.sum() == want and got[:want].all()
                    # each gathered slot holds its token's features through the embedding: compare by recomputing
                    dxy = pool_pose[b, n, nearest, :2] - traj[b, n, q, step]
                    rel = torch.cat([dxy, pool_pose[b, n, nearest, 2:4], dxy.norm(dim=-1, keepdim=True)], -1)
                    with torch.no_grad():
                        emb = mem.norm(pool[b, n, nearest] + mem.pose(rel) + mem.waypoint_embedding.weight[w])
                    torch.testing.assert_close(out[b, n, q, w * k:w * k + want], emb, atol=1e-5, rtol=1e-5)
                    assert (out[b, n, q, w * k + want:(w + 1) * k] == 0).all()


def test_equal_distances_come_in_token_order_on_both_search_paths():
    """Pool tokens at one spot (lane segments sharing an end point): the search keeps the lower token index, as the
    encoder's does, by the C kernel and by torch; both paths gather the same memory."""
    torch.manual_seed(0)
    B, N, Q, T, P, D = 1, 1, 2, 8, 6, 8
    mem = PathMemory(D, [3, 7], neighbors=2, pose_hidden_dim=8).eval()
    traj = torch.zeros(B, N, Q, T, 2)
    pool = torch.randn(B, N, P, D)
    pool_pose = torch.cat([torch.full((B, N, P, 2), 50.0), torch.randn(B, N, P, 3)], -1)
    pool_pose[0, 0, [4, 1, 3], :2] = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])  # 1, 3, 4 tie at distance 1
    pool_mask = torch.ones(B, N, P, dtype=torch.bool)
    outs = []
    for kernels in ("native", "torch"):
        mem.cpu_kernels = kernels
        with torch.no_grad():
            out, valid = mem(traj, pool, pool_pose, pool_mask)
        assert valid.all()
        outs.append(out)
    rel = torch.cat([pool_pose[0, 0, [1, 3], :2], pool_pose[0, 0, [1, 3], 2:4], torch.ones(2, 1)], -1)
    with torch.no_grad():
        want = mem.norm(pool[0, 0, [1, 3]] + mem.pose(rel) + mem.waypoint_embedding.weight[0])
    torch.testing.assert_close(outs[0][0, 0, 0, :2], want, atol=1e-5, rtol=1e-5)  # tokens 1 and 3, not 4
    torch.testing.assert_close(outs[0], outs[1], atol=1e-6, rtol=1e-6)
