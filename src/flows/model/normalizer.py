"""Per-type, per-step standardisation of future trajectories (manifest `normalization`, contracts §3)."""

from __future__ import annotations

import torch
from torch import nn

from data_prep.womd import FUTURE_STEPS, OBJECT_TYPE_NAMES
from flows.model.trajectory_basis import bspline_basis

# WOMD type code -> row of the normalisation table (VEHICLE, PEDESTRIAN, CYCLIST).
# UNSET (0) and OTHER (4) use the VEHICLE row: WOMD targets are never of those types,
# and padded targets are masked out of every loss anyway.
_TYPE_TO_ROW = (0, 0, 1, 2, 0)
TYPE_NAMES = OBJECT_TYPE_NAMES


def smoothed(mean: torch.Tensor, std: torch.Tensor, num_control: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step statistics [3, T, 2] projected (least squares) onto cubic B-splines over time (std kept >= 1/4 of its raw value).

    Any smooth invertible per-step affine map is a valid normalisation; the empirical per-step
    statistics wobble from step to step (the set of valid targets changes), and that wobble would
    reappear in every de-normalised prediction as jaggedness however smooth the model's output is.
    """
    T = mean.shape[1]
    basis = bspline_basis(min(num_control, T), T).double()  # [C, T]
    proj = basis.T @ torch.linalg.pinv(basis.T)  # [T, T] projection onto the spline space

    def fit(x: torch.Tensor) -> torch.Tensor:  # [3, T, 2] -> same, along T
        return torch.einsum("st,rtj->rsj", proj, x.double()).float()

    return fit(mean), torch.maximum(fit(std), 0.25 * std)


class TrajectoryNormalizer(nn.Module):
    """Maps target-frame futures in metres to per-type, per-step standardised units and back."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, smooth_control_points: int = 0) -> None:
        super().__init__()
        mean = torch.as_tensor(mean, dtype=torch.float32)
        std = torch.as_tensor(std, dtype=torch.float32)
        if mean.ndim != 3 or mean.shape[0] != 3 or mean.shape[-1] != 2 or mean.shape != std.shape:
            raise ValueError(
                f"normalization: expected mean/std of shape [3, T, 2] with equal shapes, "
                f"got mean {tuple(mean.shape)} and std {tuple(std.shape)}"
            )
        if not bool((std > 0).all()):
            raise ValueError("normalization: every std entry must be > 0")
        if smooth_control_points > 0:
            mean, std = smoothed(mean, std, smooth_control_points)
        self.register_buffer("mean", mean)  # [3, T, 2]
        self.register_buffer("std", std)  # [3, T, 2]
        self.register_buffer("type_to_row", torch.tensor(_TYPE_TO_ROW, dtype=torch.long), persistent=False)

    @classmethod
    def from_manifest(cls, normalization: dict | None, future_steps: int = FUTURE_STEPS,
                      smooth_control_points: int = 12) -> TrajectoryNormalizer:
        """Builds from a manifest `normalization` entry (smoothed over time with that many spline control
        points when > 0); None gives the identity (mean 0, std 1)."""
        if normalization is None:
            return cls(torch.zeros(3, future_steps, 2), torch.ones(3, future_steps, 2))
        for key in ("types", "mean", "std"):
            if key not in normalization:
                raise ValueError(f"normalization: missing key '{key}' (expected types/mean/std, contracts §3)")
        types = list(normalization["types"])
        if types != list(TYPE_NAMES):
            raise ValueError(f"normalization.types: expected {list(TYPE_NAMES)}, got {types}")
        mean = torch.tensor(normalization["mean"], dtype=torch.float32)
        std = torch.tensor(normalization["std"], dtype=torch.float32)
        if mean.shape[1] != future_steps:
            raise ValueError(f"normalization.mean: expected {future_steps} steps, got shape {tuple(mean.shape)}")
        return cls(mean, std, smooth_control_points)

    def _stats(self, target_type: torch.Tensor, extra_dims: int) -> tuple[torch.Tensor, torch.Tensor]:
        rows = self.type_to_row[target_type.clamp(0, len(_TYPE_TO_ROW) - 1)]  # [B, N]
        # whole rows by index_select: the same values, ~4x faster on CPU than advanced indexing of the [3, T, 2] table
        flat = rows.reshape(-1)
        mean, std = self.mean.index_select(0, flat), self.std.index_select(0, flat)  # [B * N, T, 2]
        shape = rows.shape + (1,) * extra_dims + self.mean.shape[1:]
        return mean.reshape(shape), std.reshape(shape)

    def stats(self, target_type: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) of each target's type, [B, N, T, 2] each (metres)."""
        return self._stats(target_type, 0)

    def normalize(self, traj: torch.Tensor, target_type: torch.Tensor) -> torch.Tensor:
        """[B, N, ..., T, 2] metres -> standardised units."""
        mean, std = self._stats(target_type, traj.ndim - target_type.ndim - 2)
        return (traj - mean) / std

    def denormalize(self, traj: torch.Tensor, target_type: torch.Tensor) -> torch.Tensor:
        """[B, N, ..., T, 2] standardised units -> metres."""
        mean, std = self._stats(target_type, traj.ndim - target_type.ndim - 2)
        return traj * std + mean
