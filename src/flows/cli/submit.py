"""`flows submit`: a WOMD motion-challenge submission (tar.gz of MotionChallengeSubmission shards)."""

from __future__ import annotations

import argparse
import sys


def _bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "y"):
        return True
    if value in ("0", "false", "no", "n"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `submit` subcommand."""
    p = subparsers.add_parser("submit", help="write a WOMD motion-challenge submission tar.gz")
    p.add_argument("--out", required=True, help="output .tar.gz")
    p.add_argument("--predictions", help="predictions npz (global frame); needs --scenarios")
    p.add_argument("--scenarios", nargs="+", help="Scenario TFRecords defining the tracks_to_predict")
    p.add_argument("--ckpt", help="checkpoint to predict with (with --data)")
    p.add_argument("--data", help="prepared split directory (with --ckpt)")
    p.add_argument("--account-name", required=True)
    p.add_argument("--method-name", required=True)
    p.add_argument("--authors", nargs="*", default=[])
    p.add_argument("--affiliation", default="")
    p.add_argument("--description", default="")
    p.add_argument("--method-link", default="")
    p.add_argument("--uses-lidar-data", type=_bool, default=False)
    p.add_argument("--uses-camera-data", type=_bool, default=False)
    p.add_argument("--uses-public-model-pretraining", type=_bool, default=False)
    p.add_argument("--num-model-parameters", default="")
    p.add_argument("--shards", type=int, default=1, help="number of proto files in the archive")
    p.set_defaults(func=run)


def _check_out(out: str) -> str | None:
    """Why `--out` cannot be written as a file (a directory, a missing or read-only parent), or None."""
    import os
    from pathlib import Path

    path = Path(out)
    if path.is_dir():
        return f"--out {out} is a directory; expected the path of the .tar.gz to write"
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        return f"--out {out}: {parent} is a file, not a directory"
    if parent.is_dir() and not os.access(parent, os.W_OK | os.X_OK):
        return f"--out {out}: the directory {parent} is not writable"
    return None


def _required_from_split(data_dir: str) -> dict[str, list[int]]:
    from data_prep.shards import open_split

    split = open_split(data_dir)
    required = {}
    for i in range(len(split)):
        rec = split[i]
        required[str(rec["scenario_id"])] = [int(x) for x in rec["track_ids"][rec["target_index"]]]
    return required


def run(args: argparse.Namespace) -> int:
    """Validate everything, then write the archive atomically; exit code 1 on invalid input."""
    from data_prep.tfrecord import TFRecordError
    from flows.io.predictions import PredictionsError, read_predictions, validate_predictions
    from flows.io.submission import (
        SubmissionMetadata,
        build_submissions,
        required_from_scenarios,
        write_submission,
    )
    from flows.metrics.evaluate import iter_scenario_protos

    problem = _check_out(args.out)
    if problem is None and args.shards < 1:
        problem = f"--shards must be >= 1, got {args.shards}"
    for flag, value in (("--account-name", args.account_name), ("--method-name", args.method_name)):
        if problem is None and not value.strip():
            problem = f"{flag} is empty: the challenge server needs it"
    if problem is not None:
        print(f"flows submit: error: {problem}", file=sys.stderr)
        return 2
    try:
        if args.predictions and args.scenarios and not (args.ckpt or args.data):
            pred = read_predictions(args.predictions)
            source = args.predictions
            required = required_from_scenarios(iter_scenario_protos(args.scenarios))
        elif args.ckpt and args.data and not (args.predictions or args.scenarios):
            try:
                from flows.evaluation import predict_split
            except ImportError as err:
                print(f"flows submit: error: --ckpt needs flows.evaluation.predict_split ({err})", file=sys.stderr)
                return 1
            source = f"predictions of {args.ckpt}"
            pred = validate_predictions(predict_split(args.ckpt, args.data), source)
            required = _required_from_split(args.data)
        else:
            print("flows submit: error: give either --predictions P.npz --scenarios FILE... or --ckpt C --data DIR",
                  file=sys.stderr)
            return 2
        meta = SubmissionMetadata(
            account_name=args.account_name, unique_method_name=args.method_name, authors=list(args.authors),
            affiliation=args.affiliation, description=args.description, method_link=args.method_link,
            uses_lidar_data=args.uses_lidar_data, uses_camera_data=args.uses_camera_data,
            uses_public_model_pretraining=args.uses_public_model_pretraining,
            num_model_parameters=str(args.num_model_parameters),
        )
        shards = build_submissions(pred, required, meta, num_shards=args.shards, source=source)
        write_submission(args.out, shards)
    except (PredictionsError, TFRecordError, ValueError, OSError) as err:
        print(f"flows submit: error: {err}", file=sys.stderr)
        return 1
    targets = sum(len(v) for v in required.values())
    print(f"wrote {args.out}: {len(required)} scenarios, {targets} targets, {len(shards)} shards")
    return 0
