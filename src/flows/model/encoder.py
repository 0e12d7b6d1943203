"""MTR++-style symmetric, query-centric scene encoder: batch (contracts §4) -> SceneContext (§5)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from data_prep.womd import NUM_MAP_TYPES
from flows.data.features import AGENT_FEATURE_DIM, MAP_FEATURE_DIM
from flows.model import local_attention, product_kernels
from flows.model.context import SceneContext
from flows.model.local_attention import LocalAttentionLayer, gather_tokens, row_blocks
from flows.model.polyline_encoder import PolylineEncoder
from flows.model.relative_pose import RelativePoseEmbedding
from flows.model.scene_geometry import SceneGeometry, scene_geometry

NUM_AGENT_TYPES = 5  # WOMD Track.ObjectType codes 0..4
# "read": the layers compute only the tokens the per-target fields depend on; "all": every token (SceneEncoder)
COMPUTE_TOKENS = ("read", "all")


# compute_tokens "read" follows its row plan only when the layers' queries are at most this share of all
# layers x tokens (the demo config's small scenes need ~97 % of theirs, the real sample at the paper config ~57 %)
_PLAN_MAX_ROWS = 0.9
# point rows x hidden channels per block of polyline inference (16 MiB of float32 per intermediate: 3276 map
# polylines of 20 points x 64 channels, 1489 agents of 11 steps x 256). Products of more rows run faster per row
# (the per-polyline MLP most) and each block pays its ~25 calls again, which on the Intel host outweighed keeping
# a block in L2: 4096 map polylines per block ran the paper batch's 8805 in 85.5 ms against 112.3 for blocks of 256
# (docs/decisions.md, issue 16)
_POLYLINE_BLOCK_ELEMENTS = 1 << 22


def polyline_block_rows(encoder: PolylineEncoder, points: int) -> int:
    """Polylines of `points` elements per block of `polyline_blocks`: _POLYLINE_BLOCK_ELEMENTS / (points x hidden)."""
    return max(1, _POLYLINE_BLOCK_ELEMENTS // max(1, points * encoder.hidden_dim))


def polyline_blocks(encoder: PolylineEncoder, features: torch.Tensor, valid: torch.Tensor, rows: int | None = None) -> torch.Tensor:
    """encoder(features [1, S, P, F], valid [1, S, P]) -> [1, S, D], in blocks of `rows` polylines without autograd (same
    values); None: `polyline_block_rows`."""
    rows = polyline_block_rows(encoder, features.shape[2]) if rows is None else rows
    S = features.shape[1]
    if torch.is_grad_enabled() or S <= rows or torch.compiler.is_compiling():
        return encoder(features, valid)
    return torch.cat([encoder(features[:, s:s + rows], valid[:, s:s + rows]) for s in range(0, S, rows)], dim=1)


@dataclass
class RowPlan:
    """Which packed tokens each attention layer computes when only the read ones are wanted (`_needed_rows`, `_row_plan`).

    `inputs` [s]: the tokens to embed (packed positions, ascending); per layer l, `queries[l]` [m_l]:
    the tokens whose output layer l computes (nested: each layer's are a subset of the one before's),
    `positions[l]` [m_l]: their rows in layer l's input (`inputs` for l = 0, else `queries[l - 1]`),
    `neighbours[l]` [m_l, k]: the rows of their neighbours there.
    """

    inputs: torch.Tensor
    queries: list[torch.Tensor]
    positions: list[torch.Tensor]
    neighbours: list[torch.Tensor]

    def pose_rows(self, query: torch.Tensor) -> torch.Tensor:
        """Rows of `query` (a subset of queries[0]) in queries[0], whose pose features the encoder builds."""
        return torch.searchsorted(self.queries[0], query)


def _needed_rows(read: torch.Tensor, nbr_index: torch.Tensor, num_layers: int) -> list[torch.Tensor]:
    """[n] bool masks: [0] the tokens to embed, [l + 1] layer l's queries, so that those marked in `read` are exact.

    Layer l's outputs at its queries need its inputs there and at their neighbours (nbr_index [n, k],
    every slot), which are the queries of layer l - 1."""
    need = [read]
    for _ in range(num_layers):
        # index_select / index_fill_ on the flat rows: boolean and advanced indexing ran several times slower
        rows = nbr_index.index_select(0, need[-1].nonzero().squeeze(1)).reshape(-1)
        need.append(need[-1].clone().index_fill_(0, rows, True))
    return need[::-1]


def _row_plan(need: list[torch.Tensor], nbr_index: torch.Tensor) -> RowPlan:
    """The RowPlan of `_needed_rows`' masks (one host sync per layer)."""
    inputs = need[0].nonzero().squeeze(1)
    queries, positions, neighbours = [], [], []
    slot = torch.empty(need[0].numel(), dtype=nbr_index.dtype, device=need[0].device)
    k = nbr_index.shape[-1]
    previous = inputs
    for mask in need[1:]:
        query = mask.nonzero().squeeze(1)  # [m]
        slot.index_copy_(0, previous, torch.arange(previous.numel(), dtype=slot.dtype, device=slot.device))
        queries.append(query)
        positions.append(slot.index_select(0, query))
        neighbours.append(slot.index_select(0, nbr_index.index_select(0, query).reshape(-1)).reshape(-1, k))  # [m, k]
        previous = query
    return RowPlan(inputs, queries, positions, neighbours)


