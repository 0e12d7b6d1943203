"""Local (k-nearest-neighbour) attention with relative-pose embeddings, MTR++-style."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from flows.model import native_attention, native_kernels, product_kernels
from flows.model.dropout import Dropout, ReLUDropout, dropout
from flows.model.linear import Linear, linear_add, linear_relu
from flows.model.softmax import softmax_lastdim

ATTENTION_BACKENDS = ("factored", "sdpa", "math")

# The CUDA fused SDPA kernels have been limited to a batch dimension below 2**16; every query
# token is its own attention batch here, so long inputs are split into chunks of this size.
_SDPA_MAX_BATCH = 32768
# Elements of one gathered key/value block of the factored attention on CPU: 4 MiB of float32, so
# the block, and in the backward the two blocks of outer products as large, stay in the cache from
# the op that writes them to the ones that read them (16 MiB blocks, which went out to memory, ran a
# paper-config training step ~6 % slower: docs/decisions.md, "Cache-sized attention chunks").
_GATHER_CHUNK_ELEMENTS = 1 << 20
# The same on CUDA: 16 MiB, fewer chunks and so fewer kernel launches.
_GATHER_CHUNK_ELEMENTS_CUDA = 1 << 22
# Elements of one block of kNN distances [B, queries, Lk] for the torch path (8 MiB of float32, and 16 MiB of the
# int64 ranking keys: under glibc's largest mmap threshold, 32 MiB, and few blocks, so few small ops on many-thread
# machines).
_KNN_BLOCK_ELEMENTS = 1 << 21
# Rows of the per-token blocks of inference (row_blocks, the layers' query blocks): the paper config's FFN hidden of
# 6144 rows is 24 MiB, under glibc's 32 MiB mmap threshold (flows.allocator keeps such blocks mapped; a whole layer
# of 16 real-size scenes in one block took ~18k page faults per pass). Fewer, larger blocks ran the paper batch
# ~6 % faster than blocks of 2048 on the Intel host (docs/decisions.md, issue 16).
_ROW_BLOCK = 6144
# Elements of the normalised keys whose key/value products one block computes (24 MiB of float32, row_blocks)
_KEY_BLOCK_ELEMENTS = 6 << 20
# ATen's CPU bmm multiplies matrices with rows x columns x contraction below this in its own scalar loop
# instead of the BLAS (measured 5-7x slower per element than MKL's batched path just above it).
_BMM_SCALAR_LOOP_BELOW = 400


def row_blocks(fn, x: torch.Tensor, rows: int | None = None) -> torch.Tensor:
    """fn(x) for a per-row fn of x [..., R, C], in blocks of `rows` rows when no gradient is recorded (same values).

    Without autograd nothing keeps the intermediates, so blocks keep them small: a fresh tensor
    above glibc's mmap threshold (at most 32 MiB) costs a page fault per 4 KiB on first touch,
    which made batches of real-size scenes cost more per scene than one scene alone.
    """
    rows = _ROW_BLOCK if rows is None else rows
    n = x.shape[-2]
    if torch.is_grad_enabled() or n <= rows or torch.compiler.is_compiling():
        return fn(x)
    first = fn(x[..., :rows, :])
    out = first.new_empty(*first.shape[:-2], n, first.shape[-1])  # written block by block: no list of blocks to join
    out[..., :rows, :] = first
    for s in range(rows, n, rows):
        out[..., s:s + rows, :] = fn(x[..., s:s + rows, :])
    return out


def nearest_valid(
    query_xy: torch.Tensor, key_xy: torch.Tensor, key_mask: torch.Tensor, k: int, cpu_kernels: str = "native"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest valid keys of every query by Euclidean distance, nearest first.

    query_xy [B, Lq, 2], key_xy [B, Lk, 2], key_mask [B, Lk] -> (index [B, Lq, k] into the key axis,
    valid [B, Lq, k]). Padding keys are never selected; slots beyond the number of valid keys are
    invalid and their index is 0 (a safe gather target whose value must be masked by the caller).
    Equal distances come in key order (the k smallest (distance², key index) pairs), on every path:
    real maps have many (segments share end points), and torch's topk leaves their order
    unspecified, so the torch path ranks keys that pack the two. `cpu_kernels` "native" runs the C
    kernel where it applies (native_kernels.nearest_valid, the same arithmetic); "torch" the
    distance tensor and topk.
    """
    if k < 1:
        raise ValueError(f"nearest_valid: k must be >= 1, got {k}")
    if cpu_kernels not in native_kernels.CPU_KERNELS:
        raise ValueError(f"nearest_valid: cpu_kernels must be one of {native_kernels.CPU_KERNELS}, got {cpu_kernels!r}")
    if cpu_kernels == "native" and native_kernels.applies(query_xy, key_xy) and key_mask.device.type == "cpu":
        return native_kernels.nearest_valid(query_xy, key_xy, key_mask.bool(), k)
    B, Lq, Lk = query_xy.shape[0], query_xy.shape[1], key_xy.shape[1]
    block = max(1, _KNN_BLOCK_ELEMENTS // max(1, B * Lk))  # queries per block
    if Lq > block and not torch.compiler.is_compiling():
        parts = [nearest_valid(query_xy[:, s:s + block], key_xy, key_mask, k, "torch") for s in range(0, Lq, block)]
        return torch.cat([p[0] for p in parts], dim=1), torch.cat([p[1] for p in parts], dim=1)
    dx = query_xy[:, :, None, 0] - key_xy[:, None, :, 0]  # [B, Lq, Lk]
    dy = query_xy[:, :, None, 1] - key_xy[:, None, :, 1]
    d2 = dx * dx + dy * dy
    # NaN (a garbage padded query pose) is no key, as padding is: both rank last and end up invalid
    d2 = d2.masked_fill(~key_mask[:, None, :] | torch.isnan(d2), math.inf)
    num_keys = d2.shape[-1]
    if num_keys < k:
        d2 = F.pad(d2, (0, k - num_keys), value=math.inf)
    if d2.dtype == torch.float32:
        # d2 >= 0: its bits order as the floats do, so (bits << 32) | key index ranks by (d2, index),
        # every key distinct; +inf is 0x7F800000
        rank = d2.view(torch.int32).to(torch.int64).bitwise_left_shift_(32)
        rank.bitwise_or_(torch.arange(rank.shape[-1], device=rank.device))
        top, index = torch.topk(rank, k, dim=-1, largest=False, sorted=True)  # [B, Lq, k]
        valid = top < (0x7F800000 << 32)
    else:
        dist2, index = torch.sort(d2, dim=-1, stable=True)  # stable: equal distances in key order
        index, valid = index[..., :k], torch.isfinite(dist2[..., :k])
    index = torch.where(valid, index, torch.zeros_like(index))
    return index, valid


def flat_token_index(index: torch.Tensor, num_tokens: int) -> torch.Tensor:
    """index [B, Lq, k] into a per-scene axis of length L -> [B * Lq * k] into the flattened [B * L] axis."""
    B = index.shape[0]
    offset = torch.arange(B, device=index.device, dtype=index.dtype) * num_tokens
    return (index + offset[:, None, None]).reshape(-1)


def gather_tokens(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x [B, L, C], index [B, Lq, k] -> [B, Lq, k, C]."""
    B, Lq, k = index.shape
    L, C = x.shape[1], x.shape[-1]
    # Row copies by index_select on the flattened token axis move whole C-vectors at once;
    # torch.gather with an expanded index reads one index per element and was ~3x slower.
    flat = flat_token_index(index, L)
    return x.reshape(B * L, C).index_select(0, flat).reshape(B, Lq, k, C)


def neighbour_attention(
    q: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    valid: torch.Tensor,
    dropout_p: float = 0.0,
    backend: str = "sdpa",
) -> torch.Tensor:
    """Each query attends to its own neighbour set.

    q [B, L, H, dh], key/value [B, L, n, H, dh], valid [B, L, n] -> [B, L, H * dh].
    Rows without a valid neighbour return zeros (never NaN).
    """
    B, L, H, dh = q.shape
    n = key.shape[2]
    any_valid = valid.any(dim=-1, keepdim=True)  # [B, L, 1]
    # An all-False mask row would give NaN; let such rows see slot 0 (finite values) and zero
    # their output below.
    first = torch.zeros_like(valid)
    first[..., 0] = True
    mask = valid | (first & ~any_valid)
    q4 = q.reshape(B * L, H, 1, dh)
    k4 = key.reshape(B * L, n, H, dh).transpose(1, 2)  # [B*L, H, n, dh]
    v4 = value.reshape(B * L, n, H, dh).transpose(1, 2)
    m4 = mask.reshape(B * L, 1, 1, n)
    if backend == "sdpa":
        outs = [
            F.scaled_dot_product_attention(qc, kc, vc, attn_mask=mc, dropout_p=dropout_p)
            for qc, kc, vc, mc in zip(
                q4.split(_SDPA_MAX_BATCH),
                k4.split(_SDPA_MAX_BATCH),
                v4.split(_SDPA_MAX_BATCH),
                m4.split(_SDPA_MAX_BATCH),
                strict=True,
            )
        ]
        out = outs[0] if len(outs) == 1 else torch.cat(outs, dim=0)
    elif backend == "math":
        scores = (q4 @ k4.transpose(-1, -2)) / math.sqrt(dh)  # [B*L, H, 1, n]
        scores = scores.masked_fill(~m4, float("-inf"))
        weights = torch.softmax(scores, dim=-1)
        weights = dropout(weights, dropout_p, dropout_p > 0.0)
        out = weights @ v4
    else:
        raise ValueError(f"neighbour_attention: backend must be 'sdpa' or 'math', got {backend!r}")
    out = out.reshape(B, L, H * dh)
    return out * any_valid.to(out.dtype)


def _chunk_rows(flat: torch.Tensor, heads: int) -> torch.Tensor:
    """Rows of the (token, key/value, head) kv layout read by a chunk: flat [c, k] -> [2, c, H, k]."""
    part = torch.arange(2 * heads, device=flat.device, dtype=flat.dtype).reshape(2, 1, heads, 1)
    return flat[None, :, None, :] * (2 * heads) + part


def _chunk_size(k: int, dh: int, heads: int, device: torch.device) -> int:
    """Query tokens per chunk of the attention core: a gathered [2, c * heads, k, dh] block of the device's size."""
    elements = _GATHER_CHUNK_ELEMENTS if device.type == "cpu" else _GATHER_CHUNK_ELEMENTS_CUDA
    return max(1, elements // (k * 2 * heads * dh))


def _gather_block(kv: torch.Tensor, rows: torch.Tensor, buffer: torch.Tensor | None) -> torch.Tensor:
    """kv rows [R] -> [R, dh], into `buffer` (reused across chunks) where given."""
    if buffer is None or torch.compiler.is_compiling():
        return kv.index_select(0, rows)
    # A fresh output block cost ~2x the copy itself in first-touch page faults (measured with the
    # 16 MiB blocks of the time); reusing one buffer across chunks keeps it resident.
    out = buffer[: rows.numel()]
    torch.index_select(kv, 0, rows, out=out)
    return out


def _weighted_rows(w: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """sum_j w_j rows_j per batch entry: w [N, k], rows [N, k, dh] -> [N, dh] (bmm of [1, k] x [k, dh])."""
    if rows.device.type == "cpu" and rows.shape[1] * rows.shape[2] < _BMM_SCALAR_LOOP_BELOW:
        # under ATen's scalar-loop threshold (the demo's k = 12, dh = 16) a broadcast product and a sum
        # over k ran ~3.5x faster than that loop; above it MKL's batched product is faster
        return (w[..., None] * rows).sum(dim=1)
    return torch.bmm(w[:, None], rows)[:, 0]


def _mix_forward(q, q_pose, kv, pose, flat, mask, dropout_p: float, keep_weights: bool, chunk: int | None = None,
                 train: bool | None = None):
    """Forward of the attention core chunk by chunk -> (out, mix, weights or None, dropped weights or None)."""
    n, H, dh = q.shape
    k = flat.shape[1]
    chunk = _chunk_size(k, dh, H, q.device) if chunk is None else chunk
    train = dropout_p > 0.0 if train is None else train  # a bool given by compiled callers (never symbolic)
    buffer = kv.new_empty(2 * min(chunk, n) * H * k, dh) if n > chunk else None
    outs, mixes, weights_all, dropped_all = [], [], [], []
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        c = e - s
        kv_nbr = _gather_block(kv, _chunk_rows(flat[s:e], H).reshape(-1), buffer).reshape(2, c * H, k, dh)
        scores = torch.bmm(q[s:e].reshape(c * H, 1, dh), kv_nbr[0].transpose(1, 2)).reshape(c, H, k)
        scores = torch.baddbmm(scores, q_pose[s:e], pose[s:e].transpose(1, 2))  # + (W_k^T q) . p_j
        scores = scores.masked_fill(~mask[s:e, None, :], float("-inf"))
        weights = softmax_lastdim(scores)
        dropped = dropout(weights, dropout_p, train)  # [c, H, k]
        outs.append(_weighted_rows(dropped.reshape(c * H, k), kv_nbr[1]).reshape(c, H, dh))
        mix = torch.bmm(dropped, pose[s:e])  # [c, H, P]: sum_j w_j p_j
        if train:
            mix = torch.cat([mix, dropped.sum(dim=-1, keepdim=True)], dim=-1)  # with sum_j w_j
        mixes.append(mix)
        if keep_weights:
            weights_all.append(weights)
            dropped_all.append(dropped)
    out, mix = _cat(outs), _cat(mixes)
    if not keep_weights:
        return out, mix, None, None
    return out, mix, _cat(weights_all), _cat(dropped_all)


def _cat(xs: list[torch.Tensor]) -> torch.Tensor:
    return xs[0] if len(xs) == 1 else torch.cat(xs, dim=0)


class _NeighbourMix(torch.autograd.Function):
    """The factored attention core, chunked over tokens, with a hand-written backward.

    Autograd through the chunked forward kept every gathered key/value block for the backward
    and gave each chunk's gather a zero-filled gradient of the whole kv tensor, summed chunk by
    chunk (a fill, a scatter and an add of B * L * 2D floats per chunk). Here the backward
    re-gathers each block (nothing of size k * 2D is kept: less activation memory) and scatters
    all chunks into one gradient buffer, whole token rows at a time; it saves only the [n, H, k]
    weights.
    """

    @staticmethod
    def forward(ctx, q, q_pose, kv, pose, flat, mask, dropout_p: float):  # noqa: D102 (autograd.Function API)
        out, mix, weights, dropped = _mix_forward(q, q_pose, kv, pose, flat, mask, dropout_p, keep_weights=True)
        ctx.save_for_backward(q, q_pose, kv, pose, flat, weights, dropped)
        ctx.dropout = dropout_p > 0.0
        ctx.mark_non_differentiable(flat, mask)
        return out, mix

    @staticmethod
    def backward(ctx, grad_out, grad_mix):  # noqa: D102 (autograd.Function API)
        q, q_pose, kv, pose, flat, weights, dropped = ctx.saved_tensors
        n, H, dh = q.shape
        k, P = flat.shape[1], pose.shape[-1]
        chunk = _chunk_size(k, dh, H, q.device)
        buffer = kv.new_empty(2 * min(chunk, n) * H * k, dh) if n > chunk else None
        grad_q = torch.empty_like(q)
        grad_q_pose = torch.empty_like(q_pose)
        grad_pose = torch.empty_like(pose)
        # kv rows are (token, key/value, head): keys and values scattered by whole token rows into
        # one buffer each, joined token-major [n, 2, H, dh] at the end (writing the outer products
        # into the two halves of one [c, k, 2, H, dh] block directly ran 2x slower: strided writes)
        grad_key = torch.zeros(n, H, dh, dtype=kv.dtype, device=kv.device)
        grad_value = torch.zeros(n, H, dh, dtype=kv.dtype, device=kv.device)
        block_key = kv.new_empty(min(chunk, n), k, H, dh)
        block_value = kv.new_empty(min(chunk, n), k, H, dh)
        grad_out = grad_out.contiguous()
        grad_mix = grad_mix.contiguous()
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            c = e - s
            kv_nbr = _gather_block(kv, _chunk_rows(flat[s:e], H).reshape(-1), buffer).reshape(2, c * H, k, dh)
            w, wd = weights[s:e], dropped[s:e]  # [c, H, k]
            g_out = grad_out[s:e]  # [c, H, dh]
            g_mix = grad_mix[s:e]
            # d(dropped weights): from out = w' V, mix = w' p (and sum_j w'_j)
            g_wd = torch.bmm(g_out.reshape(c * H, 1, dh), kv_nbr[1].transpose(1, 2)).reshape(c, H, k)
            g_wd = torch.baddbmm(g_wd, g_mix[..., :P], pose[s:e].transpose(1, 2))
            if ctx.dropout:
                g_wd = g_wd + g_mix[..., P:]
                # the dropout mask as a factor per weight (0 where dropped; w = 0 gives no gradient anyway)
                g_w = g_wd * torch.where(w > 0, wd / torch.where(w > 0, w, 1.0), 0.0)
            else:
                g_w = g_wd
            g_s = w * (g_w - (w * g_w).sum(dim=-1, keepdim=True))  # softmax backward [c, H, k]
            grad_q[s:e] = _weighted_rows(g_s.reshape(c * H, k), kv_nbr[0]).reshape(c, H, dh)
            grad_q_pose[s:e] = torch.bmm(g_s, pose[s:e])
            # outer products per neighbour slot: d key_j = g_s_j q, d value_j = w'_j d out  [c, k, H, dh]
            bk, bv = block_key[:c], block_value[:c]
            torch.mul(g_s.transpose(1, 2)[..., None], q[s:e, None], out=bk)
            torch.mul(wd.transpose(1, 2)[..., None], g_out[:, None], out=bv)
            rows = flat[s:e].reshape(-1)
            grad_key.index_add_(0, rows, bk.reshape(c * k, H, dh))
            grad_value.index_add_(0, rows, bv.reshape(c * k, H, dh))
            grad_pose[s:e] = torch.bmm(g_s.transpose(1, 2), q_pose[s:e]) + torch.bmm(wd.transpose(1, 2), g_mix[..., :P])
        grad_kv = torch.stack([grad_key, grad_value], dim=1)  # [n, 2, H, dh]
        return grad_q, grad_q_pose, grad_kv.reshape(n * 2 * H, dh), grad_pose, None, None, None


def neighbour_mix(
    q: torch.Tensor, q_pose: torch.Tensor, kv: torch.Tensor, pose: torch.Tensor, flat: torch.Tensor,
    mask: torch.Tensor, dropout_p: float = 0.0, train: bool | None = None, cpu_kernels: str = "native",
    pose_rows: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The factored attention core: each token's softmax over its k neighbours.

    q [n, H, dh] (scaled), q_pose [n, H, P] (W_k^T q), kv [n * 2H, dh] rows (token, key/value,
    head), pose [n, k, P], flat [n, k] neighbour rows into the n tokens, mask [n, k] (every row
    with one True) -> (sum_j w_j v_j [n, H, dh], sum_j w_j p_j [n, H, P], with sum_j w_j appended
    [n, H, P + 1] when dropout_p > 0). `cpu_kernels` (native_kernels.CPU_KERNELS) picks the CPU implementation:
    the C kernels (native_attention) or chunked torch ops. `pose_rows` [n], if given: query c's pose
    features are row pose_rows[c] of pose [u, k, P] (the C kernels read them there, without autograd).
    """
    native = cpu_kernels == "native" and native_kernels.applies(q, q_pose, kv, pose)  # never while compiling
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (q, q_pose, kv, pose))
    if pose_rows is not None and (grad or not native):  # only the kernels' forward reads the rows in place
        pose, pose_rows = pose.index_select(0, pose_rows), None
    if torch.compiler.is_compiling():
        # one block, autograd through plain ops: the compiler fuses and plans memory itself
        return _mix_forward(q, q_pose, kv, pose, flat, mask, dropout_p, keep_weights=False, chunk=q.shape[0], train=train)[:2]
    if native:
        if grad:
            return native_attention.NativeNeighbourMix.apply(q, q_pose, kv, pose, flat, mask, float(dropout_p))
        return native_attention.mix_forward(q, q_pose, kv, pose, flat, mask, float(dropout_p), dropout_p > 0.0,
                                            pose_rows)
    # Token chunks keep each gathered block small (cache-resident, and below the allocator's
    # mmap threshold: large fresh tensors cost a page fault per 4 KiB on first touch).
    if grad:
        return _NeighbourMix.apply(q, q_pose, kv, pose, flat, mask, float(dropout_p))
    return _mix_forward(q, q_pose, kv, pose, flat, mask, float(dropout_p), keep_weights=False)[:2]


class PoseProjection(Linear):
    """The relative-pose projection [W_k; W_v] p + [b_k; b_v] added to the keys and values (pose_dim -> 2D),
    with the two products the factored attention takes from it instead of calling it."""

    def query_pose(self, q: torch.Tensor) -> torch.Tensor:
        """W_k^T q per head: q [n, H, dh] -> [n, H, P]."""
        _, H, dh = q.shape
        w_key = self.weight[: H * dh].reshape(H, dh, -1)
        return torch.einsum("nhd,hdp->nhp", q, w_key)

    def _value_terms(self, mix: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """W_v mix per head, a fresh product [n, H, dh], and b_v [1, H, dh], for mix [n, H, P]."""
        _, H, P = mix.shape
        D = self.out_features // 2
        return (torch.einsum("nhp,hdp->nhd", mix, self.weight[D:].reshape(H, D // H, P)),
                self.bias[D:].reshape(1, H, D // H))

    def pose_value(self, mix: torch.Tensor, weight_sum: torch.Tensor | None = None) -> torch.Tensor:
        """W_v (sum_j w_j p_j) + (sum_j w_j) b_v per head: mix [n, H, P], weight_sum [n, H, 1] (None: 1) -> [n, H, dh]."""
        value, b_value = self._value_terms(mix)
        return value + (b_value if weight_sum is None else weight_sum * b_value)

    def add_pose_value_(self, out: torch.Tensor, mix: torch.Tensor) -> torch.Tensor:
        """out + pose_value(mix) written into out [n, H, dh] (no autograd): the same sums, the bias joining the
        product first, without the two fresh tensors."""
        value, b_value = self._value_terms(mix)
        return out.add_(value.add_(b_value))


class LocalAttentionLayer(nn.Module):
    """Pre-norm transformer layer where each token attends to its k nearest valid tokens.

    The neighbour's relative pose (in the query token's frame) enters as an embedding added to
    the keys and the values, so the layer sees only relative geometry.
    """

    cpu_kernels: str = "native"  # native_kernels.CPU_KERNELS, per instance through native_kernels.set_cpu_kernels

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        ffn_dim: int,
        dropout: float,
        pose_dim: int,
        attention_backend: str = "factored",
    ) -> None:
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"LocalAttentionLayer: d_model {d_model} not divisible by num_heads {num_heads}")
        if attention_backend not in ATTENTION_BACKENDS:
            raise ValueError(f"LocalAttentionLayer: attention_backend must be one of {ATTENTION_BACKENDS}")
        self.num_heads = num_heads
        self.dropout = dropout
        # a bool fixed here: torch.compile(dynamic=True) traces float attributes symbolically, bools as constants
        self.has_dropout = dropout > 0.0
        self.attention_backend = attention_backend
        self.norm_attn = nn.LayerNorm(d_model)
        self.q_proj = Linear(d_model, d_model)
        self.kv_proj = Linear(d_model, 2 * d_model)
        self.pose_proj = nn.Sequential(nn.ReLU(), PoseProjection(pose_dim, 2 * d_model))
        self.out_proj = Linear(d_model, d_model)
        self.norm_ffn = nn.LayerNorm(d_model)
        # ReLU and dropout as one op (it saves only its output, no mask); the Identity keeps the
        # second Linear at index 3, where the state dicts of earlier checkpoints have it
        self.ffn = nn.Sequential(Linear(d_model, ffn_dim), ReLUDropout(dropout), nn.Identity(), Linear(ffn_dim, d_model))
        self.drop = Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        nbr_index: torch.Tensor,
        nbr_valid: torch.Tensor,
        pose_feat: torch.Tensor,
        token_mask: torch.Tensor,
        pose_act: torch.Tensor | None = None,
        query_rows: torch.Tensor | None = None,
        pose_rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x [B, L, D], nbr_index/nbr_valid [B, L, k], pose_feat [B, L, k, pose_dim], token_mask [B, L] -> [B, L, D].

        `pose_act`, if given, must be relu(pose_feat) (the start of pose_proj): callers that share
        pose_feat across layers compute it once. `query_rows` [m] (with B = 1) asks for the outputs of
        those rows of x only, [1, m, D]: the neighbour inputs (nbr_index, nbr_valid, pose_feat,
        pose_act, token_mask) are then the m queries' [1, m, ...], nbr_index into x's rows; the keys
        and values are built from x, the rest of the layer (query, attention, output projection, FFN)
        runs on the m queries.

        `pose_rows` [L] (with B = 1), if given: query i's pose features are row pose_rows[i] of pose_feat
        and pose_act [1, u, k, ...] (u >= L), which callers share across layers whose queries are
        subsets of one set. Blocked inference then copies one block's rows at a time.
        """
        if self.attention_backend == "factored" and pose_act is None:
            pose_act = torch.relu(pose_feat)
        x_all = x  # [B, L, D]: the tokens whose keys and values the queries read
        if query_rows is not None:
            if x.shape[0] != 1 or nbr_index.shape[:2] != (1, query_rows.shape[0]):
                raise ValueError(f"LocalAttentionLayer: query_rows [{query_rows.shape[0]}] needs one row of packed "
                                 f"tokens and the queries' neighbours, got x {tuple(x.shape)}, nbr_index "
                                 f"{tuple(nbr_index.shape)}")
            x = x.index_select(1, query_rows)  # [1, m, D]
        blocked = self._blocked_inference(x)
        if pose_rows is not None and not blocked:
            # the rows of the whole layer at once where no blocks run (autograd, CUDA, the other backends)
            selected = pose_feat.index_select(1, pose_rows)
            if pose_act is not None:
                pose_act = selected if pose_act is pose_feat else pose_act.index_select(1, pose_rows)
            pose_feat, pose_rows = selected, None
        if blocked:
            return self._forward_blocks(x, nbr_index, nbr_valid, pose_act, token_mask,
                                        None if query_rows is None else x_all, pose_rows)
        h_all = self.norm_attn(x_all)
        h = h_all if query_rows is None else h_all.index_select(1, query_rows)  # [B, L or m, D]
        if self.attention_backend == "factored":
            attn = self._factored_attention(h, nbr_index, nbr_valid, pose_act, h_all)
        else:
            attn = self._materialised_attention(h, nbr_index, nbr_valid, pose_feat, h_all)
        x = x + self.drop(self.out_proj(attn))
        x = x + self.drop(row_blocks(lambda t: self.ffn(self.norm_ffn(t)), x))
        # Padded tokens are never read by valid ones; zeroing keeps their garbage out of the outputs.
        return x * token_mask[..., None].to(x.dtype)

    def _blocked_inference(self, x: torch.Tensor) -> bool:
        """Whether this forward runs token block by token block (`_forward_blocks`)."""
        # CPU only: there, fresh large tensors cost page faults; CUDA's caching allocator reuses its blocks.
        # Any size, down to one block: its fused residual sums and ReLU serve one scene too (batch 1, real time).
        return (self.attention_backend == "factored" and x.device.type == "cpu" and not torch.is_grad_enabled()
                and not (self.training and self.has_dropout) and not torch.compiler.is_compiling())

    def _forward_blocks(
        self, x: torch.Tensor, nbr_index: torch.Tensor, nbr_valid: torch.Tensor, pose_act: torch.Tensor,
        token_mask: torch.Tensor, x_all: torch.Tensor | None = None, pose_rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """forward() without autograd, in blocks of _ROW_BLOCK query tokens (the same values): [B, L, D].

        `x_all` [1, n, D]: the packed tokens whose keys and values the queries x [1, L, D] read, with
        nbr_index into its rows (None: x itself). `pose_rows` [L]: the queries' rows of pose_act
        [1, u, k, P] (None: row i is query i).

        Only the keys/values of all tokens (every block's neighbours) are built whole; the rest of
        the layer (query, attention, output projection, FFN) runs on one block at a time, so its
        intermediates stay small and cache-resident instead of batch-sized tensors that cost a
        page fault per 4 KiB and a pass through memory each (a batch of 16 real-size scenes holds
        ~12k tokens: 12 MiB per [n, D] float32 tensor).
        """
        B, L, D = x.shape
        H, n, k, P = self.num_heads, B * L, nbr_index.shape[-1], pose_act.shape[-1]
        dh = D // H
        projection = self.pose_proj[1]
        xf = x.reshape(n, D)
        keys = xf if x_all is None else x_all[0]  # [n or n_all, D]: the tokens whose keys and values are read
        # the keys' blocks copy each product's output into kv: one block where their normalised rows stay under 24 MiB
        def norm(module: nn.Module, t: torch.Tensor) -> torch.Tensor:
            return product_kernels.layer_norm(module, t, self.cpu_kernels)

        kv = row_blocks(lambda t: self.kv_proj(norm(self.norm_attn, t)), keys,
                        rows=max(_ROW_BLOCK, _KEY_BLOCK_ELEMENTS // D)).reshape(-1, dh)  # row (token, key/value, head)
        # one row of packed tokens (x_all): neighbour indices are already rows of it
        flat = (flat_token_index(nbr_index, L) if x_all is None else nbr_index).reshape(n, k)
        valid, keep = nbr_valid.reshape(n, k), token_mask.reshape(n)
        # a subset's pose rows: the C kernels read them where they lie, the torch core copies a block's rows
        # (still in cache when it reads them), where a whole layer's copy (35 MB for 16 real scenes) went out
        # to memory and back
        pose = pose_act.reshape(-1, k, P)  # [n or u, k, P]
        # packed tokens (token_mask all ones): y * 1 is y, so a block's y is the output as it is, and one block's is the
        # whole layer's (no pass to copy it)
        every_kept = bool(keep.all())
        out = None if every_kept and n <= _ROW_BLOCK else torch.empty_like(xf)
        for s in range(0, n, _ROW_BLOCK):
            e = min(n, s + _ROW_BLOCK)
            xb = xf[s:e]
            q = self.q_proj(norm(self.norm_attn, xb)).mul_(1.0 / math.sqrt(dh)).reshape(e - s, H, dh)
            any_valid = valid[s:e].any(dim=-1)
            mask = valid[s:e].clone()
            mask[:, 0] |= ~any_valid  # as in _factored_attention
            # the kernels read a subset's pose rows where they lie (no copy of the block's [e - s, k, P])
            pose_b, rows_b = (pose[s:e], None) if pose_rows is None else (pose, pose_rows[s:e])
            mixed, mix = neighbour_mix(q, projection.query_pose(q), kv, pose_b, flat[s:e], mask, 0.0, False,
                                       self.cpu_kernels, rows_b)
            attn = projection.add_pose_value_(mixed, mix).reshape(e - s, D)  # mixed + pose_value(mix)
            if not bool(any_valid.all()):  # a packed token always has itself for a neighbour: no pass then
                attn.mul_(any_valid[:, None].to(xb.dtype))
            # the residual sums and the FFN's ReLU ride along with the products (the same float operations)
            y = linear_add(self.out_proj, attn, xb)  # xb + out_proj(attn)
            first, _, _, last = self.ffn  # Linear, ReLUDropout (a ReLU: no dropout runs here), Identity, Linear
            y = linear_add(last, linear_relu(first, norm(self.norm_ffn, y)), y)  # y + ffn(norm_ffn(y))
            if out is None:
                return y.reshape(B, L, D)
            if every_kept:
                out[s:e] = y
            else:
                torch.mul(y, keep[s:e, None].to(y.dtype), out=out[s:e])
        return out.reshape(B, L, D)

    def _materialised_attention(
        self, h: torch.Tensor, nbr_index: torch.Tensor, nbr_valid: torch.Tensor, pose_feat: torch.Tensor,
        h_all: torch.Tensor,
    ) -> torch.Tensor:
        """Keys/values built per neighbour as gathered projection + projected pose: [B, L, D] (queries h, keys h_all)."""
        B, L, D = h.shape
        H = self.num_heads
        q = self.q_proj(h).reshape(B, L, H, D // H)
        kv = gather_tokens(self.kv_proj(h_all), nbr_index) + self.pose_proj(pose_feat)  # [B, L, k, 2D]
        key, value = kv.chunk(2, dim=-1)
        n = nbr_index.shape[-1]
        return neighbour_attention(
            q,
            key.reshape(B, L, n, H, D // H),
            value.reshape(B, L, n, H, D // H),
            nbr_valid,
            dropout_p=self.dropout if self.training else 0.0,
            backend=self.attention_backend,
        )

    def _factored_attention(
        self, h: torch.Tensor, nbr_index: torch.Tensor, nbr_valid: torch.Tensor, pose_act: torch.Tensor,
        h_all: torch.Tensor,
    ) -> torch.Tensor:
        """The same attention without materialising the [B, L, k, 2D] pose-augmented keys/values: [B, L, D]
        (queries h [B, L, D], keys and values of h_all [B, L_all, D]).

        With p_j = pose_act_j = relu(pose_feat_j) and the pose projection W = [W_k; W_v], b = [b_k; b_v]:
        q . (k_j + W_k p_j + b_k) = q . k_j + (W_k^T q) . p_j + const (the constant q . b_k cancels
        in the softmax), and sum_j w_j (v_j + W_v p_j + b_v) = sum_j w_j v_j + W_v (sum_j w_j p_j)
        + (sum_j w_j) b_v. The pose terms then live in the pose_dim space (64) instead of 2D (512).
        """
        B, L, D = h.shape
        H = self.num_heads
        dh = D // H
        k = nbr_index.shape[-1]
        n = B * L
        P = pose_act.shape[-1]
        projection = self.pose_proj[1]
        pose = pose_act.reshape(n, k, P)  # [n, k, P]
        q = (self.q_proj(h) * (1.0 / math.sqrt(dh))).reshape(n, H, dh)
        q_pose = projection.query_pose(q)  # [n, H, P]: W_k^T q per head
        kv = self.kv_proj(h_all).reshape(-1, dh)  # row (token, key/value, head)
        flat = flat_token_index(nbr_index, h_all.shape[1]).reshape(n, k)  # [n, k] into the B * L_all tokens
        valid = nbr_valid.reshape(n, k)
        any_valid = valid.any(dim=-1)  # [n]
        # An all-False row would give NaN; let it see slot 0 (finite) and zero its output below.
        mask = valid.clone()
        mask[:, 0] |= ~any_valid
        train = self.training and self.has_dropout
        dropout_p = self.dropout if train else 0.0
        out, mix = neighbour_mix(q, q_pose, kv, pose, flat, mask, dropout_p, train,
                                 self.cpu_kernels)  # [n, H, dh], [n, H, P (+1)]
        pose_value = projection.pose_value(mix[..., :P], mix[..., P:] if train else None)  # [n, H, dh]
        out = (out + pose_value).reshape(B, L, D)
        return out * any_valid.reshape(B, L, 1).to(out.dtype)
