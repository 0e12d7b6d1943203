"""The prep job: TFRecord files of Scenario protos -> memory-mapped shards + manifest.json of one split.

Work assignment (deterministic): the inputs matching the glob are sorted by path; input file i
belongs to job `i % num_shards` (`--shard-index`), and becomes the shards
`shard-{i:05d}-{c:03d}.shard` (c counts chunks of `scenes_per_shard` scenes; by default a file is one
shard). Within a job, `workers` processes take one input file each.

Progress and re-runs: after an input file's shards are renamed into place, the job writes
`.prep/file-{i:05d}.json` (atomically): the file's shards (name, scenes, sha256, bytes), skipped
records, target count and normalisation sums. When the job has done all its files it writes
`.prep/job-{j:03d}-of-{n:03d}.json` (its split, assigned files, `complete: true`). A re-run skips an
input file whose entry exists, was made with the same settings (split, `scenes_per_shard`,
`max_map_segments`, shard schema) from an input of the same size, mtime and sha256, and whose shards
still match their sha256; it redoes any other (a crash leaves only temp files and unlisted shards,
which are deleted first; only names prep itself writes are ever deleted). A job holds a lock on
`.prep/job-{j:03d}-of-{n:03d}.lock` while it runs: a second run of the same job is refused.
An output directory holding files prep did not write is refused unless `overwrite=True`
(`--overwrite`; those files are left untouched).

Merging: when a job finishes it looks for the completion records of all `num_shards` jobs; if all
are there it merges the per-file entries (in input order) into `manifest.json`, written
atomically (merging twice gives the same file, so two jobs finishing together is harmless). If
another job is still running, that job merges when it ends; `flows prep merge --output DIR
--num-shards n` (`merge_manifests`) does it by hand. Every job record carries a `run_key` (digest
of the sorted input paths and the settings): records of another run (other inputs or settings)
are never merged, nor a file entry whose input changed since (size or mtime). A merge that finds
a real problem (the same scenario twice, a missing entry) is an error, not "pending".

Bad records: a corrupt record (bad CRC, truncation, payload that is not a Scenario, a scenario
the scene extraction rejects) is reported with file / record / byte offset. With
`on_error="fail"` the job stops (the shard being written is dropped); with `"skip"` it is logged
in the manifest's `skipped` and counted in `num_skipped_records`. After a bad data CRC the file
framing is intact and reading goes on with the next record; after a truncation or a bad length
the next record is searched for (a position whose length CRC and data CRC both hold): reading goes
on from there and the skipped entry says how many bytes were passed over; when none is found the
entry says the rest of the file is unreadable. A gzip or text file given as input is named as such.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import glob
import hashlib
import json
import mmap
import multiprocessing
import os
import re
import struct
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from data_prep import shards as shards_mod
from data_prep.normalization import NormalizationAccumulator
from data_prep.scenario_features import SceneError, extract_scene, extract_wire_scene
from data_prep.scenarios import SPLITS, check_scenario, parse_scenario
from data_prep.tfrecord import Record, TFRecordError, describe_bad_start, masked_crc32c
from data_prep.wire_scenario import WireScenario, decode_scenarios

STATE_DIR = ".prep"
JOB_PATTERN = "job-{job:03d}-of-{num:03d}.json"
FILE_PATTERN = "file-{index:05d}.json"
LOCK_PATTERN = "job-{job:03d}-of-{num:03d}.lock"
# Records decoded together (`decode_scenarios`): its numpy steps cost about as much for one scene as
# for a few; past ~8 real scenes (~8 MB of bytes) the arrays outgrow the caches (bench/prep.py).
DECODE_BATCH = 8
# Every name prep writes in a split directory (shards, their temp names, old and new, the manifest's
# temp name): nothing else there is ever deleted, and a directory holding anything else is refused.
OWN_NAMES = re.compile(
    r"^(manifest\.json|\.manifest\.json\.\d+\.tmp|" + re.escape(STATE_DIR) + r"|"
    r"shard-\d{5}-\d{3}\.shard(\.tmp)?|\.shard-\d{5}-\d{3}\.shard\.\d+\.tmp)$"
)


class PrepError(RuntimeError):
    """The prep job cannot go on (bad arguments, a corrupt record under on_error=fail, ...)."""


class MergePending(PrepError):
    """The split cannot be merged yet: a job has not finished (or must be re-run on these inputs)."""


def list_inputs(inputs: str | os.PathLike | list) -> list[str]:
    """Sorted absolute paths of the input files (a glob, a path, or a list of either)."""
    patterns = [inputs] if isinstance(inputs, str | os.PathLike) else list(inputs)
    files: set[str] = set()
    for pattern in patterns:
        matched = glob.glob(os.fspath(pattern))
        files.update(os.path.abspath(m) for m in matched if os.path.isfile(m))
    if not files:
        raise PrepError(f"no input files match {[os.fspath(p) for p in patterns]}")
    return sorted(files)


def _find_next_record(mm: mmap.mmap, start: int, size: int) -> int | None:
    """First offset >= start where a whole record (length CRC and data CRC both valid) begins."""
    for pos in range(start, size - 15):
        header = mm[pos:pos + 12]
        if masked_crc32c(header[:8]) != struct.unpack("<I", header[8:])[0]:
            continue
        (length,) = struct.unpack("<Q", header[:8])
        if length > size - pos - 16:
            continue
        (data_crc,) = struct.unpack("<I", mm[pos + 12 + length:pos + 16 + length])
        if masked_crc32c(mm[pos + 12:pos + 12 + length]) == data_crc:
            return pos
    return None


def iter_records_tolerant(path: str | os.PathLike) -> Iterator[Record | TFRecordError]:
    """Like `iter_records`, but yields a TFRecordError for a bad record and goes on with the next one.

    After a bad data CRC the framing is intact; after a bad length CRC the next record is searched
    for byte by byte (`_find_next_record`), so one damaged length field loses one record, not the
    rest of the file. The error says how many bytes were passed over.
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        yield TFRecordError(path, 0, 0, f"cannot open: {exc.strerror or exc}")
        return
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            yield TFRecordError(path, 0, 0, "empty file (0 bytes): no records")
            return
        index = offset = 0
        while True:
            f.seek(offset)
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                part = "length field" if len(header) < 8 else "length CRC"
                yield TFRecordError(path, index, offset, f"truncated in the {part} (file size {size})")
                return
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if masked_crc32c(header[:8]) != length_crc:
                if offset == 0:
                    what = describe_bad_start(_head(path))
                    if what is not None:
                        yield TFRecordError(path, index, offset, what)
                        return
                with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                    found = _find_next_record(mm, offset + 1, size)
                message = f"bad length CRC: stored 0x{length_crc:08x}"
                if found is None:
                    yield TFRecordError(
                        path, index, offset,
                        f"{message}; no valid record after it: the remaining {size - offset} bytes of the "
                        "file are unreadable (records in them are lost)",
                    )
                    return
                yield TFRecordError(
                    path, index, offset,
                    f"{message}; next valid record found at byte offset {found} ({found - offset} bytes "
                    "passed over, counted as this one record)",
                )
                index += 1
                offset = found
                continue
            if length > size - offset - 12:
                yield TFRecordError(
                    path, index, offset,
                    f"truncated in the data: record length {length} but only {size - offset - 12} bytes remain",
                )
                return
            data = f.read(length)
            footer = f.read(4)
            if len(footer) < 4:
                yield TFRecordError(path, index, offset, f"truncated in the data CRC ({len(footer)} of 4 bytes)")
                return
            (data_crc,) = struct.unpack("<I", footer)
            computed = masked_crc32c(data)
            if computed != data_crc:
                yield TFRecordError(
                    path, index, offset, f"bad data CRC: stored 0x{data_crc:08x}, computed 0x{computed:08x}"
                )
            else:
                yield Record(index=index, offset=offset, data=data)
            index += 1
            offset += 16 + length


