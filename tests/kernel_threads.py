"""torch's intra-op threads set for a block, with native_kernels splitting work down to one item per thread: the C
kernels' tests of results that must not depend on how the items are split."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import pytest
import torch

from flows.model import native_kernels as nk


@contextlib.contextmanager
def kernel_threads(threads: int, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """`threads` torch threads inside the block (the old count after it); ranges of one item allowed from here on."""
    monkeypatch.setattr(nk, "_MIN_ROWS_PER_THREAD", 1)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(old)
