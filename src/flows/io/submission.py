"""WOMD motion-challenge submissions: MotionChallengeSubmission shards in a tar.gz, validated first."""

from __future__ import annotations

import io
import os
import tarfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from data_prep.proto import motion_submission_pb2 as pb
from flows.io.atomic import atomic_write
from flows.io.predictions import PredictionsError

MAX_TRAJECTORIES = 6
NUM_POINTS = 16  # 2 Hz, 0.5 .. 8.0 s (track steps 15, 20, ..., 90)
MAX_LISTED = 50


@dataclass
class SubmissionMetadata:
    """The metadata fields of MotionChallengeSubmission."""

    account_name: str
    unique_method_name: str
    authors: list[str] = field(default_factory=list)
    affiliation: str = ""
    description: str = ""
    method_link: str = ""
    uses_lidar_data: bool = False
    uses_camera_data: bool = False
    uses_public_model_pretraining: bool = False
    num_model_parameters: str = ""
    public_model_names: list[str] = field(default_factory=list)


def shard_name(index: int, count: int) -> str:
    """Name of shard `index` of `count` inside the archive."""
    return f"motion_submission.binproto-{index:05d}-of-{count:05d}"


def to_two_hz(trajectory: np.ndarray) -> np.ndarray:
    """[R, K, 80 or 16, 2] -> [R, K, 16, 2] (10 Hz elements 4, 9, ..., 79)."""
    if trajectory.shape[2] == NUM_POINTS:
        return trajectory
    return trajectory[:, :, 4::5]


def required_from_scenarios(scenarios) -> dict[str, list[int]]:
    """scenario_id -> object ids of its tracks_to_predict, from Scenario protos."""
    return {s.scenario_id: [s.tracks[t.track_index].id for t in s.tracks_to_predict] for s in scenarios}


def check_coverage(pred: dict, required: Mapping[str, Sequence[int]], source: str = "predictions") -> None:
    """Raise PredictionsError naming every missing or unexpected (scenario, object)."""
    have = set(zip(pred["scenario_id"].tolist(), pred["object_id"].tolist(), strict=True))
    want = {(s, int(o)) for s, ids in required.items() for o in ids}
    problems = []
    missing = sorted(want - have)
    if missing:
        scenes = sorted({s for s, _ in missing if not any(k[0] == s for k in have)})
        listed = ", ".join(f"scenario {s} object {o}" for s, o in missing[:MAX_LISTED])
        problems.append(f"{len(missing)} tracks_to_predict without a prediction: {listed}")
        if scenes:
            problems.append(f"{len(scenes)} scenarios without any prediction: {', '.join(scenes[:MAX_LISTED])}")
    extra = sorted(have - want)
    if extra:
        listed = ", ".join(f"scenario {s} object {o}" for s, o in extra[:MAX_LISTED])
        problems.append(f"{len(extra)} predictions for objects that are not tracks_to_predict: {listed}")
    if problems:
        raise PredictionsError(source, problems)


def build_submissions(
    pred: dict, required: Mapping[str, Sequence[int]], meta: SubmissionMetadata, num_shards: int = 1,
    source: str = "predictions",
) -> list[pb.MotionChallengeSubmission]:
    """Validated predictions (global frame) -> `num_shards` MotionChallengeSubmission protos.

    Each target keeps its first 6 modes in the given order, at 2 Hz; scenarios are split evenly
    over the shards in the order of `required`.
    """
    for name, value in (("--account-name", meta.account_name), ("--method-name", meta.unique_method_name)):
        if not str(value).strip():
            raise ValueError(f"{name} is empty: the challenge server needs it")
    check_coverage(pred, required, source)
    if num_shards < 1:
        raise ValueError(f"--shards must be >= 1, got {num_shards}")
    if num_shards > max(len(required), 1):
        raise ValueError(f"--shards {num_shards} but only {len(required)} scenarios: every shard must hold at least "
                         f"one (use --shards {max(len(required), 1)} or fewer)")
    points = to_two_hz(pred["trajectory"])[:, :MAX_TRAJECTORIES]  # [R, <=6, 16, 2]
    scores = pred["score"][:, :MAX_TRAJECTORIES]
    row = {k: i for i, k in enumerate(zip(pred["scenario_id"].tolist(), pred["object_id"].tolist(), strict=True))}
    scenario_ids = list(required)
    shards = []
    for part in np.array_split(np.arange(len(scenario_ids)), num_shards):
        sub = pb.MotionChallengeSubmission(
            account_name=meta.account_name,
            unique_method_name=meta.unique_method_name,
            authors=list(meta.authors),
            affiliation=meta.affiliation,
            description=meta.description,
            method_link=meta.method_link,
            submission_type=pb.MotionChallengeSubmission.MOTION_PREDICTION,
            uses_lidar_data=meta.uses_lidar_data,
            uses_camera_data=meta.uses_camera_data,
            uses_public_model_pretraining=meta.uses_public_model_pretraining,
            num_model_parameters=meta.num_model_parameters,
            public_model_names=list(meta.public_model_names),
        )
        for i in part.tolist():
            sid = scenario_ids[i]
            scene = sub.scenario_predictions.add(scenario_id=sid)
            for oid in required[sid]:
                r = row[(sid, int(oid))]
                obj = scene.single_predictions.predictions.add(object_id=int(oid))
                for k in range(points.shape[1]):
                    st = obj.trajectories.add(confidence=float(scores[r, k]))
                    st.trajectory.center_x.extend(points[r, k, :, 0].tolist())
                    st.trajectory.center_y.extend(points[r, k, :, 1].tolist())
        shards.append(sub)
    return shards


def write_submission(path: str | os.PathLike, shards: Sequence[pb.MotionChallengeSubmission]) -> None:
    """Write the shards as a tar.gz atomically."""
    with atomic_write(path) as handle, tarfile.open(fileobj=handle, mode="w:gz") as tar:
        for i, sub in enumerate(shards):
            data = sub.SerializeToString()
            info = tarfile.TarInfo(shard_name(i, len(shards)))
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def read_submission(path: str | os.PathLike) -> list[pb.MotionChallengeSubmission]:
    """Parse every shard of a submission tar.gz (in name order)."""
    shards = []
    with tarfile.open(path, mode="r:gz") as tar:
        for member in sorted(tar.getmembers(), key=lambda m: m.name):
            if not member.isfile():
                continue
            sub = pb.MotionChallengeSubmission()
            sub.ParseFromString(tar.extractfile(member).read())
            shards.append(sub)
    return shards


def submission_to_predictions(shards: Sequence[pb.MotionChallengeSubmission]) -> dict:
    """Shards -> predictions dict (npz layout, T = 16); every target must carry the same number of modes."""
    sids, oids, trajs, scores = [], [], [], []
    for sub in shards:
        for scene in sub.scenario_predictions:
            for obj in scene.single_predictions.predictions:
                sids.append(scene.scenario_id)
                oids.append(obj.object_id)
                trajs.append([np.stack([t.trajectory.center_x, t.trajectory.center_y], -1) for t in obj.trajectories])
                scores.append([t.confidence for t in obj.trajectories])
    return {
        "scenario_id": np.asarray(sids, dtype=str),
        "object_id": np.asarray(oids, dtype=np.int64),
        "trajectory": np.asarray(trajs, dtype=np.float32).reshape(len(sids), -1, NUM_POINTS, 2),
        "score": np.asarray(scores, dtype=np.float32).reshape(len(sids), -1),
    }
