"""`flows fit --config C [overrides] [--resume PATH|last] [--overwrite] [--print-config]`: train as configured.

`flows fit -m --config C key=v1,v2 other=a,b [run.dir=DIR]` runs the grid of every comma-separated
override (a sweep): run i writes to DIR/<i>/ and DIR/sweep.json lists each run's directory and
overrides. `--launcher local` (default) runs them one after the other; `--launcher slurm` submits
them as one SLURM job array through submitit (`--slurm partition=gpu --slurm time=240 ...`).

Exit status: 0 when training ended as configured; 128 + the signal number when a signal (SIGTERM 143,
SIGUSR1 138, SIGINT 130) stopped it after saving checkpoints/last.ckpt; 2 when it could not start
or stopped at a non-finite loss (one line on stderr saying why); a sweep: 0 when every run did,
else the first failed run's status."""

from __future__ import annotations

import argparse

from flows.cli._common import add_config_args, guarded, print_config


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `fit` subcommand."""
    p = subparsers.add_parser("fit", help="train a model from a config (Lightning; one to many GPUs/nodes)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p)
    p.add_argument("--resume", default=None, metavar="PATH|last",
                   help="continue exactly from a checkpoint, or 'last' (run.dir's checkpoints/last.ckpt; when run.dir "
                        "is named per launch, the default, else the newest sibling run's)")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in a run.dir that already holds a run (its checkpoints, exports and config are deleted)")
    p.add_argument("-m", "--multirun", action="store_true",
                   help="sweep: run the grid of every override with comma-separated values (run i in run.dir/<i>/, "
                        "run.dir/sweep.json)")
    p.add_argument("--launcher", choices=("local", "slurm"), default="local",
                   help="with -m: run the grid here one run after the other (default), or submit a SLURM job array (submitit)")
    p.add_argument("--slurm", action="append", default=[], metavar="KEY=VALUE",
                   help="with --launcher slurm: a submitit SlurmExecutor parameter (partition=gpu, time=240 minutes, "
                        "gpus_per_node=1, cpus_per_task=8, array_parallelism=4, ...); repeat for several")
    p.set_defaults(func=guarded("fit", _run))


def _run(args: argparse.Namespace) -> int:
    from flows.config import ConfigError
    from flows.config.checks import check_values
    from flows.config.compose import compose_config, resolve, run_dir_is_per_launch
    from flows.config.provenance import stamp

    if args.multirun:
        from flows.cli._sweep import run_sweep

        return run_sweep(args)
    if args.launcher != "local" or args.slurm:
        raise ConfigError("--launcher / --slurm: only with -m (a sweep)")
    # the config (schema, values) is checked before torch and Lightning are imported: a typo in an
    # override is reported at once
    overrides = [*args.overrides, *(["callbacks.progress_bar=false"] if args.no_progress else [])]
    raw = compose_config(args.config, overrides)
    per_launch = run_dir_is_per_launch(raw)
    cfg = resolve(raw)
    check_values(cfg)
    stamp(cfg, args.config, overrides)
    if args.print_config:
        print_config(cfg)
        return 0
    from flows.train import check_config_for_fit, fit

    check_config_for_fit(cfg)
    result = fit(cfg, resume=args.resume, overwrite=args.overwrite, per_launch_dir=per_launch)
    _report(result)
    return 128 + result.signal if result.interrupted and result.signal else 0


def _report(result) -> None:
    from lightning.pytorch.utilities.rank_zero import rank_zero_info

    lines = [f"run dir:      {result.run_dir}", f"last:         {result.last}"]
    if result.best:
        lines.append(f"best:         {result.best}")
    if result.best_score is not None:
        lines.append(f"best {result.monitor}: {result.best_score:.4f}")
    if result.export:
        lines.append(f"export:       {result.export}")
    if result.interrupted:
        lines.append(f"interrupted at step {result.global_step}; continue with --resume {result.last}")
    rank_zero_info("\n".join(lines))
