"""`flows report`: the page's numbers (against the analyses and an independent error computation) and the page
itself loaded in headless Chromium (no console errors, nothing from the network, every table and image shown)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from browser import find_chromium, load_page
from fit_utils import fit_tiny

from flows.analysis import classes
from flows.analysis.common import open_inputs
from flows.analysis.predictions import predicted_batches
from flows.cli import main

PAGE_PROBE = """JSON.stringify({
  tables: Object.fromEntries([...document.querySelectorAll('table')].map(t => [t.id, t.tBodies[0].rows.length])),
  images: [...document.images].map(i => ({src: i.getAttribute('src'), complete: i.complete, width: i.naturalWidth,
                                          shown: i.getBoundingClientRect().width})),
  headings: [...document.querySelectorAll('h2')].map(h => h.textContent)})"""


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    data, ckpt = fit_tiny(tmp, "trainer.max_epochs=1", num_train=4, num_val=3)
    out = tmp / "report"
    assert main(["report", "--ckpt", str(ckpt), "--data", str(data / "val"), "--out", str(out), "--steps", "1,2",
                 "--worst-k", "2", "--random-k", "2", "--timing-repeats", "1"]) == 0
    return {"out": out, "ckpt": ckpt, "val": data / "val", "json": json.loads((out / "report.json").read_text())}


def test_report_numbers(report):
    data = report["json"]
    inputs = open_inputs(report["ckpt"], report["val"])
    expected = classes.analyze(inputs).data["rows"]  # `flows analyze classes`: its own predict pass
    assert [r["type"] for r in data["classes"]] == [r["type"] for r in expected]
    for got, want in zip(data["classes"], expected, strict=True):
        assert got == pytest.approx(want)
    assert [r["steps"] for r in data["steps"]] == [1, 2] and all(r["ms_per_scene"] > 0 for r in data["steps"])
    assert data["metrics"]["scenes"] == 3 and data["provenance"]["overrides"]
    # each scene's mean minFDE straight from the model's target-frame output (no frame changes, no drawer)
    fde = {}
    for batch, out, _ in predicted_batches(inputs):
        dist = torch.linalg.vector_norm(out["trajectory"] - batch["target_future"][:, :, None], dim=-1)  # [B, N, K, T]
        valid = batch["target_future_valid"]
        last = (valid.cumsum(-1) == valid.sum(-1, keepdim=True)) & valid  # the last valid step, one-hot
        per_target = (dist * last[:, :, None]).sum(-1).min(-1).values  # [B, N]
        for b, sid in enumerate(batch["scenario_id"]):
            keep = batch["target_mask"][b] & valid[b].any(-1)
            fde[sid] = float(per_target[b][keep].mean())
    worst = sorted(fde, key=fde.get, reverse=True)[:2]
    assert [e["scenario_id"] for e in data["gallery"]["worst"]] == worst
    assert [e["minFDE"] for e in data["gallery"]["worst"]] == pytest.approx([fde[s] for s in worst], abs=1e-3)
    assert len(data["gallery"]["random"]) == 2 and {e["scenario_id"] for e in data["gallery"]["random"]} <= set(fde)
    for entries in data["gallery"].values():
        for e in entries:
            assert (report["out"] / "images" / e["file"]).is_file()


def test_report_refuses_an_ensemble_or_bad_option(report, tmp_path, capsys):
    assert main(["report", "--ckpt", str(report["ckpt"]), "--data", str(report["val"]), "--out", str(tmp_path),
                 "--worst-k", "-1"]) == 2
    assert "--worst-k must be >= 0" in capsys.readouterr().err


CHROMIUM = find_chromium()
NO_BROWSER = "no chromium on PATH (`.ci/run` installs Debian's chromium; apt-get install chromium)"


@pytest.mark.skipif(CHROMIUM is None, reason=NO_BROWSER)
def test_report_page_in_a_headless_browser(report):
    loaded = load_page(report["out"] / "index.html", PAGE_PROBE, CHROMIUM)
    assert loaded["errors"] == [] and loaded["failed"] == []
    assert loaded["requests"] and all(u.startswith("file://") for u in loaded["requests"])  # nothing from the network
    page = json.loads(loaded["value"])
    assert page["headings"] == ["Checkpoint and split", "Metrics by type and horizon", "Per class",
                                "Inference steps and latency", "Gallery"]
    tables = page["tables"]
    assert tables["average"] == 1 and tables["classes"] == len(report["json"]["classes"]) and tables["steps"] == 2
    assert tables["breakdowns"] == len(report["json"]["metrics"]["breakdowns"]) > 0
    images = page["images"]
    gallery = [e["file"] for entries in report["json"]["gallery"].values() for e in entries]
    assert sorted(i["src"] for i in images) == sorted(["images/steps.png", *(f"images/{f}" for f in gallery)])
    assert all(i["complete"] and i["width"] > 300 and i["shown"] > 100 for i in images), images


@pytest.mark.skipif(CHROMIUM is None, reason=NO_BROWSER)
def test_browser_check_sees_a_broken_page(tmp_path):
    """The checks above can fail: a missing image and a script error are reported."""
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><body><img src="missing.png"><script>undefinedName()</script></body></html>')
    loaded = load_page(page, "JSON.stringify([...document.images].map(i => i.naturalWidth))", CHROMIUM)
    assert any("undefinedName" in e for e in loaded["errors"]) and loaded["failed"]
    assert json.loads(loaded["value"]) == [0]


def test_gallery_numbers_are_finite(report):
    for entries in report["json"]["gallery"].values():
        assert all(np.isfinite(e["minADE"]) and np.isfinite(e["minFDE"]) for e in entries)
