"""flows.allocator: the glibc thresholds it sets, when it leaves the allocator alone, and who calls it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from flows import allocator


class _FakeLibc:
    def __init__(self, answer: int = 1) -> None:
        self.calls: list[tuple[int, int]] = []
        self.answer = answer

    def mallopt(self, param: int, value: int) -> int:
        self.calls.append((param, value))
        return self.answer


@pytest.fixture
def libc(monkeypatch):
    """A recording libc, a glibc process, a fresh module state and none of the variables that decide."""
    fake = _FakeLibc()
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name, use_errno=False: fake)
    monkeypatch.setattr(allocator, "_glibc", lambda: True)
    monkeypatch.setattr(allocator, "_state", None)
    for name in (*allocator._GLIBC_VARIABLES, "GLIBC_TUNABLES", "LD_PRELOAD", allocator.SWITCH):
        monkeypatch.delenv(name, raising=False)
    return fake


def test_sets_both_thresholds_once(libc):
    state = allocator.keep_freed_memory()
    assert state["applied"] is True
    assert libc.calls == [(-3, 32 << 20), (-1, 1 << 30)]  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD (glibc malloc.h)
    assert allocator.keep_freed_memory() is state and len(libc.calls) == 2


@pytest.mark.parametrize(("name", "value", "reason"), [
    ("MALLOC_TRIM_THRESHOLD_", "1000000", "MALLOC_TRIM_THRESHOLD_"),
    ("MALLOC_MMAP_THRESHOLD_", "1000000", "MALLOC_MMAP_THRESHOLD_"),
    ("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=1000000", "GLIBC_TUNABLES"),
    ("LD_PRELOAD", "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2", "jemalloc"),
    ("FLOWS_KEEP_FREED_MEMORY", "0", "FLOWS_KEEP_FREED_MEMORY=0"),
])  # fmt: skip
def test_leaves_a_chosen_allocator_alone(libc, monkeypatch, name, value, reason):
    monkeypatch.setenv(name, value)
    state = allocator.keep_freed_memory()
    assert state["applied"] is False and reason in state["reason"]
    assert libc.calls == []


def test_other_tunables_do_not_count_as_a_choice(libc, monkeypatch):
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.pthread.rseq=0")
    assert allocator.keep_freed_memory()["applied"] is True


def test_a_refused_setting_is_reported(libc):
    libc.answer = 0
    state = allocator.keep_freed_memory()
    assert state["applied"] is False and "refused" in state["reason"]


def test_off_glibc_does_nothing(libc, monkeypatch):
    monkeypatch.setattr(allocator, "_glibc", lambda: False)
    assert allocator.keep_freed_memory()["applied"] is False and libc.calls == []


def test_the_flows_command_sets_it_before_parsing(monkeypatch):
    from flows import cli

    called = []
    monkeypatch.setattr(allocator, "keep_freed_memory", lambda: called.append(True) or {})
    assert cli.main([]) == 0
    assert called == [True]


@pytest.mark.skipif(not allocator._glibc(), reason="needs glibc")
def test_real_glibc_accepts_the_thresholds():
    env = {k: v for k, v in os.environ.items() if k not in (*allocator._GLIBC_VARIABLES, "GLIBC_TUNABLES", "LD_PRELOAD",
                                                           allocator.SWITCH)}
    code = "import json; from flows.allocator import keep_freed_memory; print(json.dumps(keep_freed_memory()))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert json.loads(out)["applied"] is True
