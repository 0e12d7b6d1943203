"""Memory-mapped scene shards and the per-split manifest (docs/contracts.md section 3).

File layout of one shard (little endian throughout):

    b"FLOWSHD1"                      8-byte magic
    scene 0 arrays, scene 1 arrays ... each array starts on a 64-byte boundary
    index                            int64 [num_scenes, num_fields, 2]: (byte offset, leading length)
    footer                           UTF-8 JSON (see below)
    uint64 footer length | b"FLOWSHD1"

The footer JSON holds `schema_version`, `num_scenes`, `fields` (ordered list of
{name, dtype, trailing_shape}), `index_offset`, `scenario_ids` and `strings` (other str-valued
keys, one list per key). Arrays are written scene by scene while the writer streams, so writing
needs no more memory than one scene; reading scene i is O(1): one index lookup per field and
`np.frombuffer` views on the map (read-only). Every field's shape is `[lead, *trailing_shape]`,
with `lead` free per scene (A, N, M ...) and the trailing shape fixed across the shard.

Fixed-point positions (schema 2). The scene-frame x, y (columns 0, 1 of the last axis) of
`history`, `future`, `box_future` and `map_points` are stored as int32 micrometres, exact to
0.5e-6 m over +-2147.48 m from the SDC (float32 would give only |p| * 2^-24, 6e-6 m at 100 m).
A scene record carries them as the extra keys `<field>_xy_um` (int32 [..., 2], written by
`extract_scene`, which derives the float32 x, y from the same integers with `xy_to_float32`).
The writer then stores two fields per position array: `<field>_xy_um` and `<field>.rest`
(float32, the other columns), and lists the array in the footer's `xy_fixed_point_um`; it
refuses a scene whose float32 x, y disagree with its `_xy_um` integers (edited after extraction).
`ShardReader[i]` reassembles the contract's float32 arrays (`xy_to_float32`: bit-identical to what
`extract_scene` returned); `ShardReader.get(i, exact=True)` returns them as float64 with x, y =
micrometres / 1e6 (what `flows prep dump` writes). A scene without the `_xy_um` keys (one built
by hand) has its float32 arrays stored whole, as in schema 1; the first scene of a shard decides.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from data_prep.atomic_file import atomic_file

SCHEMA_VERSION = 2  # 2: fixed-point scene-frame x, y (module docstring)
MAGIC = b"FLOWSHD1"
ALIGN = 64
_ZEROS = bytes(ALIGN)
MANIFEST_NAME = "manifest.json"
SHARD_SUFFIX = ".shard"
TEMP_SUFFIX = ".tmp"
FIXED_POINT_FIELDS = ("box_future", "future", "history", "map_points")  # x, y = last-axis columns 0, 1
XY_SUFFIX = "_xy_um"  # scene key / shard field of a position array's int32 micrometres
REST_SUFFIX = ".rest"  # shard field of its other columns
UM_PER_M = 1e6
FIXED_POINT_LIMIT_UM = 2**31 - 1  # int32: +-2147.483647 m


class ShardError(ValueError):
    """A shard or manifest that is missing, malformed or does not match its manifest."""


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            digest.update(block)
    return digest.hexdigest()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to a temp name in the same directory, fsync, then rename over `path`."""
    path = Path(path)
    with atomic_file(path, temp_path(path)) as f:
        f.write(data)


def temp_path(path: Path) -> Path:
    """The hidden temp name `path` is written under: unique per process, so two writers never share one."""
    return path.with_name(f".{path.name}.{os.getpid()}{TEMP_SUFFIX}")


def write_manifest(directory: str | os.PathLike, manifest: dict[str, Any]) -> Path:
    """Write `manifest.json` of a split atomically."""
    path = Path(directory) / MANIFEST_NAME
    atomic_write_bytes(path, (json.dumps(manifest, indent=1) + "\n").encode("utf-8"))
    return path


