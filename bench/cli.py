"""CLI start-up benchmark: wall time of `flows --help` and of a bad-override error beside `import torch`.

The three are run alternately in fresh processes (`--repeats` times each, median kept) in the same
run, so the ratio holds on a busy machine too. Target (issue 14): each CLI figure at most 0.25x of
`python -c "import torch"`. Also records whether torch / lightning were imported (they must not be).
Writes bench/results/cli.json and prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

from flows.config.provenance import bench_code_state
from flows.io.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results" / "cli.json"
TARGET_RATIO = 0.25
# prints the loaded heavy modules after the command, so a regression names its culprit
PROBE = ("import sys, runpy; sys.argv = ['flows', *sys.argv[1:]]\n"
         "try:\n    runpy.run_module('flows', run_name='__main__')\n"
         "except SystemExit:\n    pass\n"
         "print('HEAVY', sorted(m for m in ('torch', 'lightning', 'matplotlib') if m in sys.modules), file=sys.stderr)")

CASES = {
    "import_torch": [sys.executable, "-c", "import torch"],
    "flows_help": [sys.executable, "-m", "flows", "--help"],
    "bad_override": [sys.executable, "-m", "flows", "fit", "--config", "configs/demo.yaml", "trainer.max_stepz=4"],
}


def _time(cmd: list[str]) -> tuple[float, int, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    return time.perf_counter() - t0, proc.returncode, proc.stderr


def _heavy(args: list[str]) -> list[str]:
    proc = subprocess.run([sys.executable, "-c", PROBE, *args], cwd=REPO, capture_output=True, text=True)
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("HEAVY ")]
    return json.loads(line[-1][6:].replace("'", '"')) if line else ["?"]


def main() -> int:
    """Measure, print and write bench/results/cli.json."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    times: dict[str, list[float]] = {k: [] for k in CASES}
    status: dict[str, int] = {}
    stderr: dict[str, str] = {}
    for _ in range(args.repeats):
        for name, cmd in CASES.items():  # interleaved: a load spike hits all three alike
            seconds, rc, err = _time(cmd)
            times[name].append(seconds)
            status[name], stderr[name] = rc, err
    if status["bad_override"] != 2 or "trainer.max_stepz" not in stderr["bad_override"]:
        print(f"bad override not reported as expected (status {status['bad_override']}):\n{stderr['bad_override']}")
        return 1
    median = {k: statistics.median(v) for k, v in times.items()}
    ratio = {k: median[k] / median["import_torch"] for k in ("flows_help", "bad_override")}
    result = {
        "median_s": {k: round(v, 4) for k, v in median.items()},
        "min_s": {k: round(min(v), 4) for k, v in times.items()},
        "ratio_to_import_torch": {k: round(v, 3) for k, v in ratio.items()},
        "target_ratio": TARGET_RATIO,
        "meets_target": all(v <= TARGET_RATIO for v in ratio.values()),
        "heavy_modules_loaded": {"flows_help": _heavy(["--help"]),
                                 "bad_override": _heavy(CASES["bad_override"][3:])},
        "bad_override_message": stderr["bad_override"].strip().splitlines()[-1][:200],
        "repeats": args.repeats,
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "git": bench_code_state(),
    }
    text = json.dumps(result, indent=2)
    print(text)
    atomic_write_text(RESULTS, text + "\n")
    print(f"target (each <= {TARGET_RATIO}x import torch): {'met' if result['meets_target'] else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
