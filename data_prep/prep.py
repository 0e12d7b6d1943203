"""The prep job: TFRecord files of Scenario protos -> memory-mapped shards + manifest.json of one split.

Work assignment (deterministic): the inputs matching the glob are sorted by path; input file i
belongs to job `i % num_shards` (`--shard-index`), and becomes the shards
`shard-{i:05d}-{c:03d}.shard` (c counts chunks of `scenes_per_shard` scenes; by default a file is one
shard). Within a job, `workers` processes take one input file each.

Progress and re-runs: after an input file's shards are renamed into place, the job writes
`.prep/file-{i:05d}.json` (atomically): the file's shards (name, scenes, sha256, bytes), skipped
records, target count and normalisation sums. When the job has done all its files it writes
`.prep/job-{j:03d}-of-{n:03d}.json` (its split, assigned files, `complete: true`). A re-run skips an
input file whose entry exists and whose shards still match their sha256, and redoes any other
(a crash leaves only `*.tmp` files and unlisted shards, which are deleted first).

Merging: when a job finishes it looks for the completion records of all `num_shards` jobs; if all
are there it merges the per-file entries (in input order) into `manifest.json`, written
atomically (merging twice gives the same file, so two jobs finishing together is harmless). If
another job is still running, that job merges when it ends; `flows prep merge --output DIR
--num-shards n` (`merge_manifests`) does it by hand.

Bad records: a corrupt record (bad CRC, truncation, payload that is not a Scenario, a scenario
the scene extraction rejects) is reported with file / record / byte offset. With
`on_error="fail"` the job stops (the shard being written is dropped); with `"skip"` it is logged
in the manifest's `skipped` and counted in `num_skipped_records`. After a bad data CRC the file
framing is intact and reading goes on with the next record; after a truncation or a bad length
the rest of the file cannot be located, so reading that file stops there.
"""

from __future__ import annotations

import glob
import json
import multiprocessing
import os
import struct
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from data_prep import shards as shards_mod
from data_prep.normalization import NormalizationAccumulator
from data_prep.scenario_features import SceneError, extract_scene
from data_prep.scenarios import SPLITS, parse_scenario
from data_prep.tfrecord import Record, TFRecordError, masked_crc32c

STATE_DIR = ".prep"
JOB_PATTERN = "job-{job:03d}-of-{num:03d}.json"
FILE_PATTERN = "file-{index:05d}.json"


class PrepError(RuntimeError):
    """The prep job cannot go on (bad arguments, a corrupt record under on_error=fail, ...)."""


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


def iter_records_tolerant(path: str | os.PathLike) -> Iterator[Record | TFRecordError]:
    """Like `iter_records`, but yields a TFRecordError for a record with a bad data CRC and goes on."""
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
                yield TFRecordError(path, index, offset, f"bad length CRC: stored 0x{length_crc:08x}")
                return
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


def shard_name(file_index: int, chunk: int) -> str:
    """File name of chunk `chunk` of input file `file_index`."""
    return f"shard-{file_index:05d}-{chunk:03d}{shards_mod.SHARD_SUFFIX}"


def _skip_entry(err: TFRecordError) -> dict[str, Any]:
    return {"file": err.path, "record": err.record_index, "offset": err.offset, "error": err.message}


def process_file(
    path: str, file_index: int, output: str, split: str, on_error: str,
    scenes_per_shard: int | None, max_map_segments: int = 1024,
) -> dict[str, Any]:
    """Prep one input file into its shards; returns its entry for the partial manifest."""
    out = Path(output)
    entry: dict[str, Any] = {"file": path, "file_index": file_index, "shards": [], "skipped": [],
                             "num_targets": 0, "timing_s": {"parse": 0.0, "extract": 0.0, "write": 0.0}}
    norm = NormalizationAccumulator()
    timing = entry["timing_s"]
    writer: shards_mod.ShardWriter | None = None
    chunk = 0

    def finish() -> None:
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
        for item in iter_records_tolerant(path):
            try:
                if isinstance(item, TFRecordError):
                    raise item
                t0 = time.perf_counter()
                scenario = parse_scenario(path, item, split)
                t1 = time.perf_counter()
                try:
                    scene = extract_scene(scenario, split, max_map_segments=max_map_segments, raw=item.data)
                except (SceneError, ValueError, IndexError) as exc:
                    # a malformed scenario (inconsistent arrays, out-of-range indices) is a bad record
                    raise TFRecordError(path, item.index, item.offset, f"{type(exc).__name__}: {exc}") from exc
                t2 = time.perf_counter()
                timing["parse"] += t1 - t0
                timing["extract"] += t2 - t1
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
            if _on_scene is not None:
                _on_scene()
            entry["num_targets"] += int(len(scene["target_index"]))
            if scenes_per_shard and len(writer) >= scenes_per_shard:
                finish()
        finish()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    entry["normalization_state"] = norm.state()
    entry["num_scenes"] = sum(s["num_scenes"] for s in entry["shards"])
    return entry


_on_scene = None  # per-scene progress hook: set in this process (inline) or by _init_worker (pool)


def _init_worker(counter) -> None:
    global _on_scene

    def tick() -> None:
        with counter.get_lock():
            counter.value += 1

    _on_scene = tick


def _process_star(args: tuple) -> dict[str, Any]:
    return process_file(*args)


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


