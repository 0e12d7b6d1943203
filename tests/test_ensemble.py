"""Ensembles of tiny FlowS models: equality with the single model, stacked == sequential, refusals, file round trip, CLI."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from batch_factory import random_batch
from tiny_model import tiny_config

from flows.checkpoint.export import export_inference_checkpoint
from flows.cli import main as flows_main
from flows.ensemble.io import build_from_files, load_ensemble, model_from_payload, save_ensemble
from flows.ensemble.members import EnsembleError
from flows.ensemble.options import AGGREGATIONS, DEFAULT_AGGREGATION, DEFAULT_RANKING, RANKINGS
from flows.ensemble.stacked import StackedMembers
from flows.evaluation import load_predictor
from flows.module import FlowsModule

T = 80


def _normalization(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(1, T + 1).float()[None, :, None]
    mean = torch.cat([steps * 0.8, torch.zeros(1, T, 1)], -1).expand(3, T, 2) + torch.rand(3, T, 2, generator=g) * 0.1
    std = 0.2 + steps.expand(3, T, 2) * 0.05 + torch.rand(3, T, 2, generator=g) * 0.1
    return {"types": ["VEHICLE", "PEDESTRIAN", "CYCLIST"], "mean": mean.tolist(), "std": std.tolist(), "count": [10, 5, 2]}


def _module(seed: int, normalization: dict | None = None, **model_overrides: dict) -> FlowsModule:
    cfg = tiny_config(**model_overrides)
    torch.manual_seed(seed)
    module = FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], cfg["inference"],
                         _normalization() if normalization is None else normalization)
    # Distinct EMA and raw weights, so a test notices which ones a member carries.
    with torch.no_grad():
        for p in module.ema_model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return module.eval()


def _export(tmp_path: Path, name: str, module: FlowsModule, **extra) -> Path:
    return export_inference_checkpoint(tmp_path / name, module, {"data": {"max_agents": 12}}, extra or None)


def _training_ckpt(tmp_path: Path, name: str, module: FlowsModule) -> Path:
    path = tmp_path / name
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


@pytest.fixture(scope="module")
def batch() -> dict:
    return random_batch(batch_size=2, num_agents=12, num_map=16, num_targets=3, seed=1)


def _ensemble(payload: dict, stack: bool = True, aggregation: str | None = None, ranking: str | None = None):
    return model_from_payload(payload, "<test>", stack=stack, aggregation=aggregation, ranking=ranking).eval()


def test_ensemble_of_one_equals_the_model(tmp_path, batch):
    module = _module(0)
    ref = module.eval_model().predict(batch)
    for ckpt in (_export(tmp_path, "a.ckpt", module), _training_ckpt(tmp_path, "a_train.ckpt", module)):
        out = _ensemble(build_from_files([ckpt])).predict(batch)
        assert torch.equal(out["candidates"], ref["candidates"])
        valid = batch["target_mask"]  # padded targets carry no prediction (all-zero candidates)
        assert torch.allclose(out["trajectory"][valid], ref["trajectory"][valid], atol=1e-6)
        assert torch.allclose(out["score"][valid], ref["score"][valid], atol=1e-6)
        assert torch.allclose(out["candidate_score"].softmax(-1), ref["candidate_score"].softmax(-1), atol=1e-6)


def test_member_carries_the_evaluation_weights(tmp_path):
    module = _module(1)
    payload = build_from_files([_export(tmp_path, "a.ckpt", module)])
    stored = payload["members"][0]["state_dict"]
    for k, v in module.ema_model.state_dict().items():
        assert torch.equal(stored[k], v)
    assert any(not torch.equal(stored[k], v) for k, v in module.model.state_dict().items() if v.is_floating_point())


def test_ensemble_of_a_model_with_itself_equals_the_model(tmp_path, batch):
    module = _module(2)
    ref = module.eval_model().predict(batch)
    a = _export(tmp_path, "a.ckpt", module)
    for aggregation in AGGREGATIONS:
        for ranking in RANKINGS:
            for stack in (True, False):
                ens = _ensemble(build_from_files([a, a, a], weights=[1, 2, 1]), stack, aggregation, ranking)
                out = ens.predict(batch)
                valid = batch["target_mask"]  # padded targets carry no prediction (all-zero candidates)
                assert torch.allclose(out["trajectory"][valid], ref["trajectory"][valid], atol=1e-5), (aggregation, ranking, stack)
                assert torch.allclose(out["score"][valid], ref["score"][valid], atol=1e-5), (aggregation, ranking, stack)


def test_stacked_equals_sequential(tmp_path, batch):
    same = [_module(s) for s in (3, 4, 5)]
    other = _module(6, encoder={"d_model": 48, "ffn_dim": 96})
    # Dropout differs (a training-only setting): still one architecture, stacked together.
    dropped = _module(7, prior={"dropout": 0.3})
    paths = [_export(tmp_path, f"m{i}.ckpt", m) for i, m in enumerate([*same, other, dropped])]
    payload = build_from_files(paths, weights=[1, 2, 3, 4, 5])
    stacked, sequential = _ensemble(payload, stack=True), _ensemble(payload, stack=False)
    assert stacked.groups == [[0, 1, 2, 4], [3]] and sequential.groups == [[0], [1], [2], [3], [4]]
    assert isinstance(stacked.runners["0"], StackedMembers)
    a, b = stacked.predict(batch), sequential.predict(batch)
    assert torch.allclose(a["candidates"], b["candidates"], atol=1e-5)
    assert torch.allclose(a["candidate_score"], b["candidate_score"], atol=1e-5)
    assert torch.allclose(a["trajectory"], b["trajectory"], atol=1e-5)
    assert torch.allclose(a["score"], b["score"], atol=1e-5)
    # Each stacked member equals that model run alone.
    for i, m in enumerate(same):
        ref = m.eval_model().predict(batch)
        assert torch.allclose(a["candidates"][:, :, 6 * i: 6 * (i + 1)], ref["candidates"], atol=1e-5)
    # Unstacking gives back the stored member weights.
    for i, sd in enumerate(stacked.member_state_dicts()):
        for k, v in payload["members"][i]["state_dict"].items():
            assert torch.equal(sd[k], v), (i, k)


def test_members_may_differ_in_architecture_and_candidates(tmp_path, batch):
    a = _module(8)
    b = _module(9, prior={"samples": 2}, field={"hidden_dim": 48}, scoring={"num_layers": 2})
    ens = _ensemble(build_from_files([_export(tmp_path, "a.ckpt", a), _export(tmp_path, "b.ckpt", b)]))
    out = ens.predict(batch, steps=2)
    assert out["candidates"].shape == (2, 3, 6 + 12, T, 2)
    assert out["trajectory"].shape == (2, 3, 6, T, 2)
    assert torch.allclose(out["score"].sum(-1), torch.ones(2, 3), atol=1e-5)


def test_mismatched_members_are_refused(tmp_path):
    a = _export(tmp_path, "a.ckpt", _module(10), data_schema_version=1)
    cases = {
        "other_norm.ckpt": (lambda: _module(11, normalization=_normalization(seed=5)), {}, "normalization.mean differs"),
        "other_schema.ckpt": (lambda: _module(12), {"data_schema_version": 2}, "data_schema_version 2 (expected 1)"),
        "other_dims.ckpt": (lambda: _module(13, encoder={"agent_feature_dim": 17}), {}, "agent_feature_dim 17 (expected 21)"),
        "no_norm.ckpt": (lambda: _module_without_normalization(15), {}, "normalization statistics missing"),
    }
    for name, (make, extra, expected) in cases.items():
        module = make()
        bad = _export(tmp_path, name, module, **extra)
        with pytest.raises(EnsembleError) as info:
            build_from_files([a, bad])
        msg = str(info.value)
        assert name in msg and "a.ckpt" in msg and expected in msg, msg


def _module_without_normalization(seed: int) -> FlowsModule:
    cfg = tiny_config()
    torch.manual_seed(seed)
    return FlowsModule(cfg["model"], cfg["loss"], cfg["optim"], cfg["inference"], None).eval()


def test_refused_by_the_command_with_a_clear_message(tmp_path, capsys):
    a = _export(tmp_path, "a.ckpt", _module(16))
    b = _export(tmp_path, "b.ckpt", _module(17, normalization=_normalization(seed=3)))
    out = tmp_path / "ens.ckpt"
    assert flows_main(["ensemble", "--out", str(out), str(a), str(b)]) == 2
    err = capsys.readouterr().err
    assert "b.ckpt" in err and "normalization" in err
    assert not out.exists() and list(tmp_path.glob(".ens.ckpt*")) == []
    assert flows_main(["ensemble", "--out", str(out), "--weights", "1,2,3", str(a), str(a)]) == 2
    assert "expected 2 values" in capsys.readouterr().err


def test_save_load_round_trip_through_the_command_and_the_loader(tmp_path, batch, capsys):
    m1, m2 = _module(18), _module(19, encoder={"num_layers": 2})
    paths = [_export(tmp_path, "a.ckpt", m1), _training_ckpt(tmp_path, "b.ckpt", m2)]
    out = tmp_path / "ens.ckpt"
    rc = flows_main(["ensemble", "--out", str(out), "--weights", "3,1", "--aggregation", "nms", "--ranking", "mix",
                     *map(str, paths)])
    assert rc == 0, capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp file left
    predictor = load_predictor(out)
    assert predictor.kind == "ensemble" and predictor.config == {"data": {"max_agents": 12}}
    ens = predictor.module.eval_model()
    assert ens.aggregation == "nms" and ens.ranking == "mix" and torch.allclose(ens.weights, torch.tensor([0.75, 0.25]))
    for sd, m in zip(ens.member_state_dicts(), (m1, m2), strict=True):
        for k, v in m.ema_model.state_dict().items():
            assert torch.equal(sd[k], v), k
    expected = _ensemble(build_from_files(paths, weights=[3, 1], aggregation="nms", ranking="mix")).predict(batch)
    got = predictor.module.validation_step(batch, 0)
    assert torch.equal(got["trajectory"], expected["trajectory"]) and torch.equal(got["score"], expected["score"])
    # Saving the loaded file's dict again gives the same predictions (the file is self-contained).
    again = tmp_path / "again.ckpt"
    save_ensemble(torch.load(out, weights_only=False), again)
    assert torch.equal(load_ensemble(again).validation_step(batch, 0)["trajectory"], expected["trajectory"])
    # predict_step: global frame predictions of the valid targets.
    pred = predictor.module.predict_step(batch, 0)
    R = int(batch["target_mask"].sum())
    assert pred["trajectory"].shape == (R, 6, T, 2) and pred["trajectory"].dtype == torch.float64
    assert len(pred["scenario_id"]) == R and pred["object_id"].shape == (R,)


def test_an_ensemble_member_contributes_its_members(tmp_path, batch):
    a, b, c = (_export(tmp_path, f"{n}.ckpt", _module(20 + i)) for i, n in enumerate("abc"))
    inner = tmp_path / "inner.ckpt"
    save_ensemble(build_from_files([a, b], weights=[1, 3]), inner)
    outer = build_from_files([inner, c], weights=[1, 1])
    assert [Path(r["source"]).name for r in outer["members"]] == ["a.ckpt", "b.ckpt", "c.ckpt"]
    assert outer["weights"] == pytest.approx([0.125, 0.375, 0.5])
    flat = build_from_files([a, b, c], weights=[0.125, 0.375, 0.5])
    x, y = _ensemble(outer).predict(batch), _ensemble(flat).predict(batch)
    assert torch.equal(x["trajectory"], y["trajectory"]) and torch.allclose(x["score"], y["score"])


def test_bad_ensemble_file_is_named(tmp_path):
    a = _export(tmp_path, "a.ckpt", _module(24))
    payload = copy.deepcopy(build_from_files([a]))
    payload["format_version"] = 99
    bad = tmp_path / "bad.ckpt"
    save_ensemble(payload, bad)
    with pytest.raises(EnsembleError, match="bad.ckpt: ensemble format_version 99"):
        load_predictor(bad)


def test_ranking_is_saved_and_defaults(tmp_path, batch, capsys):
    a, b = _export(tmp_path, "a.ckpt", _module(25)), _export(tmp_path, "b.ckpt", _module(26))
    out = tmp_path / "ens.ckpt"
    assert flows_main(["ensemble", "--out", str(out), str(a), str(b)]) == 0, capsys.readouterr().err
    saved = torch.load(out, weights_only=False)["aggregation"]
    assert (saved["method"], saved["ranking"]) == (DEFAULT_AGGREGATION, DEFAULT_RANKING)
    payload = build_from_files([a, b])
    assert payload["aggregation"]["ranking"] == DEFAULT_RANKING
    # The ranking decides the output between differing members (and is what the file says).
    outs = {r: _ensemble(build_from_files([a, b], aggregation="nms", ranking=r)).predict(batch) for r in RANKINGS}
    assert not torch.equal(outs["selection"]["index"], outs["confidence"]["index"])
    # A file written before the key existed ranked by the selection logits, and still does.
    legacy = copy.deepcopy(build_from_files([a, b], aggregation="nms", ranking="selection"))
    del legacy["aggregation"]["ranking"]
    assert _ensemble(legacy).ranking == "selection"
    assert torch.equal(_ensemble(legacy).predict(batch)["index"], outs["selection"]["index"])
    legacy["aggregation"]["ranking"] = "loudest"
    bad = tmp_path / "bad_rank.ckpt"
    save_ensemble(legacy, bad)
    with pytest.raises(EnsembleError, match="bad_rank.ckpt: ensemble aggregation.ranking 'loudest'"):
        load_predictor(bad)
    with pytest.raises(EnsembleError, match="ranking"):
        build_from_files([a, b], ranking="loudest")
