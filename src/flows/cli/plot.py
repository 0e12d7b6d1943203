"""`flows plot --scenarios TFRECORD... --predictions NPZ (--scenario-id ID... | --all | --worst-k N) (--out PNG | --out-dir DIR)`:
scenes with their predicted modes, one panel per target in metres around it.

--out-dir writes DIR/<scenario_id>.png per scene and DIR/gallery.json, DIR/gallery.md (the scenes in
order with their mean minADE / minFDE over targets); --worst-k ranks scenes by --rank-by (default
minFDE, worst first). --out writes one scene (one --scenario-id) to a PNG."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `plot` subcommand."""
    p = subparsers.add_parser("plot", help="draw scenarios with their predictions (one PNG, or a gallery)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenarios", nargs="+", required=True, help="Scenario TFRecord file(s)")
    p.add_argument("--predictions", required=True, help="predictions npz (global frame)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--scenario-id", nargs="+", metavar="ID", help="the scenario(s) to draw")
    which.add_argument("--all", action="store_true", help="every scenario that has predictions")
    which.add_argument("--worst-k", type=int, metavar="N", help="the N scenarios with the largest error (--rank-by)")
    p.add_argument("--rank-by", choices=("minFDE", "minADE"), default="minFDE",
                   help="--worst-k: the scene error (mean over its targets) to rank by (default minFDE)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", help="output PNG (one --scenario-id)")
    where.add_argument("--out-dir", help="gallery directory: <scenario_id>.png per scene, gallery.json, gallery.md")
    p.set_defaults(func=run)


def _fail(message: str) -> int:
    print(f"flows plot: error: {message}", file=sys.stderr)
    return 1


def run(args: argparse.Namespace) -> int:
    """Stream the scenarios once, keep the chosen ones, draw them."""
    import numpy as np

    from data_prep.tfrecord import TFRecordError
    from flows.io.predictions import PredictionsError, read_predictions
    from flows.metrics.evaluate import iter_scenario_protos
    from flows.plotting.gallery import Selection, write_gallery, write_scene_png
    from flows.plotting.view import from_scenario

    if args.out and (not args.scenario_id or len(args.scenario_id) != 1):
        return _fail("--out writes one scene: give one --scenario-id, or --out-dir for a gallery")
    if args.worst_k is not None and args.worst_k < 1:
        return _fail(f"--worst-k must be >= 1, got {args.worst_k}")
    selection = Selection(ids=args.scenario_id or (), everything=args.all, worst_k=args.worst_k or 0,
                          rank_by=args.rank_by)
    try:
        pred = read_predictions(args.predictions)
        rows_of: dict[str, list[int]] = {}
        for i, sid in enumerate(pred["scenario_id"].tolist()):
            rows_of.setdefault(str(sid), []).append(i)
        for sid in selection.ids:
            if sid not in rows_of:
                return _fail(f"{args.predictions}: no predictions for scenario {sid}")
        found: set[str] = set()
        for scenario in iter_scenario_protos(args.scenarios):
            sid = str(scenario.scenario_id)
            if sid not in rows_of or not selection.wants(sid):
                continue
            rows = np.asarray(rows_of[sid])
            found.add(sid)
            selection.offer(from_scenario(scenario, pred["object_id"][rows].tolist(), pred["trajectory"][rows],
                                          pred["score"][rows]))
    except (PredictionsError, TFRecordError, ValueError, OSError) as err:
        return _fail(str(err))
    missing = selection.missing()
    if missing:
        return _fail(f"scenario {', '.join(missing)} not found in {', '.join(args.scenarios)}")
    unmatched = len(set(rows_of) - found)
    if (args.all or args.worst_k) and unmatched:
        print(f"flows plot: {unmatched} scenario(s) of {args.predictions} are not in --scenarios (not drawn)",
              file=sys.stderr)
    groups = selection.groups()
    if not groups:
        return _fail(f"no scenario of {args.predictions} found in {', '.join(args.scenarios)}")
    if args.out:
        (entry,) = groups["selected"]
        write_scene_png(entry, args.out, title=f"scenario {entry.scenario_id}: {entry.targets} targets")
        print(f"wrote {args.out}")
        return 0
    index = write_gallery(groups, args.out_dir)
    count = sum(len(v) for v in groups.values())
    print(f"wrote {count} scene(s) to {args.out_dir} (index: {index})")
    return 0
