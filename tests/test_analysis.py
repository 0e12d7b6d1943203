"""flows.analysis: every analysis on a tiny checkpoint + split, checked against direct computations."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from data_scene_factory import random_scene, write_split
from tiny_model import tiny_config

from data_prep.shards import open_split
from flows.analysis import classes, density, horizon, scale, steps, transport
from flows.analysis.common import open_inputs
from flows.checkpoint.export import export_inference_checkpoint
from flows.evaluation import eval_loader, evaluate_loader, load_predictor, to_device
from flows.metrics.ground_truth import from_batch
from flows.metrics.motion_metrics import MotionMetrics
from flows.module import FlowsModule

T = 80
DATA_CFG = {"max_agents": 16, "max_map": 24, "eval_batch_size": 3, "num_workers": 0}


def _normalization() -> dict:
    """A non-trivial per-type, per-step normalisation (so 'normalised space' is really tested)."""
    steps_ = np.arange(1, T + 1, dtype=np.float64)
    mean = [[[0.8 * s * (r + 1) * 0.1, 0.05 * s] for s in steps_] for r in range(3)]
    std = [[[0.5 + 0.05 * s, 0.3 + 0.02 * s * (r + 1)] for s in steps_] for r in range(3)]
    return {"types": ["VEHICLE", "PEDESTRIAN", "CYCLIST"], "mean": mean, "std": std, "count": [1, 1, 1]}


def _make_ckpt(path, prior: bool = True, seed: int = 0):
    cfg = tiny_config(prior={"enabled": prior}, field={"enabled": True})
    cfg["inference"].update(steps=1, tau=0.0, use_ema=True)
    torch.manual_seed(seed)
    module = FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], cfg["inference"], _normalization())
    # The zero-initialised output layers would make every displacement 0: give them random weights.
    with torch.no_grad():
        for name, p in module.model.named_parameters():
            if name.startswith(("field.out.", "prior.refiner.conv_out", "prior.sigma_head")):
                p.normal_(0.0, 0.05)
    module.ema_model.load_state_dict(module.model.state_dict())
    export_inference_checkpoint(path, module, {"data": DATA_CFG, **{k: cfg[k] for k in ("model", "loss", "optim", "inference")}})
    return path


def _fill_future(scene: dict) -> None:
    """Every target future valid (interpolated over the factory's random gaps), so the l2 over R^{T x 2} exists."""
    fut, val = scene["future"], scene["future_valid"]
    steps_ = np.arange(fut.shape[1])
    for n in range(fut.shape[0]):
        if val[n].sum() >= 2:
            for c in range(fut.shape[2]):
                fut[n, :, c] = np.interp(steps_, steps_[val[n]], fut[n, val[n], c])
        val[n] = True


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    scenes = []
    for i, (agents, targets) in enumerate([(4, 1), (5, 2), (7, 2), (9, 3), (12, 3), (6, 2), (14, 4)]):
        scene = random_scene(num_agents=agents, num_targets=targets, num_map=10, seed=100 + i, scenario_id=f"s{i}")
        _fill_future(scene)
        if i == 3:  # one target with a partly invalid future: left out of transport/scale, in horizon
            scene["future_valid"][0, 40:] = False
        if i == 5:  # everybody invalid now except targets + sdc: a sparse scene
            keep = np.zeros(agents, bool)
            keep[scene["target_index"]] = True
            keep[scene["is_sdc"]] = True
            scene["history_valid"][~keep, 10] = False
        scenes.append(scene)
    write_split(root / "val", scenes, "val", per_shard=4)
    return root / "val"


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return _make_ckpt(tmp_path_factory.mktemp("ckpt") / "prior.ckpt", prior=True)


@pytest.fixture(scope="module")
def gauss_ckpt(tmp_path_factory):
    return _make_ckpt(tmp_path_factory.mktemp("ckpt") / "gauss.ckpt", prior=False, seed=1)


def _batches(inputs):
    return list(inputs.batches())


def _norm_y(model, batch):
    """Normalised ground truth computed from the raw normalisation table (not the model's normaliser)."""
    table = _normalization()
    mean, std = np.asarray(table["mean"]), np.asarray(table["std"])
    rows = {1: 0, 2: 1, 3: 2}
    y = batch["target_future"].double().numpy()
    types = batch["target_type"].numpy()
    out = np.zeros_like(y)
    for b in range(y.shape[0]):
        for n in range(y.shape[1]):
            r = rows.get(int(types[b, n]), 0)
            out[b, n] = (y[b, n] - mean[r]) / std[r]
    return out


def _full(batch):
    return (batch["target_mask"] & batch["target_future_valid"].all(-1)).numpy()


def test_transport_matches_direct_computation(split_dir, ckpt):
    inputs = open_inputs(ckpt, split_dir, seed=7)
    result = transport.analyze(inputs)
    model = inputs.model
    gen = torch.Generator().manual_seed(7)
    prior_d, gauss_d, gauss_min, disp = [], [], [], []
    with torch.no_grad():
        for batch in _batches(inputs):
            ctx = model.encode(batch)
            mu = model.prior(ctx.target_context).mu.double().numpy()  # tau = 0: anchors = mu
            B, N, Q = mu.shape[:3]
            z = torch.randn((B, N, Q, T, 2), generator=gen).double().numpy()
            t0 = torch.zeros(B, N, Q)
            a0 = torch.as_tensor(mu, dtype=torch.float32)
            s = model.field(a0, t0, t0 + 1, torch.arange(Q).expand(B, N, Q), ctx, a0).double().numpy()
            y, full = _norm_y(model, batch), _full(batch)
            for b in range(B):
                for n in range(N):
                    if not full[b, n]:
                        continue
                    dz = [np.sqrt(((y[b, n] - z[b, n, q]) ** 2).sum()) for q in range(Q)]
                    prior_d.append(min(np.sqrt(((y[b, n] - mu[b, n, q]) ** 2).sum()) for q in range(Q)))
                    gauss_d.append(dz[0])
                    gauss_min.append(min(dz))
                    disp.extend(np.sqrt((s[b, n, q] ** 2).sum()) for q in range(Q))
    d = result.data
    assert d["l2"]["prior"]["count"] == len(prior_d) < sum(len(open_split(split_dir)[i]["target_index"]) for i in range(7))
    np.testing.assert_allclose(d["l2"]["prior"]["mean"], np.mean(prior_d), rtol=1e-4)
    np.testing.assert_allclose(d["l2"]["prior"]["p95"], np.percentile(prior_d, 95), rtol=1e-4)
    np.testing.assert_allclose(d["l2"]["gaussian"]["mean"], np.mean(gauss_d), rtol=1e-4)
    np.testing.assert_allclose(d["l2"]["gaussian"]["median"], np.median(gauss_d), rtol=1e-4)
    np.testing.assert_allclose(d["l2"]["gaussian_min_q"]["mean"], np.mean(gauss_min), rtol=1e-4)
    np.testing.assert_allclose(d["l2"]["displacement"]["mean"], np.mean(disp), rtol=1e-4)
    np.testing.assert_allclose(d["rms"]["prior"]["mean"], np.mean(prior_d) / np.sqrt(2 * T), rtol=1e-4)
    np.testing.assert_allclose(d["reduction_vs_gaussian"], 1 - np.mean(prior_d) / np.mean(gauss_d), rtol=1e-4)
    assert np.mean(disp) > 0 and result.figure is not None


def test_transport_gaussian_checkpoint_has_no_prior_distance(split_dir, gauss_ckpt, ckpt, tmp_path):
    inputs = open_inputs(gauss_ckpt, split_dir)
    result = transport.analyze(inputs, reference=open_inputs(ckpt, split_dir))
    assert "prior" not in result.data["l2"] and "reduction_vs_gaussian" not in result.data
    assert result.data["l2"]["displacement"]["mean"] > 0
    assert result.data["reference"]["l2"]["prior"]["count"] == result.data["l2"]["gaussian"]["count"]


def test_scale_matches_direct_computation(split_dir, ckpt):
    inputs = open_inputs(ckpt, split_dir)
    result = scale.analyze(inputs)
    model = inputs.model
    per = {p: {"displacement": [], "target": [], "cosine": [], "l2": []} for p in scale.DEFAULT_POINTS}
    with torch.no_grad():
        for batch in _batches(inputs):
            ctx = model.encode(batch)
            mu = model.prior(ctx.target_context).mu.double().numpy()
            y, full = _norm_y(model, batch), _full(batch)
            B, N, Q = mu.shape[:3]
            for b in range(B):
                for n in range(N):
                    if not full[b, n]:
                        continue
                    k = int(np.argmin([((y[b, n] - mu[b, n, q]) ** 2).sum() for q in range(Q)]))
                    a = mu[b, n, k]
                    for t, dd in scale.DEFAULT_POINTS:
                        x = torch.zeros(B, N, 1, T, 2)
                        x[b, n, 0] = torch.as_tensor((1 - t) * a + t * y[b, n], dtype=torch.float32)
                        mode = torch.full((B, N, 1), k)
                        start = torch.zeros(B, N, 1, T, 2)
                        start[b, n, 0] = torch.as_tensor(a, dtype=torch.float32)
                        s = model.field(x, torch.full((B, N, 1), t), torch.full((B, N, 1), dd), mode, ctx, start)[b, n, 0]
                        delta, tgt = dd * s.double().numpy(), (1 - t) * (y[b, n] - a)  # t + d = 1
                        per[(t, dd)]["displacement"].append(np.linalg.norm(delta))
                        per[(t, dd)]["target"].append(np.linalg.norm(tgt))
                        per[(t, dd)]["cosine"].append((delta * tgt).sum() / np.linalg.norm(delta) / np.linalg.norm(tgt))
                        per[(t, dd)]["l2"].append(np.linalg.norm(delta - tgt))
    rows = {(r["t"], r["d"]): r for r in result.data["rows"]}
    for p, vals in per.items():
        for q, v in vals.items():
            np.testing.assert_allclose(rows[p][q], np.mean(v), rtol=2e-4, atol=1e-6, err_msg=f"{p} {q}")
    # the target shrinks as 1 - t along the path
    np.testing.assert_allclose(rows[(0.5, 0.5)]["target"], 0.5 * rows[(0.0, 1.0)]["target"], rtol=1e-5)


def test_steps_match_official_evaluation(split_dir, ckpt):
    inputs = open_inputs(ckpt, split_dir)
    result = steps.analyze(inputs, steps=[1, 2])
    rows = {r["steps"]: r for r in result.data["rows"]}
    predictor = load_predictor(ckpt)
    for n in (1, 2):
        predictor.module.inference_cfg["steps"] = n
        ref = evaluate_loader(predictor, eval_loader(predictor, split_dir))["average"]
        for m in ("mAP", "minADE", "minFDE", "MissRate"):
            np.testing.assert_allclose(rows[n][m], ref[m], rtol=1e-9, atol=1e-12, err_msg=f"steps {n} {m}")
        assert rows[n]["ms_per_scene"] > 0 and rows[n]["scenes"] == 7
    assert rows[1]["minADE"] != rows[2]["minADE"]  # the field is not zero: more steps move the candidates


def test_horizon_matches_brute_force(split_dir, ckpt):
    inputs = open_inputs(ckpt, split_dir)
    result = horizon.analyze(inputs)
    model = inputs.model
    fde = {h: [] for h in horizon.DEFAULT_HORIZONS}
    cum = {h: [] for h in horizon.DEFAULT_HORIZONS}
    for batch in _batches(inputs):
        out = model.predict(batch, steps=1, tau=0.0)
        traj, gt = out["trajectory"].double().numpy(), batch["target_future"].double().numpy()
        valid, mask = batch["target_future_valid"].numpy(), batch["target_mask"].numpy()
        for b, n in zip(*np.nonzero(mask), strict=True):
            e = np.sqrt(((traj[b, n] - gt[b, n][None]) ** 2).sum(-1))  # [6, T]
            v = valid[b, n]
            k = int(np.argmin([e[j][v].mean() for j in range(6)]))
            for h in horizon.DEFAULT_HORIZONS:
                s = 10 * h - 1
                if v[s]:
                    fde[h].append(e[k, s])
                if v[: s + 1].any():
                    cum[h].append(e[k, : s + 1][v[: s + 1]].mean())
    rows = {r["horizon_s"]: r for r in result.data["rows"]}
    for h in horizon.DEFAULT_HORIZONS:
        r = rows[h]
        assert r["targets"] == len(fde[h])
        np.testing.assert_allclose([r["mean"], r["median"], r["p95"], r["p99"], r["cum_ade"]],
                                   [np.mean(fde[h]), np.median(fde[h]), np.percentile(fde[h], 95),
                                    np.percentile(fde[h], 99), np.mean(cum[h])], rtol=1e-6)
    assert rows[8]["targets"] < rows[1]["targets"]  # the partly invalid target drops out at 8 s


def test_density_bins_and_means(split_dir, ckpt):
    inputs = open_inputs(ckpt, split_dir)
    bins = density.parse_bins("1-3,4-5,6+")
    result = density.analyze(inputs, bins)
    split = open_split(split_dir)
    # agent counts straight from the scene records
    counts = [int(np.asarray(split[i]["history_valid"])[:, -1].sum()) for i in range(len(split))]
    expect_bin = [0 if c <= 3 else 1 if c <= 5 else 2 for c in counts]
    model = inputs.model
    ade = {i: [] for i in range(3)}
    metrics = [MotionMetrics() for _ in range(3)]
    scene = 0
    for batch in _batches(inputs):
        out = model.predict(batch, steps=1, tau=0.0)
        traj, gt = out["trajectory"].double().numpy(), batch["target_future"].double().numpy()
        valid, mask = batch["target_future_valid"].numpy(), batch["target_mask"].numpy()
        for b in range(mask.shape[0]):
            k = expect_bin[scene + b]
            for n in np.nonzero(mask[b])[0]:
                e = np.sqrt(((traj[b, n] - gt[b, n][None]) ** 2).sum(-1))
                ade[k].append(min(e[j][valid[b, n]].mean() for j in range(6)))
            # the official metric on one scene's targets at a time
            single = {key: (v[b : b + 1] if torch.is_tensor(v) else v) for key, v in batch.items() if key != "gt"}
            single["gt"] = {key: v[b : b + 1] for key, v in batch["gt"].items()}
            single["scenario_id"] = batch["scenario_id"][b : b + 1]
            from flows.model.frames import predictions_in_scene_frame

            o1 = {key: out[key][b : b + 1] for key in ("trajectory", "score")}
            tr, sc = predictions_in_scene_frame(o1, single)
            metrics[k].update(tr, sc, from_batch(single))
        scene += mask.shape[0]
    rows = result.data["rows"]
    assert [r["scenes"] for r in rows] == [expect_bin.count(i) for i in range(3)]
    assert all(r["scenes"] > 0 for r in rows), counts  # the fixture covers every bin
    for i, r in enumerate(rows):
        assert r["targets"] == len(ade[i])
        np.testing.assert_allclose(r["minADE_10hz"], np.mean(ade[i]), rtol=1e-6)
        official = metrics[i].compute()["average"]
        np.testing.assert_allclose([r["minADE"], r["minFDE"]], [official["minADE"], official["minFDE"]], rtol=1e-9)


def test_parse_bins_errors():
    assert density.parse_bins("1-3, 4-5, 6+") == ((1, 3), (4, 5), (6, None))
    assert density.parse_bins("1,2-9,10+") == ((1, 1), (2, 9), (10, None))
    for bad in ("3-1", "1-3,2-5", "6+,7-8", "a-b", ""):
        with pytest.raises(ValueError, match="--bins"):
            density.parse_bins(bad)


def test_classes_match_official_evaluation(split_dir, ckpt):
    result = classes.analyze(open_inputs(ckpt, split_dir))
    predictor = load_predictor(ckpt)
    ref = evaluate_loader(predictor, eval_loader(predictor, split_dir))
    rows = {r["type"]: r for r in result.data["rows"]}
    for name, entry in ref["by_object_type"].items():
        t = name.removeprefix("TYPE_")
        np.testing.assert_allclose([rows[t]["mAP"], rows[t]["minADE"]], [entry["mAP"], entry["minADE"]], rtol=1e-12)
    np.testing.assert_allclose(rows["Avg"]["minADE"], ref["average"]["minADE"], rtol=1e-12)


def test_cli_writes_markdown_json_png(split_dir, ckpt, tmp_path):
    from flows.cli import main

    out = tmp_path / "out"
    for kind in ("transport", "steps", "scale", "horizon", "density", "classes"):
        extra = ["--steps", "1,2"] if kind == "steps" else []
        assert main(["analyze", kind, "--ckpt", str(ckpt), "--data", str(split_dir), "--out", str(out),
                     "--max-scenes", "4", "--batch-size", "2", *extra]) == 0
        data = json.loads((out / f"{kind}.json").read_text())
        assert data["kind"] == kind and data["inputs"]["scenes"] == 4
        assert (out / f"{kind}.md").read_text().startswith("|")
        assert (out / f"{kind}.png").is_file() == (kind in ("transport", "steps"))
    assert (out / "transport.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_errors_are_clear(split_dir, ckpt, tmp_path, capsys):
    from flows.cli import main

    assert main(["analyze", "density", "--ckpt", str(ckpt), "--data", str(split_dir), "--bins", "5-1",
                 "--out", str(tmp_path)]) == 2
    assert "--bins" in capsys.readouterr().err
    assert main(["analyze", "classes", "--ckpt", str(tmp_path / "none.ckpt"), "--data", str(split_dir)]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert main(["analyze", "classes", "--ckpt", str(ckpt), "--data", str(tmp_path)]) == 2
    assert "manifest.json" in capsys.readouterr().err


def test_to_device_batches_are_the_loader_batches(split_dir, ckpt):
    inputs = open_inputs(ckpt, split_dir, max_scenes=5, batch_size=2)
    got = [b["scenario_id"] for b in inputs.batches()]
    assert got == [b["scenario_id"] for b in (to_device(x, "cpu") for x in inputs.loader)]
    assert sum(len(g) for g in got) == 5
