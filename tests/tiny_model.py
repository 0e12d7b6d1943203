"""Tiny FlowS configs for fast CPU tests of the model, the losses and the module."""

from __future__ import annotations

import copy
from pathlib import Path

import torch
import yaml

from flows.model.flows_model import FlowsModel

REPO_ROOT = Path(__file__).resolve().parents[1]


def default_config() -> dict:
    """configs/model/flows.yaml as a dict (model, loss, optim, inference)."""
    with open(REPO_ROOT / "configs" / "model" / "flows.yaml") as f:
        return yaml.safe_load(f)


def tiny_config(**model_overrides: dict) -> dict:
    """The default config shrunk to D = 32 (one encoder layer); model_overrides update model sections."""
    cfg = copy.deepcopy(default_config())
    m = cfg["model"]
    m["encoder"].update(d_model=32, num_layers=1, num_heads=2, ffn_dim=64, num_neighbors=6, memory_size=8, dropout=0.0)
    m["prior"].update(hidden_dim=32, decoder_channels=16, dropout=0.0)
    m["field"].update(hidden_dim=32, num_heads=2, time_embed_dim=16, num_layers=1)
    m["scoring"].update(hidden_dim=32, num_heads=2)
    for section, values in model_overrides.items():
        m[section].update(values)
    cfg["optim"]["total_steps"] = 100
    cfg["optim"]["warmup_steps"] = 0
    return cfg


def activate_field(model: FlowsModel, std: float = 0.05, consistency: bool = True) -> FlowsModel:
    """The field's output layer starts at zero (an untrained field is a no-op): give it random weights, and the
    step tokens its objective would train (velocity and the consistency jumps, FlowsObjective defaults)."""
    from flows.losses.objective import FlowsObjective

    for p in model.field.out.parameters():
        torch.nn.init.normal_(p, std=std)
    model.set_step_tokens(FlowsObjective(consistency=consistency).trained_step_tokens())
    return model


def student_and_teacher(pairing: str = "wta"):
    """Two tiny FlowsModels (seed 0, in eval mode) whose field outputs are non-trivial: a student and its teacher."""
    torch.manual_seed(0)
    model = FlowsModel.build(tiny_config(field={"pairing": pairing})["model"])
    teacher = FlowsModel.build(tiny_config(field={"pairing": pairing})["model"])
    for m in (model, teacher):
        activate_field(m).eval()
    return model, teacher
