"""C sources built into a shared library with the system's compiler on first use, cached, loaded by ctypes.

Used by the model's CPU kernels (`flows.model.native_kernels`) and prep's decoders
(`data_prep.native`). A library is keyed by its sources, the flags and the compiler's path, kept in
`$FLOWS_KERNEL_CACHE` (default `$XDG_CACHE_HOME/flows/kernels`, i.e. ~/.cache/flows/kernels),
and written to a temp name and renamed into place, so concurrent builds (several prep workers)
never load a half-written file. No torch and no Python headers: a build takes well under a second.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import threading
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

CACHE_ENV = "FLOWS_KERNEL_CACHE"
# what `build` raises (callers catch these to fall back to their Python path)
BUILD_ERRORS = (OSError, RuntimeError, subprocess.SubprocessError, AttributeError)


def cache_dir() -> Path:
    """Where built libraries are kept: `$FLOWS_KERNEL_CACHE`, else `$XDG_CACHE_HOME/flows/kernels` (~/.cache)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "flows" / "kernels"


def compiler() -> str | None:
    """The C compiler to build with: `$CC`, else the first of cc, gcc, clang on PATH (None: none)."""
    if os.environ.get("CC"):
        return shutil.which(os.environ["CC"]) or os.environ["CC"]
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _compile(cc: str, flags: Sequence[str], source_dir: Path, units: list[str], target: Path) -> None:
    """Compile `units` into `target` (temp name, then rename); RuntimeError with the compiler's message."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    cmd = [cc, *flags, "-I", str(source_dir), *units, "-o", str(tmp), "-lm"]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise RuntimeError(f"`{' '.join(cmd)}` failed ({done.returncode}): {done.stderr.strip()[-500:]}")
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def build(name: str, source_dir: Path, sources: Sequence[str], flags: Sequence[str]) -> ctypes.CDLL:
    """The library `name` of `sources` (files of source_dir; the .c ones are compiled), built unless cached.

    Raises one of BUILD_ERRORS where no compiler or cache directory works."""
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found ($CC, cc, gcc, clang)")
    key = hashlib.sha256()
    for part in (os.path.realpath(cc), " ".join(flags)):
        key.update(part.encode() + b"\0")
    for source in sources:
        key.update((source_dir / source).read_bytes())
    target = cache_dir() / f"{name}-{key.hexdigest()[:20]}.so"
    if not target.exists():
        _compile(cc, flags, source_dir, [str(source_dir / s) for s in sources if s.endswith(".c")], target)
    return ctypes.CDLL(str(target))


def load_once(state: dict, lock: threading.Lock, load: Callable[[], ctypes.CDLL], unavailable: str) -> ctypes.CDLL | None:
    """`load()` on the first call (once across threads), kept in state["lib"]; later calls return it.

    Where it raises one of BUILD_ERRORS: None, the reason in state["reason"] and one RuntimeWarning,
    `unavailable` formatted with the reason. `state` holds "tried", "lib" and "reason"."""
    if state["tried"]:
        return state["lib"]
    with lock:
        if not state["tried"]:
            try:
                state["lib"] = load()
            except BUILD_ERRORS as exc:
                state["reason"] = str(exc)
                warnings.warn(unavailable.format(exc), RuntimeWarning, stacklevel=3)
            state["tried"] = True
    return state["lib"]
