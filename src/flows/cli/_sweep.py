"""`flows fit -m`: a sweep's runs, one after the other here or as one SLURM job array (submitit).

Every run is checked (its composed config and data) before the first starts. Run i is a plain
`flows fit --config C <fixed overrides> <its values> run.dir=DIR/<i>` in its own process (a fresh
interpreter per run: DDP re-launches its command, and one run's crash leaves the others alone).
DIR/sweep.json lists the runs (name = the directory under DIR, dir, overrides, values) with their
status, rewritten after each run.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from flows.analysis.report import write_json
from flows.analysis.runs import SWEEP_FILE
from flows.cli._common import print_config
from flows.config import ConfigError

FORWARDED = (signal.SIGTERM, signal.SIGUSR1)


def plan(args: argparse.Namespace) -> dict[str, Any]:
    """The sweep: its directory, the runs' overrides and values, each run's config checked (ConfigError else)."""
    from flows.config.checks import check_values
    from flows.config.compose import compose_config, resolve
    from flows.config.provenance import stamp
    from flows.config.sweep import parse_grid

    if args.resume not in (None, "last"):
        raise ConfigError(f"-m --resume {args.resume}: a sweep resumes only with 'last' (each run from its own last.ckpt)")
    grid = parse_grid(args.overrides)
    if not grid.axes:
        raise ConfigError("-m: no override has comma-separated values (e.g. optim.lr=1e-3,1e-4): nothing to sweep")
    sweep_dir = Path(str(resolve(compose_config(args.config, grid.fixed)).run.dir)).absolute()
    fixed = [o for o in grid.fixed if not o.startswith("run.dir=")]
    runs = []
    for i, (overrides, values) in enumerate(zip(grid.runs(), grid.values(), strict=True)):
        run_overrides = [*(o for o in overrides if not o.startswith("run.dir=")), f"run.dir={sweep_dir / str(i)}"]
        with _naming_run(i, values):
            cfg = resolve(compose_config(args.config, run_overrides))
            check_values(cfg)
        runs.append({"index": i, "name": str(i), "dir": str(sweep_dir / str(i)), "overrides": run_overrides,
                     "values": values, "status": "pending", "config": stamp(cfg, args.config, run_overrides)})
    if not args.print_config:
        # every run's keys and values are checked above without torch (a typo is reported at once); the data
        # paths are checked by flows.train, which imports torch and Lightning
        from flows.train import check_config_for_fit

        for run in runs:
            with _naming_run(run["index"], run["values"]):
                check_config_for_fit(run["config"])
    return {"sweep_dir": sweep_dir, "config": str(Path(args.config).absolute()), "fixed": fixed,
            "axes": {k: v for k, v in grid.axes}, "runs": runs}


@contextlib.contextmanager
def _naming_run(index: int, values: dict[str, Any]) -> Iterator[None]:
    """A ConfigError raised inside names the sweep run (its index and swept values)."""
    try:
        yield
    except ConfigError as e:
        raise ConfigError(f"sweep run {index} ({', '.join(f'{k}={v}' for k, v in values.items())}): {e}") from e


def _write(sweep: dict[str, Any], launcher: str) -> Path:
    record = {"config": sweep["config"], "launcher": launcher, "fixed": sweep["fixed"], "axes": sweep["axes"],
              "runs": [{k: v for k, v in r.items() if k != "config"} for r in sweep["runs"]]}
    sweep["sweep_dir"].mkdir(parents=True, exist_ok=True)
    return write_json(sweep["sweep_dir"] / SWEEP_FILE, record)


def fit_argv(sweep: dict[str, Any], run: dict[str, Any], args: argparse.Namespace) -> list[str]:
    """The `flows fit` arguments of one run of the sweep."""
    extra = (["--overwrite"] if args.overwrite else []) + (["--no-progress"] if args.no_progress else [])
    if args.resume == "last" and (Path(run["dir"]) / "checkpoints" / "last.ckpt").is_file():
        extra.append("--resume=last")  # runs that never saved start afresh
    return ["--config", sweep["config"], *run["overrides"], *extra]


def run_sweep(args: argparse.Namespace) -> int:
    """Plan the sweep, then print the configs, run it here, or submit it to SLURM."""
    sweep = plan(args)
    if args.print_config:
        for run in sweep["runs"]:
            print(f"# sweep run {run['index']}: {' '.join(run['overrides'])}")
            print_config(run["config"])
        return 0
    if args.launcher == "slurm":
        return submit_slurm(sweep, args)
    if args.slurm:
        raise ConfigError("--slurm: only with --launcher slurm")
    return run_local(sweep, args)


def run_local(sweep: dict[str, Any], args: argparse.Namespace) -> int:
    """Each run in turn as a child `flows fit`; SIGTERM/SIGUSR1 go to the running child and end the sweep after it."""
    from flows.analysis.runs import read_run

    child: dict[str, subprocess.Popen | None] = {"proc": None}
    received: list[int] = []

    def forward(signum: int, _frame: Any) -> None:
        received.append(signum)
        if child["proc"] is not None:
            child["proc"].send_signal(signum)

    previous = {s: signal.signal(s, forward) for s in FORWARDED}
    first_failure = 0
    try:
        _write(sweep, "local")
        for run in sweep["runs"]:
            if received:
                break
            print(f"== sweep run {run['index']}/{len(sweep['runs'])}: {' '.join(f'{k}={v}' for k, v in run['values'].items())}"
                  f" -> {run['dir']}", flush=True)
            run["status"] = "running"
            _write(sweep, "local")
            child["proc"] = subprocess.Popen([sys.executable, "-m", "flows", "fit", *fit_argv(sweep, run, args)])
            try:
                code = child["proc"].wait()
            except KeyboardInterrupt:
                # Ctrl-C reached the child too (same process group): it saves last.ckpt and exits; wait for that
                received.append(signal.SIGINT)
                code = child["proc"].wait()
            child["proc"] = None
            run["exit_code"] = code
            run["status"] = "done" if code == 0 else ("interrupted" if code > 128 else "failed")
            if code == 0:
                best = read_run(run["dir"]).best()
                if best:
                    run["best"] = {"monitor": best["monitor"], "value": best["value"], "step": best["step"]}
            first_failure = first_failure or code
            _write(sweep, "local")
            if code > 128:
                break  # stopped by a signal (Ctrl-C reaches the child directly): the rest is not started
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    path = _write(sweep, "local")
    for run in sweep["runs"]:
        best = run.get("best")
        score = f"  best {best['monitor']} {best['value']:.4f}" if best else ""
        print(f"run {run['index']}: {run['status']:<11} {run['dir']}{score}")
    print(f"sweep: {path} (compare the runs: flows compare {sweep['sweep_dir']} --out {sweep['sweep_dir'] / 'compare'})")
    return first_failure


def slurm_parameters(items: list[str]) -> dict[str, Any]:
    """`--slurm KEY=VALUE` items -> submitit SlurmExecutor parameters (values read as YAML: 240 -> int)."""
    params: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--slurm {item}: expected KEY=VALUE (e.g. partition=gpu, time=240)")
        key, value = item.split("=", 1)
        params[key] = yaml.safe_load(value) if value else None
    return params


def fit_job(argv: list[str]) -> int:
    """What each array task runs: `flows fit ARGV` in the job's process (a non-zero status fails the task)."""
    from flows.cli import main

    code = main(["fit", *argv])
    if code != 0:
        raise RuntimeError(f"flows fit {' '.join(argv)} exited with status {code}")
    return code


