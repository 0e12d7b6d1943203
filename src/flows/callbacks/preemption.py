"""SIGTERM / SIGUSR1 (SLURM pre-emption) / SIGINT (Ctrl-C): write last.ckpt at the next batch boundary,
then stop cleanly (`flows fit` then exits with 128 + the signal number, e.g. 143 for SIGTERM).

The handler only sets a flag; the checkpoint is written from `on_train_batch_end`, where the
loop state is consistent, so resuming from it continues with the next batch (nothing lost or
repeated). Under DDP the ranks agree on the flag (any rank signalled -> all save and stop).
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities.rank_zero import rank_zero_info, rank_zero_warn


class PreemptionCheckpoint(Callback):
    """Save `path` and set `trainer.should_stop` once one of `signals` arrived."""

    def __init__(self, path: str | os.PathLike, signals: list[str], requeue: bool = False) -> None:
        self.path = Path(path)
        self.signal_names = list(signals)
        self.requeue = requeue
        self.received: int | None = None
        self.saved = False
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if signum == signal.SIGINT and self.received == signal.SIGINT and not self.saved:
            raise KeyboardInterrupt  # a second Ctrl-C before the save: stop at once
        self.received = signum
        prev = self._previous.get(signum)
        if callable(prev) and prev not in (signal.default_int_handler,):
            prev(signum, frame)

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        """Install the handlers (before Lightning's, which chain to ours)."""
        if stage != "fit":
            return
        for name in self.signal_names:
            signum = getattr(signal, name, None)
            if signum is None:
                raise ValueError(f"callbacks.preemption.signals: unknown signal {name!r}")
            self._previous[signum] = signal.getsignal(signum)
            signal.signal(signum, self._handler)

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        """Restore the previous handlers."""
        for signum, prev in self._previous.items():
            if prev is not None:
                signal.signal(signum, prev)
        self._previous = {}

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        """Checkpoint and stop if any rank got the signal."""
        flag = self.received is not None
        if trainer.world_size > 1:
            flag = trainer.strategy.reduce_boolean_decision(flag, all=False)
        if not flag or self.saved:
            return
        trainer.save_checkpoint(str(self.path))
        self.saved = True
        trainer.should_stop = True
        rank_zero_info(f"signal {self.received}: saved {self.path} at step {trainer.global_step}; stopping")
        if self.requeue and trainer.is_global_zero:
            self._requeue()

    @staticmethod
    def _requeue() -> None:
        job = os.environ.get("SLURM_JOB_ID")
        if os.environ.get("SLURM_ARRAY_JOB_ID"):
            job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ.get('SLURM_ARRAY_TASK_ID', '')}"
        if not job:
            rank_zero_warn("callbacks.preemption.requeue: not a SLURM job; not requeued")
            return
        result = subprocess.run(["scontrol", "requeue", job], check=False)
        rank_zero_info(f"scontrol requeue {job}: exit code {result.returncode}")
