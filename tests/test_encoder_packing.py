"""SceneEncoder `pack_tokens`: the packed (valid tokens only) and the padded grid compute the same function;
`compute_tokens`: the per-target fields are the same when the layers compute only the tokens they depend on."""

from __future__ import annotations

import pytest
import torch
from batch_factory import random_batch

from flows.model.encoder import SceneEncoder

TINY = dict(d_model=32, num_layers=2, num_heads=4, ffn_dim=48, dropout=0.0, num_neighbors=6, memory_size=8,
            map_polyline_dim=16, pose_hidden_dim=16, pool_size=5)  # fmt: skip


# four layers over three neighbours: the tokens the layers need grow layer by layer and stay short of all
DEEP = dict(num_layers=4, num_neighbors=3, memory_size=3, pool_size=2)


def _padded_batch(seed: int) -> dict:
    """Three scenes of unequal sizes (padding in every token axis, a scene with one agent), float64."""
    batch = random_batch(3, 10, 14, 6, 3, seed=seed)
    batch["agent_mask"][1, 1:] = False
    batch["map_mask"][0, 9:] = False
    batch["map_mask"][2, 4:] = False
    batch["target_mask"][1, 1:] = False
    batch["target_index"][1, 0] = 0
    return {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in batch.items()}


def _read(ctx_geometry, B: int, L: int) -> torch.Tensor:
    """[B, L] True at the tokens the per-target fields gather (own token, memory, pool), computed here by loops."""
    read = torch.zeros(B, L, dtype=torch.bool)
    for index in (ctx_geometry.target_index[..., None], ctx_geometry.mem_index, ctx_geometry.pool_index):
        for b in range(B):
            for row in index[b].reshape(-1).tolist():
                read[b, row] = True
    return read


@pytest.mark.parametrize("compute_tokens,depth", [("all", {}), ("read", {}), ("read", DEEP)])
@pytest.mark.parametrize("seed", [0, 1])
def test_packed_equals_padded_forward_and_gradient(seed, compute_tokens, depth):
    torch.manual_seed(0)
    packed = SceneEncoder(**{**TINY, **depth}, pack_tokens=True, compute_tokens=compute_tokens).double().train()
    padded = SceneEncoder(**{**TINY, **depth}, pack_tokens=False).double().train()
    padded.load_state_dict(packed.state_dict())
    batch = _padded_batch(seed)
    a, b = packed(batch), padded(batch)
    names = ("tokens", "memory", "pool", "target_context") if compute_tokens == "all" else ("memory", "pool", "target_context")
    for name in names:
        torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=1e-12, rtol=1e-12)
    assert torch.all(a.tokens[~a.token_mask] == 0)
    if compute_tokens == "read":  # every token the per-target fields read, and only those
        read = _read(packed.geometry(batch), *a.token_mask.shape) & a.token_mask
        assert (a.token_mask & ~read).any()  # some tokens are left out, so the case is tested
        torch.testing.assert_close(a.tokens[read], b.tokens[read], atol=1e-12, rtol=1e-12)
        assert torch.all(a.tokens[~read] == 0)
    g = torch.Generator().manual_seed(seed)
    weights = [torch.randn(getattr(a, n).shape, generator=g, dtype=torch.float64) for n in names]

    def loss(ctx):
        return sum((getattr(ctx, n) * w).sum() for n, w in zip(names, weights, strict=True))

    ga = torch.autograd.grad(loss(a), list(packed.parameters()), allow_unused=True)
    gb = torch.autograd.grad(loss(b), list(padded.parameters()), allow_unused=True)
    for (name, _), x, y in zip(packed.named_parameters(), ga, gb, strict=True):
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-10, msg=name)


