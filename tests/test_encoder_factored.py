"""Factored local attention and the restructured polyline encoder against straightforward references."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from flows.model import local_attention
from flows.model.local_attention import LocalAttentionLayer, gather_tokens
from flows.model.polyline_encoder import PolylineEncoder, masked_max


def _reference_layer(layer: LocalAttentionLayer, x, nbr_index, nbr_valid, pose_feat, token_mask):
    """The layer written out directly: per-neighbour keys/values = gathered projection + projected pose."""
    B, L, D = x.shape
    H = layer.num_heads
    dh = D // H
    k = nbr_index.shape[-1]
    h = layer.norm_attn(x)
    q = layer.q_proj(h).reshape(B, L, H, dh)
    kv = layer.kv_proj(h)  # [B, L, 2D]
    nbr = torch.stack([kv[b, nbr_index[b]] for b in range(B)])  # [B, L, k, 2D] by plain indexing
    kv_nbr = nbr + layer.pose_proj(pose_feat)
    key = kv_nbr[..., :D].reshape(B, L, k, H, dh)
    value = kv_nbr[..., D:].reshape(B, L, k, H, dh)
    scores = torch.einsum("blhd,blkhd->blhk", q, key) / math.sqrt(dh)
    scores = scores.masked_fill(~nbr_valid[:, :, None, :], float("-inf"))
    weights = torch.softmax(scores, dim=-1).nan_to_num(0.0)  # rows without a neighbour -> 0
    p = layer.dropout if layer.training else 0.0
    weights = F.dropout(weights, p=p, training=p > 0.0)
    attn = torch.einsum("blhk,blkhd->blhd", weights, value).reshape(B, L, D)
    attn = attn * nbr_valid.any(-1, keepdim=True).to(attn.dtype)
    x = x + layer.drop(layer.out_proj(attn))
    x = x + layer.drop(layer.ffn(layer.norm_ffn(x)))
    return x * token_mask[..., None].to(x.dtype)


def _inputs(B=3, L=11, k=5, D=16, P=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, L, D, generator=g, dtype=torch.float64)
    nbr_index = torch.randint(0, L, (B, L, k), generator=g)
    nbr_valid = torch.rand(B, L, k, generator=g) > 0.3
    nbr_valid[0, 2] = False  # a token without any neighbour
    pose_feat = torch.randn(B, L, k, P, generator=g, dtype=torch.float64)
    token_mask = torch.rand(B, L, generator=g) > 0.2
    return x, nbr_index, nbr_valid, pose_feat, token_mask


@pytest.mark.parametrize("chunk", [1 << 20, 7 * 5 * 2 * 16])  # one chunk; several uneven chunks
@pytest.mark.parametrize("backend", ["factored", "sdpa", "math"])
@pytest.mark.parametrize("bmm_below", [0, 400])  # weighted sums by bmm; by broadcast product and sum (k dh = 20 here)
@pytest.mark.parametrize("cpu_kernels", ["native", "torch"])
def test_layer_matches_reference_forward_and_gradient(backend, chunk, bmm_below, cpu_kernels, monkeypatch):
    monkeypatch.setattr(local_attention, "_GATHER_CHUNK_ELEMENTS", chunk)
    monkeypatch.setattr(local_attention, "_BMM_SCALAR_LOOP_BELOW", bmm_below)
    torch.manual_seed(0)
    layer = LocalAttentionLayer(16, 4, 24, 0.0, 6, attention_backend=backend).double().train()
    layer.cpu_kernels = cpu_kernels
    inputs = _inputs()
    x = inputs[0].clone().requires_grad_(True)
    out = layer(x, *inputs[1:])
    ref_x = inputs[0].clone().requires_grad_(True)
    ref = _reference_layer(layer, ref_x, *inputs[1:])
    torch.testing.assert_close(out, ref, atol=1e-10, rtol=1e-10)
    assert torch.all(out[0, 2][None] == out[0, 2][None])  # finite, no NaN from the empty row
    w = torch.randn_like(out)
    grads = torch.autograd.grad((out * w).sum(), [x, *layer.parameters()])
    ref_grads = torch.autograd.grad((ref * w).sum(), [ref_x, *layer.parameters()])
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)


def _layer_under_fixed_mask(weight_seed: int, input_seed: int, mask_seed: int):
    """A factored layer with only the attention dropout left (the others off), its inputs, and a fixed
    keep mask [B, L, H, k] (scaled by 1 / (1 - p)) to stand in for that dropout."""
    torch.manual_seed(weight_seed)
    layer = LocalAttentionLayer(16, 4, 24, 0.5, 6, attention_backend="factored").double().train()
    layer.drop = torch.nn.Identity()
    layer.ffn[1] = torch.nn.ReLU()  # the FFN's ReLU without its dropout
    inputs = _inputs(seed=input_seed)
    B, L, k = inputs[1].shape
    g = torch.Generator().manual_seed(mask_seed)
    keep = (torch.rand(B, L, layer.num_heads, k, generator=g) > 0.5).double() * 2.0
    return layer, inputs, keep


@pytest.mark.parametrize("cpu_kernels", ["native", "torch"])
def test_factored_dropout_matches_reference_under_the_same_mask(cpu_kernels, monkeypatch):
    # A fixed multiplicative mask in place of dropout makes sum_j w_j != 1, exercising the b_v term.
    layer, (x, nbr_index, nbr_valid, pose_feat, token_mask), keep = _layer_under_fixed_mask(1, 3, 5)
    layer.cpu_kernels = cpu_kernels
    H, k = keep.shape[2:]

    def factored_dropout(t, p=0.5, training=True, inplace=False):  # t [c, H, k] token-major
        return t * keep.reshape(-1, H, k)[: t.shape[0]] if training and p > 0 else t

    monkeypatch.setattr(local_attention, "_GATHER_CHUNK_ELEMENTS", 1 << 20)
    monkeypatch.setattr(local_attention.F, "dropout", factored_dropout)
    out = layer(x, nbr_index, nbr_valid, pose_feat, token_mask)
    monkeypatch.setattr(F, "dropout", lambda t, p=0.5, training=True, inplace=False: t * keep if training and p > 0 else t)
    ref = _reference_layer(layer, x, nbr_index, nbr_valid, pose_feat, token_mask)
    torch.testing.assert_close(out, ref, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("chunk", [1 << 20, 7 * 5 * 2 * 16])  # one chunk; several uneven chunks
@pytest.mark.parametrize("cpu_kernels", ["native", "torch"])
def test_factored_dropout_gradient_matches_reference_under_the_same_mask(chunk, cpu_kernels, monkeypatch):
    """The hand-written backwards of the attention core (local_attention._NeighbourMix, the C kernels') with a dropout mask."""
    layer, (x0, nbr_index, nbr_valid, pose_feat, token_mask), keep = _layer_under_fixed_mask(2, 4, 6)
    layer.cpu_kernels = cpu_kernels
    H, k = keep.shape[2:]
    flat_keep = keep.reshape(-1, H, k)
    calls = []

    def factored_dropout(t, p=0.5, training=True, inplace=False):  # t [c, H, k]: consecutive token chunks
        if not (training and p > 0):
            return t
        start = sum(calls)
        calls.append(t.shape[0])
        return t * flat_keep[start : start + t.shape[0]]

    monkeypatch.setattr(local_attention, "_GATHER_CHUNK_ELEMENTS", chunk)
    monkeypatch.setattr(local_attention.F, "dropout", factored_dropout)
    x = x0.clone().requires_grad_(True)
    pose = pose_feat.clone().requires_grad_(True)
    out = layer(x, nbr_index, nbr_valid, pose, token_mask)
    w = torch.randn_like(out)
    grads = torch.autograd.grad((out * w).sum(), [x, pose, *layer.parameters()])
    monkeypatch.setattr(F, "dropout", lambda t, p=0.5, training=True, inplace=False: t * keep if training and p > 0 else t)
    ref_x = x0.clone().requires_grad_(True)
    ref_pose = pose_feat.clone().requires_grad_(True)
    ref = _reference_layer(layer, ref_x, nbr_index, nbr_valid, ref_pose, token_mask)
    torch.testing.assert_close(out, ref, atol=1e-10, rtol=1e-10)
    ref_grads = torch.autograd.grad((ref * w).sum(), [ref_x, ref_pose, *layer.parameters()])
    for a, b in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)


