"""PNG grid of fixed validation scenes each validation epoch: map, histories, ground truth, 6 modes.

The scenes are the first ones of the (in-order) validation loader, so every epoch shows the same
scenes. Drawn in the scene frame from the batch itself (tokens' poses + local-frame features).
Saved as `plots/val_epoch{E:03d}.png` (and `plots/val_latest.png`) and logged to wandb when present.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from flows.io.atomic import atomic_write
from flows.model.frames import gather_target_pose


def _to_scene(local_xy: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """local_xy [..., P, 2] in the frame of pose [..., 3] -> scene frame."""
    c, s = torch.cos(pose[..., 2])[..., None], torch.sin(pose[..., 2])[..., None]
    x, y = local_xy[..., 0], local_xy[..., 1]
    return torch.stack([pose[..., None, 0] + c * x - s * y, pose[..., None, 1] + s * x + c * y], -1)


def draw_scene(ax: Any, batch: dict, out: dict, b: int) -> None:
    """Draw scene `b` of `batch` with predictions `out` (model.predict output) on matplotlib axes `ax`."""
    mp = batch["map_pose"][b].float().cpu()  # [M, 3]
    mf = batch["map_features"][b, ..., :2].float().cpu()  # [M, P, 2] segment frame
    mv = batch["map_point_valid"][b].cpu()
    mm = batch["map_mask"][b].cpu()
    seg = _to_scene(mf, mp)
    for m in torch.nonzero(mm).flatten().tolist():
        pts = seg[m][mv[m]].numpy()
        if len(pts) > 1:
            ax.plot(pts[:, 0], pts[:, 1], color="0.75", lw=0.6, zorder=1)
    ap = batch["agent_pose"][b].float().cpu()
    af = batch["agent_features"][b, ..., :2].float().cpu()  # [A, 11, 2] agent frame
    av = batch["agent_valid"][b].cpu()
    hist = _to_scene(af, ap)
    for a in torch.nonzero(batch["agent_mask"][b].cpu()).flatten().tolist():
        pts = hist[a][av[a]].numpy()
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], color="tab:blue", lw=1.0, zorder=2)
            ax.scatter(pts[-1:, 0], pts[-1:, 1], s=4, color="tab:blue", zorder=3)
    tpose = gather_target_pose(batch["agent_pose"][b : b + 1], batch["target_index"][b : b + 1])[0].float().cpu()  # [N, 3]
    gt = _to_scene(batch["target_future"][b].float().cpu(), tpose)  # [N, T, 2]
    gv = batch["target_future_valid"][b].cpu()
    traj = out["trajectory"][b].float().cpu()  # [N, 6, T, 2]
    prob = out["score"][b].float().cpu()  # [N, 6]
    pred = _to_scene(traj.flatten(1, 2), tpose).reshape(traj.shape)
    xs, ys = [], []
    for n in torch.nonzero(batch["target_mask"][b].cpu()).flatten().tolist():
        for k in range(pred.shape[1]):
            p = float(prob[n, k])
            ax.plot(pred[n, k, :, 0], pred[n, k, :, 1], color="tab:orange", alpha=0.25 + 0.75 * p, lw=1.0, zorder=4)
            ax.text(float(pred[n, k, -1, 0]), float(pred[n, k, -1, 1]), f"{p:.2f}", fontsize=4, color="tab:orange")
        g = gt[n][gv[n]].numpy()
        if len(g):
            ax.plot(g[:, 0], g[:, 1], color="tab:green", lw=1.2, zorder=5)
            xs.extend(g[:, 0].tolist())
            ys.extend(g[:, 1].tolist())
        xs.extend(pred[n, :, :, 0].flatten().tolist())
        ys.extend(pred[n, :, :, 1].flatten().tolist())
    if xs:
        cx, cy = (min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2
        half = max(max(xs) - min(xs), max(ys) - min(ys)) / 2 + 10
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half, cy + half)
    ax.set_aspect("equal")
    ax.set_title(str(batch["scenario_id"][b])[:24], fontsize=6)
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
            draw_scene(ax, batch, out, i)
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
        for logger in trainer.loggers:
            log_image = getattr(logger, "log_image", None)
            if callable(log_image):
                log_image(key="val/predictions", images=[str(path)], step=trainer.global_step)
