"""`flows profile`: latency rows for every (steps, batch size), metrics equal to `flows validate`, table/PNG/JSON."""

from __future__ import annotations

import json

import pytest
import torch
from fit_utils import DEMO_CONFIG, make_data_root, tiny_overrides

from flows.checkpoint.export import save_atomic
from flows.checkpoint.reading import read_checkpoint
from flows.cli import main
from flows.evaluation import eval_loader, load_predictor
from flows.profiling import METRIC_KEYS, latency_batches, parse_int_list

STEPS = (1, 2, 4)
BATCH_SIZES = (1, 3)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("profile")
    data = make_data_root(root / "data")
    run = root / "run"
    assert main(["fit", "--config", str(DEMO_CONFIG), *tiny_overrides(data, run), "trainer.max_steps=6",
                 "optim.ema_decay=0.5"]) == 0
    return data, run


@pytest.fixture(scope="module")
def profiled(trained, tmp_path_factory):
    data, run = trained
    out = tmp_path_factory.mktemp("profile_out")
    assert main(["profile", "--ckpt", str(run / "export" / "flows.ckpt"), "--data", str(data / "val"), "--out", str(out),
                 "--steps", ",".join(map(str, STEPS)), "--batch-sizes", ",".join(map(str, BATCH_SIZES)),
                 "--repeats", "1", "--warmup", "1", "--latency-scenes", "4"]) == 0
    return out, json.loads((out / "profile.json").read_text())


def _validate(ckpt, data, path) -> dict:
    assert main(["validate", "--ckpt", str(ckpt), "--data", str(data), "--json", str(path)]) == 0
    return json.loads(path.read_text())["average"]


def test_rows_cover_every_pair(profiled):
    out, result = profiled
    pairs = [(r["steps"], r["batch_size"]) for r in result["rows"]]
    assert sorted(pairs) == sorted((s, b) for s in STEPS for b in BATCH_SIZES) and len(set(pairs)) == len(pairs)
    for r in result["rows"]:
        assert r["ms_per_scene"] > 0 and r["ms_per_agent"] > 0 and r["fps"] > 0
        # every timed batch holds exactly batch_size scenes (reused cyclically: 4 val scenes, 2 targets each)
        assert r["scenes"] == r["batch_size"] * -(-4 // r["batch_size"])
        assert r["agents"] == 2 * r["scenes"]
        assert r["fps"] == pytest.approx(1000.0 / r["ms_per_scene"])
        assert r["ms_per_batch"] == pytest.approx(r["ms_per_scene"] * r["batch_size"])
        assert r["mAP"] == result["metrics_by_steps"][str(r["steps"])]["mAP"]
    table = (out / "profile.md").read_text().splitlines()
    assert len(table) == 2 + len(pairs) and table[0].startswith("| steps | batch | ms/scene | ms/agent | FPS | mAP |")
    png = (out / "profile.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    assert result["kind"] == "inference" and result["scenes_evaluated"] == 4


def test_metrics_equal_validate(trained, profiled, tmp_path):
    data, run = trained
    _, result = profiled
    by_steps = result["metrics_by_steps"]
    one = _validate(run / "export" / "flows.ckpt", data / "val", tmp_path / "v1.json")
    assert {k: by_steps["1"][k] for k in METRIC_KEYS} == {k: float(one[k]) for k in METRIC_KEYS}
    # steps = 4 through an independent route: a copy of the checkpoint whose config says inference.steps = 4
    ckpt = read_checkpoint(run / "export" / "flows.ckpt")
    ckpt["hyper_parameters"]["inference"] = {**ckpt["hyper_parameters"]["inference"], "steps": 4}
    save_atomic(ckpt, tmp_path / "steps4.ckpt")
    four = _validate(tmp_path / "steps4.ckpt", data / "val", tmp_path / "v4.json")
    assert {k: by_steps["4"][k] for k in METRIC_KEYS} == {k: float(four[k]) for k in METRIC_KEYS}
    # the step count really reaches the model (a 6-step model's 1- and 4-step predictions differ)
    assert by_steps["1"]["minADE"] != by_steps["4"]["minADE"]


def test_training_checkpoint_and_restored_steps(trained, tmp_path):
    data, run = trained
    out = tmp_path / "p"
    assert main(["profile", "--ckpt", str(run / "checkpoints" / "last.ckpt"), "--data", str(data / "val"), "--out", str(out),
                 "--steps", "1", "--batch-sizes", "2", "--repeats", "1", "--latency-scenes", "2", "--max-scenes", "2"]) == 0
    result = json.loads((out / "profile.json").read_text())
    assert result["kind"] == "training" and result["scenes_evaluated"] == 2
    assert [(r["steps"], r["batch_size"]) for r in result["rows"]] == [(1, 2)]


def test_latency_batches_exact_sizes(trained):
    data, run = trained
    predictor = load_predictor(run / "export" / "flows.ckpt")
    loader = eval_loader(predictor, data / "val")
    batches = latency_batches(loader.dataset, loader.collate_fn, 3, 7, torch.device("cpu"))
    assert [b["target_mask"].shape[0] for b in batches] == [3, 3, 3]
    ids = [s for b in batches for s in b["scenario_id"]]
    assert ids == [f"va{i % 4}" for i in range(9)]


def test_bad_arguments(trained, tmp_path, capsys):
    data, run = trained
    ckpt = str(run / "export" / "flows.ckpt")
    assert main(["profile", "--ckpt", ckpt, "--data", str(data / "val"), "--steps", "0,2", "--out", str(tmp_path)]) == 2
    assert "--steps" in capsys.readouterr().err
    assert main(["profile", "--ckpt", ckpt, "--data", str(tmp_path / "missing"), "--out", str(tmp_path)]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["profile", "--ckpt", str(tmp_path / "none.ckpt"), "--out", str(tmp_path)]) == 2
    with pytest.raises(ValueError, match="--batch-sizes"):
        parse_int_list("4,x", "--batch-sizes")
    assert parse_int_list("16,1,4,4", "--batch-sizes") == [1, 4, 16]


def test_no_data_times_synthetic_scenes(trained, tmp_path):
    _, run = trained
    # an exported checkpoint whose config points at no prepared data
    ckpt = read_checkpoint(run / "export" / "flows.ckpt")
    ckpt["config"] = {**ckpt["config"], "data": {**ckpt["config"]["data"], "root": str(tmp_path / "nowhere")}}
    save_atomic(ckpt, tmp_path / "nodata.ckpt")
    out = tmp_path / "p"
    assert main(["profile", "--ckpt", str(tmp_path / "nodata.ckpt"), "--out", str(out), "--steps", "1,2",
                 "--batch-sizes", "2", "--repeats", "1", "--latency-scenes", "2"]) == 0
    result = json.loads((out / "profile.json").read_text())
    assert result["metrics_by_steps"] == {} and all(r["mAP"] is None for r in result["rows"])
    assert result["data"].startswith("synthetic") and len(result["rows"]) == 2
    assert (out / "profile.png").is_file() and "n/a" in (out / "profile.md").read_text()
