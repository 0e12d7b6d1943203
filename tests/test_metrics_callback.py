"""ValidationMetrics: target-frame model outputs + batch `gt` give the same numbers as the metric in the scene frame."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from metrics_scenes import straight_gt

from flows.callbacks.validation_metrics import ValidationMetrics
from flows.metrics.motion_metrics import MotionMetrics


def _scene_batch():
    """Two scenes of 3 agents; scene 0 has 2 targets, scene 1 one (its second target slot padded)."""
    g = torch.Generator().manual_seed(1)
    scenes = [straight_gt([12.0, 5.0, 1.0], headings=[0.3, -1.0, 2.5], types=[1, 1, 2]),
              straight_gt([8.0, 0.5, 3.0], headings=[-2.0, 0.0, 1.0], types=[2, 1, 1])]
    targets = [[0, 2], [1, 0]]
    mask = torch.tensor([[True, True], [True, False]])
    B, N, A = 2, 2, 3
    gt = {"target_future": torch.zeros(B, N, 80, 5), "target_future_valid": torch.zeros(B, N, 80, dtype=torch.bool),
          "target_current": torch.zeros(B, N, 7), "target_current_valid": torch.zeros(B, N, dtype=torch.bool),
          "box_future": torch.zeros(B, A, 16, 5), "box_future_valid": torch.zeros(B, A, 16, dtype=torch.bool),
          "box_current_valid": torch.ones(B, A, dtype=torch.bool), "target_row": torch.zeros(B, N, dtype=torch.long)}
    agent_pose = torch.zeros(B, A, 3)
    target_type = torch.zeros(B, N, dtype=torch.long)
    trajectory = torch.zeros(B, N, 6, 80, 2)
    score = torch.rand(B, N, 6, generator=g)
    for b, sc in enumerate(scenes):
        gt["box_future"][b] = sc.boxes[0].float()
        gt["box_future_valid"][b] = sc.box_valid[0]
        agent_pose[b] = sc.states[:, 0, :3].float()
        for n, row in enumerate(targets[b]):
            if not mask[b, n]:
                continue
            gt["target_future"][b, n] = sc.states[row, 1:].float()
            gt["target_future_valid"][b, n] = True
            gt["target_current"][b, n, :5] = sc.states[row, 0].float()
            gt["target_current"][b, n, 5:] = sc.size[row, 0].float()
            gt["target_current_valid"][b, n] = True
            gt["target_row"][b, n] = row
            target_type[b, n] = sc.object_type[row]
            # Modes: GT plus noise, expressed in the target's own frame (what model.predict returns).
            x0, y0, h = agent_pose[b, row].double()
            scene_xy = sc.states[row, 1:, :2][None] + torch.randn(6, 80, 2, generator=g, dtype=torch.float64)
            d = scene_xy - torch.stack([x0, y0])
            c, s = torch.cos(h), torch.sin(h)
            trajectory[b, n] = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1).float()
    batch = {"agent_pose": agent_pose, "target_index": torch.tensor(targets), "target_mask": mask,
             "target_type": target_type, "gt": gt, "scenario_id": ["a", "b"],
             "target_ids": torch.tensor(targets)}
    return batch, {"trajectory": trajectory, "score": score}, scenes, targets, mask


def test_callback_logs_the_scene_frame_metric():
    batch, outputs, scenes, targets, mask = _scene_batch()
    logged = {}
    module = SimpleNamespace(device=torch.device("cpu"), log=lambda name, value, **kw: logged.__setitem__(name, value))
    trainer = SimpleNamespace(sanity_checking=False, current_epoch=0)
    callback = ValidationMetrics(print_table=False)
    callback.on_validation_epoch_start(trainer, module)
    callback.on_validation_batch_end(trainer, module, outputs, batch, 0)
    callback.on_validation_epoch_end(trainer, module)

    expected = MotionMetrics()
    for b, sc in enumerate(scenes):
        for n, row in enumerate(targets[b]):
            if not mask[b, n]:
                continue
            pose = batch["agent_pose"][b, row].double()
            local = outputs["trajectory"][b, n].double()
            c, s = torch.cos(pose[2]), torch.sin(pose[2])
            xy = torch.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1) + pose[:2]
            one = straight_gt([0.0])
            one.object_type, one.states, one.valid = sc.object_type[row:row + 1], sc.states[row:row + 1].float().double(), sc.valid[row:row + 1]
            one.size, one.boxes, one.box_valid = sc.size[row:row + 1].float().double(), sc.boxes.float().double(), sc.box_valid
            one.row = torch.tensor([row])
            expected.update(xy[None], outputs["score"][b, n][None], one)
    report = expected.compute()
    assert logged["val/mAP"] == pytest.approx(report["average"]["mAP"], abs=1e-9)
    assert logged["val/minADE"] == pytest.approx(report["average"]["minADE"], abs=1e-5)
    assert logged["val/VEHICLE_8s/minFDE"] == pytest.approx(report["breakdowns"]["TYPE_VEHICLE_15"]["minFDE"], abs=1e-5)
    assert logged["val/PEDESTRIAN_3s/MissRate"] == report["breakdowns"]["TYPE_PEDESTRIAN_5"]["MissRate"]
    assert logged["val/soft_mAP"] == pytest.approx(report["average"]["soft_mAP"], abs=1e-9)
    assert "val/CYCLIST_3s/mAP" not in logged  # absent breakdowns are not logged
    assert callback.last_report["breakdowns"]["TYPE_VEHICLE_5"]["counts"]["agents"] == 2
