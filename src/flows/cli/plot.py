"""`flows plot`: one scenario's map, histories, ground truth and predicted modes to a PNG."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `plot` subcommand."""
    p = subparsers.add_parser("plot", help="draw a scenario with its predictions to a PNG")
    p.add_argument("--scenarios", nargs="+", required=True, help="Scenario TFRecord file(s)")
    p.add_argument("--predictions", required=True, help="predictions npz (global frame)")
    p.add_argument("--scenario-id", required=True)
    p.add_argument("--out", required=True, help="output PNG")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Find the scenario, draw it with its predictions, write the PNG atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from data_prep.tfrecord import TFRecordError
    from flows.io.atomic import atomic_write
    from flows.io.predictions import PredictionsError, read_predictions
    from flows.metrics.evaluate import iter_scenario_protos
    from flows.plotting.scene import draw_scene, scenario_arrays

    try:
        pred = read_predictions(args.predictions)
        scenario = next((s for s in iter_scenario_protos(args.scenarios) if s.scenario_id == args.scenario_id), None)
        if scenario is None:
            raise ValueError(f"scenario {args.scenario_id} not found in {', '.join(args.scenarios)}")
        rows = np.nonzero(pred["scenario_id"] == args.scenario_id)[0]
        if len(rows) == 0:
            raise ValueError(f"{args.predictions}: no predictions for scenario {args.scenario_id}")
        arrays = scenario_arrays(scenario, pred["object_id"][rows].tolist())
    except (PredictionsError, TFRecordError, ValueError, OSError) as err:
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
