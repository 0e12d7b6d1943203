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


def skip_to_field(buf: bytes, tag: int) -> int:
    """Byte position of the first occurrence of a one-byte `tag` among the top-level fields of buf (-1: none)."""
    pos, n = 0, len(buf)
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
            length, shift = 0, 0
            while pos < n:
                b = buf[pos]
                pos += 1
                length |= (b & 0x7F) << shift
                shift += 7
                if not b & 0x80:
                    break
            pos += length
        else:
            return -1
    return -1


def record_bounds(
    u8: np.ndarray, first: np.ndarray, count: np.ndarray, tag: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """Starts of `count[g]` consecutive length-delimited records (one-byte tag and length) from `first[g]`.

    Returns flat int64 (starts, ends) of the payloads (group-major), or None when a tag or length
    byte is not the simple form.
    """
    groups = len(first)
    total = int(count.sum())
    starts = np.empty(total, dtype=np.int64)
    ends = np.empty(total, dtype=np.int64)
    base = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    cur = first.astype(np.int64).copy()
    if groups == 0 or total == 0:
        return starts, ends
    for k in range(int(count.max())):
        active = np.nonzero(count > k)[0]
        c = cur[active]
        if c.max() + 1 >= len(u8) or (u8[c] != tag).any():
            return None
        length = u8[c + 1].astype(np.int64)
        if (length & 0x80).any():
            return None
        starts[base[active] + k] = c + 2
        ends[base[active] + k] = c + 2 + length
        cur[active] = c + 2 + length
    if cur.max() > len(u8):
        return None
    return starts, ends


def decode_records(
    u8: np.ndarray, starts: np.ndarray, ends: np.ndarray, fields, tables
) -> np.ndarray | None:
    """Decode messages whose payloads are u8[starts:ends] into float64 [R, len(fields)] (absent fields: 0)."""
    width, column = tables
    n_rec, n_col = len(starts), len(fields)
    fpos = np.full((n_rec, n_col), -1, dtype=np.int64)
    pos = starts.astype(np.int64).copy()
    for _ in range(n_col + 1):
        active = np.nonzero(pos < ends)[0]
        if len(active) == 0:
            break
        p = pos[active]
        tag = u8[p]
        w = width[tag]
        if (w < 0).any():
            return None
        fpos[active, column[tag]] = p + 1
        pos[active] = p + 1 + w
    if (pos != ends).any():
        return None
    out = np.zeros((n_rec, n_col), dtype=np.float64)
    for col, (_, _, w, dtype) in enumerate(fields):
        rows = np.nonzero(fpos[:, col] >= 0)[0]
        if len(rows) == 0:
            continue
        raw = u8[fpos[rows, col][:, None] + np.arange(w)]
        values = np.ascontiguousarray(raw).view(dtype)[:, 0]
        if dtype == "u1" and (values > 1).any():
            return None  # a bool varint is one byte 0/1
        out[rows, col] = values
    return out


def decode_uniform_points(u8: np.ndarray, first: np.ndarray, count: np.ndarray, tag: int) -> np.ndarray | None:
    """MapPoints stored as runs of full 29-byte records (tag, 27, x, y, z): float64 [sum(count), 3], or None.

    This is how every WOMD map point is written; anything else (a missing z, other field order)
    returns None and the caller uses the general decoder.
    """
    total = int(count.sum())
    if total == 0:
        return np.zeros((0, 3))
    rank = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
    pos = np.repeat(first.astype(np.int64), count) + 29 * rank
    if pos[-1] + 29 > len(u8) or pos.max() + 29 > len(u8):
        return None
    heads = u8[pos[:, None] + np.array([0, 1, 2, 11, 20])]
    if not (heads == np.array([tag, 27, 0x09, 0x11, 0x19], dtype=np.uint8)).all():
        return None
    raw = u8[pos[:, None] + (np.array([3, 12, 21])[:, None] + np.arange(8)).reshape(-1)]
    return np.ascontiguousarray(raw).view("<f8").reshape(total, 3)
