"""Checkpoint integrity: a sha256 trailer after the torch zip, checked before every load.

Layout: `<torch.save bytes> + b"\\nFLOWS-SHA256:" + 64 hex digits + b"\\n"`, the digest being that of
the bytes before the trailer. `torch.load` ignores the trailer (the zip's end record is found from
the end), so the file stays an ordinary checkpoint. A file without the trailer (written by another
tool or an older flows) is accepted when it ends with a zip end record; one whose digest does not
match, or whose end is neither, is refused: a flipped byte or a truncated copy is never loaded.
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
from typing import Any

import torch

from flows.io.atomic import atomic_write

MAGIC = b"\nFLOWS-SHA256:"
TRAILER_LEN = len(MAGIC) + 64 + 1
ZIP_END = b"PK\x05\x06"  # end-of-central-directory signature, 22 bytes before the end (no comment)


class ChecksumError(ValueError):
    """A checkpoint whose bytes are not those it was written with (names the file)."""


def trailer(digest: str) -> bytes:
    """The trailer of a payload whose sha256 hex digest is `digest`."""
    return MAGIC + digest.encode("ascii") + b"\n"


def save_with_checksum(obj: Any, path: str | os.PathLike) -> Path:
    """torch.save `obj` to `path` atomically (temp file in its directory, fsync, rename) with the trailer."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    data = buffer.getbuffer()
    digest = hashlib.sha256(data).hexdigest()
    with atomic_write(path) as handle:
        handle.write(data)
        handle.write(trailer(digest))
    return Path(path)


def verify_checksum(path: str | os.PathLike, chunk: int = 1 << 20) -> bool:
    """True when the trailer matches, False for a file without one (ends with a zip end record); else ChecksumError."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(size - TRAILER_LEN, 0))
        tail = f.read()
        if tail.startswith(MAGIC) and len(tail) == TRAILER_LEN:
            stored = tail[len(MAGIC):-1].decode("ascii", errors="replace")
            digest = hashlib.sha256()
            f.seek(0)
            remaining = size - TRAILER_LEN
            while remaining > 0:
                block = f.read(min(chunk, remaining))
                if not block:
                    break
                digest.update(block)
                remaining -= len(block)
            if digest.hexdigest() != stored:
                raise ChecksumError(f"{path}: checksum mismatch (stored sha256 {stored}, the bytes give "
                                    f"{digest.hexdigest()}): the file is damaged; use another copy")
            return True
    if len(tail) >= 22 and tail[-22:-18] == ZIP_END:
        return False  # no trailer: written elsewhere; torch's own checks are all there is
    raise ChecksumError(f"{path}: truncated or damaged: its end is neither a flows checksum nor a zip end record "
                        f"({size} bytes)")
