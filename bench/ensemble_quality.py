"""Does the default ensemble of two trained members score at least their mean? (training quality, not a test)

Two pairs of the demo model shrunk to D = 32 (32 map segments, 16 agents), trained 150 steps each with
a cosine schedule ending at the last step, seeds (1, 2) and (3, 4), fixed before the aggregation
options were measured (docs/decisions.md, "Ensemble aggregation"). Validation: 48 synthetic scenes
(seed 12; training scenes seed 11), the same for members and ensembles, official metric code. The
ensemble is what `flows ensemble` writes without flags. Lower is better for minADE, minFDE and
MissRate. The model-with-itself invariant stays in tests/test_ensemble_metrics.py.

    .venv/bin/python bench/ensemble_quality.py      # writes bench/results/ensemble_quality.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from oracle import git_commit  # bench/ is the script's directory, so its modules import directly

from data_prep.synthetic_split import write_synthetic_split
from flows.config import load_config
from flows.ensemble.io import build_from_files, save_ensemble
from flows.ensemble.options import DEFAULT_AGGREGATION, DEFAULT_RANKING
from flows.evaluation.loaders import eval_loader
from flows.evaluation.loops import evaluate_loader
from flows.evaluation.predictors import load_predictor
from flows.io.atomic import atomic_write_text
from flows.train import fit

REPO = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPO / "configs" / "demo.yaml"
STEPS = 150
PAIRS = ((1, 2), (3, 4))
SHRINK = [
    "model.encoder.d_model=32", "model.encoder.ffn_dim=64", "model.encoder.num_heads=2", "model.encoder.num_layers=1",
    "model.prior.hidden_dim=32", "model.prior.decoder_channels=16", "model.field.hidden_dim=32",
    "model.field.num_heads=2", "model.field.time_embed_dim=16", "model.scoring.hidden_dim=32", "model.scoring.num_heads=2",
    "data.batch_size=8", "data.eval_batch_size=8", "data.num_workers=0", "data.max_agents=16", "data.max_map=32",
    "optim.warmup_steps=0", "optim.lr=3e-3", f"optim.total_steps={STEPS}", f"trainer.max_steps={STEPS}",
    "trainer.max_epochs=100", "trainer.limit_val_batches=0", "trainer.num_sanity_val_steps=0",
    "logger=csv", "callbacks=minimal", "trainer.accelerator=cpu", "callbacks.checkpoint.train_time_interval_min=0",
]
METRICS = ("minADE", "minFDE", "MissRate", "mAP", "soft_mAP")
LOWER_IS_BETTER = ("minADE", "minFDE", "MissRate")


def averages(path: Path, val: Path) -> dict[str, float]:
    """Official metric averages of any checkpoint kind on the validation split."""
    predictor = load_predictor(path)
    report = evaluate_loader(predictor, eval_loader(predictor, val, batch_size=8, num_workers=0))
    return {k: float(report["average"][k]) for k in METRICS}


def main(argv: list[str] | None = None) -> int:
    """Train the pairs, ensemble them, write and print the table."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", default=str(REPO / "bench" / "results" / "ensemble_quality.json"))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    code = git_commit()
    out: dict = {"bench": "ensemble_quality", "git": code, "steps": STEPS, "aggregation": DEFAULT_AGGREGATION,
                 "ranking": DEFAULT_RANKING, "pairs": {}}
    with tempfile.TemporaryDirectory(prefix="flows_ensq_") as tmp:
        root = Path(tmp)
        write_synthetic_split(root / "raw_train", root / "data" / "train", 48, seed=11, split="train")
        write_synthetic_split(root / "raw_val", root / "data" / "val", 48, seed=12, split="val")
        for pair in PAIRS:
            members = []
            for seed in pair:
                run = root / f"run{seed}"
                cfg = load_config(DEMO_CONFIG, [f"data.root={root / 'data'}", f"run.dir={run}", *SHRINK, f"seed={seed}"])
                members.append(fit(cfg).export)
            ens = save_ensemble(build_from_files(members), root / f"ens{pair[0]}{pair[1]}.ckpt")
            rows = {f"member seed {s}": averages(m, root / "data" / "val") for s, m in zip(pair, members, strict=True)}
            a, b = rows.values()
            mean = {k: (a[k] + b[k]) / 2 for k in METRICS}
            e = averages(ens, root / "data" / "val")
            at_least = {k: (e[k] <= mean[k] + 1e-9) if k in LOWER_IS_BETTER else (e[k] >= mean[k] - 1e-9) for k in METRICS}
            out["pairs"][f"{pair[0]},{pair[1]}"] = {**rows, "members_mean": mean, "ensemble": e, "ensemble_at_least_mean": at_least}
            print(f"seeds {pair}: " + "  ".join(f"{k} members' mean {mean[k]:.4f} ensemble {e[k]:.4f}"
                                                 f"{' +' if at_least[k] else ' -'}" for k in METRICS), flush=True)
    out["seconds"] = time.perf_counter() - t0
    atomic_write_text(Path(args.results), json.dumps(out, indent=2))
    print(f"wrote {args.results} ({out['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