def _head(path: Path, n: int = 64) -> bytes:
    with open(path, "rb") as f:
        return f.read(n)


def shard_name(file_index: int, chunk: int) -> str:
    """File name of chunk `chunk` of input file `file_index`."""
    return f"shard-{file_index:05d}-{chunk:03d}{shards_mod.SHARD_SUFFIX}"


def _skip_entry(err: TFRecordError) -> dict[str, Any]:
    return {"file": err.path, "record": err.record_index, "offset": err.offset, "error": err.message}


def _batches(items: Iterator[Record | TFRecordError], size: int) -> Iterator[list[tuple[Record | TFRecordError, Any]]]:
    """The read records in lists of up to `size`, each with its `decode_scenarios` result (None for a read error)."""
    batch: list[Record | TFRecordError] = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield _decoded(batch)
            batch = []
    if batch:
        yield _decoded(batch)


def _decoded(batch: list[Record | TFRecordError]) -> list[tuple[Record | TFRecordError, Any]]:
    t = time.perf_counter()
    records = [item for item in batch if not isinstance(item, TFRecordError)]
    decoded = iter(decode_scenarios([r.data for r in records]))
    share = (time.perf_counter() - t) / max(len(records), 1)  # the joined decode, split evenly
    return [(item, None if isinstance(item, TFRecordError) else (next(decoded), share)) for item in batch]


