"""2024+ submission fields (issue 14 item 6) and the identical-members warning of `flows ensemble` (item 7)."""

from __future__ import annotations

import pytest
import torch
from fit_utils import fit_tiny

from flows.cli import main
from flows.evaluation import load_predictor
from flows.io.checksum import save_with_checksum
from flows.io.submission import read_submission

META = ["--account-name", "a@b.c", "--method-name", "flows-t", "--authors", "A", "--affiliation", "Lab",
        "--description", "one-step flows"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("submit_fields")
    data, ckpt = fit_tiny(root, "trainer.max_steps=2")
    # a second member with other weights: the export with one weight changed
    other = root / "other.ckpt"
    payload = torch.load(ckpt, map_location="cpu", weights_only=False)
    name = next(k for k in payload["model_state_dict"] if k.startswith("encoder.") and k.endswith(".weight"))
    payload["model_state_dict"][name] = payload["model_state_dict"][name] + 1.0
    save_with_checksum(payload, other)
    return data / "val", ckpt, other, root


def _parameters(ckpt) -> int:
    """Counted on the loaded training module's evaluation model (another path than the submit command's)."""
    return sum(p.numel() for p in load_predictor(ckpt).module.eval_model().parameters())


def test_num_model_parameters_from_ckpt_and_flags(trained, tmp_path):
    val, ckpt, _, _ = trained
    out = tmp_path / "s.tar.gz"
    assert main(["submit", "--ckpt", str(ckpt), "--data", str(val), "--out", str(out), *META, "--uses-camera",
                 "--public-model-names", "CLIP ViT-B/32"]) == 0
    sub = read_submission(out)[0]
    assert sub.num_model_parameters == str(_parameters(ckpt)) and int(sub.num_model_parameters) > 1000
    assert sub.uses_camera_data and not sub.uses_lidar_data
    assert sub.uses_public_model_pretraining and list(sub.public_model_names) == ["CLIP ViT-B/32"]
    assert list(sub.authors) == ["A"] and sub.description == "one-step flows"


def test_ensemble_parameters_are_the_sum(trained, tmp_path, capsys):
    val, ckpt, other, _ = trained
    ens = tmp_path / "ens.ckpt"
    assert main(["ensemble", "--out", str(ens), str(ckpt), str(other)]) == 0
    assert "identical weights" not in capsys.readouterr().err
    out = tmp_path / "s.tar.gz"
    pred = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", str(ens), "--data", str(val), "--out", str(pred)]) == 0
    # --predictions with --ckpt: the checkpoint is only counted
    assert main(["submit", "--predictions", str(pred), "--ckpt", str(ens), "--data", str(val), "--out", str(out), *META]) == 0
    sub = read_submission(out)[0]
    assert int(sub.num_model_parameters) == _parameters(ckpt) + _parameters(other) == 2 * _parameters(ckpt)
    assert not sub.uses_public_model_pretraining and not sub.uses_lidar_data and not sub.uses_camera_data


@pytest.mark.parametrize("drop, named", [("--authors", "--authors"), ("--affiliation", "--affiliation"),
                                         ("--description", "--description")])
def test_required_field_empty_is_refused_by_name(trained, tmp_path, capsys, drop, named):
    val, ckpt, _, _ = trained
    meta = list(META)
    i = meta.index(drop)
    meta[i + 1] = " "
    out = tmp_path / "s.tar.gz"
    assert main(["submit", "--ckpt", str(ckpt), "--data", str(val), "--out", str(out), *meta]) == 2
    err = capsys.readouterr().err
    assert f"{named} is empty" in err and not out.exists()


def test_parameters_and_pretraining_names_required(trained, tmp_path, capsys):
    val, ckpt, _, _ = trained
    pred = tmp_path / "p.npz"
    assert main(["predict", "--ckpt", str(ckpt), "--data", str(val), "--out", str(pred)]) == 0
    out = tmp_path / "s.tar.gz"
    base = ["submit", "--predictions", str(pred), "--data", str(val), "--out", str(out), *META]
    assert main(base) == 2
    assert "--num-model-parameters is empty" in capsys.readouterr().err
    assert main([*base, "--num-model-parameters", "5K", "--uses-public-model-pretraining", "true"]) == 2
    assert "--public-model-names is empty" in capsys.readouterr().err
    assert not out.exists()
    assert main([*base, "--num-model-parameters", "5K", "--uses-lidar-data", "true"]) == 0
    sub = read_submission(out)[0]
    assert sub.num_model_parameters == "5K" and sub.uses_lidar_data


def test_ensemble_warns_on_identical_members(trained, tmp_path, capsys):
    _, ckpt, _, root = trained
    assert main(["ensemble", "--out", str(tmp_path / "e.ckpt"), str(ckpt), str(ckpt)]) == 0
    err = capsys.readouterr().err
    assert "warning: members 1" in err and "and 2" in err and "identical weights" in err
    # the export and the run's last.ckpt evaluate the same (EMA) weights: the same model under two names
    assert main(["ensemble", "--out", str(tmp_path / "f.ckpt"), str(ckpt), str(root / "run" / "checkpoints" / "last.ckpt")]) == 0
    assert "identical weights" in capsys.readouterr().err
