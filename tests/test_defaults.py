"""Constructor defaults equal the config defaults wherever both exist (one value per default)."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import pytest
import yaml

from flows.callbacks.export import InferenceExport
from flows.callbacks.latency import LatencyProfiler
from flows.callbacks.plots import PredictionPlots
from flows.config import schema
from flows.data.datamodule import FlowsDataModule
from flows.losses.objective import FlowsObjective
from flows.model.displacement_field import DisplacementField
from flows.model.encoder import SceneEncoder
from flows.model.flows_model import OBJECTIVE_FIELD_KEYS
from flows.model.nms import nms
from flows.model.prior import LearnedPrior
from flows.model.scoring import ScoringHead
from flows.module import _INFERENCE_DEFAULTS, _OPTIM_DEFAULTS

MODEL_YAML = Path(__file__).resolve().parents[1] / "configs" / "model" / "flows.yaml"
# Keys of a model section that FlowsModel.build reads itself (not constructor arguments of the part).
_BUILD_KEYS = {"enabled", "samples", *OBJECTIVE_FIELD_KEYS}


def _defaults(fn) -> dict:
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not inspect.Parameter.empty}


def _common(config: dict, ctor: dict) -> list[tuple[str, object, object]]:
    """(key, config value, constructor default) for every key both define and where they differ."""
    norm = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731
    return [(k, config[k], ctor[k]) for k in sorted(set(config) & set(ctor)) if norm(config[k]) != norm(ctor[k])]


def _dataclass_defaults(cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING}


@pytest.fixture(scope="module")
def model_yaml() -> dict:
    return yaml.safe_load(MODEL_YAML.read_text())


# Where the two differ on purpose: the DataModule's None means "batch_size" (30 in the schema as
# well), and direct construction (tests, notebooks) loads in-process where a run config uses workers.
_DATA_DIFFERENCES = {"eval_batch_size", "num_workers"}


def test_data_defaults():
    diff = _common(_dataclass_defaults(schema.DataConfig), _defaults(FlowsDataModule.__init__))
    assert [d for d in diff if d[0] not in _DATA_DIFFERENCES] == []


def test_callback_defaults():
    cb = schema.CallbacksConfig()
    assert _common(dataclasses.asdict(cb.latency), _defaults(LatencyProfiler.__init__)) == []
    assert _common(dataclasses.asdict(cb.plots), _defaults(PredictionPlots.__init__)) == []
    assert _common(dataclasses.asdict(cb.checkpoint), _defaults(InferenceExport.__init__)) == []


@pytest.mark.parametrize("section, ctor", [("encoder", SceneEncoder), ("prior", LearnedPrior),
                                           ("field", DisplacementField), ("scoring", ScoringHead)])
def test_model_part_defaults(model_yaml, section, ctor):
    config = {k: v for k, v in model_yaml["model"][section].items() if k not in _BUILD_KEYS}
    assert _common(config, _defaults(ctor.__init__)) == []


def test_nms_defaults(model_yaml):
    assert _common(model_yaml["model"]["nms"], _defaults(nms)) == []


def test_normalizer_defaults(model_yaml):
    from flows.model.normalizer import TrajectoryNormalizer

    assert _common(model_yaml["model"]["normalizer"], _defaults(TrajectoryNormalizer.from_manifest)) == []


def test_loss_defaults(model_yaml):
    assert _common(model_yaml["loss"], _defaults(FlowsObjective.__init__)) == []
    # the training-only keys of model.field are the objective's arguments, with the same defaults
    field = {k: v for k, v in model_yaml["model"]["field"].items() if k in OBJECTIVE_FIELD_KEYS}
    assert set(field) == set(OBJECTIVE_FIELD_KEYS) and _common(field, _defaults(FlowsObjective.__init__)) == []


def test_optim_and_inference_defaults(model_yaml):
    assert _common(model_yaml["optim"], _OPTIM_DEFAULTS) == []
    assert _common(model_yaml["inference"], _INFERENCE_DEFAULTS) == []
