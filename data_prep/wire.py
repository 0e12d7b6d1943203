"""Vectorised decoding of repeated small protobuf messages (ObjectState, MapPoint) with numpy.

Reading 7,500 `ObjectState`s and 20,000 `MapPoint`s attribute by attribute costs ~15 ms per WOMD
scene in Python; decoding their wire bytes with numpy costs well under 1 ms. Each decoder checks
the bytes it reads (known one-byte tags, record bounds that add up exactly) and returns None when
anything is unexpected, so callers fall back to the attribute path and results never differ.
"""

from __future__ import annotations

import numpy as np

# (field number, wire type, value width in bytes, numpy dtype) in output column order
STATE_FIELDS = (
    (2, 1, 8, "<f8"),  # center_x
    (3, 1, 8, "<f8"),  # center_y
    (4, 1, 8, "<f8"),  # center_z
    (5, 5, 4, "<f4"),  # length
    (6, 5, 4, "<f4"),  # width
    (7, 5, 4, "<f4"),  # height
    (8, 5, 4, "<f4"),  # heading
    (9, 5, 4, "<f4"),  # velocity_x
    (10, 5, 4, "<f4"),  # velocity_y
    (11, 0, 1, "u1"),  # valid (bool varint: one byte 0/1)
)
POINT_FIELDS = ((1, 1, 8, "<f8"), (2, 1, 8, "<f8"), (3, 1, 8, "<f8"))  # x, y, z


def _tables(fields):
    width = np.full(256, -1, dtype=np.int64)
    column = np.full(256, -1, dtype=np.int64)
    for col, (num, wire_type, w, _) in enumerate(fields):
        tag = (num << 3) | wire_type
        width[tag] = w
        column[tag] = col
    return width, column


_STATE_TABLES = _tables(STATE_FIELDS)
_POINT_TABLES = _tables(POINT_FIELDS)


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value, shift = 0, 0
    while True:
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, pos


def skip_to_field(buf: bytes, tag: int, start: int = 0, end: int | None = None) -> int:
    """Byte position of the first one-byte `tag` among the fields of buf[start:end] (-1: none)."""
    pos, n = start, len(buf) if end is None else end
    while pos < n:
        key = buf[pos]
        if key & 0x80:
            return -1  # multi-byte tag: not one of the layouts handled here
        if key == tag:
            return pos
        wire_type = key & 7
        pos += 1
        if wire_type == 0:
            while pos < n and buf[pos] & 0x80:
                pos += 1
            pos += 1
        elif wire_type == 1:
            pos += 8
        elif wire_type == 5:
            pos += 4
        elif wire_type == 2:
            length, pos = _varint(buf, pos)
            pos += length
        else:
            return -1
    return -1


def field_ranges(buf: bytes, start: int = 0, end: int | None = None) -> list[tuple[int, int, int]] | None:
    """(field number, payload start, payload end) of every length-delimited field of buf[start:end].

    None when the bytes do not walk cleanly (unknown wire type, overrun).
    """
    out = []
    pos, n = start, len(buf) if end is None else end
    try:
        while pos < n:
            key, pos = _varint(buf, pos)
            wire_type = key & 7
            if wire_type == 2:
                length, pos = _varint(buf, pos)
                out.append((key >> 3, pos, pos + length))
                pos += length
            elif wire_type == 0:
                _, pos = _varint(buf, pos)
            elif wire_type == 1:
                pos += 8
            elif wire_type == 5:
                pos += 4
            else:
                return None
    except IndexError:
        return None
    return out if pos == n else None


