"""`flows report --ckpt C --data SPLIT_DIR|TFRECORD... --out DIR`: one static HTML page of a checkpoint on a split.

DIR/index.html (open it from disk: no server, nothing from the network) with the official metrics by
object type and horizon, the per-class table, the step sweep with its latency, and a gallery of the
worst scenes (largest mean minFDE over their targets) and of a random sample; DIR/images/ holds its
figures and DIR/report.json the numbers."""

from __future__ import annotations

import argparse
import sys

from flows.cli._common import comma_list, device_arg, guarded, pick_device, require_file


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `report` subcommand."""
    p = subparsers.add_parser("report", help="a static HTML report of a checkpoint on a split (metrics, steps, gallery)",
                              description=__doc__)
    p.add_argument("--ckpt", required=True, help="training or exported checkpoint (a single model)")
    from flows.cli._data import add_data_arg

    add_data_arg(p, "--data", "--scenarios", required=True, help_suffix="; with ground truth (e.g. data/val)")
    p.add_argument("--out", required=True, help="output directory (index.html, images/, report.json)")
    p.add_argument("--steps", type=comma_list(int, "integers"), default=[1, 2, 4, 8],
                   help="inference step counts of the sweep (default 1,2,4,8)")
    p.add_argument("--worst-k", type=int, default=6, help="worst scenes in the gallery (default 6)")
    p.add_argument("--random-k", type=int, default=6, help="random scenes in the gallery (default 6)")
    p.add_argument("--max-scenes", type=int, default=None, help="use only the first N scenes of the split")
    p.add_argument("--batch-size", type=int, default=None,
                   help="scenes per batch (default: the checkpoint config's data.eval_batch_size)")
    p.add_argument("--timing-repeats", type=int, default=3, help="time each batch this often, keep the minimum (default 3)")
    p.add_argument("--tau", type=float, default=None, help="anchor temperature (default: the checkpoint's inference.tau)")
    p.add_argument("--seed", type=int, default=0, help="seed of the predictions' noise and of the random sample (default 0)")
    device_arg(p)
    p.set_defaults(func=guarded("report", _run))


def _run(args: argparse.Namespace) -> int:
    from flows.cli._data import prepared_split, scenario_source
    from flows.cli._progress import progress_enabled
    from flows.config import ConfigError

    # the arguments and input paths are checked before torch is imported
    for name, value in (("--worst-k", args.worst_k), ("--random-k", args.random_k)):
        if value < 0:
            raise ConfigError(f"{name} must be >= 0, got {value}")
    if args.max_scenes is not None and args.max_scenes < 1:
        raise ConfigError(f"--max-scenes must be >= 1, got {args.max_scenes}")
    if args.timing_repeats < 1 or any(n < 1 for n in args.steps):
        raise ConfigError("--timing-repeats and every --steps value must be >= 1")
    require_file("--ckpt", args.ckpt, "checkpoint file")
    try:
        source = scenario_source(args.data, "--data")
        with prepared_split(source, "val", progress_enabled(args)) as data:
            paths = _build(args, data)
    except ValueError as e:  # an ensemble checkpoint, a split without ground truth, no valid target
        print(f"flows report: error: {e}", file=sys.stderr)
        return 2
    print(f"report: {paths['html']} (open it in a browser; numbers in {paths['json']})")
    return 0


def _build(args: argparse.Namespace, data) -> dict:
    from flows.analysis.common import open_inputs
    from flows.analysis.evaluation_report import build_report
    from flows.cli._progress import ProgressLoader, tracker

    inputs = open_inputs(args.ckpt, data, pick_device(args.device), args.batch_size, args.max_scenes, args.seed)
    inputs.loader = ProgressLoader(inputs.loader, args, "report")  # a bar per pass: metrics, then each step count
    inputs.data = " ".join(args.data)
    return build_report(inputs, args.out, args.steps, args.worst_k, args.random_k, args.tau, args.timing_repeats,
                        args.seed, track=tracker(args))
