"""Pooled PR curve and VOC all-points AP (official SortSamples / ComputePrCurve / ComputeMapMetric)."""

from __future__ import annotations

import torch


def average_precision(score: torch.Tensor, is_tp: torch.Tensor, num_trajectories: int) -> float:
    """AP of one pool of (confidence, TP) samples; 0 when the pool is empty.

    score, is_tp: [S]. Samples are sorted by confidence, descending, FPs before TPs at equal
    confidence; precision and recall are float32 as in the official code.
    """
    if score.numel() == 0 or num_trajectories <= 0:
        return 0.0
    # Stable two-pass sort: FPs (False) first, then by confidence descending.
    order = torch.argsort(is_tp.to(torch.int8), stable=True)
    order = order[torch.argsort(score[order], descending=True, stable=True)]
    tp = is_tp[order].to(torch.float64)
    tp_cum = torch.cumsum(tp, dim=0)
    rank = torch.arange(1, tp.numel() + 1, dtype=torch.float64, device=tp.device)
    precision = (tp_cum / rank).to(torch.float32).to(torch.float64)
    recall = (tp_cum / num_trajectories).to(torch.float32).to(torch.float64)
    # Precision envelope: best precision at any recall >= this point's.
    envelope = torch.flip(torch.cummax(torch.flip(precision, [0]), dim=0).values, [0])
    width = torch.diff(recall, prepend=recall.new_zeros(1))
    return float((width * envelope).sum())


def mean_average_precision(
    score: torch.Tensor, is_tp: torch.Tensor, bucket: torch.Tensor, num_trajectories: torch.Tensor
) -> float:
    """Unweighted mean AP over the trajectory buckets holding at least one sample (0 if none).

    score, is_tp, bucket: [S] samples of one (object type, step) pool; num_trajectories: [8].
    """
    aps = []
    for b in torch.unique(bucket).tolist():
        sel = bucket == b
        aps.append(average_precision(score[sel], is_tp[sel], int(num_trajectories[b])))
    return sum(aps) / len(aps) if aps else 0.0
