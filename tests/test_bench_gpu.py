"""bench/gpu.py's CPU path with a tiny config: every part runs and the JSON holds consistent figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run_tiny(tmp_path: Path, *extra: str) -> dict:
    out = tmp_path / "gpu.json"
    cmd = [sys.executable, str(ROOT / "bench" / "gpu.py"), "--device", "cpu", "--config", str(ROOT / "configs" / "demo.yaml"),
           "--override", "model.encoder.num_layers=1", "--batch-sizes", "1,3", "--protocol-batch-size", "3",
           "--val-scenes", "5", "--num-workers", "0", "--train-batch-size", "2", "--train-steps", "1", "--members", "2",
           "--repeats", "1", "--warmup", "1", "--out", str(out), *extra]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def test_gpu_bench_cpu_path_tiny(tmp_path):
    r = _run_tiny(tmp_path, "--no-compile")
    assert r["machine"]["device"] == "cpu" and r["data"]["scenes"] == 5
    for dtype in ("fp32", "bf16"):
        for B in ("1", "3"):
            cell = r["inference"]["eager"][dtype][B]
            assert cell["ms_per_scene"] > 0
            assert abs(cell["ms_per_batch"] - cell["ms_per_scene"] * int(B)) < 1e-6 * cell["ms_per_batch"]
    # the whole split once (5 scenes at batch 3: two batches), loading included
    for label in ("fp32_eager", "fastest"):
        proto = r["protocol"][label]
        assert proto["scenes"] == 5 and proto["batch_size"] == 3
        assert abs(proto["ms_per_scene"] - 1e3 * proto["seconds"] / 5) < 1e-9
        assert proto["meets_target"] == (proto["ms_per_scene"] <= r["targets"]["protocol_ms_per_scene_max"])
    assert r["training"]["precision"] == "bf16-mixed" and r["training"]["steps_per_s"] > 0
    assert abs(r["training"]["scenes_per_s"] - 2 * r["training"]["steps_per_s"]) < 1e-6 * r["training"]["scenes_per_s"]
    ens = r["ensemble"]["members"]["2"]
    assert ens["stacked_ms_per_scene"] > 0 and ens["sequential_ms_per_scene"] > 0
    assert r["batch1_ms_per_scene_fp32_eager"] == r["inference"]["eager"]["fp32"]["1"]["ms_per_scene"]


def test_gpu_bench_out_of_budget_keeps_eager_inference_and_says_what_it_skipped(tmp_path):
    """With no time left every part but eager inference is skipped (the compiled modes never start
    compiling), each with its reason, and the JSON is still written."""
    r = _run_tiny(tmp_path, "--budget-s", "0", "--commit", "0123abc")
    assert r["commit"]["commit"] == "0123abc"  # as bench/gpu_kit.sh states it on a machine without .git
    assert all(r["inference"]["eager"][dtype][B]["ms_per_scene"] > 0 for dtype in ("fp32", "bf16") for B in ("1", "3"))
    assert "time budget" in r["inference"]["compiled"]["skipped"]
    assert "CUDA only" in r["inference"]["cudagraphs"]["skipped"]
    for part in (r["protocol"]["fp32_eager"], r["protocol"]["fastest"], r["training"], r["ensemble"]):
        assert "time budget" in part["skipped"]
    assert r["batch1_ms_per_scene_fp32_eager"] == r["inference"]["eager"]["fp32"]["1"]["ms_per_scene"]
