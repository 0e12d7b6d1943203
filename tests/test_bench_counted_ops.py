"""bench/counted_ops.py: the FLOP-counted ops of a pass replayed alone, without changing the pass."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def counted_ops(bench_module):
    return bench_module("counted_ops")


def test_replays_only_the_counted_ops_and_counts_their_flops(counted_ops):
    torch.manual_seed(0)
    x, w, b = torch.randn(37, 11), torch.randn(5, 11), torch.randn(5)
    m1, m2 = torch.randn(3, 4, 6), torch.randn(3, 6, 2)

    def fn():
        y = torch.nn.functional.linear(x, w, b).relu()  # addmm: 2 * 37 * 11 * 5 FLOPs; relu is not counted
        return y.sum() + torch.bmm(m1, m2).exp().sum()  # bmm: 2 * 3 * 4 * 6 * 2

    with torch.no_grad():
        result = counted_ops.counted_ops_alone(fn, repeats=2, warmup=1)
    assert result["calls"] == 2
    assert result["flops"] == 2 * 37 * 11 * 5 + 2 * 3 * 4 * 6 * 2
    assert {g["op"].split(".")[1] for g in result["slowest"]} == {"addmm", "bmm"}
    assert result["ms"] == pytest.approx(sum(g["ms"] for g in result["slowest"]))
    assert all(g["ms"] > 0 for g in result["slowest"])


def test_an_op_writing_an_input_is_replayed_on_copies(counted_ops):
    torch.manual_seed(0)
    acc, a, c = torch.randn(4, 3), torch.randn(4, 5), torch.randn(5, 3)
    expected = acc + a @ c + 1.0

    def fn():
        out = acc.clone()
        # aten.addmm.out into its own input: each replay on `out` itself would add a @ c once more
        return torch.addmm(out, a, c, out=out).add_(1.0)

    result = counted_ops.counted_ops_alone(fn, repeats=3, warmup=2)
    assert result["calls"] == 1
    torch.testing.assert_close(fn(), expected)
    with counted_ops._ReplayCountedOps(repeats=3, warmup=2):
        got = fn()
    torch.testing.assert_close(got, expected)
