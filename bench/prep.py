"""Prep benchmark: ms per scene split into decode / feature extraction / shard write, beside the bare
proto parse (`Scenario.FromString`, the reference: prep decodes tracks and map from the bytes instead,
`data_prep.wire_scenario`), bytes per scene on disk, peak RSS, ratio of prep to the bare parse; on the real WOMD sample (parsed repeatedly) and
on synthetic scenes (`data_prep.synth`, skipped when absent). Also times the whole `run_prep` job
(TFRecord read with CRC checks + normalisation + manifest). Single process.
Writes bench/results/prep.json and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path

from data_prep.prep import DECODE_BATCH, run_prep
from data_prep.proto import scenario_pb2
from data_prep.scenario_features import extract_scene, extract_wire_scene
from data_prep.shards import ShardWriter
from data_prep.tfrecord import iter_records, write_records
from data_prep.wire_scenario import decode_scenarios
from flows.allocator import keep_freed_memory
from flows.io.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
SAMPLE = (Path(os.environ.get("FLOWS_SHARED_DIR", REPO.parent / "shared")) / "womd_sample"
          / "motion_data_one_scenario.tfrecord")
RESULTS = REPO / "bench" / "results" / "prep.json"
TARGETS = {"prep_ms_per_real_scene_max": 15.0, "bytes_per_real_scene_max": 300_000,
           "direction_ratio_to_parse": 2.0, "ratio_to_parse_max": 3.0}
MTR_REFERENCE = {
    "note": "reference figures for the MTR pipeline on the same real scenarios and machine kind "
            "(protobuf upb backend), quoted from issue 2; not measured here",
    "scenario_fromstring_ms_per_scene": [2.2, 3.4],
    "mtr_offline_preprocessing_ms_per_scene": [150.0, 165.0],
    "mtr_pickle_bytes_per_scene": [1_000_000, 1_200_000],
    "mtr_getitem_ms_per_scene": [24.0, 29.0],
    "mtr_collate_ms_per_target_agent": 8.0,
    "mtr_tensor_mb_per_target_agent": 0.8,
}


def _git_head() -> dict:
    """HEAD commit and whether tracked files (results files aside) are unchanged from it."""
    from flows.config.provenance import bench_code_state

    return bench_code_state()


def _stats(values_s: list[float]) -> dict[str, float]:
    ms = [v * 1e3 for v in values_s]
    return {"mean": statistics.fmean(ms), "median": statistics.median(ms), "min": min(ms)}


def measure(payloads: list[bytes], split: str, workdir: Path, name: str) -> dict:
    """Per-stage wall and CPU (this thread) timings over `payloads` (one shard holds them all).

    `parse` is the bare full proto parse, timed as the reference only; prep's own stages are `decode`
    (bytes -> light Scenario + track and map arrays, `DECODE_BATCH` records at a time, each scene
    taking an even share of its batch's call; the full parse where the bytes do not allow),
    `extract` (-> scene record) and `write`, as `data_prep.prep` runs them; `total` is their sum."""
    stages = ("parse", "decode", "extract", "write")
    wall: dict = {k: [] for k in stages}
    cpu: dict = {k: [] for k in stages}
    shard = workdir / f"{name}.shard"
    writer = ShardWriter(shard)
    wire_decoded = 0
    for b0 in range(0, len(payloads), DECODE_BATCH):
        batch = payloads[b0 : b0 + DECODE_BATCH]
        for data in batch:  # the reference, interleaved with prep batch by batch
            w0, c0 = time.perf_counter(), time.thread_time()
            scenario_pb2.Scenario.FromString(data)
            wall["parse"].append(time.perf_counter() - w0)
            cpu["parse"].append(time.thread_time() - c0)
        w0, c0 = time.perf_counter(), time.thread_time()
        decoded = decode_scenarios(batch)
        full = [scenario_pb2.Scenario.FromString(data) if d is None else None for d, data in zip(decoded, batch, strict=True)]
        wall["decode"].extend([(time.perf_counter() - w0) / len(batch)] * len(batch))
        cpu["decode"].extend([(time.thread_time() - c0) / len(batch)] * len(batch))
        for k, (d, scenario, data) in enumerate(zip(decoded, full, batch, strict=True)):
            w2, c2 = time.perf_counter(), time.thread_time()
            scene = extract_wire_scene(d, split) if d is not None else extract_scene(scenario, split, raw=data)
            w3, c3 = time.perf_counter(), time.thread_time()
            scene["scenario_id"] = f"{scene['scenario_id']}-{b0 + k}"
            writer.add(scene)
            w4, c4 = time.perf_counter(), time.thread_time()
            wire_decoded += d is not None
            for clock, marks in ((wall, (w2, w3, w4)), (cpu, (c2, c3, c4))):
                clock["extract"].append(marks[1] - marks[0])
                clock["write"].append(marks[2] - marks[1])
    w, c = time.perf_counter(), time.thread_time()
    _, nbytes = writer.close()
    close_wall, close_cpu = time.perf_counter() - w, time.thread_time() - c
    n = len(payloads)
    # the footer + fsync are shared by the shard's scenes
    wall["write"] = [x + close_wall / n for x in wall["write"]]
    cpu["write"] = [x + close_cpu / n for x in cpu["write"]]
    out: dict = {"scenes": n, "scenes_decoded_from_wire": wire_decoded, "decode_batch": DECODE_BATCH,
                 "stages": "parse: bare Scenario.FromString (reference, not part of prep); "
                           "total = decode + extract + write (what prep spends per scene)"}
    for label, clock in (("ms_per_scene", wall), ("cpu_ms_per_scene", cpu)):
        clock["total"] = [a + b + c for a, b, c in zip(clock["decode"], clock["extract"], clock["write"], strict=True)]
        out[label] = {k: _stats(v) for k, v in clock.items()}
    t, p = out["ms_per_scene"]["total"]["median"], out["ms_per_scene"]["parse"]["median"]
    ct, cp = out["cpu_ms_per_scene"]["total"]["median"], out["cpu_ms_per_scene"]["parse"]["median"]
    out["ratio_total_to_parse_median"] = t / p
    out["cpu_ratio_total_to_parse_median"] = ct / cp
    out["bytes_per_scene_on_disk"] = nbytes / n
    out["payload_bytes_per_scene"] = statistics.fmean(len(d) for d in payloads)
    return out


def end_to_end(payloads: list[bytes], split: str, workdir: Path, name: str) -> dict:
    """The whole prep job on a TFRecord of the payloads: scenes/s and ms per scene."""
    src = workdir / f"{name}.tfrecord"
    write_records(src, payloads)
    t = time.perf_counter()
    summary = run_prep(str(src), workdir / f"{name}_out", split, progress=False)
    elapsed = time.perf_counter() - t
    man = summary["manifest"]
    return {"scenes": man["num_scenes"], "seconds": elapsed, "ms_per_scene": 1e3 * elapsed / man["num_scenes"],
            "scenes_per_s": man["num_scenes"] / elapsed,
            "bytes_per_scene_on_disk": sum(s["bytes"] for s in man["shards"]) / man["num_scenes"]}


def _unique_ids(payload: bytes, n: int) -> list[bytes]:
    base = scenario_pb2.Scenario.FromString(payload)
    out = []
    for k in range(n):
        base.scenario_id = f"{base.scenario_id.split('#')[0]}#{k}"
        out.append(base.SerializeToString())
    return out


def main() -> int:
    """Run the benchmark and write bench/results/prep.json."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=50, help="times the real sample is parsed")
    parser.add_argument("--synth-scenes", type=int, default=20, help="synthetic scenes timed (0: none)")
    args = parser.parse_args()
    heap = keep_freed_memory()  # as the `flows` command does at start: prep and the reference parse run with it
    result: dict = {"benchmark": "prep", "allocator": heap, "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "load_average_at_start": list(os.getloadavg()),
                    "note": "2-core machine shared with other jobs: timings are noisy"},
                    "targets": TARGETS, "mtr_reference": MTR_REFERENCE, "commit": _git_head()}
    with tempfile.TemporaryDirectory(prefix="flows_bench_prep_") as tmp:
        work = Path(tmp)
        payload = next(iter_records(SAMPLE)).data
        extract_scene(scenario_pb2.Scenario.FromString(payload), "val")  # warm-up (imports, caches)
        real = measure([payload] * args.repeats, "val", work, "real")
        real["source"] = f"{SAMPLE.name} parsed {args.repeats}x (val split)"
        real["end_to_end_run_prep"] = end_to_end(_unique_ids(payload, min(args.repeats, 20)), "val", work, "real")
        real["meets_target_ms"] = real["ms_per_scene"]["total"]["median"] <= TARGETS["prep_ms_per_real_scene_max"]
        real["meets_target_cpu_ms"] = (real["cpu_ms_per_scene"]["total"]["median"]
                                       <= TARGETS["prep_ms_per_real_scene_max"])
        real["meets_target_bytes"] = real["bytes_per_scene_on_disk"] <= TARGETS["bytes_per_real_scene_max"]
        real["within_direction_ratio"] = real["ratio_total_to_parse_median"] <= TARGETS["direction_ratio_to_parse"]
        # issue 16: `flows prep` per real scene against the bare proto parse of it (target: within 3x)
        real["ratio_to_parse"] = real["ratio_total_to_parse_median"]
        real["within_ratio_to_parse_target"] = real["ratio_to_parse"] <= TARGETS["ratio_to_parse_max"]
        result["real_sample"] = real
        try:
            from data_prep.synth.generate import generate_scenario_bytes
        except ImportError as exc:
            result["synthetic"] = {"skipped": f"data_prep.synth is not available ({exc})"}
        else:
            if args.synth_scenes < 1:  # nothing to time (statistics of no scenes are undefined)
                result["synthetic"] = {"skipped": f"--synth-scenes {args.synth_scenes}"}
            else:
                synth = list(generate_scenario_bytes(args.synth_scenes, 0))
                s = measure(synth, "val", work, "synth")
                s["source"] = f"data_prep.synth, {args.synth_scenes} scenes, seed 0 (val split)"
                s["end_to_end_run_prep"] = end_to_end(synth, "val", work, "synth")
                s["ratio_to_parse"] = s["ratio_total_to_parse_median"]
                result["synthetic"] = s
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS, json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
