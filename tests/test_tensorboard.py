"""`logger=tensorboard`: the same scalars as the CSV logs and the validation figures, in TensorBoard event files."""

from __future__ import annotations

import json

import pytest
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from flows.cli import main


def test_tensorboard_logger_scalars_and_figures(tmp_path):
    data = make_data_root(tmp_path / "data", num_train=4, num_val=2)
    run = tmp_path / "run"
    # TensorBoard alone (no CSV): `flows compare` must read the event files then
    rc = main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "logger=tensorboard",
               "logger.csv.enabled=false", "callbacks.plots.enabled=true", "callbacks.plots.num_scenes=2",
               "trainer.max_epochs=1"])
    assert rc == 0 and not list(run.glob("logs/*/metrics.csv"))
    (version,) = (run / "tensorboard").glob("version_*")
    acc = EventAccumulator(str(version), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    scalars = set(acc.Tags()["scalars"])
    for key in ("loss/total", "loss/flow", "val/mAP", "val/minADE", "val/VEHICLE/mAP", "train/grad_norm",
                "lr-AdamW", "time/elapsed_s"):
        assert key in scalars, key
    (image,) = acc.Images("val/predictions")
    assert image.width > 500 and image.height > 300 and image.step == 2
    assert main(["compare", str(run), "--out", str(tmp_path / "cmp")]) == 0
    (entry,) = json.loads((tmp_path / "cmp" / "compare.json").read_text())["runs"]
    val = acc.Scalars("val/mAP")
    assert entry["steps"] == 2 and entry["best"]["value"] == pytest.approx(max(e.value for e in val))