def test_gather_tokens_matches_indexing():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 7, 5, generator=g)
    index = torch.randint(0, 7, (3, 4, 2), generator=g)
    expect = torch.stack([x[b, index[b]] for b in range(3)])
    assert torch.equal(gather_tokens(x, index), expect)


def test_polyline_encoder_matches_concatenating_reference():
    torch.manual_seed(0)
    enc = PolylineEncoder(7, 12, 10, num_layers=4).double()
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(2, 5, 6, 7, generator=g, dtype=torch.float64)
    valid = torch.rand(2, 5, 6, generator=g) > 0.3
    valid[1, 2] = False
    x = enc.pre(feats.masked_fill(~valid[..., None], 0.0))
    pooled = masked_max(x, valid)
    x = enc.post(torch.cat([x, pooled[..., None, :].expand_as(x)], dim=-1))
    ref = enc.out(masked_max(x, valid)) * valid.any(-1, keepdim=True).double()
    torch.testing.assert_close(enc(feats, valid), ref, atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_polyline_encoder_inference_path_equals_the_autograd_path(dtype):
    """Without autograd the encoder runs in place (ReLUs, zeroed padding for the pools): same values,
    garbage in padding and polylines with no valid element included."""
    torch.manual_seed(0)
    enc = PolylineEncoder(7, 12, 10, num_layers=4).to(dtype)
    enc.cpu_kernels = "torch"  # torch's LayerNorm both ways (the C one: tests/test_native_kernels.py)
    g = torch.Generator().manual_seed(2)
    feats = torch.randn(3, 9, 6, 7, generator=g).to(dtype)
    valid = torch.rand(3, 9, 6, generator=g) > 0.4
    valid[0, 1] = False
    feats[~valid] = float("nan")  # padding must never reach a value
    expect = enc(feats, valid)
    assert expect.requires_grad and torch.isfinite(expect).all()
    with torch.no_grad():
        got = enc(feats, valid)
    assert torch.equal(got, expect.detach())
    assert torch.equal(got[0, 1], torch.zeros_like(got[0, 1]))
