"""Prep's C decoders (data_prep/csrc): the map segmentation, track states and map points, built on first use.

The numpy versions (`scenario_features._layout`, `wire.decode_records`, `wire_scenario._points`)
run a few dozen passes over a scene's 20,000 map points and 7,500 state records, each pass a
numpy call; these do one pass in C (docs/decisions.md, "`flows prep` against the bare proto
parse"). They give the same arrays bit for bit (tests/test_prep_native.py): the same checks of the
bytes, the same floating-point operations in the same order (libm's hypot, as np.hypot calls it,
and no FMA contraction).

`FLOWS_PREP_KERNELS=numpy` keeps prep on the numpy versions; so does a machine where the library
cannot be built (warned once; `flows.c_library` builds it, with `$CC` or cc / gcc / clang, cached
in `$FLOWS_KERNEL_CACHE`) or a big-endian one (the records are little-endian).
"""

from __future__ import annotations

import ctypes
import os
import sys
import threading
from pathlib import Path

import numpy as np

from flows.c_library import build, load_once

SOURCE_DIR = Path(__file__).with_name("csrc")
SOURCES = ("map_segments.c", "wire_records.c")
SWITCH = "FLOWS_PREP_KERNELS"
CHOICES = ("native", "numpy")
# ISO C (no FMA contraction, which -std=gnu* allows): the operations are numpy's, one rounding each
FLAGS = ("-O2", "-std=c11", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared", "-Wall")

_P, _I, _D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double
_SIGNATURES = {
    # x, y, n, lens, types, is_polyline, F, spacing, gap, P, rows, flat, dup, dup_flat, seg_feat, step, counts
    "map_segments": [_P, _P, _I, _P, _P, _P, _I, _D, _D, _I, _P, _P, _P, _P, _P, _P, _P],
    # buf, size, first, end, T, S, out
    "track_states": [_P, _I, _P, _P, _I, _I, _P],
    # buf, size, first, counts, rec_tag, F, xyz
    "map_points": [_P, _I, _P, _P, _P, _I, _P],
}

_lock = threading.Lock()
_state: dict = {"tried": False, "lib": None, "reason": None}


def _wanted() -> bool:
    choice = os.environ.get(SWITCH, "native")
    if choice not in CHOICES:
        raise ValueError(f"{SWITCH}: expected one of {CHOICES}, got {choice!r}")
    return choice == "native" and sys.byteorder == "little"


def _load() -> ctypes.CDLL:
    lib = build("flows_prep", SOURCE_DIR, SOURCES, FLAGS)
    for name, argtypes in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = argtypes, ctypes.c_int
    return lib


def library() -> ctypes.CDLL | None:
    """The built decoders, or None: switched off, a big-endian host, or not buildable here (warned once)."""
    if not _wanted():
        return None
    return load_once(_state, _lock, _load, "flows prep: the C decoders are unavailable ({}); prep runs its numpy "
                     "decoders instead (same shards, slower)")


def unavailable_reason() -> str | None:
    """Why the library could not be built (None when it was, or was not tried)."""
    return _state["reason"]


def _required() -> ctypes.CDLL:
    lib = library()
    if lib is None:
        raise RuntimeError(f"data_prep.native: the C decoders are off or unavailable ({_state['reason'] or SWITCH})")
    return lib


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


def map_segments(
    x: np.ndarray, y: np.ndarray, lens: np.ndarray, types: np.ndarray, is_polyline: np.ndarray,
    spacing_m: float, gap_m: float, points_per_segment: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
    """`scenario_features._layout`'s (rows, flat, dup, dup_flat, num_segments, seg_feat) (call where `library()` is not None)."""
    lib = _required()
    x = np.ascontiguousarray(x, dtype=np.float64)  # [n]
    y = np.ascontiguousarray(y, dtype=np.float64)  # [n]
    lens = np.ascontiguousarray(lens, dtype=np.int64)  # [F]
    types = np.ascontiguousarray(types, dtype=np.int64)  # [F]
    poly = np.ascontiguousarray(is_polyline, dtype=np.uint8)  # [F]
    n, F = len(x), len(lens)
    if len(y) != n or len(types) != F or len(poly) != F:
        raise ValueError(f"map_segments: x {x.shape}, y {y.shape}, lens {lens.shape}, types {types.shape}, "
                         f"is_polyline {poly.shape} do not match")
    cap = n + F  # closing a polygon adds one point
    out = np.empty((5, cap), dtype=np.int64)
    step = np.empty(cap)
    counts = np.zeros(3, dtype=np.int64)
    rows, flat, dup, dup_flat, seg_feat = out
    if lib.map_segments(_ptr(x), _ptr(y), n, _ptr(lens), _ptr(types), _ptr(poly), F, float(spacing_m),
                        float(gap_m), int(points_per_segment), _ptr(rows), _ptr(flat), _ptr(dup), _ptr(dup_flat),
                        _ptr(seg_feat), _ptr(step), _ptr(counts)) != 0:
        raise ValueError(f"map_segments: lens must be >= 0 and add up to the {n} points given (they add up to "
                         f"{int(lens.sum())}, smallest {int(lens.min(initial=0))}), points_per_segment >= 2 "
                         f"({points_per_segment})")
    m, d, M = counts.tolist()
    return rows[:m].copy(), flat[:m].copy(), dup[:d].copy(), dup_flat[:d].copy(), M, seg_feat[:M].copy()


def track_states(u8: np.ndarray, first: np.ndarray, ends: np.ndarray, num_steps: int) -> np.ndarray | None:
    """States [T, S, 10] of the tracks whose S state records run from first[t] to ends[t] of u8.

    None: the bytes hold another layout (the caller leaves the scene to protobuf)."""
    lib = _required()
    first = np.ascontiguousarray(first, dtype=np.int64)  # [T]
    ends = np.ascontiguousarray(ends, dtype=np.int64)  # [T]
    out = np.empty((len(first), num_steps, 10))
    if lib.track_states(_ptr(u8), len(u8), _ptr(first), _ptr(ends), len(first), num_steps, _ptr(out)) != 0:
        return None
    return out


def map_points(u8: np.ndarray, first: np.ndarray, counts: np.ndarray, rec_tag: np.ndarray) -> np.ndarray | None:
    """x, y, z [sum(counts), 3] of the runs of 29-byte point records from first[g] (tag rec_tag[g]); None: a record of another form."""
    lib = _required()
    first = np.ascontiguousarray(first, dtype=np.int64)  # [F]
    counts = np.ascontiguousarray(counts, dtype=np.int64)  # [F]
    rec_tag = np.ascontiguousarray(rec_tag, dtype=np.uint8)  # [F]
    xyz = np.empty((int(counts.sum()), 3))
    if lib.map_points(_ptr(u8), len(u8), _ptr(first), _ptr(counts), _ptr(rec_tag), len(first), _ptr(xyz)) != 0:
        return None
    return xyz
