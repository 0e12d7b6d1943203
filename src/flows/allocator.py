"""glibc heap settings that keep freed tensor memory for reuse instead of returning it to the OS.

By default glibc serves blocks above a dynamic threshold (128 KiB rising to at most 32 MiB) with
fresh `mmap`s and trims the heap's free top back to the OS. A model's forward allocates and frees
tensors of a few MiB hundreds of times per pass, so every pass pays a page fault per 4 KiB of them:
~12,000 faults per real-size batch of 16 demo-model scenes, 17 % of its wall time on the AVX2 host
of docs/decisions.md ("Inference without autograd, and glibc's heap"). A fixed 32 MiB mmap
threshold and a 1 GiB trim threshold keep that memory mapped: the process's resident size stays at
its peak instead of shrinking between passes.

`keep_freed_memory()` is called by the `flows` command and `python -m flows.demo` at start. It does
nothing off glibc, when the environment already tunes the allocator (glibc's
MALLOC_MMAP_THRESHOLD_, MALLOC_TRIM_THRESHOLD_, MALLOC_TOP_PAD_ or MALLOC_MMAP_MAX_, its malloc
tunables, a preloaded jemalloc / tcmalloc / mimalloc), or with FLOWS_KEEP_FREED_MEMORY=0.
"""

from __future__ import annotations

import ctypes
import os
import platform

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc malloc.h
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest mmap threshold on 64-bit (HEAP_MAX_SIZE / 2)
TRIM_THRESHOLD_BYTES = 1 << 30
SWITCH = "FLOWS_KEEP_FREED_MEMORY"
# glibc's own variables for what keep_freed_memory sets (a user who sets one has chosen)
_GLIBC_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")

_state: dict | None = None


def _glibc() -> bool:
    """Whether this process runs on glibc (confstr answers at once; platform.libc_ver scans the binary)."""
    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (AttributeError, ValueError, OSError):
        return False


def _user_choice() -> str | None:
    """What in the environment already decides the allocator's behaviour, or None."""
    named = [k for k in _GLIBC_VARIABLES if k in os.environ]
    if named:
        return f"environment sets {', '.join(named)}"
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return "GLIBC_TUNABLES sets glibc.malloc tunables"
    preload = os.environ.get("LD_PRELOAD", "")
    for name in ("jemalloc", "tcmalloc", "mimalloc"):
        if name in preload:
            return f"LD_PRELOAD loads {name}"
    return None


def keep_freed_memory() -> dict:
    """Set glibc's mmap and trim thresholds once per process -> {"applied": bool, "reason": str} (also on later calls)."""
    global _state
    if _state is not None:
        return _state
    if os.environ.get(SWITCH, "1").strip().lower() in ("0", "false", "no", "off"):
        _state = {"applied": False, "reason": f"{SWITCH}={os.environ[SWITCH]}"}
    elif not _glibc():
        _state = {"applied": False, "reason": f"not glibc ({platform.system()})"}
    elif (choice := _user_choice()) is not None:
        _state = {"applied": False, "reason": choice}
    else:
        try:
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
        except OSError as e:
            _state = {"applied": False, "reason": f"libc.so.6 not loadable: {e}"}
        else:
            # mallopt returns 1 on success; a fixed mmap threshold also stops glibc's dynamic one
            ok = libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
            ok = libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1 and ok
            _state = {"applied": ok, "reason": "mallopt: mmap threshold 32 MiB, trim threshold 1 GiB"
                      if ok else "mallopt refused the thresholds"}
    return _state


__all__ = ["SWITCH", "keep_freed_memory"]