def merge_manifests(output: str | os.PathLike, num_shards: int, created_by: dict | None = None) -> Path:
    """Merge the `num_shards` complete partial manifests of a split into `manifest.json`."""
    output = Path(output)
    parts = []
    for job in range(num_shards):
        path = _job_path(output, job, num_shards)
        part = _load_json(path)
        if part is None or not part.get("complete"):
            raise PrepError(
                f"{path}: missing; job --shard-index {job} --num-shards {num_shards} has not finished"
            )
        parts.append(part)
    splits = {p["split"] for p in parts}
    if len(splits) != 1:
        raise PrepError(f"{output}: the jobs disagree on the split: {sorted(splits)}")
    entries = []
    for part in parts:
        for index in part["file_indices"]:
            path = _file_path(output, index)
            entry = _load_json(path)
            if entry is None:
                raise PrepError(f"{path}: missing although job {part['job']} says it is complete; re-run it")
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
) -> dict[str, Any]:
    """Run (or resume) one prep job; returns a summary (and `manifest` when it was merged)."""
    if split not in SPLITS:
        raise PrepError(f"--split must be one of {SPLITS}, got {split!r}")
    if on_error not in ("skip", "fail"):
        raise PrepError(f"--on-error must be skip or fail, got {on_error!r}")
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise PrepError(f"--shard-index {shard_index} must be in [0, --num-shards {num_shards})")
    if scenes_per_shard is not None and scenes_per_shard < 1:
        raise PrepError(f"scenes_per_shard must be >= 1, got {scenes_per_shard}")
    files = list_inputs(inputs)
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    mine = [(i, f) for i, f in enumerate(files) if i % num_shards == shard_index]
    created_by = {
        "tool": "flows prep",
        "inputs": [os.fspath(p) for p in ([inputs] if isinstance(inputs, str | os.PathLike) else inputs)],
        "num_input_files": len(files),
        "num_shards": num_shards,
        "scenes_per_shard": scenes_per_shard,
        "max_map_segments": max_map_segments,
        "python": sys.version.split()[0],
    }
    (output / STATE_DIR).mkdir(exist_ok=True)
    job_path = _job_path(output, shard_index, num_shards)
    job_path.unlink(missing_ok=True)  # not complete until this run ends
    done = 0
    todo = []
    for i, f in mine:
        entry = _load_json(_file_path(output, i))
        if (entry is not None and entry.get("file") == f and entry.get("split") == split
                and entry.get("scenes_per_shard") == scenes_per_shard and _entry_is_done(output, entry)):
            done += 1
        else:
            _file_path(output, i).unlink(missing_ok=True)
            todo.append((i, f))
    # leftovers of an interrupted run of these files (temp files, shards never listed)
    for i, _ in todo:
        for stale in output.glob(f"shard-{i:05d}-*"):
            stale.unlink()

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=None, unit="scene", desc=f"prep {split} job {shard_index}/{num_shards}",
                   dynamic_ncols=True, file=sys.stderr)
    args = [(f, i, os.fspath(output), split, on_error, scenes_per_shard, max_map_segments) for i, f in todo]
    t0 = time.perf_counter()
    new_scenes = skipped = finished = 0
    try:
        global _on_scene
        counter = None
        if workers <= 1 or len(args) <= 1:
            _on_scene = (lambda: bar.update(1)) if bar is not None else None
            results = map(_process_star, args)
            pool = None
        else:
            ctx = multiprocessing.get_context("spawn")
            counter = ctx.Value("q", 0)
            pool = ctx.Pool(min(workers, len(args)), initializer=_init_worker, initargs=(counter,))
            results = _poll(pool.imap_unordered(_process_star, args), bar, counter)
        try:
            for entry in results:
                entry.update(split=split, scenes_per_shard=scenes_per_shard)
                _write_json(_file_path(output, entry["file_index"]), entry)
                new_scenes += entry["num_scenes"]
                skipped += len(entry["skipped"])
                finished += 1
                if bar is not None:
                    if counter is not None:
                        bar.update(counter.value - bar.n)
                    bar.set_postfix(files=f"{done + finished}/{len(mine)}", skipped=skipped)
                for sk in entry["skipped"]:
                    print(f"skipped: {sk['file']}: record {sk['record']} at byte offset {sk['offset']}: "
                          f"{sk['error']}", file=sys.stderr)
        finally:
            _on_scene = None
            if pool is not None:
                pool.terminate()
                pool.join()
    except TFRecordError as err:
        raise PrepError(f"corrupt record (use --on-error skip to go on): {err}") from err
    finally:
        if bar is not None:
            bar.close()
    _write_json(job_path, {"split": split, "job": shard_index, "num_shards": num_shards, "complete": True,
                           "file_indices": [i for i, _ in mine], "files": [f for _, f in mine],
                           "created_by": created_by})
    elapsed = time.perf_counter() - t0
    summary: dict[str, Any] = {
        "output": os.fspath(output), "split": split, "job": shard_index, "num_shards": num_shards,
        "files": len(mine), "files_skipped_as_done": done, "new_scenes": new_scenes,
        "seconds": elapsed, "scenes_per_s": new_scenes / elapsed if elapsed > 0 else 0.0,
    }
    try:
        merge_manifests(output, num_shards, created_by)
        summary["manifest"] = shards_mod.read_manifest(output)
    except PrepError as exc:
        summary["merge_pending"] = str(exc)
    return summary
