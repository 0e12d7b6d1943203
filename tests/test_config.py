"""Config composition, overrides, interpolation, schema errors, and the saved resolved config."""

from __future__ import annotations

import pytest
import yaml
from fit_utils import REPO_ROOT

from flows.config import ConfigError, load_config, save_config

CONFIGS = REPO_ROOT / "configs"
EXPERIMENTS = sorted(p.stem for p in (CONFIGS / "experiment").glob("*.yaml"))


def test_demo_composes_groups_and_self():
    cfg = load_config(CONFIGS / "demo.yaml")
    assert cfg.trainer.accelerator == "cpu"  # trainer/cpu.yaml
    assert cfg.logger.wandb.enabled is False  # logger/csv.yaml
    assert cfg.model.encoder.d_model == 64  # _self_ beats model/flows.yaml (256)
    assert cfg.model.encoder.num_heads == 4
    assert cfg.model.prior.num_waypoints == 16  # untouched keys come from model/flows.yaml


def test_paper_recipe():
    cfg = load_config(CONFIGS / "experiment" / "flows_womd.yaml")
    assert (cfg.trainer.devices, cfg.data.batch_size, cfg.trainer.max_epochs) == (4, 30, 40)
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.precision == "bf16-mixed"
    assert cfg.optim.name == "adam"
    assert cfg.model.encoder.d_model == 256
    assert (cfg.model.prior.hidden_dim, cfg.model.prior.dropout, cfg.model.prior.init_log_sigma) == (128, 0.15, -0.5)
    assert (cfg.model.nms.thr_min, cfg.model.nms.thr_max, cfg.model.nms.num_out) == (2.5, 3.5, 6)
    assert 3.0 <= cfg.loss.div_margin <= 6.0
    assert cfg.inference.steps == 1
    assert cfg.run.dir.startswith("runs/flows_womd/")  # runs/<experiment>/<timestamp>


@pytest.mark.parametrize(
    "name, prior, field, consistency",
    [("gaussian_cfm", False, True, False), ("prior_only", True, True, False), ("field_only", False, True, True),
     ("flows_womd", True, True, True), ("anchors_only", True, False, False)],
)
def test_ablations(name, prior, field, consistency):
    cfg = load_config(CONFIGS / "experiment" / f"{name}.yaml")
    assert (cfg.model.prior.enabled, cfg.model.field.enabled, cfg.model.field.consistency) == (prior, field, consistency)
    assert cfg.trainer.max_epochs == 40 and cfg.run.name == name  # inherited recipe, own name


def test_dotlist_and_group_overrides():
    cfg = load_config(CONFIGS / "experiment" / "gaussian_cfm.yaml",
                      ["trainer=cpu", "model.prior.num_modes=8", "seed=7", "finetune.freeze=[encoder,prior]", "run.dir=/x/y"])
    assert cfg.trainer.accelerator == "cpu" and cfg.trainer.strategy == "auto"
    assert cfg.model.prior.num_modes == 8 and cfg.seed == 7
    assert list(cfg.finetune.freeze) == ["encoder", "prior"]
    assert cfg.run.dir == "/x/y"
    assert cfg.logger.wandb.group == "gaussian_cfm"  # ${run.name} interpolation resolved


def test_unknown_key_lists_valid_keys():
    with pytest.raises(ConfigError) as e:
        load_config(CONFIGS / "demo.yaml", ["model.prior.hiden_dim=3"])
    msg = str(e.value)
    assert "model.prior.hiden_dim" in msg and "hidden_dim" in msg and "num_modes" in msg and "did you mean" in msg
    with pytest.raises(ConfigError, match="valid keys at '<top level>'.*trainer"):
        load_config(CONFIGS / "demo.yaml", ["traner.max_steps=3"])


def test_unknown_key_in_a_file_names_the_file(tmp_path):
    (tmp_path / "trainer").mkdir()
    (tmp_path / "trainer" / "t.yaml").write_text("trainer:\n  max_stepz: 3\n")
    top = tmp_path / "top.yaml"
    top.write_text("defaults:\n  - trainer: t\n  - _self_\n")
    with pytest.raises(ConfigError) as e:
        load_config(top)
    assert str(tmp_path / "trainer" / "t.yaml") in str(e.value) and "max_steps" in str(e.value)


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match="trainer.max_steps"):
        load_config(CONFIGS / "demo.yaml", ["trainer.max_steps=many"])
    with pytest.raises(ConfigError, match="model.prior.num_modes"):
        load_config(CONFIGS / "demo.yaml", ["model.prior.num_modes=2.5"])
    with pytest.raises(ConfigError, match="data.batch_size"):
        load_config(CONFIGS / "demo.yaml", ["data.batch_size=[1,2]"])


def test_bad_group_option_lists_options():
    with pytest.raises(ConfigError, match="options in .*trainer: .*cpu"):
        load_config(CONFIGS / "demo.yaml", ["trainer=nope"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(CONFIGS / "demo.yaml", ["trainer.max_steps"])


def test_defaults_cycle_is_reported(tmp_path):
    (tmp_path / "experiment").mkdir()
    (tmp_path / "trainer").mkdir()
    (tmp_path / "experiment" / "a.yaml").write_text("defaults:\n  - experiment: b\n")
    (tmp_path / "experiment" / "b.yaml").write_text("defaults:\n  - experiment: a\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "experiment" / "a.yaml")


def test_saved_config_round_trips(tmp_path):
    cfg = load_config(CONFIGS / "demo.yaml", ["seed=5"])
    path = save_config(cfg, tmp_path / "config.yaml")
    stored = yaml.safe_load(path.read_text())
    assert stored["seed"] == 5 and "${" not in path.read_text()
    from flows.config import config_from_dict

    assert config_from_dict(stored).model.encoder.d_model == 64


def test_every_experiment_config_loads():
    assert {"flows_womd", "gaussian_cfm", "prior_only", "field_only"} <= set(EXPERIMENTS)
    for name in EXPERIMENTS:
        load_config(CONFIGS / "experiment" / f"{name}.yaml")
