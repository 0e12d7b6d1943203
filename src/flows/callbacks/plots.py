"""PNG grid of fixed validation scenes each validation epoch: map, histories, ground truth, 6 modes.

The scenes are the first ones of the (in-order) validation loader, so every epoch shows the same
scenes. Drawn in the scene frame from the batch itself (tokens' poses + local-frame features) by
`flows.plotting.scene.draw_scene`, the drawer `flows plot` uses.
Saved as `plots/val_epoch{E:03d}.png` (and `plots/val_latest.png`) and logged to wandb when present.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
from lightning.pytorch.callbacks import Callback

from flows.io.atomic import atomic_write
from flows.plotting.scene import batch_arrays, draw_scene


def draw_batch_scene(ax: Any, batch: dict, out: dict, b: int) -> None:
    """Draw scene `b` of `batch` with predictions `out` (model.predict output): flows.plotting.scene.draw_scene."""
    arrays = batch_arrays(batch, out, b)
    draw_scene(ax, **arrays, title=str(batch["scenario_id"][b])[:24], colorbar=False)
    points = [arrays["gt_future"][arrays["gt_valid"]], arrays["modes"].reshape(-1, 2)]
    xy = np.concatenate(points) if sum(len(p) for p in points) else np.zeros((0, 2))
    if len(xy):
        (x0, y0), (x1, y1) = xy.min(0), xy.max(0)
        half = max(x1 - x0, y1 - y0) / 2 + 10
        ax.set_xlim((x0 + x1) / 2 - half, (x0 + x1) / 2 + half)
        ax.set_ylim((y0 + y1) / 2 - half, (y0 + y1) / 2 + half)
    ax.title.set_fontsize(6)
    ax.tick_params(labelsize=4)


def save_grid(batch: dict, out: dict, path: str | os.PathLike, num_scenes: int, title: str = "") -> Path:
    """Draw the first `num_scenes` scenes into one PNG at `path` (written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(num_scenes, int(batch["target_mask"].shape[0]))
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 3 * rows), squeeze=False, dpi=150)
    for i, ax in enumerate(np.asarray(axes).flatten()):
        if i < n:
            draw_batch_scene(ax, batch, out, i)
        else:
            ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_write(path) as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)
    return path


class PredictionPlots(Callback):
    """Plots the first validation batch's first `num_scenes` scenes every `every_n_epochs` epochs (rank 0)."""

    def __init__(self, directory: str | os.PathLike, num_scenes: int = 4, every_n_epochs: int = 1) -> None:
        self.directory = Path(directory)
        self.num_scenes, self.every_n_epochs = num_scenes, max(1, every_n_epochs)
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
                         title=f"epoch {epoch}, step {trainer.global_step}")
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