def _read_scene(path: str, item: Record | TFRecordError, split: str, max_map_segments: int,
                timing: dict[str, float], decoded: tuple[WireScenario | None, float] | None) -> dict[str, Any]:
    """Scene record of one read record, timed into `timing`; TFRecordError for a bad record or rejected scenario.

    `decoded`: the record's `decode_scenarios` result and its share of that call's seconds (None for a read error)."""
    if isinstance(item, TFRecordError):
        raise item
    # tracks and map straight from the bytes where they allow; else the whole message (same record)
    wire, share = decoded
    t0 = time.perf_counter() - share  # this record's part of the batch's decode
    if wire is None:
        scenario = parse_scenario(path, item, split)
    else:
        check_scenario(path, item, wire.light, split, num_tracks=len(wire.track_ids))
    t1 = time.perf_counter()
    try:
        if wire is None:
            scene = extract_scene(scenario, split, max_map_segments=max_map_segments, raw=item.data)
        else:
            scene = extract_wire_scene(wire, split, max_map_segments=max_map_segments)
    except (SceneError, ValueError, IndexError) as exc:
        # a malformed scenario (inconsistent arrays, out-of-range indices) is a bad record
        raise TFRecordError(path, item.index, item.offset, f"{type(exc).__name__}: {exc}") from exc
    t2 = time.perf_counter()
    timing["parse"] += t1 - t0
    timing["extract"] += t2 - t1
    return scene


def _input_identity(path: str) -> dict[str, Any]:
    """The input's size and mtime (`input_stat`); empty when it cannot be read."""
    try:
        return input_stat(path)
    except OSError:
        return {}


