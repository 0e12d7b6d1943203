"""TFRecord framing: lazy reader with both masked CRC32C checks, atomic writer (contracts section 8).

Each record: uint64 length (LE) | uint32 masked_crc32c(length bytes) | data | uint32 masked_crc32c(data),
with masked = ((crc >> 15) | (crc << 17)) + 0xa282ead8 (mod 2^32), crc = CRC-32C (Castagnoli).
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import google_crc32c

from data_prep.atomic_file import atomic_file

_MASK_DELTA = 0xA282EAD8
_HEADER = 12  # u64 length + u32 crc
_FOOTER = 4


class TFRecordError(ValueError):
    """A TFRecord file that cannot be read; names the file, the record index and the byte offset."""

    def __init__(self, path: str | os.PathLike, record_index: int, offset: int, message: str) -> None:
        self.path = str(path)
        self.record_index = record_index
        self.offset = offset
        self.message = message
        super().__init__(f"{self.path}: record {record_index} at byte offset {offset}: {message}")

    def __reduce__(self):
        # keep the exception picklable across worker processes
        return (type(self), (self.path, self.record_index, self.offset, self.message))


@dataclass(frozen=True)
class Record:
    """One record's payload, its index in the file and the byte offset of its length field."""

    index: int
    offset: int
    data: bytes


GZIP_MAGIC = b"\x1f\x8b"


def describe_bad_start(head: bytes) -> str | None:
    """What a file whose first record header is bad looks like instead (gzip, text), or None."""
    if head.startswith(GZIP_MAGIC):
        return ("not a TFRecord file: gzip-compressed (starts with 1f 8b); decompress it first "
                "(inputs must be uncompressed TFRecord files)")
    sample = head[:64]
    if sample and all(32 <= b < 127 or b in (9, 10, 13) for b in sample):
        return f"not a TFRecord file: it starts with text {sample[:32]!r}"
    return None


def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC-32C of `data`."""
    crc = google_crc32c.value(bytes(data)) if isinstance(data, memoryview) else google_crc32c.value(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def iter_records(path: str | os.PathLike, verify: bool = True) -> Iterator[Record]:
    """Yield the records of a TFRecord file one at a time, checking both CRCs when `verify`."""
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise TFRecordError(path, 0, 0, f"cannot open: {exc.strerror or exc}") from exc
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise TFRecordError(path, 0, 0, "empty file (0 bytes): no records")
        index = 0
        offset = 0
        while True:
            header = f.read(_HEADER)
            if not header:
                return
            if len(header) < 8:
                raise TFRecordError(
                    path, index, offset, f"truncated in the length field ({len(header)} of 8 bytes; file size {size})"
                )
            if len(header) < _HEADER:
                raise TFRecordError(
                    path, index, offset,
                    f"truncated in the length CRC ({len(header) - 8} of 4 bytes; file size {size})",
                )
            length_bytes = header[:8]
            (length,) = struct.unpack("<Q", length_bytes)
            (length_crc,) = struct.unpack("<I", header[8:12])
            if verify and masked_crc32c(length_bytes) != length_crc:
                what = describe_bad_start(header) if offset == 0 else None
                if what is not None:
                    raise TFRecordError(path, index, offset, what)
                raise TFRecordError(
                    path, index, offset,
                    f"bad length CRC: stored 0x{length_crc:08x}, computed 0x{masked_crc32c(length_bytes):08x}",
                )
            remaining = size - offset - _HEADER
            if length > remaining:
                # read nothing huge: a length beyond the file end is a truncation (or garbage caught above)
                raise TFRecordError(
                    path, index, offset,
                    f"truncated in the data: record length {length} but only {max(remaining, 0)} bytes remain",
                )
            data = f.read(length)
            if len(data) < length:
                raise TFRecordError(path, index, offset, f"truncated in the data ({len(data)} of {length} bytes)")
            footer = f.read(_FOOTER)
            if len(footer) < _FOOTER:
                raise TFRecordError(
                    path, index, offset, f"truncated in the data CRC ({len(footer)} of 4 bytes)"
                )
            (data_crc,) = struct.unpack("<I", footer)
            if verify:
                computed = masked_crc32c(data)
                if computed != data_crc:
                    raise TFRecordError(
                        path, index, offset, f"bad data CRC: stored 0x{data_crc:08x}, computed 0x{computed:08x}"
                    )
            yield Record(index=index, offset=offset, data=data)
            index += 1
            offset += _HEADER + length + _FOOTER


def encode_record(payload: bytes) -> bytes:
    """Frame one payload as a TFRecord record."""
    length_bytes = struct.pack("<Q", len(payload))
    return (
        length_bytes
        + struct.pack("<I", masked_crc32c(length_bytes))
        + payload
        + struct.pack("<I", masked_crc32c(payload))
    )


def write_records(path: str | os.PathLike, payloads: Iterable[bytes]) -> int:
    """Write payloads as a TFRecord file atomically (temp name + rename); returns the record count."""
    path = Path(path)
    count = 0
    with atomic_file(path, path.with_name(f".{path.name}.{os.getpid()}.tmp")) as f:
        for payload in payloads:
            f.write(encode_record(bytes(payload)))
            count += 1
    return count


def count_records(path: str | os.PathLike) -> int:
    """Records in a TFRecord file, counted by hopping over the length fields (no payload read, no CRC checked).

    For progress totals: a damaged file counts the records before the damage (reading it reports the damage).
    """
    count = 0
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        offset = 0
        while offset + _HEADER <= size:
            f.seek(offset)
            (length,) = struct.unpack("<Q", f.read(8))
            offset += _HEADER + length + _FOOTER
            if offset > size:
                break
            count += 1
    return count
