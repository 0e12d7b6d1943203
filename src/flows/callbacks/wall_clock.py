"""Logs `time/elapsed_s`: the run's training wall time, summed over every launch (kept in checkpoints)."""

from __future__ import annotations

import time
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

KEY = "time/elapsed_s"


class WallClock(Callback):
    """Seconds since fit started plus those of earlier launches (restored from the resumed checkpoint)."""

    def __init__(self) -> None:
        self.before = 0.0  # seconds of earlier launches of this run
        self.start: float | None = None

    def elapsed(self) -> float:
        """Training wall time so far, every launch of the run included."""
        return self.before + (time.monotonic() - self.start if self.start is not None else 0.0)

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Start this launch's clock."""
        self.start = time.monotonic()

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        """Logged like the losses (every `log_every_n_steps`)."""
        pl_module.log(KEY, self.elapsed(), on_step=True, on_epoch=False, batch_size=1, rank_zero_only=True)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """The final value at the final step (the last periodic log may lie steps before it).

        Lightning's loggers index a row by the optimizer steps done before it minus one (the
        validation after 4 steps is row 3): the final row follows that."""
        if trainer.is_global_zero:
            for logger in trainer.loggers:
                logger.log_metrics({KEY: self.elapsed()}, step=max(trainer.global_step - 1, 0))

    def state_dict(self) -> dict[str, float]:
        """Saved into checkpoints: a resumed run goes on counting from here."""
        return {"elapsed_s": self.elapsed()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the time of the earlier launches."""
        self.before = float(state_dict.get("elapsed_s", 0.0))
