"""End to end: rigid motions of the scene move the global predictions rigidly; padding changes nothing."""

from __future__ import annotations

import math

import torch
from batch_factory import random_batch
from tiny_model import activate_field, tiny_config

from flows.model.flows_model import FlowsModel
from flows.model.frames import gather_target_pose, target_to_global


def _model():
    torch.manual_seed(0)
    model = FlowsModel.build(tiny_config()["model"])
    activate_field(model)
    return model.eval()


def _global_prediction(model, batch):
    pred = model.predict(batch)
    pose = gather_target_pose(batch["agent_pose"], batch["target_index"])
    return pred, target_to_global(pred["trajectory"], pose, batch["origin"])


def _transform_poses(pose: torch.Tensor, theta: float, shift: tuple[float, float]) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    x, y, h = pose.unbind(-1)
    h2 = torch.remainder(h + theta + math.pi, 2 * math.pi) - math.pi
    return torch.stack([c * x - s * y + shift[0], s * x + c * y + shift[1], h2], -1)


def test_rigid_motion_of_the_scene_moves_global_predictions_rigidly():
    model = _model()
    batch = random_batch(seed=5)
    batch["origin"] = torch.tensor([[1500.0, -800.0, 0.3], [-20.0, 40.0, -2.0]], dtype=torch.float64)
    pred, glob = _global_prediction(model, batch)
    theta, shift = 1.1, (35.0, -20.0)
    moved = dict(batch)
    moved["agent_pose"] = _transform_poses(batch["agent_pose"], theta, shift) * batch["agent_mask"][..., None]
    moved["map_pose"] = _transform_poses(batch["map_pose"], theta, shift) * batch["map_mask"][..., None]
    pred2, glob2 = _global_prediction(model, moved)
    mask = batch["target_mask"]
    # Target-frame predictions are unchanged ...
    assert float((pred2["trajectory"] - pred["trajectory"])[mask].abs().max()) < 1e-4
    # ... so global predictions move by the same rigid motion, expressed in the global frame.
    o = batch["origin"]
    c0, s0 = torch.cos(o[:, 2]), torch.sin(o[:, 2])
    rel = glob - o[:, None, None, None, :2]
    scene = torch.stack([c0[:, None, None, None] * rel[..., 0] + s0[:, None, None, None] * rel[..., 1],
                         -s0[:, None, None, None] * rel[..., 0] + c0[:, None, None, None] * rel[..., 1]], -1)
    scene_moved = torch.stack([math.cos(theta) * scene[..., 0] - math.sin(theta) * scene[..., 1] + shift[0],
                               math.sin(theta) * scene[..., 0] + math.cos(theta) * scene[..., 1] + shift[1]], -1)
    expected = torch.stack([c0[:, None, None, None] * scene_moved[..., 0] - s0[:, None, None, None] * scene_moved[..., 1],
                            s0[:, None, None, None] * scene_moved[..., 0] + c0[:, None, None, None] * scene_moved[..., 1]], -1)
    expected = expected + o[:, None, None, None, :2]
    assert glob2.dtype == torch.float64
    assert float((glob2 - expected)[mask].abs().max()) < 1e-4
    assert torch.allclose(pred2["score"][mask], pred["score"][mask], atol=1e-5)


def _pad(batch: dict, extra_agents: int, extra_map: int, extra_targets: int) -> dict:
    g = torch.Generator().manual_seed(9)
    out = dict(batch)

    def grow(x, dim, n, random=False):
        shape = list(x.shape)
        shape[dim] = n
        if random and x.is_floating_point():
            pad = torch.randn(shape, generator=g, dtype=x.dtype) * 50
        else:
            pad = torch.zeros(shape, dtype=x.dtype)
        return torch.cat([x, pad], dim)

    for key in ("agent_pose", "agent_features"):
        out[key] = grow(batch[key], 1, extra_agents, random=True)  # garbage behind a False mask
    for key in ("agent_valid", "agent_mask", "agent_type"):
        out[key] = grow(batch[key], 1, extra_agents)
    for key in ("map_pose", "map_features"):
        out[key] = grow(batch[key], 1, extra_map, random=True)
    for key in ("map_point_valid", "map_mask", "map_type"):
        out[key] = grow(batch[key], 1, extra_map)
    for key in ("target_index", "target_mask", "target_type", "target_future", "target_future_valid", "target_ids"):
        out[key] = grow(batch[key], 1, extra_targets)
    return out


def test_padding_changes_no_prediction():
    model = _model()
    batch = random_batch(seed=6)
    pred = model.predict(batch)
    padded = _pad(batch, extra_agents=5, extra_map=7, extra_targets=2)
    pred2 = model.predict(padded)
    N = batch["target_mask"].shape[1]
    mask = batch["target_mask"]
    for key in ("trajectory", "score", "candidates", "candidate_score"):
        assert float((pred2[key][:, :N] - pred[key])[mask].abs().max()) < 1e-4, key
