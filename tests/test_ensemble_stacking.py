"""Ensemble `stacking: auto|always|never`: same predictions, saved in the file, auto's device rule."""

from __future__ import annotations

import pytest
import torch
from batch_factory import random_batch
from test_ensemble import _export, _module
from torch import nn

from flows.cli import main as flows_main
from flows.ensemble.ensemble_model import EnsembleModel
from flows.ensemble.io import build_from_files, load_ensemble, model_from_payload, save_ensemble
from flows.ensemble.members import EnsembleError
from flows.ensemble.stacked import StackedMembers
from flows.model import native_kernels
from flows.model.native_kernels import set_cpu_kernels


@pytest.fixture(scope="module")
def batch() -> dict:
    return random_batch(batch_size=2, num_agents=12, num_map=16, num_targets=3, seed=5)


@pytest.fixture()
def paths(tmp_path):
    mods = [_module(40), _module(41), _module(42, encoder={"num_layers": 2})]
    return [_export(tmp_path, f"m{i}.ckpt", m) for i, m in enumerate(mods)]


def test_every_stacking_gives_the_same_predictions(paths, batch):
    payload = build_from_files(paths)
    assert payload["stacking"] == "auto"
    ens = {s: model_from_payload({**payload, "stacking": s}, "<test>").eval() for s in ("auto", "always", "never")}
    assert ens["auto"].groups == [[0, 1], [2]] and isinstance(ens["auto"].runners["0"], nn.ModuleList)
    assert isinstance(ens["always"].runners["0"], StackedMembers)
    assert ens["never"].groups == [[0], [1], [2]]
    ref = ens["never"].predict(batch)
    for name in ("auto", "always"):
        out = ens[name].predict(batch)
        torch.testing.assert_close(out["trajectory"], ref["trajectory"], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(out["score"], ref["score"], atol=1e-5, rtol=1e-5)
    # The member weights come back unchanged from every form.
    for a, b in zip(ens["auto"].member_state_dicts(), ens["always"].member_state_dicts(), strict=True):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_auto_stacks_where_the_device_rule_says(paths, batch):
    ens = model_from_payload(build_from_files(paths), "<test>").eval()
    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)
    assert ens.fold_scenes == 8
    # CUDA: the whole group; CPU: chunks whose folded batch holds at most fold_scenes scenes.
    assert ens._auto_chunk(cuda, 32, 5) == 5
    assert [ens._auto_chunk(cpu, b, 6) for b in (1, 2, 4, 5, 8, 32)] == [6, 4, 2, 1, 1, 1]
    seq = ens.predict(batch)  # 2 scenes, group [0, 1]: one stacked pass of both on CPU
    assert list(ens._stacked_cache) == [(0, 0, 2)] and isinstance(ens._stacked_cache[(0, 0, 2)][1], StackedMembers)
    assert "_stacked_cache" not in "".join(ens.state_dict())  # the cache is not saved state
    ens.fold_scenes = 2  # now a batch of 2 scenes already fills a pass: member by member
    ens._stacked_cache.clear()
    member_by_member = ens.predict(batch)
    assert ens._stacked_cache == {}
    torch.testing.assert_close(member_by_member["trajectory"], seq["trajectory"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(member_by_member["score"], seq["score"], atol=1e-5, rtol=1e-5)


def test_stacked_chunks_equal_the_sequence():
    """Three members of one architecture, chunked 2 + 1 by the CPU rule, equal running them one by one."""
    models = [_module(50 + seed).ema_model.eval() for seed in range(3)]
    batch4 = random_batch(batch_size=4, num_agents=10, num_map=12, num_targets=2, seed=9)
    auto = EnsembleModel(models, groups=[[0, 1, 2]], stacking="auto").eval()
    never = EnsembleModel(models, groups=[[0, 1, 2]], stacking="never").eval()
    got, ref = auto.member_outputs(batch4), never.member_outputs(batch4)
    assert sorted(auto._stacked_cache) == [(0, 0, 2)]  # 8 // 4 = 2 members per pass, the third alone
    for a, b in zip(got, ref, strict=True):
        torch.testing.assert_close(a.candidates, b.candidates, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a.selection, b.selection, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a.confidence, b.confidence, atol=1e-5, rtol=1e-5)


def test_stacking_is_saved_loaded_and_validated(paths, tmp_path, capsys):
    out = tmp_path / "ens.ckpt"
    assert flows_main(["ensemble", "--out", str(out), "--stacking", "never", *map(str, paths)]) == 0
    assert "stacking: never" in capsys.readouterr().out
    payload = torch.load(out, weights_only=False)
    assert payload["stacking"] == "never"
    assert load_ensemble(out).eval_model().stacking == "never"
    assert load_ensemble(out, stack=True).eval_model().stacking == "always"  # an explicit override wins
    legacy = {k: v for k, v in payload.items() if k != "stacking"}  # files written before the option
    assert model_from_payload(legacy, "<old>").stacking == "auto"
    bad = tmp_path / "bad.ckpt"
    save_ensemble({**payload, "stacking": "sometimes"}, bad)
    with pytest.raises(EnsembleError, match="stacking"):
        load_ensemble(bad)
    with pytest.raises(EnsembleError, match="stacking"):
        build_from_files(paths, stacking="sometimes")


@pytest.mark.parametrize(("overrides", "steps"), [({"field": {"enabled": False}}, 1), ({}, 4), ({"prior": {"samples": 2}}, 2)])
def test_stacked_equals_sequential_for_other_members_and_steps(overrides, steps, batch):
    """Prior-only members, several field steps, several samples per mode: the folded pass still equals the sequence."""
    models = [_module(70 + seed, **overrides).ema_model.eval() for seed in range(2)]
    stacked = EnsembleModel(models, groups=[[0, 1]], stacking="always").eval()
    never = EnsembleModel(models, groups=[[0, 1]], stacking="never").eval()
    for a, b in zip(stacked.member_outputs(batch, steps=steps), never.member_outputs(batch, steps=steps), strict=True):
        torch.testing.assert_close(a.candidates, b.candidates, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(a.selection, b.selection, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a.confidence, b.confidence, atol=1e-5, rtol=1e-5)


def test_stacked_gaussian_base_members_run():
    """Field-only members (N(0, I) base, random): the folded pass gives finite candidates of the right shape."""
    models = [_module(80 + seed, prior={"enabled": False}).ema_model.eval() for seed in range(2)]
    b = random_batch(batch_size=2, num_agents=12, num_map=16, num_targets=3, seed=6)
    out = EnsembleModel(models, groups=[[0, 1]], stacking="always").eval().predict(b)
    assert out["trajectory"].shape[:3] == (2, 3, 6) and bool(torch.isfinite(out["trajectory"]).all())


def test_members_neighbour_search_follows_their_cpu_kernels(paths, batch, monkeypatch):
    # model.cpu_kernels=torch on the members keeps the scene geometry's neighbour search off the C kernel too
    # (the ensemble shares one geometry between members; it used to build it with the default, native)
    payload = build_from_files(paths)
    ens = {s: model_from_payload({**payload, "stacking": s}, "<test>").eval() for s in ("always", "never")}
    want = {s: e.predict(batch) for s, e in ens.items()}
    calls = []
    search = native_kernels.nearest_valid
    monkeypatch.setattr(native_kernels, "nearest_valid", lambda *a: calls.append(1) or search(*a))
    ens["never"].predict(batch)
    assert calls, "the native neighbour search should run by default"
    for s, e in ens.items():
        assert set_cpu_kernels(e, "torch") > 0
        calls.clear()
        got = e.predict(batch)
        assert calls == [], f"stacking {s}: the members' cpu_kernels=torch, yet the C neighbour search ran"
        for key in ("trajectory", "score"):
            torch.testing.assert_close(got[key], want[s][key], atol=1e-5, rtol=1e-5)
