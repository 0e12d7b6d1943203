"""`flows ensemble --out ens.ckpt MEMBER.ckpt ... [--weights w1,w2,...] [--aggregation nms|cluster]
[--ranking selection|confidence|mix]`: one ensemble file.

The file holds every member's evaluation weights, resolved config and normalisation statistics;
every command that takes `--ckpt` accepts it. Members must share the data schema and the
normalisation statistics (a difference is an error naming the member file).
"""

from __future__ import annotations

import argparse

from flows.cli._common import comma_list, guarded
from flows.ensemble import options

_weights = comma_list(float, "numbers")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `ensemble` subcommand."""
    p = subparsers.add_parser("ensemble", help="assemble trained checkpoints into one ensemble checkpoint",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("members", nargs="+", metavar="MEMBER.ckpt", help="training, exported or ensemble checkpoints")
    p.add_argument("--out", required=True, help="ensemble checkpoint to write (atomically)")
    p.add_argument("--weights", type=_weights, default=None, metavar="w1,w2,...",
                   help="one non-negative weight per member file (default: equal)")
    p.add_argument("--aggregation", choices=options.AGGREGATIONS, default=options.DEFAULT_AGGREGATION,
                   help="pooled candidates -> 6 by adaptive NMS or score-weighted endpoint clustering "
                        f"(default {options.DEFAULT_AGGREGATION})")
    p.add_argument("--ranking", choices=options.RANKINGS, default=options.DEFAULT_RANKING,
                   help="what orders the pooled candidates: each member's softmax of its selection logits, of its "
                        "confidence logits, or mix (the member's selection order valued by its sorted confidence "
                        f"masses); default {options.DEFAULT_RANKING}; probabilities are the confidence masses in every case")
    p.add_argument("--merge-tol", type=float, default=options.DEFAULT_MERGE_TOL,
                   help="metres (RMS over the trajectory): candidates of different members closer than this are one "
                        f"(default {options.DEFAULT_MERGE_TOL:g})")
    p.add_argument("--stacking", choices=options.STACKING, default=options.DEFAULT_STACKING,
                   help="how members of one architecture run: always = one pass over their stacked leaf layers and "
                        "the member-folded batch, never = member by member, auto = stacked on CUDA, on CPU in chunks "
                        f"of at most 8 folded scenes (default {options.DEFAULT_STACKING}); saved in the file, same results")
    p.add_argument("--steps", type=int, default=None, help="inference steps (default: the first member's)")
    p.add_argument("--tau", type=float, default=None, help="anchor temperature (default: the first member's)")
    p.set_defaults(func=guarded("ensemble", _run))


def _run(args: argparse.Namespace) -> int:
    import os

    from flows.cli._common import require_file

    for member in args.members:
        require_file("member", member, "checkpoint file")  # before torch is imported
    from flows.checkpoint.errors import CheckpointError
    from flows.ensemble.io import build_from_files, save_ensemble

    out = os.path.realpath(args.out)
    for member in args.members:
        if os.path.realpath(member) == out:
            # the ensemble file would replace the member it was built from
            raise CheckpointError(f"--out {args.out} is one of the members ({member}); write the ensemble elsewhere")
    payload = build_from_files(args.members, args.weights, aggregation=args.aggregation, ranking=args.ranking, merge_tol=args.merge_tol,
                               steps=args.steps, tau=args.tau, stacking=args.stacking)
    path = save_ensemble(payload, args.out)
    _warn_identical(payload["members"])
    print(f"ensemble of {len(payload['members'])} members -> {path}")
    for record, w in zip(payload["members"], payload["weights"], strict=True):
        print(f"  {w:.4f}  {record['source']}")
    print(f"aggregation: {payload['aggregation']['method']} ranked by {payload['aggregation']['ranking']}, stacking: {payload['stacking']}, "
          f"inference: {payload['inference']}")
    return 0


def _warn_identical(records: list[dict]) -> None:
    """A warning on stderr for every pair of members with identical weights (the ensemble gains nothing from the copy)."""
    import sys

    from flows.ensemble.parameters import identical_pairs

    for i, j in identical_pairs(records):
        print(f"flows ensemble: warning: members {i + 1} ({records[i]['source']}) and {j + 1} ({records[j]['source']}) "
              "have identical weights: the copy only changes the weighting, it adds no second opinion", file=sys.stderr)
