"""`flows plot --scenarios SPLIT_DIR|TFRECORD... --predictions NPZ (--scenario-id ID... | --all | --worst-k N)
(--out PNG | --out-dir DIR)`: scenes with their predicted modes, one panel per target in metres around it,
from a prepared split or the scenario TFRecords.

--out-dir writes DIR/<scenario_id>.png per scene and DIR/gallery.json, DIR/gallery.md (the scenes in
order with their mean minADE / minFDE over targets); --worst-k ranks scenes by --rank-by (default
minFDE, worst first). --out writes one scene (one --scenario-id) to a PNG."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `plot` subcommand."""
    from flows.cli._data import add_data_arg

    p = subparsers.add_parser("plot", help="draw scenarios with their predictions (one PNG, or a gallery)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_data_arg(p, "--scenarios", "--data", required=True)
    p.add_argument("--predictions", required=True, help="predictions npz (global frame)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--scenario-id", nargs="+", metavar="ID", help="the scenario(s) to draw (their scenario_id)")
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
    """Stream the scenes once, keep the chosen ones, draw them."""
    import numpy as np

    from data_prep.shards import ShardError
    from data_prep.tfrecord import TFRecordError
    from flows.cli._data import scenario_source
    from flows.cli._progress import tracker
    from flows.io.predictions import PredictionsError, read_predictions
    from flows.plotting.gallery import Selection, write_gallery, write_scene_png

    if args.out and (not args.scenario_id or len(args.scenario_id) != 1):
        return _fail("--out writes one scene: give one --scenario-id, or --out-dir for a gallery")
    if args.worst_k is not None and args.worst_k < 1:
        return _fail(f"--worst-k must be >= 1, got {args.worst_k}")
    selection = Selection(ids=args.scenario_id or (), everything=args.all, worst_k=args.worst_k or 0,
                          rank_by=args.rank_by)
    try:
        source = scenario_source(args.scenarios, "--scenarios")
        pred = read_predictions(args.predictions)
        rows_of: dict[str, list[int]] = {}
        for i, sid in enumerate(pred["scenario_id"].tolist()):
            rows_of.setdefault(str(sid), []).append(i)
        for sid in selection.ids:
            if sid not in rows_of:
                return _fail(f"{args.predictions}: no predictions for scenario {sid}")

        def predictions_of(sid: str) -> tuple[list[int], Any, Any]:
            rows = np.asarray(rows_of[sid])
            return pred["object_id"][rows].tolist(), pred["trajectory"][rows], pred["score"][rows]

        found: set[str] = set()
        for view in _views(args, source, selection, rows_of, predictions_of):
            found.add(view.scenario_id)
            selection.offer(view)
    except (PredictionsError, TFRecordError, ShardError, ValueError, OSError) as err:
        return _fail(str(err))
    missing = selection.missing()
    if missing:
        return _fail(f"scenario {', '.join(missing)} not found in {' '.join(source.given)}")
    unmatched = len(set(rows_of) - found)
    if (args.all or args.worst_k) and unmatched:
        print(f"flows plot: {unmatched} scenario(s) of {args.predictions} are not in --scenarios (not drawn)",
              file=sys.stderr)
    groups = selection.groups()
    if not groups:
        return _fail(f"no scenario of {args.predictions} found in {' '.join(source.given)}")
    if args.out:
        (entry,) = groups["selected"]
        write_scene_png(entry, args.out, title=f"scenario {entry.scenario_id}: {entry.targets} targets")
        print(f"wrote {args.out}")
        return 0
    index = write_gallery(groups, args.out_dir, track=tracker(args))
    count = sum(len(v) for v in groups.values())
    print(f"wrote {count} scene(s) to {args.out_dir} (index: {index})")
    return 0


def _views(args: argparse.Namespace, source, selection, rows_of: dict[str, list[int]], predictions_of) -> Iterator:
    """The SceneView of every scene the selection may keep, from the prepared split or the TFRecords (a bar over
    the scan); only the named scenes are read when the selection names them."""
    from flows.cli._data import count_scenes
    from flows.cli._progress import bar
    from flows.plotting.view import from_dump, from_scenario

    named_only = not (selection.everything or selection.worst_k or selection.random_k)
    if source.split_dir is not None:
        from data_prep.dump import read_scene_global, scene_to_global
        from data_prep.shards import open_split

        if named_only:  # each one found through the split's index (its shard's sha256 checked)
            with bar(args, len(selection.ids), "plot: reading scenes") as progress:
                for sid in selection.ids:
                    try:
                        scene = read_scene_global(source.split_dir, sid)
                    except KeyError:
                        continue  # reported as not found
                    yield from_dump(scene, *predictions_of(sid))
                    progress.update(1)
            return
        split = open_split(source.split_dir)
        with bar(args, len(split), "plot: reading scenes") as progress:
            for i, sid in enumerate(split.scenario_ids):
                if sid in rows_of and selection.wants(sid):
                    yield from_dump(scene_to_global(split.get(i, exact=True)), *predictions_of(sid))
                progress.update(1)
        return
    from flows.metrics.evaluate import iter_scenario_protos

    wanted = set(selection.ids)
    with bar(args, count_scenes(source), "plot: reading scenes") as progress:
        for scenario in iter_scenario_protos(source.files):
            sid = str(scenario.scenario_id)
            if sid in rows_of and selection.wants(sid):
                yield from_scenario(scenario, *predictions_of(sid))
                wanted.discard(sid)
            progress.update(1)
            if named_only and not wanted:
                break  # every named scene found: the rest of the files need not be read