def submit_slurm(sweep: dict[str, Any], args: argparse.Namespace) -> int:
    """One job array (submitit `map_array`), its files under DIR/slurm/; job ids go into sweep.json."""
    try:
        import submitit
    except ImportError as e:
        raise ConfigError("--launcher slurm needs submitit (pip install submitit)") from e

    params = {"job_name": f"flows-{sweep['sweep_dir'].name}", **slurm_parameters(args.slurm)}
    try:
        executor = submitit.SlurmExecutor(folder=str(sweep["sweep_dir"] / "slurm" / "%j"))
    except RuntimeError as e:  # submitit: no srun on PATH
        raise ConfigError(f"--launcher slurm: {e}") from e
    try:
        executor.update_parameters(**params)
    except ValueError as e:
        raise ConfigError(f"--slurm: {str(e).splitlines()[0]} (see `submitit.SlurmExecutor` parameters)") from e
    # the job inherits this environment: one timestamp for the whole array is not wanted, each run names its dir
    os.environ.pop("FLOWS_RUN_TIMESTAMP", None)
    jobs = executor.map_array(fit_job, [fit_argv(sweep, run, args) for run in sweep["runs"]])
    for run, job in zip(sweep["runs"], jobs, strict=True):
        run["status"], run["job_id"] = "submitted", str(job.job_id)
    path = _write(sweep, "slurm")
    print(f"submitted {len(jobs)} runs as SLURM job array {jobs[0].job_id.split('_')[0]}; sweep: {path}")
    return 0
