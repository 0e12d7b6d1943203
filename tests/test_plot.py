"""`flows plot` writes a PNG of the real sample scenario; draw_scene works from plain arrays."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from flows.cli import main  # noqa: E402
from flows.plotting.scene import draw_scene  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_cli_plot_writes_png(tmp_path, womd_sample_file, metric_cases_dir):
    out = tmp_path / "fig.png"
    rc = main(["plot", "--scenarios", str(womd_sample_file), "--predictions", str(metric_cases_dir / "gt_noisy.npz"),
               "--scenario-id", "637f20cafde22ff8", "--out", str(out)])
    assert rc == 0 and out.read_bytes()[:8] == PNG_MAGIC and out.stat().st_size > 10_000


def test_cli_plot_unknown_scenario(tmp_path, womd_sample_file, metric_cases_dir, capsys):
    rc = main(["plot", "--scenarios", str(womd_sample_file), "--predictions", str(metric_cases_dir / "gt_noisy.npz"),
               "--scenario-id", "nope", "--out", str(tmp_path / "x.png")])
    assert rc == 1 and "scenario nope not found" in capsys.readouterr().err and not (tmp_path / "x.png").exists()


def test_draw_scene_from_arrays():
    fig, ax = plt.subplots()
    t = np.linspace(0, 8, 80)
    draw_scene(ax, [np.array([[0, -2], [80, -2]]), np.array([[0, 2], [80, 2]])], ["road_edge", "lane"],
               np.zeros((2, 11, 2)), np.ones((2, 11), bool), np.stack([t * 10, 0 * t], -1)[None],
               np.ones((1, 80), bool), np.random.default_rng(0).normal(size=(1, 6, 80, 2)), np.full((1, 6), 1 / 6))
    assert len(ax.lines) >= 2 + 2 + 1 + 6
    plt.close(fig)