def process_file(
    path: str, file_index: int, output: str, split: str, on_error: str,
    scenes_per_shard: int | None, max_map_segments: int = 1024, on_scene: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Prep one input file into its shards; returns its entry for the partial manifest.

    `on_scene` (the progress hook) is called once per scene written."""
    out = Path(output)
    entry: dict[str, Any] = {"file": path, "file_index": file_index, "shards": [], "skipped": [],
                             "num_targets": 0, "timing_s": {"parse": 0.0, "extract": 0.0, "write": 0.0}}
    norm = NormalizationAccumulator()
    timing = entry["timing_s"]
    identity = _input_identity(path)  # before reading: a change while it runs shows at resume
    writer: shards_mod.ShardWriter | None = None
    chunk = 0

    def finish() -> None:
        """Close the shard being written and list it in the entry."""
        nonlocal writer, chunk
        if writer is None:
            return
        t = time.perf_counter()
        n = len(writer)
        sha, nbytes = writer.close()
        timing["write"] += time.perf_counter() - t
        entry["shards"].append({"name": writer.path.name, "num_scenes": n, "sha256": sha, "bytes": nbytes})
        writer = None
        chunk += 1

    try:
        for batch in _batches(iter_records_tolerant(path), DECODE_BATCH):
            for item, decoded in batch:
                try:
                    scene = _read_scene(path, item, split, max_map_segments, timing, decoded)
                except TFRecordError as err:
                    if on_error == "fail":
                        raise
                    entry["skipped"].append(_skip_entry(err))
                    continue
                t = time.perf_counter()
                if writer is None:
                    writer = shards_mod.ShardWriter(out / shard_name(file_index, chunk))
                writer.add(scene)
                timing["write"] += time.perf_counter() - t
                norm.add_scene(scene)
                if on_scene is not None:
                    on_scene()
                entry["num_targets"] += int(len(scene["target_index"]))
                if scenes_per_shard and len(writer) >= scenes_per_shard:
                    finish()
        finish()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    entry["normalization_state"] = norm.state()
    if identity:
        entry["input"] = {**identity, "sha256": shards_mod.sha256_file(path)}
    entry["num_scenes"] = sum(s["num_scenes"] for s in entry["shards"])
    return entry


class _CountScenes:
    """Per-scene hook of a pool worker: adds one to the scene counter it shares with the parent."""

    def __init__(self, counter: Any) -> None:
        """Hook adding to `counter` (a multiprocessing Value, handed over when the worker starts)."""
        self.counter = counter

    def __call__(self) -> None:
        """Count one scene."""
        with self.counter.get_lock():
            self.counter.value += 1


# A pool worker's per-scene hook, given to it by _init_worker (a pool's tasks cannot carry the shared
# counter, only its initialiser can); None in the parent process, which passes its hook to process_file.
_worker_on_scene: Callable[[], None] | None = None


def _init_worker(on_scene: Callable[[], None] | None) -> None:
    """Pool worker initialiser: keep the progress hook the parent passed for this worker's files."""
    global _worker_on_scene
    _worker_on_scene = on_scene


def _process_star(args: tuple) -> dict[str, Any]:
    """process_file of one argument tuple in a pool worker, with the hook given to _init_worker."""
    return process_file(*args, on_scene=_worker_on_scene)


def _job_path(output: Path, job: int, num: int) -> Path:
    return output / STATE_DIR / JOB_PATTERN.format(job=job, num=num)


def _file_path(output: Path, index: int) -> Path:
    return output / STATE_DIR / FILE_PATTERN.format(index=index)


def _load_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PrepError(f"{path}: not valid JSON ({exc}); delete it to redo that job") from exc


def _write_json(path: Path, obj: dict[str, Any]) -> None:
    shards_mod.atomic_write_bytes(path, (json.dumps(obj) + "\n").encode("utf-8"))


def _entry_is_done(output: Path, entry: dict[str, Any]) -> bool:
    for s in entry["shards"]:
        p = output / s["name"]
        if not p.exists() or p.stat().st_size != s["bytes"] or shards_mod.sha256_file(p) != s["sha256"]:
            return False
    return True


def _settings(split: str, scenes_per_shard: int | None, max_map_segments: int) -> dict[str, Any]:
    """Everything besides the input bytes that decides what a file's shards hold."""
    return {"split": split, "scenes_per_shard": scenes_per_shard, "max_map_segments": max_map_segments,
            "schema_version": shards_mod.SCHEMA_VERSION}


def input_stat(path: str | os.PathLike) -> dict[str, int]:
    """Size and mtime (ns) of an input file: the cheap test that it changed."""
    st = os.stat(path)
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def run_key(files: list[str], settings: dict[str, Any], num_shards: int) -> str:
    """Digest of one prep run's identity (sorted inputs, settings, job count): job records of another run differ."""
    blob = json.dumps({"files": files, "settings": settings, "num_shards": num_shards}, sort_keys=True)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


def _entry_matches(entry: dict[str, Any] | None, path: str, settings: dict[str, Any]) -> bool:
    """The entry was made from this very input (path, size, mtime, sha256) with these settings."""
    if entry is None or entry.get("file") != path or entry.get("settings") != settings:
        return False
    recorded = entry.get("input") or {}
    try:
        current = input_stat(path)
    except OSError:
        return False
    if {k: recorded.get(k) for k in current} != current:
        return False
    return recorded.get("sha256") == shards_mod.sha256_file(path)


def _stale_input(entry: dict[str, Any]) -> str | None:
    """Why an entry's input no longer matches (at merge: size and mtime only), or None."""
    path = entry.get("file")
    recorded = entry.get("input")
    if recorded is None:
        return f"{path}: its entry was written by an older flows prep (no input identity)"
    try:
        current = input_stat(path)
    except OSError:
        return None  # merged where the inputs are not: the shards' own checksums still hold
    if {k: recorded.get(k) for k in current} != current:
        return f"{path}: changed since it was prepared (size/mtime {recorded.get('size')}/{recorded.get('mtime_ns')} " \
               f"then, {current['size']}/{current['mtime_ns']} now)"
    return None


def merge_manifests(output: str | os.PathLike, num_shards: int, created_by: dict | None = None,
                    expected_run_key: str | None = None) -> Path:
    """Merge the `num_shards` complete partial manifests of a split into `manifest.json`.

    MergePending when a job has not finished, or finished as part of another run (other inputs or
    settings than `expected_run_key`, or than the other jobs); PrepError for a real problem.
    """
    output = Path(output)
    parts = []
    for job in range(num_shards):
        path = _job_path(output, job, num_shards)
        part = _load_json(path)
        if part is None or not part.get("complete"):
            raise MergePending(
                f"{path}: missing; job --shard-index {job} --num-shards {num_shards} has not finished"
            )
        parts.append(part)
    keys = [p.get("run_key") for p in parts]
    reference = expected_run_key or keys[0]
    for job, key in enumerate(keys):
        if key != reference or key is None:
            raise MergePending(
                f"{_job_path(output, job, num_shards)}: job {job} finished on other inputs or settings than "
                f"{'this job' if expected_run_key else 'job 0'} (another prep run); re-run --shard-index {job} "
                f"--num-shards {num_shards} on the same inputs"
            )
    splits = {p["split"] for p in parts}
    if len(splits) != 1:
        raise PrepError(f"{output}: the jobs disagree on the split: {sorted(splits)}")
    entries = []
    for part in parts:
        for index, file in zip(part["file_indices"], part.get("files", [None] * len(part["file_indices"])),
                               strict=True):
            path = _file_path(output, index)
            entry = _load_json(path)
            if entry is None:
                raise PrepError(f"{path}: missing although job {part['job']} says it is complete; re-run it")
            if file is not None and entry.get("file") != file:
                raise MergePending(f"{path}: describes {entry.get('file')}, job {part['job']} says {file}; re-run it")
            stale = _stale_input(entry)
            if stale is not None:
                raise MergePending(f"{stale}; re-run job {part['job']} (--shard-index {part['job']})")
            entries.append(entry)
    entries.sort(key=lambda e: e["file_index"])
    norm = NormalizationAccumulator()
    shard_list, skipped = [], []
    num_targets = 0
    for e in entries:
        shard_list.extend(e["shards"])
        skipped.extend(e["skipped"])
        num_targets += e["num_targets"]
        norm.merge(NormalizationAccumulator.from_state(e["normalization_state"]))
    seen: dict[str, str] = {}
    for s in shard_list:
        for sid in shards_mod.ShardReader(output / s["name"]).scenario_ids:
            if sid in seen:
                raise PrepError(f"{output}: scenario_id {sid!r} appears in {seen[sid]} and in {s['name']}")
            seen[sid] = s["name"]
    manifest = {
        "schema_version": shards_mod.SCHEMA_VERSION,
        "split": splits.pop(),
        "num_scenes": sum(s["num_scenes"] for s in shard_list),
        "num_targets": num_targets,
        "num_skipped_records": len(skipped),
        "skipped": skipped,
        "shards": [{k: s[k] for k in ("name", "num_scenes", "sha256", "bytes")} for s in shard_list],
        "normalization": norm.result(),
        "created_by": created_by or parts[0].get("created_by", {"tool": "flows prep"}),
    }
    return shards_mod.write_manifest(output, manifest)


def foreign_files(output: Path) -> list[str]:
    """Names in a split directory that prep did not write (sorted)."""
    if not output.is_dir():
        return []
    return sorted(p.name for p in output.iterdir() if not OWN_NAMES.match(p.name))


@contextlib.contextmanager
def job_lock(output: Path, job: int, num: int) -> Iterator[None]:
    """Hold `.prep/job-j-of-n.lock` (flock) for the job's run: a second run of the same job is refused."""
    path = output / STATE_DIR / LOCK_PATTERN.format(job=job, num=num)
    handle = open(path, "a+")
    try:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PrepError(
                f"{output}: another `flows prep` is running job --shard-index {job} --num-shards {num} into this "
                f"directory ({path} is locked); wait for it to end"
            ) from None
        yield
    finally:
        handle.close()


def _own_leftovers(output: Path, index: int) -> list[Path]:
    """Shards and temp files of input file `index` (exact names prep writes, nothing else)."""
    pattern = re.compile(rf"^\.?shard-{index:05d}-\d{{3}}\.shard(\.tmp|\.\d+\.tmp)?$")
    return [p for p in output.iterdir() if pattern.match(p.name)]


def _poll(results, bar, counter) -> Iterator[dict[str, Any]]:
    """Yield pool results while refreshing the bar from the workers' scene counter."""
    while True:
        try:
            yield results.next(timeout=0.5)
        except StopIteration:
            return
        except multiprocessing.TimeoutError:
            if bar is not None:
                bar.update(counter.value - bar.n)


def _check_args(split: str, on_error: str, shard_index: int, num_shards: int, scenes_per_shard: int | None) -> None:
    """PrepError for a bad split, on_error, job index or chunk size."""
    if split not in SPLITS:
        raise PrepError(f"--split must be one of {SPLITS}, got {split!r}")
    if on_error not in ("skip", "fail"):
        raise PrepError(f"--on-error must be skip or fail, got {on_error!r}")
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise PrepError(f"--shard-index {shard_index} must be in [0, --num-shards {num_shards})")
    if scenes_per_shard is not None and scenes_per_shard < 1:
        raise PrepError(f"scenes_per_shard must be >= 1, got {scenes_per_shard}")


def _open_output(output: Path, overwrite: bool) -> None:
    """Create the output directory; PrepError when it is a file or holds files prep did not write (unless overwrite)."""
    if output.exists() and not output.is_dir():
        raise PrepError(f"--output {output}: is a file, expected a directory")
    foreign = foreign_files(output)
    if foreign and not overwrite:
        listed = ", ".join(foreign[:8]) + (f" and {len(foreign) - 8} more" if len(foreign) > 8 else "")
        raise PrepError(
            f"--output {output}: holds files prep did not write ({listed}); choose an empty directory, or pass "
            "--overwrite to prep into it anyway (those files are left untouched)"
        )
    output.mkdir(parents=True, exist_ok=True)


def _created_by(inputs: str | os.PathLike | list, files: list[str], num_shards: int, scenes_per_shard: int | None,
                max_map_segments: int) -> dict[str, Any]:
    """The `created_by` record of a job: tool, inputs as given, settings, Python version."""
    return {
        "tool": "flows prep",
        "inputs": [os.fspath(p) for p in ([inputs] if isinstance(inputs, str | os.PathLike) else inputs)],
        "num_input_files": len(files),
        "num_shards": num_shards,
        "scenes_per_shard": scenes_per_shard,
        "max_map_segments": max_map_segments,
        "python": sys.version.split()[0],
    }


@dataclasses.dataclass(frozen=True)
class _Job:
    """One prep job's inputs and settings (what run_prep checked and derived)."""

    output: Path
    files: list[str]
    mine: list[tuple[int, str]]
    split: str
    workers: int
    shard_index: int
    num_shards: int
    on_error: str
    scenes_per_shard: int | None
    max_map_segments: int
    progress: bool
    created_by: dict[str, Any]
    settings: dict[str, Any]
    key: str


def run_prep(
    inputs: str | os.PathLike | list,
    output: str | os.PathLike,
    split: str,
    workers: int = 1,
    shard_index: int = 0,
    num_shards: int = 1,
    on_error: str = "fail",
    scenes_per_shard: int | None = None,
    max_map_segments: int = 1024,
    progress: bool = True,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run (or resume) one prep job; returns a summary (and `manifest` when it was merged).

    `overwrite` lets it write into a directory that holds files prep did not write (left untouched).
    """
    _check_args(split, on_error, shard_index, num_shards, scenes_per_shard)
    files = list_inputs(inputs)
    output = Path(output)
    _open_output(output, overwrite)
    settings = _settings(split, scenes_per_shard, max_map_segments)
    job = _Job(
        output=output, files=files, mine=[(i, f) for i, f in enumerate(files) if i % num_shards == shard_index],
        split=split, workers=workers, shard_index=shard_index, num_shards=num_shards, on_error=on_error,
        scenes_per_shard=scenes_per_shard, max_map_segments=max_map_segments, progress=progress,
        created_by=_created_by(inputs, files, num_shards, scenes_per_shard, max_map_segments),
        settings=settings, key=run_key(files, settings, num_shards),
    )
    (output / STATE_DIR).mkdir(exist_ok=True)
    with job_lock(output, shard_index, num_shards):
        return _run_locked(job)


def _files_to_do(job: _Job) -> tuple[int, list[tuple[int, str]]]:
    """Count the job's files already done; forget the others' entries and delete their leftovers; (done, to do)."""
    done = 0
    todo = []
    for i, f in job.mine:
        entry = _load_json(_file_path(job.output, i))
        if _entry_matches(entry, f, job.settings) and _entry_is_done(job.output, entry):
            done += 1
        else:
            _file_path(job.output, i).unlink(missing_ok=True)
            todo.append((i, f))
    if todo:
        # the split is about to change: a manifest of its former state must not outlive it
        (job.output / shards_mod.MANIFEST_NAME).unlink(missing_ok=True)
    # leftovers of an interrupted run of these files (temp files, shards never listed)
    for i, _ in todo:
        for stale in _own_leftovers(job.output, i):
            stale.unlink()
    return done, todo


def _open_bar(job: _Job, todo: list[tuple[int, str]]) -> Any:
    """The job's tqdm progress bar on stderr (None without progress); its total is the records of the files to do."""
    if not job.progress:
        return None
    from tqdm import tqdm

    from data_prep.tfrecord import count_records

    # one hop over the length fields per record: the total (and so the ETA) costs no parse
    total = sum(count_records(f) for _, f in todo)
    return tqdm(total=total, unit="scene", desc=f"prep {job.split} job {job.shard_index}/{job.num_shards}",
                dynamic_ncols=True, file=sys.stderr)


@contextlib.contextmanager
def _file_results(args: list[tuple], workers: int, bar: Any) -> Iterator[tuple[Iterator[dict[str, Any]], Any]]:
    """process_file entries over `args` (inline, or a spawn pool terminated on exit) and the pool's scene counter."""
    if workers <= 1 or len(args) <= 1:
        on_scene = (lambda: bar.update(1)) if bar is not None else None
        yield (process_file(*a, on_scene=on_scene) for a in args), None
        return
    ctx = multiprocessing.get_context("spawn")
    counter = ctx.Value("q", 0)
    pool = ctx.Pool(min(workers, len(args)), initializer=_init_worker, initargs=(_CountScenes(counter),))
    try:
        yield _poll(pool.imap_unordered(_process_star, args), bar, counter), counter
    finally:
        pool.terminate()
        pool.join()


def _show_progress(bar: Any, counter: Any, files: str, skipped: int) -> None:
    """Bring the bar up to the workers' scene count (pool) and show files done and records skipped."""
    if bar is None:
        return
    if counter is not None:
        bar.update(counter.value - bar.n)
    bar.set_postfix(files=files, skipped=skipped)


def _report_skipped(entry: dict[str, Any]) -> None:
    """Print a file entry's skipped records to stderr."""
    for sk in entry["skipped"]:
        print(f"skipped: {sk['file']}: record {sk['record']} at byte offset {sk['offset']}: "
              f"{sk['error']}", file=sys.stderr)


def _prep_files(job: _Job, todo: list[tuple[int, str]], done: int, bar: Any) -> int:
    """Prep the files to do, writing each file's entry as it finishes; the number of new scenes."""
    args = [(f, i, os.fspath(job.output), job.split, job.on_error, job.scenes_per_shard, job.max_map_segments)
            for i, f in todo]
    new_scenes = skipped = finished = 0
    try:
        with _file_results(args, job.workers, bar) as (results, counter):
            for entry in results:
                entry.update(split=job.split, scenes_per_shard=job.scenes_per_shard, settings=job.settings)
                _write_json(_file_path(job.output, entry["file_index"]), entry)
                new_scenes += entry["num_scenes"]
                skipped += len(entry["skipped"])
                finished += 1
                _show_progress(bar, counter, f"{done + finished}/{len(job.mine)}", skipped)
                _report_skipped(entry)
    except TFRecordError as err:
        raise PrepError(f"corrupt record (use --on-error skip to go on): {err}") from err
    return new_scenes


def _finish_job(job: _Job, done: int, new_scenes: int, elapsed: float) -> dict[str, Any]:
    """Write the job's completion record, merge the manifest when every job is done; the run's summary."""
    _write_json(_job_path(job.output, job.shard_index, job.num_shards),
                {"split": job.split, "job": job.shard_index, "num_shards": job.num_shards, "complete": True,
                 "file_indices": [i for i, _ in job.mine], "files": [f for _, f in job.mine],
                 "run_key": job.key, "created_by": job.created_by})
    summary: dict[str, Any] = {
        "output": os.fspath(job.output), "split": job.split, "job": job.shard_index, "num_shards": job.num_shards,
        "files": len(job.mine), "files_skipped_as_done": done, "new_scenes": new_scenes,
        "seconds": elapsed, "scenes_per_s": new_scenes / elapsed if elapsed > 0 else 0.0,
    }
    try:
        merge_manifests(job.output, job.num_shards, job.created_by, expected_run_key=job.key)
        summary["manifest"] = shards_mod.read_manifest(job.output)
    except MergePending as exc:
        summary["merge_pending"] = str(exc)
    # any other PrepError (the same scenario twice ...) propagates: the split has no manifest
    return summary


def _run_locked(job: _Job) -> dict[str, Any]:
    """Run the job while holding its lock: redo the files not done, then record and merge."""
    _job_path(job.output, job.shard_index, job.num_shards).unlink(missing_ok=True)  # not complete until this run ends
    done, todo = _files_to_do(job)
    bar = _open_bar(job, todo)
    t0 = time.perf_counter()
    try:
        new_scenes = _prep_files(job, todo, done, bar)
    finally:
        if bar is not None:
            bar.close()
    return _finish_job(job, done, new_scenes, time.perf_counter() - t0)
