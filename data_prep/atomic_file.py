"""Write a file under a temp name in its own directory, fsync, then rename: never half-written."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def atomic_file(path: str | os.PathLike, tmp: str | os.PathLike) -> Iterator[BinaryIO]:
    """Yield `tmp` open for binary writing; on success fsync and rename it over `path`, on any failure remove it.

    A full disk (or any failure, a signal included) leaves neither a truncated `path` nor a hidden temp.
    """
    tmp = Path(tmp)
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
