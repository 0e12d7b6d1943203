"""The FLOP-counted ops of a pass (products, convolutions, attention kernels), each replayed alone.

A pass's fraction of the matmul rate mixes two things: how fast its products run at their own
shapes, and how much time the pass spends in everything else (norms, activations, gathers, copies,
Python). Replaying each op that `torch.utils.flop_counter` counts, on copies of the inputs it got in
the pass, with those inputs hot in cache, separates them: the sum of the best replay times is a
lower bound on the time the pass's FLOPs need at these shapes, and the rest of the pass is the time
no FLOP is counted for. For CPU passes: the host clock times each replay, with no device sync.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map
from torch.utils.flop_counter import FlopCounterMode, flop_registry


def _clone(x):
    return x.clone() if isinstance(x, torch.Tensor) else x


class _ReplayCountedOps(TorchDispatchMode):
    """Runs the pass as it is; each op with a FLOP formula is also run `repeats` times on copies of its inputs."""

    def __init__(self, repeats: int, warmup: int) -> None:
        super().__init__()
        self.repeats, self.warmup = repeats, warmup
        self.ops: list[dict] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func.overloadpacket in flop_registry:
            # copies: an op that writes into an input (out=, in place) must not change the pass's values
            a, k = tree_map(_clone, (args, kwargs))
            with FlopCounterMode(display=False) as counter:
                func(*a, **k)
            for _ in range(self.warmup):
                func(*a, **k)
            best = float("inf")
            for _ in range(self.repeats):
                start = time.perf_counter()
                func(*a, **k)
                best = min(best, time.perf_counter() - start)
            shapes = [list(x.shape) for x in args if isinstance(x, torch.Tensor)][:3]
            self.ops.append({"op": str(func), "shapes": shapes, "ms": best * 1e3, "flops": counter.get_total_flops()})
            del a, k
        return func(*args, **kwargs)


def counted_ops_alone(fn: Callable[[], object], repeats: int = 10, warmup: int = 2, rows: int = 12) -> dict:
    """fn() with each FLOP-counted op replayed alone: their summed best times (ms), FLOPs, and the slowest `rows` groups."""
    mode = _ReplayCountedOps(repeats, warmup)
    with mode:
        fn()
    groups: dict[tuple, dict] = {}
    for op in mode.ops:
        g = groups.setdefault((op["op"], str(op["shapes"])), {"op": op["op"], "shapes": op["shapes"], "calls": 0,
                                                              "ms": 0.0, "flops": 0})
        g["calls"] += 1
        g["ms"] += op["ms"]
        g["flops"] += op["flops"]
    top = sorted(groups.values(), key=lambda g: -g["ms"])[:rows]
    for g in top:
        g["gflops"] = g["flops"] / (g["ms"] * 1e-3) / 1e9 if g["ms"] > 0 else 0.0
    return {"ms": sum(op["ms"] for op in mode.ops), "flops": sum(op["flops"] for op in mode.ops),
            "calls": len(mode.ops), "slowest": top}
