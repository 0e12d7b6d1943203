"""`flows analyze KIND --ckpt C --data SPLIT_DIR [--out DIR]`: the paper's analyses of a checkpoint.

KIND: transport (Fig. 4), steps (Fig. 5), scale (Table 5), horizon (Table 6), density (Table 4),
classes (Table 1), smoothness (mean |second difference| of the predictions beside the ground truth's).
Each writes OUT/KIND.md, OUT/KIND.json and, for transport and steps, OUT/KIND.png.
"""

from __future__ import annotations

import argparse

from flows.cli._common import comma_list, device_arg, guarded, pick_device, require_file

KINDS = ("transport", "steps", "scale", "horizon", "density", "classes", "smoothness")


_int_list = comma_list(int, "integers")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `analyze` subcommand."""
    p = subparsers.add_parser("analyze", help="the paper's tables and figures for a checkpoint on a split",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=KINDS, help="which analysis (see above)")
    p.add_argument("--ckpt", required=True, help="training or exported checkpoint (a single model)")
    from flows.cli._data import add_data_arg

    add_data_arg(p, "--data", "--scenarios", required=True, help_suffix="; with ground truth (e.g. data/val)")
    p.add_argument("--out", default="analysis", help="output directory (default: ./analysis)")
    p.add_argument("--batch-size", type=int, default=None, help="scenes per batch (default: the checkpoint config's data.eval_batch_size)")
    p.add_argument("--max-scenes", type=int, default=None, help="analyse only the first N scenes")
    p.add_argument("--seed", type=int, default=0, help="seed of the Gaussian draws and anchor noise (default 0)")
    p.add_argument("--tau", type=float, default=None, help="anchor temperature (default: the checkpoint's inference.tau)")
    p.add_argument("--inference-steps", type=int, default=None,
                   help="horizon/density/classes/smoothness: steps of the predictions (default: the checkpoint's inference.steps)")
    p.add_argument("--steps", type=_int_list, default=[1, 2, 4, 8, 16], help="steps: the step counts (default 1,2,4,8,16)")
    p.add_argument("--timing-repeats", type=int, default=3, help="steps: time each batch this often, keep the minimum (default 3)")
    p.add_argument("--horizons", type=_int_list, default=[1, 3, 5, 8], help="horizon: seconds (default 1,3,5,8)")
    p.add_argument("--bins", default="1-3,4-5,6+", help="density: agent-count bins (default '1-3,4-5,6+')")
    p.add_argument("--reference-ckpt", default=None,
                   help="transport: a second checkpoint (e.g. field only from N(0, I)) whose displacement magnitudes are shown beside")
    device_arg(p)
    p.set_defaults(func=guarded("analyze", run))


def run_analysis(args: argparse.Namespace):
    """Load the checkpoint(s), run the chosen analysis, return its AnalysisResult."""
    from flows.cli._data import prepared_split, scenario_source
    from flows.cli._progress import progress_enabled

    if args.max_scenes is not None and args.max_scenes < 1:
        raise ValueError(f"--max-scenes must be >= 1, got {args.max_scenes}")
    require_file("--ckpt", args.ckpt, "checkpoint file")
    require_file("--reference-ckpt", args.reference_ckpt, "checkpoint file")
    source = scenario_source(args.data, "--data")
    with prepared_split(source, "val", progress_enabled(args)) as data:
        return _analyze(args, data)


def _analyze(args: argparse.Namespace, data):
    from flows.analysis import classes, density, horizon, scale, smoothness, steps, transport
    from flows.analysis.common import open_inputs
    from flows.cli._progress import ProgressLoader

    device = pick_device(args.device)

    def inputs_of(ckpt: str):
        inputs = open_inputs(ckpt, data, device, args.batch_size, args.max_scenes, args.seed)
        inputs.loader = ProgressLoader(inputs.loader, args, f"analyze {args.kind}")
        inputs.data = " ".join(args.data)
        return inputs

    inputs = inputs_of(args.ckpt)
    if args.kind == "transport":
        ref = inputs_of(args.reference_ckpt) if args.reference_ckpt else None
        return transport.analyze(inputs, args.tau, ref)
    if args.kind == "steps":
        if args.timing_repeats < 1:
            raise ValueError(f"--timing-repeats must be >= 1, got {args.timing_repeats}")
        return steps.analyze(inputs, args.steps, args.tau, args.timing_repeats)
    if args.kind == "scale":
        return scale.analyze(inputs, tau=args.tau)
    if args.kind == "horizon":
        return horizon.analyze(inputs, args.horizons, args.inference_steps, args.tau)
    if args.kind == "smoothness":
        return smoothness.analyze(inputs, args.inference_steps, args.tau)
    if args.kind == "density":
        return density.analyze(inputs, density.parse_bins(args.bins), args.inference_steps, args.tau)
    return classes.analyze(inputs, args.inference_steps, args.tau)


def run(args: argparse.Namespace) -> int:
    """Run, print the table, write the files."""
    import sys

    from flows.analysis.report import write_result

    try:
        result = run_analysis(args)
    except ValueError as e:
        print(f"flows analyze {args.kind}: error: {e}", file=sys.stderr)
        return 2
    print(result.markdown)
    for what, path in write_result(args.out, result).items():
        print(f"{what}: {path}")
    return 0