def read_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """Read `manifest.json` of a split (clear error when missing or malformed)."""
    path = Path(directory) / MANIFEST_NAME
    if not path.exists():
        raise ShardError(f"{path}: manifest not found (was `flows prep` run on this directory?)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ShardError(f"{path}: manifest is not valid JSON: {exc}") from exc
    for key in ("schema_version", "split", "num_scenes", "shards"):
        if key not in manifest:
            raise ShardError(f"{path}: manifest lacks the key {key!r}")
    if manifest["schema_version"] != SCHEMA_VERSION:
        raise ShardError(
            f"{path}: schema_version {manifest['schema_version']} but this code reads {SCHEMA_VERSION}"
        )
    if manifest.get("normalization") is not None:
        check_normalization(manifest["normalization"], path)
    return manifest


def check_normalization(norm: Any, path: str | os.PathLike) -> None:
    """ShardError naming the manifest and the entry when `normalization` is malformed, not finite or has std <= 0."""
    if not isinstance(norm, dict):
        raise ShardError(f"{path}: normalization must be a mapping, got {type(norm).__name__}")
    for key in ("mean", "std"):
        if key not in norm:
            raise ShardError(f"{path}: normalization lacks the key {key!r}")
        try:
            arr = np.asarray(norm[key], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ShardError(f"{path}: normalization.{key} is not a numeric [3][80][2] array ({exc})") from exc
        if arr.ndim != 3 or arr.shape[-1] != 2:
            raise ShardError(f"{path}: normalization.{key} has shape {list(arr.shape)}, expected [types][steps][2]")
        bad = ~np.isfinite(arr) if key == "mean" else ~(np.isfinite(arr) & (arr > 0))
        if bad.any():
            where = "][".join(str(int(i)) for i in np.argwhere(bad)[0])
            value = float(arr[tuple(np.argwhere(bad)[0])])
            expected = "a finite value" if key == "mean" else "a finite value > 0"
            raise ShardError(f"{path}: normalization.{key}[{where}] is {value!r}, expected {expected} "
                             "(re-run `flows prep`)")


def quantize_xy(xy: np.ndarray, context: str) -> np.ndarray:
    """float64 metres [..., 2] -> int32 micrometres (round half to even); ShardError naming
    `context` (scenario, field) and the value when one is outside +-2147.48 m or not finite."""
    um = np.rint(np.asarray(xy, dtype=np.float64) * UM_PER_M)
    inside = np.abs(um) <= FIXED_POINT_LIMIT_UM  # False for NaN too
    if not inside.all():
        bad = np.asarray(xy, dtype=np.float64)[~inside][0]
        raise ShardError(
            f"{context}: scene-frame x/y value {float(bad)!r} m is outside the shard's fixed-point range "
            f"+-{FIXED_POINT_LIMIT_UM / UM_PER_M} m from the SDC (or not finite)"
        )
    return um.astype(np.int32)


def xy_to_float32(um: np.ndarray) -> np.ndarray:
    """int32 micrometres -> float32 metres, the one rounding used by extract_scene and ShardReader."""
    return (um * 1e-6).astype(np.float32)


def xy_exact(um: np.ndarray) -> np.ndarray:
    """int32 micrometres -> float64 metres (correctly rounded: within 1e-12 m of the grid value)."""
    return um / UM_PER_M


def _storage_arrays(path: Path, scene: dict[str, Any]) -> dict[str, Any]:
    """The arrays of a scene as stored: each position array with `_xy_um` split into xy + rest."""
    arrays = {k: v for k, v in scene.items() if not isinstance(v, str)}
    sid = scene["scenario_id"]
    for name in FIXED_POINT_FIELDS:
        um_key = name + XY_SUFFIX
        if um_key not in arrays:
            continue
        if name not in arrays:
            raise ShardError(f"{path}: scene {sid!r} has {um_key!r} but no {name!r}")
        arr, um = np.asarray(arrays.pop(name)), np.asarray(arrays[um_key])
        if um.dtype != np.int32 or arr.ndim < 2 or um.shape != arr.shape[:-1] + (2,):
            raise ShardError(
                f"{path}: scene {sid!r} field {um_key!r} is {um.dtype}{list(um.shape)}, expected "
                f"int32{list(arr.shape[:-1]) + [2]} (the x, y of {name!r} {arr.dtype}{list(arr.shape)})"
            )
        xy = xy_to_float32(um)
        # column by column: numpy copies/compares a strided 2-wide slice several times slower
        if not ((xy[..., 0] == arr[..., 0]).all() and (xy[..., 1] == arr[..., 1]).all()):
            raise ShardError(
                f"{path}: scene {sid!r} field {name!r}: x, y disagree with {um_key!r} "
                "(edited after extract_scene? drop the _xy_um keys to store float32 as given)"
            )
        arrays[name + REST_SUFFIX] = arr[..., 2:]
    return arrays


class ShardWriter:
    """Streams scene dicts into one shard; the file appears under its name only on `close()`."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.tmp_path = temp_path(self.path)
        self._file = open(self.tmp_path, "wb")
        self._hash = hashlib.sha256()
        self._pos = 0
        self._fields: list[dict[str, Any]] | None = None
        self._dtypes: list[np.dtype] = []  # of self._fields, and their trailing shapes as tuples
        self._trailing: list[tuple] = []
        self._string_keys: list[str] = []
        self._index: list[np.ndarray] = []
        self._scenario_ids: list[str] = []
        self._strings: dict[str, list[str]] = {}
        self.sha256: str | None = None
        self.bytes: int | None = None
        self._write(MAGIC)

    def _write(self, data: bytes | memoryview) -> None:
        self._file.write(data)
        self._hash.update(data)
        self._pos += len(data)

    def _pad(self) -> None:
        pad = (-self._pos) % ALIGN
        if pad:
            self._write(b"\0" * pad)

    def __len__(self) -> int:
        return len(self._scenario_ids)

    def add(self, scene: dict[str, Any]) -> None:
        """Append one scene record (arrays + `scenario_id` and any other str values)."""
        if "scenario_id" not in scene or not isinstance(scene["scenario_id"], str):
            raise ShardError(f"{self.path}: scene {len(self)} has no str 'scenario_id'")
        arrays = _storage_arrays(self.path, scene)
        strings = sorted(k for k, v in scene.items() if isinstance(v, str) and k != "scenario_id")
        sid = scene["scenario_id"]
        if self._fields is None:
            self._fields = []
            for name in sorted(arrays):
                arr = np.asarray(arrays[name])
                if arr.ndim == 0:
                    raise ShardError(f"{self.path}: scene {sid!r} field {name!r} is 0-d; give it shape [1]")
                self._fields.append(
                    {"name": name, "dtype": arr.dtype.newbyteorder("<").str, "trailing_shape": list(arr.shape[1:])}
                )
            self._string_keys = strings
            self._strings = {k: [] for k in strings}
            self._dtypes = [np.dtype(f["dtype"]) for f in self._fields]
            self._trailing = [tuple(f["trailing_shape"]) for f in self._fields]
        names = [f["name"] for f in self._fields]
        if sorted(arrays) != names or strings != self._string_keys:
            raise ShardError(
                f"{self.path}: scene {sid!r} has keys {sorted(arrays) + strings}, "
                f"the shard's first scene had {names + self._string_keys}"
            )
        row = np.zeros((len(names), 2), dtype=np.int64)
        # the scene's bytes are collected, then written and hashed once (one call per field adds up)
        chunks: list[bytes | memoryview] = []
        pos = self._pos
        for j, spec in enumerate(self._fields):
            arr = np.asarray(arrays[spec["name"]])
            want = self._dtypes[j]
            if (arr.dtype != want and arr.dtype.newbyteorder("<").str != spec["dtype"]) or (
                    arr.shape[1:] != self._trailing[j]):
                raise ShardError(
                    f"{self.path}: scene {sid!r} field {spec['name']!r} is {arr.dtype}{list(arr.shape)}, "
                    f"expected {spec['dtype']}[*, {spec['trailing_shape']}]"
                )
            arr = np.ascontiguousarray(arr, dtype=want)
            pad = (-pos) % ALIGN
            if pad:
                chunks.append(_ZEROS[:pad])
                pos += pad
            row[j] = (pos, arr.shape[0])
            if arr.nbytes:
                chunks.append(memoryview(arr).cast("B"))
                pos += arr.nbytes
        self._write(b"".join(chunks))
        self._index.append(row)
        self._scenario_ids.append(sid)
        for k in strings:
            self._strings[k].append(scene[k])

    def close(self) -> tuple[str, int]:
        """Finish the file (index + footer), rename it into place; returns (sha256, bytes)."""
        if self._file.closed:
            assert self.sha256 is not None and self.bytes is not None
            return self.sha256, self.bytes
        fields = self._fields or []
        self._pad()
        index_offset = self._pos
        index = (
            np.stack(self._index).astype("<i8")
            if self._index
            else np.zeros((0, len(fields), 2), dtype="<i8")
        )
        self._write(np.ascontiguousarray(index).tobytes())
        footer = json.dumps(
            {
                "schema_version": SCHEMA_VERSION,
                "num_scenes": len(self._scenario_ids),
                "fields": fields,
                "xy_fixed_point_um": [
                    n for n in FIXED_POINT_FIELDS if any(f["name"] == n + XY_SUFFIX for f in fields)
                ],
                "index_offset": index_offset,
                "scenario_ids": self._scenario_ids,
                "strings": self._strings,
            }
        ).encode("utf-8")
        self._write(footer)
        self._write(struct.pack("<Q", len(footer)) + MAGIC)
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self.tmp_path, self.path)
        self.sha256 = self._hash.hexdigest()
        self.bytes = self._pos
        return self.sha256, self.bytes

    def abort(self) -> None:
        """Drop the partial temp file (nothing is left under the final name)."""
        if not self._file.closed:
            self._file.close()
        self.tmp_path.unlink(missing_ok=True)

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class ShardReader:
    """Read-only memory map of one shard: `len()`, `[i] -> dict` of views, `scenario_ids`.

    Picklable (for DataLoader workers): the map is dropped on pickling and reopened lazily.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._mm: mmap.mmap | None = None
        self._open()

    def _open(self) -> None:
        try:
            with open(self.path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size < len(MAGIC) * 2 + 8:
                    raise ShardError(f"{self.path}: {size} bytes is too small to be a shard")
                self._mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except FileNotFoundError as exc:
            raise ShardError(f"{self.path}: shard not found") from exc
        mm = self._mm
        if mm[: len(MAGIC)] != MAGIC or mm[size - len(MAGIC) :] != MAGIC:
            raise ShardError(f"{self.path}: not a FlowS shard (bad magic; truncated or partial write?)")
        (footer_len,) = struct.unpack("<Q", mm[size - len(MAGIC) - 8 : size - len(MAGIC)])
        start = size - len(MAGIC) - 8 - footer_len
        if start < len(MAGIC):
            raise ShardError(f"{self.path}: footer length {footer_len} exceeds the file size {size}")
        try:
            footer = json.loads(bytes(mm[start : start + footer_len]).decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ShardError(f"{self.path}: footer is not valid JSON: {exc}") from exc
        if footer.get("schema_version") != SCHEMA_VERSION:
            raise ShardError(
                f"{self.path}: schema_version {footer.get('schema_version')} but this code reads {SCHEMA_VERSION}"
            )
        self.footer = footer
        self.fields: list[dict[str, Any]] = footer["fields"]
        self._dtypes = [np.dtype(f["dtype"]) for f in self.fields]
        self._trailing = [tuple(f["trailing_shape"]) for f in self.fields]
        self._row_elems = [int(np.prod(t, dtype=np.int64)) for t in self._trailing]
        self.scenario_ids: list[str] = footer["scenario_ids"]
        self._strings: dict[str, list[str]] = footer["strings"]
        names = [f["name"] for f in self.fields]
        self._fixed: list[tuple[str, int, int]] = []  # (array name, field of its um, field of its rest)
        for name in footer.get("xy_fixed_point_um", []):
            if name + XY_SUFFIX not in names or name + REST_SUFFIX not in names:
                raise ShardError(f"{self.path}: footer lists {name!r} as fixed-point but lacks its fields")
            self._fixed.append((name, names.index(name + XY_SUFFIX), names.index(name + REST_SUFFIX)))
        self._plain = [j for j in range(len(names)) if all(j not in (a, b) for _, a, b in self._fixed)]
        n = footer["num_scenes"]
        self._index = np.frombuffer(
            mm, dtype="<i8", count=n * len(self.fields) * 2, offset=footer["index_offset"]
        ).reshape(n, len(self.fields), 2)

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def _field(self, rows: np.ndarray, j: int) -> np.ndarray:
        offset, lead = int(rows[j, 0]), int(rows[j, 1])
        arr = np.frombuffer(self._mm, dtype=self._dtypes[j], count=lead * self._row_elems[j], offset=offset)
        return arr.reshape((lead, *self._trailing[j]))

    def get(self, i: int, exact: bool = False) -> dict[str, Any]:
        """Scene i (contracts section 2). Plain arrays are read-only views into the map; the
        position arrays are rebuilt from their fixed-point x, y: float32, or with `exact` float64
        (x, y = micrometres / 1e6, other columns widened from float32)."""
        n = len(self.scenario_ids)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: scene index {i} out of range (shard has {n})")
        i %= n
        if self._mm is None:
            self._open()
        out: dict[str, Any] = {"scenario_id": self.scenario_ids[i]}
        rows = self._index[i]
        for j in self._plain:
            out[self.fields[j]["name"]] = self._field(rows, j)
        for name, j_um, j_rest in self._fixed:
            um, rest = self._field(rows, j_um), self._field(rows, j_rest)
            arr = np.empty(rest.shape[:-1] + (2 + rest.shape[-1],), dtype=np.float64 if exact else np.float32)
            xy = xy_exact(um) if exact else xy_to_float32(um)
            arr[..., 0] = xy[..., 0]  # column by column: a strided 2-wide slice copies several times slower
            arr[..., 1] = xy[..., 1]
            arr[..., 2:] = rest
            arr.flags.writeable = False  # read-only like the views, whichever array a caller gets
            out[name] = arr
        if exact:
            for name in FIXED_POINT_FIELDS:
                if name in out and out[name].dtype != np.float64:  # stored whole as float32
                    out[name] = out[name].astype(np.float64)
        for key, values in self._strings.items():
            out[key] = values[i]
        return out

    def __getitem__(self, i: int) -> dict[str, Any]:
        """Scene i as the contract's dict (float32 position arrays; see `get`)."""
        return self.get(i)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        """Release the map (views handed out before keep it alive until they are freed)."""
        self._index = None  # type: ignore[assignment]
        self._mm = None

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.path = state["path"]
        self._mm = None
        self._open()


class SplitReader:
    """All shards of one prepared split: `len()`, `[i]`, `index_of(scenario_id)`, `manifest`."""

    def __init__(self, directory: str | os.PathLike, verify: bool = True) -> None:
        self.directory = Path(directory)
        self.manifest = read_manifest(self.directory)
        self.shards: list[ShardReader] = []
        for entry in self.manifest["shards"]:
            path = self.directory / entry["name"]
            if not path.exists():
                raise ShardError(f"{path}: shard listed in {self.directory / MANIFEST_NAME} is missing")
            if verify:
                actual = sha256_file(path)
                if actual != entry["sha256"]:
                    raise ShardError(
                        f"{path}: sha256 mismatch: manifest expects {entry['sha256']}, file has {actual} "
                        "(corrupted or rewritten; re-run `flows prep`)"
                    )
            reader = ShardReader(path)
            if len(reader) != entry["num_scenes"]:
                raise ShardError(
                    f"{path}: holds {len(reader)} scenes, manifest says {entry['num_scenes']}"
                )
            self.shards.append(reader)
        self._starts = np.cumsum([0] + [len(s) for s in self.shards])
        if int(self._starts[-1]) != self.manifest["num_scenes"]:
            raise ShardError(
                f"{self.directory / MANIFEST_NAME}: num_scenes {self.manifest['num_scenes']} "
                f"but the shards hold {int(self._starts[-1])}"
            )
        self._by_id: dict[str, int] | None = None

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """(shard number, index inside the shard) of global scene i."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.directory}: scene index {i} out of range (split has {n})")
        i %= n
        s = int(np.searchsorted(self._starts, i, side="right")) - 1
        return s, i - int(self._starts[s])

    def __getitem__(self, i: int) -> dict[str, Any]:
        s, j = self.locate(i)
        return self.shards[s][j]

    def get(self, i: int, exact: bool = False) -> dict[str, Any]:
        """Global scene i; `exact` gives float64 position arrays (see `ShardReader.get`)."""
        s, j = self.locate(i)
        return self.shards[s].get(j, exact=exact)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for shard in self.shards:
            yield from shard

    @property
    def scenario_ids(self) -> list[str]:
        """Scenario ids in global index order."""
        return [sid for shard in self.shards for sid in shard.scenario_ids]

    def index_of(self, scenario_id: str) -> int:
        """Global index of a scenario id (KeyError naming the split when absent)."""
        if self._by_id is None:
            self._by_id = {sid: k for k, sid in enumerate(self.scenario_ids)}
        try:
            return self._by_id[scenario_id]
        except KeyError:
            raise KeyError(f"scenario_id {scenario_id!r} is not in {self.directory}") from None


def open_split(directory: str | os.PathLike, verify: bool = True) -> SplitReader:
    """Open a prepared split directory (manifest + shards), checking sha256s when `verify`."""
    return SplitReader(directory, verify=verify)
