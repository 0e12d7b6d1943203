from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Trajectory(_message.Message):
    __slots__ = ("center_x", "center_y")
    CENTER_X_FIELD_NUMBER: _ClassVar[int]
    CENTER_Y_FIELD_NUMBER: _ClassVar[int]
    center_x: _containers.RepeatedScalarFieldContainer[float]
    center_y: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, center_x: _Optional[_Iterable[float]] = ..., center_y: _Optional[_Iterable[float]] = ...) -> None: ...

class ScoredTrajectory(_message.Message):
    __slots__ = ("trajectory", "confidence")
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    trajectory: Trajectory
    confidence: float
    def __init__(self, trajectory: _Optional[_Union[Trajectory, _Mapping]] = ..., confidence: _Optional[float] = ...) -> None: ...

class SingleObjectPrediction(_message.Message):
    __slots__ = ("object_id", "trajectories")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    object_id: int
    trajectories: _containers.RepeatedCompositeFieldContainer[ScoredTrajectory]
    def __init__(self, object_id: _Optional[int] = ..., trajectories: _Optional[_Iterable[_Union[ScoredTrajectory, _Mapping]]] = ...) -> None: ...

class PredictionSet(_message.Message):
    __slots__ = ("predictions",)
    PREDICTIONS_FIELD_NUMBER: _ClassVar[int]
    predictions: _containers.RepeatedCompositeFieldContainer[SingleObjectPrediction]
    def __init__(self, predictions: _Optional[_Iterable[_Union[SingleObjectPrediction, _Mapping]]] = ...) -> None: ...

class ObjectTrajectory(_message.Message):
    __slots__ = ("object_id", "trajectory")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    TRAJECTORY_FIELD_NUMBER: _ClassVar[int]
    object_id: int
    trajectory: Trajectory
    def __init__(self, object_id: _Optional[int] = ..., trajectory: _Optional[_Union[Trajectory, _Mapping]] = ...) -> None: ...

class ScoredJointTrajectory(_message.Message):
    __slots__ = ("trajectories", "confidence")
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    trajectories: _containers.RepeatedCompositeFieldContainer[ObjectTrajectory]
    confidence: float
    def __init__(self, trajectories: _Optional[_Iterable[_Union[ObjectTrajectory, _Mapping]]] = ..., confidence: _Optional[float] = ...) -> None: ...

class JointPrediction(_message.Message):
    __slots__ = ("joint_trajectories",)
    JOINT_TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    joint_trajectories: _containers.RepeatedCompositeFieldContainer[ScoredJointTrajectory]
    def __init__(self, joint_trajectories: _Optional[_Iterable[_Union[ScoredJointTrajectory, _Mapping]]] = ...) -> None: ...

class ChallengeScenarioPredictions(_message.Message):
    __slots__ = ("scenario_id", "single_predictions", "joint_prediction")
    SCENARIO_ID_FIELD_NUMBER: _ClassVar[int]
    SINGLE_PREDICTIONS_FIELD_NUMBER: _ClassVar[int]
    JOINT_PREDICTION_FIELD_NUMBER: _ClassVar[int]
    scenario_id: str
    single_predictions: PredictionSet
    joint_prediction: JointPrediction
    def __init__(self, scenario_id: _Optional[str] = ..., single_predictions: _Optional[_Union[PredictionSet, _Mapping]] = ..., joint_prediction: _Optional[_Union[JointPrediction, _Mapping]] = ...) -> None: ...

class MotionChallengeSubmission(_message.Message):
    __slots__ = ("account_name", "unique_method_name", "authors", "affiliation", "description", "method_link", "submission_type", "uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining", "public_model_names", "num_model_parameters", "scenario_predictions")
    class SubmissionType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        UNKNOWN: _ClassVar[MotionChallengeSubmission.SubmissionType]
        MOTION_PREDICTION: _ClassVar[MotionChallengeSubmission.SubmissionType]
        INTERACTION_PREDICTION: _ClassVar[MotionChallengeSubmission.SubmissionType]
    UNKNOWN: MotionChallengeSubmission.SubmissionType
    MOTION_PREDICTION: MotionChallengeSubmission.SubmissionType
    INTERACTION_PREDICTION: MotionChallengeSubmission.SubmissionType
    ACCOUNT_NAME_FIELD_NUMBER: _ClassVar[int]
    UNIQUE_METHOD_NAME_FIELD_NUMBER: _ClassVar[int]
    AUTHORS_FIELD_NUMBER: _ClassVar[int]
    AFFILIATION_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    METHOD_LINK_FIELD_NUMBER: _ClassVar[int]
    SUBMISSION_TYPE_FIELD_NUMBER: _ClassVar[int]
    USES_LIDAR_DATA_FIELD_NUMBER: _ClassVar[int]
    USES_CAMERA_DATA_FIELD_NUMBER: _ClassVar[int]
    USES_PUBLIC_MODEL_PRETRAINING_FIELD_NUMBER: _ClassVar[int]
    PUBLIC_MODEL_NAMES_FIELD_NUMBER: _ClassVar[int]
    NUM_MODEL_PARAMETERS_FIELD_NUMBER: _ClassVar[int]
    SCENARIO_PREDICTIONS_FIELD_NUMBER: _ClassVar[int]
    account_name: str
    unique_method_name: str
    authors: _containers.RepeatedScalarFieldContainer[str]
    affiliation: str
    description: str
    method_link: str
    submission_type: MotionChallengeSubmission.SubmissionType
    uses_lidar_data: bool
    uses_camera_data: bool
    uses_public_model_pretraining: bool
    public_model_names: _containers.RepeatedScalarFieldContainer[str]
    num_model_parameters: str
    scenario_predictions: _containers.RepeatedCompositeFieldContainer[ChallengeScenarioPredictions]
    def __init__(self, account_name: _Optional[str] = ..., unique_method_name: _Optional[str] = ..., authors: _Optional[_Iterable[str]] = ..., affiliation: _Optional[str] = ..., description: _Optional[str] = ..., method_link: _Optional[str] = ..., submission_type: _Optional[_Union[MotionChallengeSubmission.SubmissionType, str]] = ..., uses_lidar_data: _Optional[bool] = ..., uses_camera_data: _Optional[bool] = ..., uses_public_model_pretraining: _Optional[bool] = ..., public_model_names: _Optional[_Iterable[str]] = ..., num_model_parameters: _Optional[str] = ..., scenario_predictions: _Optional[_Iterable[_Union[ChallengeScenarioPredictions, _Mapping]]] = ...) -> None: ...
