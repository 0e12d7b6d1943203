"""What a checkpoint file holds, counted and compared: model parameters (submissions) and identical members."""

from __future__ import annotations

import os
from typing import Any

import torch

from flows.ensemble.members import Member


def member_parameters(member: Member) -> int:
    """Learned parameters of one member's FlowsModel (buffers such as normalisation statistics not counted)."""
    return int(sum(p.numel() for p in member.build().parameters()))


def count_parameters(path: str | os.PathLike) -> int:
    """Parameters a checkpoint predicts with: its model's (one copy: the EMA weights replace, not add); an ensemble's: the sum over members."""
    from flows.ensemble.io import read_members

    return sum(member_parameters(member) for member, _ in read_members(path))


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    """Whether two state dicts hold the same keys with bit-identical tensors."""
    return a.keys() == b.keys() and all(
        a[k].shape == b[k].shape and a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]) for k in a
    )


def identical_pairs(records: list[dict[str, Any]]) -> list[tuple[int, int]]:
    """(i, j), i < j, of the ensemble member records whose weights are identical (the same model given twice)."""
    return [(i, j) for i in range(len(records)) for j in range(i + 1, len(records))
            if same_weights(records[i]["state_dict"], records[j]["state_dict"])]