def test_a_plan_needing_nearly_every_token_is_not_followed(monkeypatch):
    # the plan's row copies cost more than they save when nearly every token is needed: all are computed
    from flows.model import encoder as encoder_module

    torch.manual_seed(0)
    enc = SceneEncoder(**TINY, compute_tokens="read").double().eval()
    batch = _padded_batch(0)
    with torch.no_grad():
        planned = enc(batch)
        monkeypatch.setattr(encoder_module, "_PLAN_MAX_ROWS", 0.0)
        skipped = enc(batch)
        enc.compute_tokens = "all"
        every = enc(batch)
    assert not torch.equal(planned.tokens, every.tokens)  # the plan left tokens out
    assert torch.equal(skipped.tokens, every.tokens)
    for name in ("memory", "pool", "target_context"):
        torch.testing.assert_close(getattr(planned, name), getattr(every, name), atol=1e-12, rtol=1e-12)


def test_compute_tokens_is_checked():
    with pytest.raises(ValueError, match="compute_tokens must be one of"):
        SceneEncoder(**TINY, compute_tokens="some")
    layer = SceneEncoder(**TINY).layers[0]
    x = torch.zeros(2, 4, TINY["d_model"])
    with pytest.raises(ValueError, match="needs one row of packed tokens and the queries' neighbours"):
        layer(x, torch.zeros(2, 4, 3, dtype=torch.long), torch.ones(2, 4, 3, dtype=torch.bool),
              torch.zeros(2, 4, 3, TINY["pose_hidden_dim"]), torch.ones(2, 4, dtype=torch.bool),
              query_rows=torch.tensor([0]))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_inference_blocks_equal_one_pass(dtype, monkeypatch):
    """Without autograd the encoder runs FFNs, polylines and kNN distances in row blocks: the same values as one pass.
    In float32 every product runs through oneDNN, so the blocks' fused ReLUs and residual sums run too."""
    from flows.model import encoder as encoder_module
    from flows.model import linear, local_attention

    monkeypatch.setattr(linear, "ONEDNN_MIN_FLOPS", 0)
    torch.manual_seed(0)
    enc = SceneEncoder(**TINY).to(dtype).eval()
    batch = _padded_batch(2)
    if dtype == torch.float32:
        batch = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in batch.items()}
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    with torch.enable_grad():  # autograd on: one pass everywhere
        ref = enc(batch)
    monkeypatch.setattr(local_attention, "_ROW_BLOCK", 5)
    monkeypatch.setattr(local_attention, "_KEY_BLOCK_ELEMENTS", 0)  # the keys' products in blocks of 5 too
    monkeypatch.setattr(local_attention, "_KNN_BLOCK_ELEMENTS", 3 * 24 * 4)  # kNN in blocks of 4 queries
    monkeypatch.setattr(local_attention, "_GATHER_CHUNK_ELEMENTS", 3 * 24 * 4)  # attention chunks of a few tokens
    monkeypatch.setattr(encoder_module, "_POLYLINE_BLOCK_ELEMENTS", 1)  # blocks of one polyline
    with torch.no_grad():
        out = enc(batch)
    for name in ("tokens", "target_context", "memory", "pool", "pool_mask", "memory_mask"):
        torch.testing.assert_close(getattr(out, name), getattr(ref, name), atol=tol, rtol=tol)


@pytest.mark.parametrize("row_block", [2048, 5])  # 5: the packed path's pose MLP and FFNs run in row blocks
@pytest.mark.parametrize("pack_tokens", [True, False])
def test_attention_backends_compute_the_same_encoder(pack_tokens, row_block, monkeypatch):
    """Every layer's pose projection starts with a ReLU, so the encoder hands both kinds of layer relu(pose) (fused
    into the pose MLP): the factored and the materialised layers compute the same tokens, with and without autograd."""
    from flows.model import local_attention

    monkeypatch.setattr(local_attention, "_ROW_BLOCK", row_block)
    torch.manual_seed(0)
    factored = SceneEncoder(**TINY, pack_tokens=pack_tokens, attention_backend="factored").double().eval()
    math_ = SceneEncoder(**TINY, pack_tokens=pack_tokens, attention_backend="math").double().eval()
    math_.load_state_dict(factored.state_dict())
    batch = _padded_batch(3)
    for grad in (True, False):
        with torch.set_grad_enabled(grad):
            a, b = factored(batch), math_(batch)
        for name in ("tokens", "memory", "pool"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), atol=1e-10, rtol=1e-10)