class SceneEncoder(nn.Module):
    """Polyline tokens for agents and map segments, then local attention over relative poses.

    Every token carries a scene-frame pose but only local-frame features; attention uses only
    the relative pose of each neighbour in the query token's frame, so every output is
    invariant to a rigid transform of the scene.

    Arguments (config keys `model.encoder.*`): `d_model`, `num_layers`, `num_heads`, `ffn_dim`,
    `dropout` of the local-attention layers; `num_neighbors` k tokens each token attends to;
    `memory_size` Km tokens kept per target in `memory`; polyline encoders with
    `agent_polyline_layers` x `agent_polyline_dim` (None: d_model) and `map_polyline_layers` x
    `map_polyline_dim`; `pose_hidden_dim` width of the relative-pose embedding; `attention_backend`
    "factored" (default: pose terms applied in the pose-embedding space, no [B, L, k, 2D] keys/values
    materialised), "sdpa" (materialised keys/values through torch scaled_dot_product_attention) or
    "math" (materialised, explicit softmax); all three compute the same function;
    `check_inputs` validates shapes, codes and target rows (one host sync per forward);
    `pool_size` P tokens nearest to a point `pool_ahead` metres ahead of each target are handed to
    the displacement field's path memory (0: none); `pack_tokens` runs the polyline encoders and the
    attention layers on the valid tokens only (packed into one row, padding skipped: batches of
    unequal scenes cost what their scenes do; one host sync), else on the padded [B, L] grid; both
    compute the same function. `compute_tokens` "read" (with packed tokens) has each attention layer
    compute only the tokens the per-target fields depend on: each target's own token, memory and
    path pool after the last layer, and before each layer the tokens the next one's queries attend
    to (a quarter to three quarters of a real scene's tokens, layer by layer); `tokens` is then
    zero at the others. "all" computes every token. The per-target fields are the same either way.
    """

    cpu_kernels: str = "native"  # native_kernels.CPU_KERNELS: the neighbour search (`geometry`) and the final norm by C kernels or torch

    def __init__(
        self,
        d_model: int = 256,
        num_layers: int = 6,
        num_heads: int = 8,
        ffn_dim: int = 1024,
        dropout: float = 0.1,
        num_neighbors: int = 16,
        memory_size: int = 32,
        agent_feature_dim: int = AGENT_FEATURE_DIM,
        map_feature_dim: int = MAP_FEATURE_DIM,
        num_map_types: int = NUM_MAP_TYPES,
        agent_polyline_layers: int = 3,
        map_polyline_layers: int = 3,
        agent_polyline_dim: int | None = None,
        map_polyline_dim: int = 64,
        pose_hidden_dim: int = 64,
        num_agent_types: int = NUM_AGENT_TYPES,
        attention_backend: str = "factored",
        check_inputs: bool = True,
        pool_size: int = 64,
        pool_ahead: float = 20.0,
        pack_tokens: bool = True,
        compute_tokens: str = "read",
    ) -> None:
        super().__init__()
        if compute_tokens not in COMPUTE_TOKENS:
            raise ValueError(f"SceneEncoder: compute_tokens must be one of {COMPUTE_TOKENS}, got {compute_tokens!r}")
        self.compute_tokens = compute_tokens
        if num_neighbors < 1 or memory_size < 1:
            raise ValueError(f"SceneEncoder: num_neighbors ({num_neighbors}) and memory_size ({memory_size}) must be >= 1")
        if pool_size < 0:
            raise ValueError(f"SceneEncoder: pool_size must be >= 0, got {pool_size}")
        self.pool_size, self.pool_ahead = int(pool_size), float(pool_ahead)
        self.d_model = d_model
        self.num_neighbors = num_neighbors
        self.memory_size = memory_size
        self.num_map_types = num_map_types
        self.num_agent_types = num_agent_types
        self.check_inputs = check_inputs
        self.pack_tokens = bool(pack_tokens)
        self.agent_polyline = PolylineEncoder(
            agent_feature_dim, agent_polyline_dim or d_model, d_model, agent_polyline_layers
        )
        self.map_polyline = PolylineEncoder(map_feature_dim, map_polyline_dim, d_model, map_polyline_layers)
        self.agent_type_embedding = nn.Embedding(num_agent_types, d_model)
        self.map_type_embedding = nn.Embedding(num_map_types, d_model)
        # Shared trunk for the neighbour poses (they do not change across layers); each layer
        # projects it into its own key/value offsets.
        self.neighbor_pose = RelativePoseEmbedding(pose_hidden_dim, pose_hidden_dim)
        self.layers = nn.ModuleList(
            LocalAttentionLayer(d_model, num_heads, ffn_dim, dropout, pose_hidden_dim, attention_backend)
            for _ in range(num_layers)
        )
        self.final_norm = nn.LayerNorm(d_model)
        self.memory_pose = RelativePoseEmbedding(d_model, pose_hidden_dim)
        self.memory_norm = nn.LayerNorm(d_model)

    def _check(self, batch: dict) -> None:
        required = (
            "agent_pose", "agent_features", "agent_valid", "agent_mask", "agent_type",
            "map_pose", "map_features", "map_point_valid", "map_mask", "map_type",
            "target_index", "target_mask",
        )  # fmt: skip
        missing = [k for k in required if k not in batch]
        if missing:
            raise KeyError(f"SceneEncoder: batch lacks keys {missing}")
        B, A = batch["agent_mask"].shape
        M = batch["map_mask"].shape[1]
        expect = {
            "agent_pose": (B, A, 3),
            "agent_valid": tuple(batch["agent_features"].shape[:3]),
            "agent_type": (B, A),
            "map_pose": (B, M, 3),
            "map_point_valid": tuple(batch["map_features"].shape[:3]),
            "map_type": (B, M),
            "target_mask": tuple(batch["target_index"].shape),
        }
        for key, shape in expect.items():
            if tuple(batch[key].shape) != shape:
                raise ValueError(f"SceneEncoder: batch[{key!r}] has shape {tuple(batch[key].shape)}, expected {shape}")
        if tuple(batch["agent_features"].shape[:2]) != (B, A) or tuple(batch["map_features"].shape[:2]) != (B, M):
            raise ValueError("SceneEncoder: agent_features/map_features leading dims do not match agent_mask/map_mask")
        # One host sync per forward; disable with check_inputs=False where that matters.
        ti, tm = batch["target_index"], batch["target_mask"]
        if bool(((ti < 0) | (ti >= A)).masked_select(tm).any()):
            raise ValueError(f"SceneEncoder: target_index out of range [0, {A}) for a valid target")
        if bool((~batch["agent_mask"].gather(1, ti.clamp(0, max(A - 1, 0)))).masked_select(tm).any()):
            raise ValueError("SceneEncoder: a valid target points at a padded agent (agent_mask False)")
        for key, n in (("agent_type", self.num_agent_types), ("map_type", self.num_map_types)):
            t = batch[key]
            if bool(((t < 0) | (t >= n)).any()):
                raise ValueError(f"SceneEncoder: batch[{key!r}] has codes outside [0, {n})")

    def geometry(self, batch: dict) -> SceneGeometry:
        """The weight-free neighbourhoods this encoder attends over (shareable by models of equal k, Km)."""
        return scene_geometry(batch, *self.geometry_key, cpu_kernels=self.cpu_kernels)

    @property
    def geometry_key(self) -> tuple[int, int, int, float]:
        """Encoders with equal keys can share one geometry: (num_neighbors, memory_size, pool_size, pool_ahead)."""
        return (self.num_neighbors, self.memory_size, self.pool_size, self.pool_ahead)

    def _embedded(self, batch: dict, agent_rows, map_rows) -> tuple[torch.Tensor, torch.Tensor]:
        """Agent and map tokens of the selected polylines: rows None = all (padded), else flat [B * A] / [B * M] indices."""
        agent_mask, map_mask = batch["agent_mask"], batch["map_mask"]  # [B, A], [B, M]
        agent_valid = batch["agent_valid"] & agent_mask[..., None]  # [B, A, 11]
        map_valid = batch["map_point_valid"] & map_mask[..., None]  # [B, M, P]
        agent_feat, agent_type = batch["agent_features"], batch["agent_type"].masked_fill(~agent_mask, 0)
        map_feat, map_type = batch["map_features"], batch["map_type"].masked_fill(~map_mask, 0)
        if agent_rows is not None:  # [1, n, ...]: one row of packed polylines
            def pick(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
                return x.reshape(-1, *x.shape[2:]).index_select(0, rows)[None]

            agent_feat, agent_valid, agent_type = (pick(x, agent_rows) for x in (agent_feat, agent_valid, agent_type))
            map_feat, map_valid, map_type = (pick(x, map_rows) for x in (map_feat, map_valid, map_type))
        if agent_rows is not None:  # packed polylines: blocks of rows when nothing records a gradient (row_blocks)
            agent_tok = polyline_blocks(self.agent_polyline, agent_feat, agent_valid)
            map_tok = polyline_blocks(self.map_polyline, map_feat, map_valid)
        else:
            agent_tok, map_tok = self.agent_polyline(agent_feat, agent_valid), self.map_polyline(map_feat, map_valid)
        agent_emb, map_emb = self.agent_type_embedding(agent_type), self.map_type_embedding(map_type)  # [., A / M, D]
        if torch.is_grad_enabled():
            return agent_tok + agent_emb, map_tok + map_emb  # [., A, D], [., M, D]
        return agent_tok.add_(agent_emb), map_tok.add_(map_emb)  # the encoders' fresh outputs, no third tensor

    def _padded_tokens(self, batch: dict, geometry: SceneGeometry) -> torch.Tensor:
        """The attention layers over the padded token grid -> tokens [B, L, D] (zeros at padding)."""
        agent_tok, map_tok = self._embedded(batch, None, None)
        token_mask = geometry.token_mask  # [B, L]
        tokens = torch.cat([agent_tok, map_tok], dim=1)  # [B, L, D]
        tokens = tokens * token_mask[..., None].to(tokens.dtype)
        # relu(pose): the first op of every layer's pose_proj (relu of it changes nothing), shared, fused
        pose_feat = pose_act = self.neighbor_pose(geometry.nbr_rel_pose, relu=True)  # [B, L, k, H_pose]
        for layer in self.layers:
            tokens = layer(tokens, geometry.nbr_index, geometry.nbr_valid, pose_feat, token_mask, pose_act=pose_act)
        return self.final_norm(tokens) * token_mask[..., None].to(tokens.dtype)  # [B, L, D]

    def _packed_tokens(self, batch: dict, geometry: SceneGeometry) -> torch.Tensor:
        """The attention layers over the valid tokens only, packed scene-major into one row -> tokens [B, L, D].

        Every token reads only its valid neighbours and every op between the layers is per token,
        so skipping padded tokens changes nothing else; packed rows keep the scene order (the
        member blocks of a stacked ensemble's folded batch stay contiguous and equal). With
        `compute_tokens: read` each layer runs only the tokens the per-target fields depend on
        (`_row_plan`); the others stay zero in the output.
        """
        token_mask = geometry.token_mask  # [B, L]
        B, L = token_mask.shape
        A = batch["agent_mask"].shape[1]
        rows = token_mask.reshape(-1).nonzero().squeeze(1)  # [n] flat token rows, scene-major (host sync)
        n = rows.numel()
        slot = torch.zeros(B * L, dtype=rows.dtype, device=rows.device)  # packed position of each valid flat row
        slot.index_copy_(0, rows, torch.arange(n, dtype=rows.dtype, device=rows.device))
        k = geometry.nbr_index.shape[-1]
        nbr_flat = geometry.nbr_index + (torch.arange(B, device=rows.device) * L)[:, None, None]  # [B, L, k]
        nbr_index = slot.index_select(0, nbr_flat.reshape(B * L, k).index_select(0, rows).reshape(-1)).reshape(n, k)  # packed
        nbr_valid = geometry.nbr_valid.reshape(B * L, k).index_select(0, rows)  # [n, k]
        rel = geometry.nbr_rel_pose.reshape(B * L, k, -1).index_select(0, rows)  # [n, k, 5]
        plan = None
        if self.compute_tokens == "read" and len(self.layers) > 0:
            need = _needed_rows(self._read_rows(geometry, rows), nbr_index, len(self.layers))
            # nearly every token needed: the plan's row copies would cost more than they save (one host sync)
            if int(torch.stack([m.sum() for m in need[1:]]).sum()) <= _PLAN_MAX_ROWS * len(self.layers) * n:
                plan = _row_plan(need, nbr_index)
        tokens = self._packed_embedding(batch, rows if plan is None else rows[plan.inputs], L, A)  # [1, s, D]
        # relu(pose): the first op of every layer's pose_proj (relu of it changes nothing), shared, fused
        rel = rel if plan is None else rel.index_select(0, plan.queries[0])  # [u, k, 5]: every layer's queries
        if self._pose_blocks(rel[None]):
            pose_act = self._pose_act_blocks(rel[None])
        else:
            pose_act = self.neighbor_pose(rel[None], relu=True)  # [1, u, k, H_pose]
        if plan is None:
            ones = torch.ones(1, n, dtype=torch.bool, device=rows.device)
            for layer in self.layers:
                tokens = layer(tokens, nbr_index[None], nbr_valid[None], pose_act, ones, pose_act=pose_act)
        else:
            for layer, query, at, nbr in zip(self.layers, plan.queries, plan.positions, plan.neighbours, strict=True):
                # at: the queries' rows of the layer's input; nbr: their neighbours' rows of it
                # pose_act holds the first layer's queries, a superset of every later layer's
                pose_rows = None if query is plan.queries[0] else plan.pose_rows(query)  # [m] rows of pose_act
                ones = torch.ones(1, query.numel(), dtype=torch.bool, device=rows.device)
                # every input row a query (at is then 0..m-1): the plain call, without copying the rows
                every = at.numel() == tokens.shape[1]
                tokens = layer(tokens, nbr[None], nbr_valid.index_select(0, query)[None], pose_act, ones,
                               pose_act=pose_act, query_rows=None if every else at,
                               pose_rows=pose_rows)  # [1, m, D]: the next layer's input
        tokens = product_kernels.layer_norm(self.final_norm, tokens[0], self.cpu_kernels)  # [n or m, D]
        out = tokens.new_zeros(B * L, tokens.shape[-1])
        out.index_copy_(0, rows if plan is None else rows.index_select(0, plan.queries[-1]), tokens)  # in place: no copy of the zeros
        return out.reshape(B, L, -1)  # [B, L, D], zeros at padding (and at tokens nothing reads, with a plan)

    def _packed_embedding(self, batch: dict, flat: torch.Tensor, L: int, A: int) -> torch.Tensor:
        """Tokens of the flat rows [s] (into [B * L], scene-major, ascending) by the polyline encoders -> [1, s, D]."""
        scene, pos = flat // L, flat % L
        is_agent = pos < A
        agent_rows = scene[is_agent] * A + pos[is_agent]  # into [B * A]
        map_rows = scene[~is_agent] * (L - A) + (pos[~is_agent] - A)  # into [B * M]
        agent_tok, map_tok = self._embedded(batch, agent_rows, map_rows)  # [1, s_a, D], [1, s_m, D]
        # rows are scene-major with each scene's agents first: interleave the two back into that order
        tokens = agent_tok.new_empty(flat.numel(), agent_tok.shape[-1])
        tokens.index_copy_(0, is_agent.nonzero().squeeze(1), agent_tok[0])  # in place: no copy of the empty tensor
        return tokens.index_copy_(0, (~is_agent).nonzero().squeeze(1), map_tok[0])[None]  # [1, s, D]

    @staticmethod
    def _read_rows(geometry: SceneGeometry, rows: torch.Tensor) -> torch.Tensor:
        """[n] bool over the packed valid rows (flat into [B * L]): the tokens forward gathers per target (own token,
        memory, path pool; every slot, valid or not)."""
        B, L = geometry.token_mask.shape
        gathered = torch.cat([geometry.target_index.reshape(B, -1), geometry.mem_index.reshape(B, -1),
                              geometry.pool_index.reshape(B, -1)], dim=1)  # [B, N (1 + Km + P)] into L
        read = torch.zeros(B, L, dtype=torch.bool, device=rows.device).scatter_(1, gathered, True)
        return read.reshape(-1).index_select(0, rows)

    def _pose_blocks(self, rel: torch.Tensor) -> bool:
        """Whether the packed path builds relu(neighbor_pose) in token blocks (CPU inference; any attention backend,
        since every layer reads relu(pose))."""
        return (rel.device.type == "cpu" and not torch.is_grad_enabled() and not torch.compiler.is_compiling()
                and rel.shape[1] > local_attention._ROW_BLOCK)

    def _pose_act_blocks(self, rel: torch.Tensor) -> torch.Tensor:
        """relu(neighbor_pose(rel)) for rel [1, n, k, 5] -> [1, n, k, H_pose], _ROW_BLOCK tokens at a time (same
        values): its MLP's hidden tensors are the size of the output each (~50 MiB for a batch of 16 real scenes)."""
        _, n, k, f = rel.shape
        act = row_blocks(lambda t: self.neighbor_pose(t, relu=True), rel.reshape(n * k, f),
                         rows=local_attention._ROW_BLOCK * k)  # [n * k, H_pose], token-major
        return act.reshape(1, n, k, -1)

    def forward(self, batch: dict, geometry: SceneGeometry | None = None) -> SceneContext:
        """Encode a collated batch (docs/contracts.md §4) into a SceneContext (§5).

        `geometry`, if given, must be `scene_geometry(batch, num_neighbors, memory_size)` of this
        very batch (computed once for several models); None computes it here.
        """
        if self.check_inputs:
            self._check(batch)
        if geometry is None:
            geometry = self.geometry(batch)
        elif (geometry.num_neighbors, geometry.memory_size, geometry.pool_size) != self.geometry_key[:3]:
            raise ValueError(
                f"SceneEncoder: geometry has k={geometry.num_neighbors}, Km={geometry.memory_size}, P={geometry.pool_size}; "
                f"this encoder needs num_neighbors={self.num_neighbors}, memory_size={self.memory_size}, pool_size={self.pool_size}"
            )
        B, A = batch["agent_mask"].shape
        L = A + batch["map_mask"].shape[1]
        N = batch["target_mask"].shape[1]
        if tuple(geometry.token_mask.shape) != (B, L) or tuple(geometry.target_index.shape) != (B, N):
            raise ValueError(
                f"SceneEncoder: geometry is of a batch with tokens {tuple(geometry.token_mask.shape)} and targets "
                f"{tuple(geometry.target_index.shape)}, this batch has ({B}, {L}) and ({B}, {N})"
            )
        token_mask = geometry.token_mask  # [B, L]
        # Packing needs a data-dependent token count (nonzero): compiled graphs keep the padded grid.
        if self.pack_tokens and not torch.compiler.is_compiling():
            tokens = self._packed_tokens(batch, geometry)
        else:
            tokens = self._padded_tokens(batch, geometry)  # [B, L, D]

        target_mask = batch["target_mask"]  # [B, N]
        target_context = gather_tokens(tokens, geometry.target_index[..., None])[:, :, 0]  # [B, N, D]
        target_context = target_context * target_mask[..., None].to(tokens.dtype)

        mem_valid = geometry.mem_valid  # [B, N, Km]
        memory = gather_tokens(tokens, geometry.mem_index) + self.memory_pose(geometry.mem_rel_pose)
        memory = self.memory_norm(memory) * mem_valid[..., None].to(memory.dtype)  # [B, N, Km, D]
        pool = gather_tokens(tokens, geometry.pool_index)  # [B, N, P, D]
        return SceneContext(
            tokens=tokens,
            token_pose=geometry.token_pose,
            token_mask=token_mask,
            target_context=target_context,
            memory=memory,
            memory_mask=mem_valid,
            pool=pool,
            pool_pose=geometry.pool_rel_pose,
            pool_mask=geometry.pool_valid,
        )
