"""`flows submit`: a WOMD motion-challenge submission (tar.gz of MotionChallengeSubmission shards).

Either `--ckpt C --data SPLIT_DIR|TFRECORD...` (predict, then package) or `--predictions P.npz --data
SPLIT_DIR|TFRECORD...` (package a predictions file; the data gives the tracks_to_predict). Every field the
2024+ challenge requires must be filled: account, method name, authors, affiliation, description,
the number of model parameters (counted from --ckpt: a single model's, an ensemble's summed over its
members), and the names of public models used for pre-training when there are any. A missing one
is refused, naming it.
"""

from __future__ import annotations

import argparse
import sys

from flows.cli._common import device_arg


def _bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "y"):
        return True
    if value in ("0", "false", "no", "n"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `submit` subcommand."""
    from flows.cli._data import add_data_arg

    p = subparsers.add_parser("submit", help="write a WOMD motion-challenge submission tar.gz", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output .tar.gz")
    p.add_argument("--predictions", help="predictions npz (global frame) to package")
    add_data_arg(p, "--data", "--scenarios", required=True,
                 help_suffix="; its scenes' tracks_to_predict are the targets (test-style files are fine)")
    p.add_argument("--ckpt", help="checkpoint to predict with; with --predictions, only counted for --num-model-parameters")
    p.add_argument("--account-name", required=True, help="the account's e-mail address (required)")
    p.add_argument("--method-name", required=True, help="the method's unique name on the leaderboard (required)")
    p.add_argument("--authors", nargs="*", default=[], help="author names (at least one required)")
    p.add_argument("--affiliation", default="", help="the authors' affiliation (required)")
    p.add_argument("--description", default="", help="a short description of the method (required)")
    p.add_argument("--method-link", default="", help="link to a paper or page on the method (optional)")
    p.add_argument("--uses-lidar", dest="uses_lidar_data", action="store_true", default=False,
                   help="the model uses lidar data (flows models do not: off unless given)")
    p.add_argument("--uses-camera", dest="uses_camera_data", action="store_true", default=False,
                   help="the model uses camera data (flows models do not: off unless given)")
    p.add_argument("--uses-lidar-data", dest="uses_lidar_data", type=_bool, metavar="true|false",
                   help="the same as --uses-lidar, as a value")
    p.add_argument("--uses-camera-data", dest="uses_camera_data", type=_bool, metavar="true|false",
                   help="the same as --uses-camera, as a value")
    p.add_argument("--uses-public-model-pretraining", type=_bool, default=None, metavar="true|false",
                   help="whether public (open-source) models were used for pre-training (default: true exactly "
                        "when --public-model-names are given)")
    p.add_argument("--public-model-names", nargs="*", default=[],
                   help="names of the public models used for pre-training (required when there were any)")
    p.add_argument("--num-model-parameters", default="",
                   help="number of model parameters (default with --ckpt: counted from it, summed over an "
                        "ensemble's members; required otherwise)")
    p.add_argument("--shards", type=int, default=1, help="number of proto files in the archive")
    p.add_argument("--batch-size", type=int, default=None, help="with --ckpt: scenes per batch")
    p.add_argument("--num-workers", type=int, default=None, help="with --ckpt: data loader workers")
    device_arg(p)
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


def _pretraining(args: argparse.Namespace) -> tuple[bool, str | None]:
    """(uses_public_model_pretraining, the problem with it or None)."""
    names = [n for n in args.public_model_names if n.strip()]
    uses = bool(names) if args.uses_public_model_pretraining is None else args.uses_public_model_pretraining
    if uses and not names:
        return uses, "--public-model-names is empty but --uses-public-model-pretraining is true: name the models"
    if names and not uses:
        return uses, "--public-model-names given but --uses-public-model-pretraining is false"
    return uses, None


def missing_field(args: argparse.Namespace) -> str | None:
    """The first required submission field left empty, as the flag that fills it (None when all are there)."""
    if not args.account_name.strip():
        return "--account-name"
    if not args.method_name.strip():
        return "--method-name"
    if not [a for a in args.authors if a.strip()]:
        return "--authors"
    for flag, value in (("--affiliation", args.affiliation), ("--description", args.description)):
        if not value.strip():
            return flag
    return None


def _problem(args: argparse.Namespace) -> str | None:
    """Why the arguments cannot make a submission (checked before anything is loaded), or None."""
    problem = _check_out(args.out)
    if problem is None and args.shards < 1:
        problem = f"--shards must be >= 1, got {args.shards}"
    if problem is None and (field := missing_field(args)):
        problem = f"{field} is empty: the challenge (2024+) requires it"
    if problem is None:
        problem = _pretraining(args)[1]
    if problem is None and not args.predictions and not args.ckpt:
        problem = "give --ckpt C (predict) or --predictions P.npz (package), with --data"
    if problem is None and not args.ckpt and not str(args.num_model_parameters).strip():
        problem = ("--num-model-parameters is empty: the challenge (2024+) requires it; give it, or --ckpt to "
                   "count it from the checkpoint")
    return problem


def run(args: argparse.Namespace) -> int:
    """Validate everything, then write the archive atomically; exit code 1 on invalid input, 2 on bad arguments."""
    from flows.cli._common import require_file

    problem = _problem(args)
    if problem is None:
        for flag in ("--ckpt", "--predictions"):
            value = getattr(args, flag[2:])
            if value and problem is None:
                try:
                    require_file(flag, value, "checkpoint file" if flag == "--ckpt" else "file")
                except FileNotFoundError as err:
                    problem = str(err)
    if problem is not None:
        print(f"flows submit: error: {problem}", file=sys.stderr)
        return 2
    from data_prep.shards import ShardError
    from data_prep.tfrecord import TFRecordError
    from flows.checkpoint.errors import CheckpointError
    from flows.cli._data import count_scenes, scenario_source, tracks_to_predict
    from flows.cli._progress import bar
    from flows.io.predictions import PredictionsError, read_predictions, validate_predictions
    from flows.io.submission import SubmissionMetadata, build_submissions, write_submission

    try:
        source = scenario_source(args.data, "--data")
        if args.predictions:
            pred = read_predictions(args.predictions)
            where = args.predictions
        else:
            from flows.cli.predict import predict_source

            pred = validate_predictions(predict_source(args, source), f"predictions of {args.ckpt}")
            where = f"predictions of {args.ckpt}"
        with bar(args, count_scenes(source), "submit: tracks_to_predict") as progress:
            required = tracks_to_predict(source, lambda: progress.update(1))
        parameters = str(args.num_model_parameters).strip()
        if not parameters:
            from flows.ensemble.parameters import count_parameters

            parameters = str(count_parameters(args.ckpt))
        meta = SubmissionMetadata(
            account_name=args.account_name, unique_method_name=args.method_name, authors=list(args.authors),
            affiliation=args.affiliation, description=args.description, method_link=args.method_link,
            uses_lidar_data=bool(args.uses_lidar_data), uses_camera_data=bool(args.uses_camera_data),
            uses_public_model_pretraining=_pretraining(args)[0],
            public_model_names=[n for n in args.public_model_names if n.strip()],
            num_model_parameters=parameters,
        )
        shards = build_submissions(pred, required, meta, num_shards=args.shards, source=where)
        write_submission(args.out, shards)
    except (PredictionsError, TFRecordError, ShardError, CheckpointError, ValueError, OSError) as err:
        print(f"flows submit: error: {err}", file=sys.stderr)
        return 1
    targets = sum(len(v) for v in required.values())
    print(f"wrote {args.out}: {len(required)} scenarios, {targets} targets, {len(shards)} shards, "
          f"{meta.num_model_parameters} model parameters")
    return 0
