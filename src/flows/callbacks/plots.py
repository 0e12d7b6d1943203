"""Panels of fixed validation scenes each validation epoch: one per target, drawn by `flows.plotting.scene`.

The scenes are the first ones of the (in-order) validation loader, so every epoch shows the same
scenes. Drawn in each target's frame from the batch itself (tokens' poses + local-frame features)
by `scene_figure`, the drawer `flows plot` and `flows report` use.
Saved as `plots/val_epoch{E:03d}.png` (and `plots/val_latest.png`) and logged to TensorBoard / wandb when present.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback

from flows.io.atomic import atomic_write
from flows.plotting.scene import scene_figure, target_panels
from flows.plotting.view import from_batch


def save_grid(batch: dict, out: dict, path: str | os.PathLike, num_scenes: int, title: str = "",
              max_panels: int = 8) -> Path:
    """The targets of the first `num_scenes` scenes (at most `max_panels` panels) into one PNG at `path` (atomic)."""
    views = [from_batch(batch, out, b) for b in range(min(num_scenes, int(batch["target_mask"].shape[0])))]
    fig = scene_figure(target_panels(views, max_panels), columns=4, title=title or None)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    path = Path(path)
    with atomic_write(path) as handle:
        handle.write(buf.getvalue())
    return path


class PredictionPlots(Callback):
    """Plots the first validation batch's first `num_scenes` scenes every `every_n_epochs` epochs (rank 0)."""

    def __init__(self, directory: str | os.PathLike, num_scenes: int = 4, every_n_epochs: int = 1,
                 max_panels: int = 8) -> None:
        self.directory = Path(directory)
        self.num_scenes, self.every_n_epochs = num_scenes, max(1, every_n_epochs)
        self.max_panels = max_panels
        self.saved: list[Path] = []

    def on_validation_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any,
                                batch: Any, batch_idx: int, dataloader_idx: int = 0) -> None:
        """Draw from the first batch and its predictions."""
        if batch_idx != 0 or dataloader_idx != 0 or trainer.sanity_checking or not trainer.is_global_zero:
            return
        if trainer.current_epoch % self.every_n_epochs != 0 or not isinstance(outputs, dict) or "trajectory" not in outputs:
            return
        epoch = trainer.current_epoch
        path = save_grid(batch, outputs, self.directory / f"val_epoch{epoch:03d}.png", self.num_scenes,
                         title=f"validation, epoch {epoch}, step {trainer.global_step}", max_panels=self.max_panels)
        with atomic_write(self.directory / "val_latest.png") as handle:
            handle.write(path.read_bytes())
        self.saved.append(path)
        log_figure(trainer, path)


def log_figure(trainer: pl.Trainer, path: Path, key: str = "val/predictions") -> None:
    """The PNG at `path` to every logger that takes images (TensorBoard: add_image; wandb: log_image)."""
    from lightning.pytorch.loggers import TensorBoardLogger

    for logger in trainer.loggers:
        if isinstance(logger, TensorBoardLogger):
            import matplotlib.image as mpimg

            image = mpimg.imread(str(path))[..., :3]  # [H, W, 3] floats in [0, 1]
            logger.experiment.add_image(key, image, global_step=trainer.global_step, dataformats="HWC")
            logger.experiment.flush()
            continue
        log_image = getattr(logger, "log_image", None)
        if callable(log_image):
            log_image(key=key, images=[str(path)], step=trainer.global_step)
