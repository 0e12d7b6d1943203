"""`flows plot --scenarios SPLIT_DIR|TFRECORD... --predictions P.npz --scenario-id ID --out fig.png`: one scenario's
map, histories, ground truth and predicted modes to a PNG (from a prepared split or the scenario TFRecords)."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `plot` subcommand."""
    from flows.cli._data import add_data_arg

    p = subparsers.add_parser("plot", help="draw a scenario with its predictions to a PNG", description=__doc__)
    add_data_arg(p, "--scenarios", "--data", required=True)
    p.add_argument("--predictions", required=True, help="predictions npz (global frame)")
    p.add_argument("--scenario-id", required=True, help="the scenario to draw (its scenario_id)")
    p.add_argument("--out", required=True, help="output PNG")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Find the scenario, draw it with its predictions, write the PNG atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from data_prep.shards import ShardError
    from data_prep.tfrecord import TFRecordError
    from flows.cli._data import scenario_source
    from flows.io.atomic import atomic_write
    from flows.io.predictions import PredictionsError, read_predictions
    from flows.plotting.scene import draw_scene

    try:
        source = scenario_source(args.scenarios, "--scenarios")
        pred = read_predictions(args.predictions)
        scene = _find_scene(args, source)
        rows = np.nonzero(pred["scenario_id"] == args.scenario_id)[0]
        if len(rows) == 0:
            raise ValueError(f"{args.predictions}: no predictions for scenario {args.scenario_id}")
        arrays = scene(pred["object_id"][rows].tolist())
    except (PredictionsError, TFRecordError, ShardError, ValueError, OSError) as err:
        print(f"flows plot: error: {err}", file=sys.stderr)
        return 1
    score = pred["score"][rows].astype(np.float64)
    total = score.sum(axis=1, keepdims=True)
    probability = np.where(total > 0, score / np.where(total > 0, total, 1.0), 1.0 / score.shape[1])
    fig, ax = plt.subplots(figsize=(9, 9), dpi=120)
    draw_scene(ax, **arrays, modes=pred["trajectory"][rows], probability=probability,
               title=f"scenario {args.scenario_id}: {len(rows)} targets")
    # Zoom on the targets: their histories, GT and modes, with a margin.
    pts = np.concatenate([pred["trajectory"][rows].reshape(-1, 2), arrays["gt_future"][arrays["gt_valid"]]])
    lo, hi = pts.min(0) - 30, pts.max(0) + 30
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    with atomic_write(args.out) as handle:
        fig.savefig(handle, format="png", bbox_inches="tight")
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


def _find_scene(args: argparse.Namespace, source):
    """--scenario-id's drawing arrays as a function of the target ids: from its prepared scene, or the first
    matching proto (a bar over the scan); ValueError when it is not there."""
    from functools import partial

    from flows.plotting.scene import dump_arrays, scenario_arrays

    if source.split_dir is not None:
        from data_prep.dump import read_scene_global

        try:
            return partial(dump_arrays, read_scene_global(source.split_dir, args.scenario_id))
        except KeyError:
            raise ValueError(f"scenario {args.scenario_id} not found in {source.split_dir}") from None
    from flows.cli._data import count_scenes
    from flows.cli._progress import bar
    from flows.metrics.evaluate import iter_scenario_protos

    with bar(args, count_scenes(source), f"plot: looking for {args.scenario_id}") as progress:
        for scenario in iter_scenario_protos(source.files):
            if scenario.scenario_id == args.scenario_id:
                return partial(scenario_arrays, scenario)
            progress.update(1)
    raise ValueError(f"scenario {args.scenario_id} not found in {', '.join(source.given)}")
