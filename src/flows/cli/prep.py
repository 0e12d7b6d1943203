"""`flows prep`: WOMD TFRecords -> shards + manifest; `flows prep dump` / `flows prep merge`."""

from __future__ import annotations

import argparse
import json
import sys

DESCRIPTION = """\
Prepare one split of WOMD Scenario TFRecords into memory-mapped shards + manifest.json:

  flows prep --input 'DIR/*.tfrecord*' --output data/val --split val [--workers N]
             [--shard-index i --num-shards n] [--on-error skip|fail] [--scenes-per-shard K]

A re-run skips finished shards (checked by sha256, made from the same input bytes with the same
settings) and redoes any other. An output directory holding files prep did not write is refused
unless --overwrite (they are left untouched; prep only ever deletes names it writes itself). With --num-shards n,
run the n jobs (--shard-index 0..n-1, e.g. a SLURM array); the last one to finish merges their
partial manifests into manifest.json (or run `flows prep merge`).

Sub-commands:
  flows prep dump --data DIR --scenario-id ID --out scene.npz
        write one prepared scene back in its scenario's global frame (keys: see data_prep.dump)
  flows prep merge --output DIR --num-shards n
        merge the n jobs' partial manifests into manifest.json
"""


def _run(args: argparse.Namespace) -> int:
    from data_prep.prep import PrepError, run_prep
    from flows.cli._progress import progress_enabled

    missing = [flag for flag, value in (("--input", args.input), ("--output", args.output),
                                        ("--split", args.split)) if value is None]
    if missing:
        print(f"flows prep: missing {', '.join(missing)} (see `flows prep --help`)", file=sys.stderr)
        return 2
    try:
        summary = run_prep(
            args.input, args.output, args.split, workers=args.workers, shard_index=args.shard_index,
            num_shards=args.num_shards, on_error=args.on_error, scenes_per_shard=args.scenes_per_shard,
            max_map_segments=args.max_map_segments, progress=progress_enabled(args), overwrite=args.overwrite,
        )
    except PrepError as exc:
        print(f"flows prep: {exc}", file=sys.stderr)
        return 1
    manifest = summary.pop("manifest", None)
    if manifest is not None:
        summary.update(num_scenes=manifest["num_scenes"], num_targets=manifest["num_targets"],
                       num_shards_written=len(manifest["shards"]),
                       num_skipped_records=manifest["num_skipped_records"])
    print(json.dumps(summary, indent=1))
    return 0


def _dump(args: argparse.Namespace) -> int:
    from data_prep.dump import dump_scene
    from data_prep.shards import ShardError

    try:
        out = dump_scene(args.data, args.scenario_id, args.out)
    except (ShardError, KeyError) as exc:
        print(f"flows prep dump: {exc}", file=sys.stderr)
        return 1
    print(out)
    return 0


def _merge(args: argparse.Namespace) -> int:
    from data_prep.prep import PrepError, merge_manifests

    try:
        print(merge_manifests(args.output, args.num_shards))
    except PrepError as exc:
        print(f"flows prep merge: {exc}", file=sys.stderr)
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `flows prep` (with `dump` and `merge`)."""
    p = subparsers.add_parser(
        "prep", help="WOMD TFRecords -> shards + manifest (also: prep dump, prep merge)",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--input", help="glob of TFRecord files of Scenario protos (quote it)")
    p.add_argument("--output", help="output directory of the split")
    p.add_argument("--split", choices=["train", "val", "test"], help="train / val (with ground truth) / test (history only)")
    p.add_argument("--workers", type=int, default=1, help="processes (one input file each)")
    p.add_argument("--shard-index", type=int, default=0, help="this job's index in [0, --num-shards)")
    p.add_argument("--num-shards", type=int, default=1, help="number of jobs the inputs are split across")
    p.add_argument("--on-error", choices=["skip", "fail"], default="fail",
                   help="corrupt record: skip it (logged in the manifest) or stop (default)")
    p.add_argument("--scenes-per-shard", type=int, default=None,
                   help="cut an input file into shards of this many scenes (default: one shard per file)")
    p.add_argument("--max-map-segments", type=int, default=1024, help="map segments kept per scene, nearest the targets first (default 1024)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (it is off anyway when stdout is not a terminal)")
    p.add_argument("--overwrite", action="store_true",
                   help="prep into a directory that holds files prep did not write (they are left untouched)")
    p.set_defaults(func=_run)
    sub = p.add_subparsers(dest="prep_command", metavar="{dump,merge}")
    d = sub.add_parser("dump", help="one prepared scene back in the global frame, as npz")
    d.add_argument("--data", required=True, help="prepared split directory (with manifest.json)")
    d.add_argument("--scenario-id", required=True, help="the scene to write (its scenario_id)")
    d.add_argument("--out", required=True, help="output .npz")
    d.set_defaults(func=_dump)
    m = sub.add_parser("merge", help="merge the partial manifests of --num-shards jobs")
    m.add_argument("--output", required=True, help="the split directory the jobs wrote")
    m.add_argument("--num-shards", type=int, required=True, help="the --num-shards the jobs ran with")
    m.set_defaults(func=_merge)