def record_bounds(
    u8: np.ndarray, first: np.ndarray, count: np.ndarray, tag: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """Payload bounds of `count[g]` consecutive length-delimited records (one-byte tag and length) from `first[g]`.

    Returns flat int64 (starts, ends) of the payloads (group-major), or None when a tag or length
    byte is not the simple form.
    """
    total = int(count.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    size = len(u8)
    # common case: every record has the same length as the first one of its group
    first = first.astype(np.int64)
    f0, c0 = int(first[0]), int(count[0])
    l0 = int(u8[f0 + 1]) + 2 if f0 + 1 < size else 0
    probe = u8[f0 : f0 + l0 * c0 : l0] if l0 else u8[:0]
    # common case (checked on the first group before paying for all): equal-length records
    if first.max() + 1 < size and len(probe) == c0 and (probe == tag).all():
        rec = u8[first + 1].astype(np.int64) + 2
        rank = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        pos = np.repeat(first, count) + np.repeat(rec, count) * rank
        if pos.max() + 1 < size and (u8[pos] == tag).all() and (u8[pos + 1].astype(np.int64) + 2
                                                                == np.repeat(rec, count)).all():
            ends = pos + np.repeat(rec, count)
            if ends.max() <= size and not (rec - 2 >= 0x80).any():
                return pos + 2, ends
    if len(first) >= 32:
        return _bounds_stepwise(u8, first, count, tag, total)
    # few groups: walk the records in a plain loop (cheaper than numpy steps here)
    buf = u8.base if isinstance(u8.base, bytes) else u8.tobytes()
    starts = np.empty(total, dtype=np.int64)
    ends = np.empty(total, dtype=np.int64)
    k = 0
    for g in range(len(first)):
        pos = int(first[g])
        for _ in range(int(count[g])):
            if pos + 1 >= size or buf[pos] != tag:
                return None
            length = buf[pos + 1]
            if length & 0x80:
                return None
            starts[k] = pos + 2
            pos += 2 + length
            ends[k] = pos
            k += 1
        if pos > size:
            return None
    return starts, ends


def _bounds_stepwise(u8, first, count, tag, total):
    """One numpy step per record position, across all groups at once (fast with many groups)."""
    size = len(u8)
    steps = int(count.max())
    pos = np.empty((steps, len(first)), dtype=np.int64)
    # row k holds record k's start minus 2k: its length byte is then u8[2k + 1:][row], so one step
    # is a read and an add (clipped reads keep indexes in range; the checks below reject anything
    # that needed clipping)
    last = size - 2
    pos[0] = first
    for k in range(steps - 1):
        np.add(pos[k], u8[2 * k + 1 :].take(pos[k], mode="clip"), out=pos[k + 1])
    pos += 2 * np.arange(steps)[:, None]
    # record k of group g exists when k < count[g]; group-major order like the other paths
    live = (np.arange(steps)[:, None] < count[None, :]).T
    starts = pos.T[live]
    if starts.max() > last or (u8[starts] != tag).any() or (u8[starts + 1] & 0x80).any():
        return None
    ends = starts + 2 + u8[starts + 1].astype(np.int64)
    if ends.max() > size:
        return None
    return starts + 2, ends


def _template(buf: bytes, start: int, end: int, width: np.ndarray, column: np.ndarray):
    """Field layout of one record: list of (tag offset, tag, column, width), or None."""
    layout, pos = [], start
    while pos < end:
        tag = buf[pos]
        w = int(width[tag])
        if w < 0:
            return None
        layout.append((pos - start, tag, int(column[tag]), w))
        pos += 1 + w
    return layout if pos == end else None


def decode_records(
    u8: np.ndarray, starts: np.ndarray, ends: np.ndarray, fields, tables
) -> np.ndarray | None:
    """Decode messages whose payloads are u8[starts:ends] into float64 [R, len(fields)] (absent fields: 0).

    Records are grouped by length; each group must share the field layout of its first record
    (checked on every record's tag bytes), which is how protobuf writers lay out these messages.
    The result is column-major (each field's column contiguous).
    """
    width, column = tables
    out = np.zeros((len(fields), len(starts)), dtype=np.float64).T
    if len(starts) == 0:
        return out
    lengths = ends - starts
    buf = u8.base if isinstance(u8.base, bytes) else u8.tobytes()  # np.frombuffer(bytes) keeps its bytes
    longest = int(lengths.max())
    if longest == 0:
        return None if _template(buf, 0, 0, width, column) is None else out
    # every record's bytes padded to the longest: one gather, then one pass per field and layout
    # (values of another layout's rows are read and masked out, never scattered row by row)
    block = np.ascontiguousarray(_rows(u8, np.lib.stride_tricks.sliding_window_view(u8, longest), starts, longest))
    groups = np.flatnonzero(np.bincount(lengths)).tolist()
    for length in groups:
        rows = None if len(groups) == 1 else lengths == length
        first = int(starts[np.argmax(lengths == length)])
        layout = _template(buf, first, first + length, width, column)
        if layout is None:
            return None
        if length == 0:
            continue
        tag_off = np.array([t[0] for t in layout], dtype=np.int64)
        tags = np.array([t[1] for t in layout], dtype=np.uint8)
        tags_ok = (block[:, tag_off] == tags).all(axis=1)
        if not (tags_ok.all() if rows is None else tags_ok[rows].all()):
            return None
        names = [f"f{k}" for k in range(len(layout))]
        view = np.ndarray(
            shape=(len(starts),), buffer=block,
            dtype=np.dtype({"names": names, "formats": [fields[t[2]][3] for t in layout],
                            "offsets": [t[0] + 1 for t in layout], "itemsize": longest}),
        )
        for name, (_, _, col, _) in zip(names, layout, strict=True):
            values = view[name]
            if fields[col][3] == "u1" and (values > 1 if rows is None else (values > 1) & rows).any():
                return None  # a bool varint is one byte 0/1
            np.copyto(out[:, col], values, where=True if rows is None else rows)
    return out


def _rows(u8: np.ndarray, windows: np.ndarray, starts: np.ndarray, length: int) -> np.ndarray:
    """u8[s : s + length] for each s in starts, as [len(starts), length]."""
    safe = starts <= len(u8) - windows.shape[1]
    if safe.all():
        return windows[starts, :length]
    # rows running past the end of the buffer: their bytes there repeat the last one (callers read
    # only each record's own length)
    return u8[np.minimum(starts[:, None] + np.arange(length), len(u8) - 1)]


_POINT_RECORD = np.dtype({
    "names": ["tag", "len", "tx", "x", "ty", "y", "tz", "z"],
    "formats": ["u1", "u1", "u1", "<f8", "u1", "<f8", "u1", "<f8"],
    "offsets": [0, 1, 2, 3, 11, 12, 20, 21],
    "itemsize": 29,
})


def decode_uniform_points(
    buf: bytes, first: np.ndarray, count: np.ndarray, tag: int
) -> np.ndarray | None:
    """MapPoints stored as runs of full 29-byte records (tag, 27, x, y, z): float64 [sum(count), 3], or None.

    This is how every WOMD map point is written; anything else (a missing z, other field order)
    returns None and the caller uses the general decoder.
    """
    total = int(count.sum())
    if total == 0:
        return np.zeros((0, 3))
    if int((first + 29 * count).max()) > len(buf):
        return None
    runs = b"".join(buf[f : f + 29 * c] for f, c in zip(first.tolist(), count.tolist(), strict=True))
    rec = np.frombuffer(runs, dtype=_POINT_RECORD)
    if not ((rec["tag"] == tag).all() and (rec["len"] == 27).all() and (rec["tx"] == 0x09).all()
            and (rec["ty"] == 0x11).all() and (rec["tz"] == 0x19).all()):
        return None
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
