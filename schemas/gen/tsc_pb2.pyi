import datetime

from google.protobuf import timestamp_pb2 as _timestamp_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ShelfRaw(_message.Message):
    __slots__ = ("shelf_id", "device_seq", "device_time_us", "counts", "host_time")
    SHELF_ID_FIELD_NUMBER: _ClassVar[int]
    DEVICE_SEQ_FIELD_NUMBER: _ClassVar[int]
    DEVICE_TIME_US_FIELD_NUMBER: _ClassVar[int]
    COUNTS_FIELD_NUMBER: _ClassVar[int]
    HOST_TIME_FIELD_NUMBER: _ClassVar[int]
    shelf_id: str
    device_seq: int
    device_time_us: int
    counts: _containers.RepeatedScalarFieldContainer[int]
    host_time: _timestamp_pb2.Timestamp
    def __init__(self, shelf_id: _Optional[str] = ..., device_seq: _Optional[int] = ..., device_time_us: _Optional[int] = ..., counts: _Optional[_Iterable[int]] = ..., host_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ...) -> None: ...

class ShelfStatus(_message.Message):
    __slots__ = ("shelf_id", "port", "connected", "frames_good", "frames_bad_crc", "frames_malformed", "bytes_skipped", "gaps", "reconnects", "rate_hz", "outage_s", "last_error", "take_active", "take_name", "rejected_samples")
    SHELF_ID_FIELD_NUMBER: _ClassVar[int]
    PORT_FIELD_NUMBER: _ClassVar[int]
    CONNECTED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_GOOD_FIELD_NUMBER: _ClassVar[int]
    FRAMES_BAD_CRC_FIELD_NUMBER: _ClassVar[int]
    FRAMES_MALFORMED_FIELD_NUMBER: _ClassVar[int]
    BYTES_SKIPPED_FIELD_NUMBER: _ClassVar[int]
    GAPS_FIELD_NUMBER: _ClassVar[int]
    RECONNECTS_FIELD_NUMBER: _ClassVar[int]
    RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    OUTAGE_S_FIELD_NUMBER: _ClassVar[int]
    LAST_ERROR_FIELD_NUMBER: _ClassVar[int]
    TAKE_ACTIVE_FIELD_NUMBER: _ClassVar[int]
    TAKE_NAME_FIELD_NUMBER: _ClassVar[int]
    REJECTED_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    shelf_id: str
    port: str
    connected: bool
    frames_good: int
    frames_bad_crc: int
    frames_malformed: int
    bytes_skipped: int
    gaps: int
    reconnects: int
    rate_hz: float
    outage_s: float
    last_error: str
    take_active: bool
    take_name: str
    rejected_samples: int
    def __init__(self, shelf_id: _Optional[str] = ..., port: _Optional[str] = ..., connected: _Optional[bool] = ..., frames_good: _Optional[int] = ..., frames_bad_crc: _Optional[int] = ..., frames_malformed: _Optional[int] = ..., bytes_skipped: _Optional[int] = ..., gaps: _Optional[int] = ..., reconnects: _Optional[int] = ..., rate_hz: _Optional[float] = ..., outage_s: _Optional[float] = ..., last_error: _Optional[str] = ..., take_active: _Optional[bool] = ..., take_name: _Optional[str] = ..., rejected_samples: _Optional[int] = ...) -> None: ...

class DemoSample(_message.Message):
    __slots__ = ("t_s", "positions_rad", "velocities_rad_s")
    T_S_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_RAD_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_RAD_S_FIELD_NUMBER: _ClassVar[int]
    t_s: float
    positions_rad: _containers.RepeatedScalarFieldContainer[float]
    velocities_rad_s: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, t_s: _Optional[float] = ..., positions_rad: _Optional[_Iterable[float]] = ..., velocities_rad_s: _Optional[_Iterable[float]] = ...) -> None: ...

class Demonstration(_message.Message):
    __slots__ = ("name", "source", "joint_names", "samples", "calibration_json", "filter_json", "metadata", "created", "path")
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    JOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    CALIBRATION_JSON_FIELD_NUMBER: _ClassVar[int]
    FILTER_JSON_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    CREATED_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    name: str
    source: str
    joint_names: _containers.RepeatedScalarFieldContainer[str]
    samples: _containers.RepeatedCompositeFieldContainer[DemoSample]
    calibration_json: str
    filter_json: str
    metadata: _containers.ScalarMap[str, str]
    created: _timestamp_pb2.Timestamp
    path: str
    def __init__(self, name: _Optional[str] = ..., source: _Optional[str] = ..., joint_names: _Optional[_Iterable[str]] = ..., samples: _Optional[_Iterable[_Union[DemoSample, _Mapping]]] = ..., calibration_json: _Optional[str] = ..., filter_json: _Optional[str] = ..., metadata: _Optional[_Mapping[str, str]] = ..., created: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., path: _Optional[str] = ...) -> None: ...

class TakeRequest(_message.Message):
    __slots__ = ("command", "name")
    class Command(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        STATUS: _ClassVar[TakeRequest.Command]
        START: _ClassVar[TakeRequest.Command]
        STOP: _ClassVar[TakeRequest.Command]
    STATUS: TakeRequest.Command
    START: TakeRequest.Command
    STOP: TakeRequest.Command
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    command: TakeRequest.Command
    name: str
    def __init__(self, command: _Optional[_Union[TakeRequest.Command, str]] = ..., name: _Optional[str] = ...) -> None: ...

class TakeReply(_message.Message):
    __slots__ = ("ok", "message", "path", "samples")
    OK_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    ok: bool
    message: str
    path: str
    samples: int
    def __init__(self, ok: _Optional[bool] = ..., message: _Optional[str] = ..., path: _Optional[str] = ..., samples: _Optional[int] = ...) -> None: ...

class SimResetRequest(_message.Message):
    __slots__ = ("env_id", "seed", "task", "options_json", "session", "demo")
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_JSON_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    DEMO_FIELD_NUMBER: _ClassVar[int]
    env_id: str
    seed: int
    task: str
    options_json: str
    session: str
    demo: Demonstration
    def __init__(self, env_id: _Optional[str] = ..., seed: _Optional[int] = ..., task: _Optional[str] = ..., options_json: _Optional[str] = ..., session: _Optional[str] = ..., demo: _Optional[_Union[Demonstration, _Mapping]] = ...) -> None: ...

class TwinStepInfo(_message.Message):
    __slots__ = ("step", "sim_time_s", "joints_rad", "theta_cmd_rad", "demo_index", "reward_terms", "wheel_deg", "target_wheel_deg", "palm_dist_left_m", "palm_dist_right_m", "fingertip", "target", "track_point", "points_reached")
    class RewardTermsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    STEP_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    JOINTS_RAD_FIELD_NUMBER: _ClassVar[int]
    THETA_CMD_RAD_FIELD_NUMBER: _ClassVar[int]
    DEMO_INDEX_FIELD_NUMBER: _ClassVar[int]
    REWARD_TERMS_FIELD_NUMBER: _ClassVar[int]
    WHEEL_DEG_FIELD_NUMBER: _ClassVar[int]
    TARGET_WHEEL_DEG_FIELD_NUMBER: _ClassVar[int]
    PALM_DIST_LEFT_M_FIELD_NUMBER: _ClassVar[int]
    PALM_DIST_RIGHT_M_FIELD_NUMBER: _ClassVar[int]
    FINGERTIP_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    TRACK_POINT_FIELD_NUMBER: _ClassVar[int]
    POINTS_REACHED_FIELD_NUMBER: _ClassVar[int]
    step: int
    sim_time_s: float
    joints_rad: _containers.RepeatedScalarFieldContainer[float]
    theta_cmd_rad: _containers.RepeatedScalarFieldContainer[float]
    demo_index: int
    reward_terms: _containers.ScalarMap[str, float]
    wheel_deg: float
    target_wheel_deg: float
    palm_dist_left_m: float
    palm_dist_right_m: float
    fingertip: _containers.RepeatedScalarFieldContainer[float]
    target: _containers.RepeatedScalarFieldContainer[float]
    track_point: int
    points_reached: int
    def __init__(self, step: _Optional[int] = ..., sim_time_s: _Optional[float] = ..., joints_rad: _Optional[_Iterable[float]] = ..., theta_cmd_rad: _Optional[_Iterable[float]] = ..., demo_index: _Optional[int] = ..., reward_terms: _Optional[_Mapping[str, float]] = ..., wheel_deg: _Optional[float] = ..., target_wheel_deg: _Optional[float] = ..., palm_dist_left_m: _Optional[float] = ..., palm_dist_right_m: _Optional[float] = ..., fingertip: _Optional[_Iterable[float]] = ..., target: _Optional[_Iterable[float]] = ..., track_point: _Optional[int] = ..., points_reached: _Optional[int] = ...) -> None: ...

class TwinEnvSpec(_message.Message):
    __slots__ = ("obs_low", "obs_high", "act_low", "act_high", "control_period_s", "start_joints_rad")
    OBS_LOW_FIELD_NUMBER: _ClassVar[int]
    OBS_HIGH_FIELD_NUMBER: _ClassVar[int]
    ACT_LOW_FIELD_NUMBER: _ClassVar[int]
    ACT_HIGH_FIELD_NUMBER: _ClassVar[int]
    CONTROL_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    START_JOINTS_RAD_FIELD_NUMBER: _ClassVar[int]
    obs_low: _containers.RepeatedScalarFieldContainer[float]
    obs_high: _containers.RepeatedScalarFieldContainer[float]
    act_low: _containers.RepeatedScalarFieldContainer[float]
    act_high: _containers.RepeatedScalarFieldContainer[float]
    control_period_s: float
    start_joints_rad: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, obs_low: _Optional[_Iterable[float]] = ..., obs_high: _Optional[_Iterable[float]] = ..., act_low: _Optional[_Iterable[float]] = ..., act_high: _Optional[_Iterable[float]] = ..., control_period_s: _Optional[float] = ..., start_joints_rad: _Optional[_Iterable[float]] = ...) -> None: ...

class SimResetReply(_message.Message):
    __slots__ = ("observation", "error", "info", "spec")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    SPEC_FIELD_NUMBER: _ClassVar[int]
    observation: _containers.RepeatedScalarFieldContainer[float]
    error: str
    info: TwinStepInfo
    spec: TwinEnvSpec
    def __init__(self, observation: _Optional[_Iterable[float]] = ..., error: _Optional[str] = ..., info: _Optional[_Union[TwinStepInfo, _Mapping]] = ..., spec: _Optional[_Union[TwinEnvSpec, _Mapping]] = ...) -> None: ...

class SimStepRequest(_message.Message):
    __slots__ = ("action", "session")
    ACTION_FIELD_NUMBER: _ClassVar[int]
    SESSION_FIELD_NUMBER: _ClassVar[int]
    action: _containers.RepeatedScalarFieldContainer[float]
    session: str
    def __init__(self, action: _Optional[_Iterable[float]] = ..., session: _Optional[str] = ...) -> None: ...

class SimStepReply(_message.Message):
    __slots__ = ("observation", "reward", "terminated", "truncated", "error", "info")
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    TERMINATED_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    observation: _containers.RepeatedScalarFieldContainer[float]
    reward: float
    terminated: bool
    truncated: bool
    error: str
    info: TwinStepInfo
    def __init__(self, observation: _Optional[_Iterable[float]] = ..., reward: _Optional[float] = ..., terminated: _Optional[bool] = ..., truncated: _Optional[bool] = ..., error: _Optional[str] = ..., info: _Optional[_Union[TwinStepInfo, _Mapping]] = ...) -> None: ...

class TwinTask(_message.Message):
    __slots__ = ("task", "sim_time_s", "episode", "step", "wheel_rad", "wheel_target_rad", "palm_dist_left_m", "palm_dist_right_m", "fingertip_x", "fingertip_y", "target_x", "target_y", "track_point", "reward_terms", "mode", "plan_name", "plan_points", "max_palm_dist_m", "clamped_points", "joints_rad", "wheel_final_error_rad")
    class RewardTermsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    TASK_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    WHEEL_RAD_FIELD_NUMBER: _ClassVar[int]
    WHEEL_TARGET_RAD_FIELD_NUMBER: _ClassVar[int]
    PALM_DIST_LEFT_M_FIELD_NUMBER: _ClassVar[int]
    PALM_DIST_RIGHT_M_FIELD_NUMBER: _ClassVar[int]
    FINGERTIP_X_FIELD_NUMBER: _ClassVar[int]
    FINGERTIP_Y_FIELD_NUMBER: _ClassVar[int]
    TARGET_X_FIELD_NUMBER: _ClassVar[int]
    TARGET_Y_FIELD_NUMBER: _ClassVar[int]
    TRACK_POINT_FIELD_NUMBER: _ClassVar[int]
    REWARD_TERMS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    PLAN_NAME_FIELD_NUMBER: _ClassVar[int]
    PLAN_POINTS_FIELD_NUMBER: _ClassVar[int]
    MAX_PALM_DIST_M_FIELD_NUMBER: _ClassVar[int]
    CLAMPED_POINTS_FIELD_NUMBER: _ClassVar[int]
    JOINTS_RAD_FIELD_NUMBER: _ClassVar[int]
    WHEEL_FINAL_ERROR_RAD_FIELD_NUMBER: _ClassVar[int]
    task: str
    sim_time_s: float
    episode: int
    step: int
    wheel_rad: float
    wheel_target_rad: float
    palm_dist_left_m: float
    palm_dist_right_m: float
    fingertip_x: float
    fingertip_y: float
    target_x: float
    target_y: float
    track_point: int
    reward_terms: _containers.ScalarMap[str, float]
    mode: str
    plan_name: str
    plan_points: int
    max_palm_dist_m: float
    clamped_points: int
    joints_rad: _containers.RepeatedScalarFieldContainer[float]
    wheel_final_error_rad: float
    def __init__(self, task: _Optional[str] = ..., sim_time_s: _Optional[float] = ..., episode: _Optional[int] = ..., step: _Optional[int] = ..., wheel_rad: _Optional[float] = ..., wheel_target_rad: _Optional[float] = ..., palm_dist_left_m: _Optional[float] = ..., palm_dist_right_m: _Optional[float] = ..., fingertip_x: _Optional[float] = ..., fingertip_y: _Optional[float] = ..., target_x: _Optional[float] = ..., target_y: _Optional[float] = ..., track_point: _Optional[int] = ..., reward_terms: _Optional[_Mapping[str, float]] = ..., mode: _Optional[str] = ..., plan_name: _Optional[str] = ..., plan_points: _Optional[int] = ..., max_palm_dist_m: _Optional[float] = ..., clamped_points: _Optional[int] = ..., joints_rad: _Optional[_Iterable[float]] = ..., wheel_final_error_rad: _Optional[float] = ...) -> None: ...

class LearnerStep(_message.Message):
    __slots__ = ("run", "agent", "global_step", "episode", "reward", "reward_terms", "critic_loss", "actor_loss", "steps_per_s", "variant", "seed")
    class RewardTermsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    RUN_FIELD_NUMBER: _ClassVar[int]
    AGENT_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_STEP_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    REWARD_TERMS_FIELD_NUMBER: _ClassVar[int]
    CRITIC_LOSS_FIELD_NUMBER: _ClassVar[int]
    ACTOR_LOSS_FIELD_NUMBER: _ClassVar[int]
    STEPS_PER_S_FIELD_NUMBER: _ClassVar[int]
    VARIANT_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    run: str
    agent: int
    global_step: int
    episode: int
    reward: float
    reward_terms: _containers.ScalarMap[str, float]
    critic_loss: float
    actor_loss: float
    steps_per_s: float
    variant: str
    seed: int
    def __init__(self, run: _Optional[str] = ..., agent: _Optional[int] = ..., global_step: _Optional[int] = ..., episode: _Optional[int] = ..., reward: _Optional[float] = ..., reward_terms: _Optional[_Mapping[str, float]] = ..., critic_loss: _Optional[float] = ..., actor_loss: _Optional[float] = ..., steps_per_s: _Optional[float] = ..., variant: _Optional[str] = ..., seed: _Optional[int] = ...) -> None: ...

class LearnerEpisode(_message.Message):
    __slots__ = ("run", "agent", "episode", "episode_return", "steps", "wall_s", "reward_terms", "final_wheel_deg", "final_palm_dist_m", "updates", "variant", "seed")
    class RewardTermsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    RUN_FIELD_NUMBER: _ClassVar[int]
    AGENT_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_RETURN_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    WALL_S_FIELD_NUMBER: _ClassVar[int]
    REWARD_TERMS_FIELD_NUMBER: _ClassVar[int]
    FINAL_WHEEL_DEG_FIELD_NUMBER: _ClassVar[int]
    FINAL_PALM_DIST_M_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    VARIANT_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    run: str
    agent: int
    episode: int
    episode_return: float
    steps: int
    wall_s: float
    reward_terms: _containers.ScalarMap[str, float]
    final_wheel_deg: float
    final_palm_dist_m: float
    updates: int
    variant: str
    seed: int
    def __init__(self, run: _Optional[str] = ..., agent: _Optional[int] = ..., episode: _Optional[int] = ..., episode_return: _Optional[float] = ..., steps: _Optional[int] = ..., wall_s: _Optional[float] = ..., reward_terms: _Optional[_Mapping[str, float]] = ..., final_wheel_deg: _Optional[float] = ..., final_palm_dist_m: _Optional[float] = ..., updates: _Optional[int] = ..., variant: _Optional[str] = ..., seed: _Optional[int] = ...) -> None: ...

class TrajectoryPoint(_message.Message):
    __slots__ = ("t_s", "positions_rad")
    T_S_FIELD_NUMBER: _ClassVar[int]
    POSITIONS_RAD_FIELD_NUMBER: _ClassVar[int]
    t_s: float
    positions_rad: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, t_s: _Optional[float] = ..., positions_rad: _Optional[_Iterable[float]] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("name", "source", "joint_names", "points", "period_s", "path", "skill")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    JOINT_NAMES_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    SKILL_FIELD_NUMBER: _ClassVar[int]
    name: str
    source: str
    joint_names: _containers.RepeatedScalarFieldContainer[str]
    points: _containers.RepeatedCompositeFieldContainer[TrajectoryPoint]
    period_s: float
    path: str
    skill: SkillRef
    def __init__(self, name: _Optional[str] = ..., source: _Optional[str] = ..., joint_names: _Optional[_Iterable[str]] = ..., points: _Optional[_Iterable[_Union[TrajectoryPoint, _Mapping]]] = ..., period_s: _Optional[float] = ..., path: _Optional[str] = ..., skill: _Optional[_Union[SkillRef, _Mapping]] = ...) -> None: ...

class SkillRef(_message.Message):
    __slots__ = ("name", "origin", "wheel_target_deg", "template", "parts", "request_id")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_FIELD_NUMBER: _ClassVar[int]
    WHEEL_TARGET_DEG_FIELD_NUMBER: _ClassVar[int]
    TEMPLATE_FIELD_NUMBER: _ClassVar[int]
    PARTS_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    name: str
    origin: str
    wheel_target_deg: float
    template: str
    parts: _containers.RepeatedScalarFieldContainer[str]
    request_id: str
    def __init__(self, name: _Optional[str] = ..., origin: _Optional[str] = ..., wheel_target_deg: _Optional[float] = ..., template: _Optional[str] = ..., parts: _Optional[_Iterable[str]] = ..., request_id: _Optional[str] = ...) -> None: ...

class SkillRequest(_message.Message):
    __slots__ = ("command", "names", "wait_s")
    class Command(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        LIST: _ClassVar[SkillRequest.Command]
        SHOW: _ClassVar[SkillRequest.Command]
        PERFORM: _ClassVar[SkillRequest.Command]
        DELETE: _ClassVar[SkillRequest.Command]
    LIST: SkillRequest.Command
    SHOW: SkillRequest.Command
    PERFORM: SkillRequest.Command
    DELETE: SkillRequest.Command
    COMMAND_FIELD_NUMBER: _ClassVar[int]
    NAMES_FIELD_NUMBER: _ClassVar[int]
    WAIT_S_FIELD_NUMBER: _ClassVar[int]
    command: SkillRequest.Command
    names: _containers.RepeatedScalarFieldContainer[str]
    wait_s: float
    def __init__(self, command: _Optional[_Union[SkillRequest.Command, str]] = ..., names: _Optional[_Iterable[str]] = ..., wait_s: _Optional[float] = ...) -> None: ...

class SkillInfo(_message.Message):
    __slots__ = ("name", "origin", "wheel_target_deg", "approved", "verdict", "plan_sha256", "plan_duration_s", "time_to_skill_s", "folder")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_FIELD_NUMBER: _ClassVar[int]
    WHEEL_TARGET_DEG_FIELD_NUMBER: _ClassVar[int]
    APPROVED_FIELD_NUMBER: _ClassVar[int]
    VERDICT_FIELD_NUMBER: _ClassVar[int]
    PLAN_SHA256_FIELD_NUMBER: _ClassVar[int]
    PLAN_DURATION_S_FIELD_NUMBER: _ClassVar[int]
    TIME_TO_SKILL_S_FIELD_NUMBER: _ClassVar[int]
    FOLDER_FIELD_NUMBER: _ClassVar[int]
    name: str
    origin: str
    wheel_target_deg: float
    approved: bool
    verdict: str
    plan_sha256: str
    plan_duration_s: float
    time_to_skill_s: float
    folder: str
    def __init__(self, name: _Optional[str] = ..., origin: _Optional[str] = ..., wheel_target_deg: _Optional[float] = ..., approved: _Optional[bool] = ..., verdict: _Optional[str] = ..., plan_sha256: _Optional[str] = ..., plan_duration_s: _Optional[float] = ..., time_to_skill_s: _Optional[float] = ..., folder: _Optional[str] = ...) -> None: ...

class SkillReply(_message.Message):
    __slots__ = ("ok", "message", "skills", "plan_sha256", "verdict")
    OK_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    SKILLS_FIELD_NUMBER: _ClassVar[int]
    PLAN_SHA256_FIELD_NUMBER: _ClassVar[int]
    VERDICT_FIELD_NUMBER: _ClassVar[int]
    ok: bool
    message: str
    skills: _containers.RepeatedCompositeFieldContainer[SkillInfo]
    plan_sha256: str
    verdict: PlanVerdict
    def __init__(self, ok: _Optional[bool] = ..., message: _Optional[str] = ..., skills: _Optional[_Iterable[_Union[SkillInfo, _Mapping]]] = ..., plan_sha256: _Optional[str] = ..., verdict: _Optional[_Union[PlanVerdict, _Mapping]] = ...) -> None: ...

class PlanCheck(_message.Message):
    __slots__ = ("check", "passed", "reasons")
    CHECK_FIELD_NUMBER: _ClassVar[int]
    PASSED_FIELD_NUMBER: _ClassVar[int]
    REASONS_FIELD_NUMBER: _ClassVar[int]
    check: str
    passed: bool
    reasons: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, check: _Optional[str] = ..., passed: _Optional[bool] = ..., reasons: _Optional[_Iterable[str]] = ...) -> None: ...

class PlanVerdict(_message.Message):
    __slots__ = ("plan_name", "plan_sha256", "approved", "reasons", "checks", "issued_unix_ns", "valid_for_s", "verify_s", "plan_duration_s", "task", "robot", "final_wheel_rad", "wheel_target_rad", "max_palm_dist_m", "final_palm_dist_left_m", "final_palm_dist_right_m", "verified", "skill", "signature")
    PLAN_NAME_FIELD_NUMBER: _ClassVar[int]
    PLAN_SHA256_FIELD_NUMBER: _ClassVar[int]
    APPROVED_FIELD_NUMBER: _ClassVar[int]
    REASONS_FIELD_NUMBER: _ClassVar[int]
    CHECKS_FIELD_NUMBER: _ClassVar[int]
    ISSUED_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    VALID_FOR_S_FIELD_NUMBER: _ClassVar[int]
    VERIFY_S_FIELD_NUMBER: _ClassVar[int]
    PLAN_DURATION_S_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    ROBOT_FIELD_NUMBER: _ClassVar[int]
    FINAL_WHEEL_RAD_FIELD_NUMBER: _ClassVar[int]
    WHEEL_TARGET_RAD_FIELD_NUMBER: _ClassVar[int]
    MAX_PALM_DIST_M_FIELD_NUMBER: _ClassVar[int]
    FINAL_PALM_DIST_LEFT_M_FIELD_NUMBER: _ClassVar[int]
    FINAL_PALM_DIST_RIGHT_M_FIELD_NUMBER: _ClassVar[int]
    VERIFIED_FIELD_NUMBER: _ClassVar[int]
    SKILL_FIELD_NUMBER: _ClassVar[int]
    SIGNATURE_FIELD_NUMBER: _ClassVar[int]
    plan_name: str
    plan_sha256: str
    approved: bool
    reasons: _containers.RepeatedScalarFieldContainer[str]
    checks: _containers.RepeatedCompositeFieldContainer[PlanCheck]
    issued_unix_ns: int
    valid_for_s: float
    verify_s: float
    plan_duration_s: float
    task: str
    robot: str
    final_wheel_rad: float
    wheel_target_rad: float
    max_palm_dist_m: float
    final_palm_dist_left_m: float
    final_palm_dist_right_m: float
    verified: Trajectory
    skill: SkillRef
    signature: VerdictSignature
    def __init__(self, plan_name: _Optional[str] = ..., plan_sha256: _Optional[str] = ..., approved: _Optional[bool] = ..., reasons: _Optional[_Iterable[str]] = ..., checks: _Optional[_Iterable[_Union[PlanCheck, _Mapping]]] = ..., issued_unix_ns: _Optional[int] = ..., valid_for_s: _Optional[float] = ..., verify_s: _Optional[float] = ..., plan_duration_s: _Optional[float] = ..., task: _Optional[str] = ..., robot: _Optional[str] = ..., final_wheel_rad: _Optional[float] = ..., wheel_target_rad: _Optional[float] = ..., max_palm_dist_m: _Optional[float] = ..., final_palm_dist_left_m: _Optional[float] = ..., final_palm_dist_right_m: _Optional[float] = ..., verified: _Optional[_Union[Trajectory, _Mapping]] = ..., skill: _Optional[_Union[SkillRef, _Mapping]] = ..., signature: _Optional[_Union[VerdictSignature, _Mapping]] = ...) -> None: ...

class VerdictSignature(_message.Message):
    __slots__ = ("signer", "certificate_der", "signature", "algorithm")
    SIGNER_FIELD_NUMBER: _ClassVar[int]
    CERTIFICATE_DER_FIELD_NUMBER: _ClassVar[int]
    SIGNATURE_FIELD_NUMBER: _ClassVar[int]
    ALGORITHM_FIELD_NUMBER: _ClassVar[int]
    signer: str
    certificate_der: bytes
    signature: bytes
    algorithm: str
    def __init__(self, signer: _Optional[str] = ..., certificate_der: _Optional[bytes] = ..., signature: _Optional[bytes] = ..., algorithm: _Optional[str] = ...) -> None: ...

class TwinWatch(_message.Message):
    __slots__ = ("plan_name", "plan_sha256", "state", "feedback_unix_ns", "predicted_rad", "actual_rad", "divergence_rad", "tolerance_rad", "max_divergence_rad", "reason", "samples")
    PLAN_NAME_FIELD_NUMBER: _ClassVar[int]
    PLAN_SHA256_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    FEEDBACK_UNIX_NS_FIELD_NUMBER: _ClassVar[int]
    PREDICTED_RAD_FIELD_NUMBER: _ClassVar[int]
    ACTUAL_RAD_FIELD_NUMBER: _ClassVar[int]
    DIVERGENCE_RAD_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_RAD_FIELD_NUMBER: _ClassVar[int]
    MAX_DIVERGENCE_RAD_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    plan_name: str
    plan_sha256: str
    state: str
    feedback_unix_ns: int
    predicted_rad: _containers.RepeatedScalarFieldContainer[float]
    actual_rad: _containers.RepeatedScalarFieldContainer[float]
    divergence_rad: _containers.RepeatedScalarFieldContainer[float]
    tolerance_rad: float
    max_divergence_rad: float
    reason: str
    samples: int
    def __init__(self, plan_name: _Optional[str] = ..., plan_sha256: _Optional[str] = ..., state: _Optional[str] = ..., feedback_unix_ns: _Optional[int] = ..., predicted_rad: _Optional[_Iterable[float]] = ..., actual_rad: _Optional[_Iterable[float]] = ..., divergence_rad: _Optional[_Iterable[float]] = ..., tolerance_rad: _Optional[float] = ..., max_divergence_rad: _Optional[float] = ..., reason: _Optional[str] = ..., samples: _Optional[int] = ...) -> None: ...

class MirrorGate(_message.Message):
    __slots__ = ("open", "reason", "rejected")
    OPEN_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    open: bool
    reason: str
    rejected: int
    def __init__(self, open: _Optional[bool] = ..., reason: _Optional[str] = ..., rejected: _Optional[int] = ...) -> None: ...

class DriveStatus(_message.Message):
    __slots__ = ("node_id", "joint", "state", "statusword", "fault", "error_code", "position_rad", "following_error_rad", "error_text", "following_error_max_rad")
    NODE_ID_FIELD_NUMBER: _ClassVar[int]
    JOINT_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    STATUSWORD_FIELD_NUMBER: _ClassVar[int]
    FAULT_FIELD_NUMBER: _ClassVar[int]
    ERROR_CODE_FIELD_NUMBER: _ClassVar[int]
    POSITION_RAD_FIELD_NUMBER: _ClassVar[int]
    FOLLOWING_ERROR_RAD_FIELD_NUMBER: _ClassVar[int]
    ERROR_TEXT_FIELD_NUMBER: _ClassVar[int]
    FOLLOWING_ERROR_MAX_RAD_FIELD_NUMBER: _ClassVar[int]
    node_id: int
    joint: str
    state: str
    statusword: int
    fault: bool
    error_code: int
    position_rad: float
    following_error_rad: float
    error_text: str
    following_error_max_rad: float
    def __init__(self, node_id: _Optional[int] = ..., joint: _Optional[str] = ..., state: _Optional[str] = ..., statusword: _Optional[int] = ..., fault: _Optional[bool] = ..., error_code: _Optional[int] = ..., position_rad: _Optional[float] = ..., following_error_rad: _Optional[float] = ..., error_text: _Optional[str] = ..., following_error_max_rad: _Optional[float] = ...) -> None: ...

class ActuatorStatus(_message.Message):
    __slots__ = ("interface", "mode", "drives", "cycles", "late_cycles", "deadline_misses", "lateness_median_us", "lateness_p99_us", "reason", "plans_rejected", "last_rejection", "setpoints_clamped", "tracking_error_max_rad", "plan", "plan_to_first_setpoint_ms", "watchdog_holds", "samples_rejected", "frames_sent", "frames_received", "lateness_max_us", "estop", "sync_period_s", "plans_done", "gate", "plan_sha256", "plans_waiting", "host_stalls", "host_stall_max_ms", "drive_waits", "drive_wait_max_ms", "skill", "phases", "bare_cycles", "bare_deadline_misses", "bare_lateness_median_us", "bare_lateness_p99_us", "bare_lateness_max_us", "realtime", "gc_collections", "gc_longest_ms", "verdicts_refused")
    INTERFACE_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    DRIVES_FIELD_NUMBER: _ClassVar[int]
    CYCLES_FIELD_NUMBER: _ClassVar[int]
    LATE_CYCLES_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MISSES_FIELD_NUMBER: _ClassVar[int]
    LATENESS_MEDIAN_US_FIELD_NUMBER: _ClassVar[int]
    LATENESS_P99_US_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    PLANS_REJECTED_FIELD_NUMBER: _ClassVar[int]
    LAST_REJECTION_FIELD_NUMBER: _ClassVar[int]
    SETPOINTS_CLAMPED_FIELD_NUMBER: _ClassVar[int]
    TRACKING_ERROR_MAX_RAD_FIELD_NUMBER: _ClassVar[int]
    PLAN_FIELD_NUMBER: _ClassVar[int]
    PLAN_TO_FIRST_SETPOINT_MS_FIELD_NUMBER: _ClassVar[int]
    WATCHDOG_HOLDS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_REJECTED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_SENT_FIELD_NUMBER: _ClassVar[int]
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    LATENESS_MAX_US_FIELD_NUMBER: _ClassVar[int]
    ESTOP_FIELD_NUMBER: _ClassVar[int]
    SYNC_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    PLANS_DONE_FIELD_NUMBER: _ClassVar[int]
    GATE_FIELD_NUMBER: _ClassVar[int]
    PLAN_SHA256_FIELD_NUMBER: _ClassVar[int]
    PLANS_WAITING_FIELD_NUMBER: _ClassVar[int]
    HOST_STALLS_FIELD_NUMBER: _ClassVar[int]
    HOST_STALL_MAX_MS_FIELD_NUMBER: _ClassVar[int]
    DRIVE_WAITS_FIELD_NUMBER: _ClassVar[int]
    DRIVE_WAIT_MAX_MS_FIELD_NUMBER: _ClassVar[int]
    SKILL_FIELD_NUMBER: _ClassVar[int]
    PHASES_FIELD_NUMBER: _ClassVar[int]
    BARE_CYCLES_FIELD_NUMBER: _ClassVar[int]
    BARE_DEADLINE_MISSES_FIELD_NUMBER: _ClassVar[int]
    BARE_LATENESS_MEDIAN_US_FIELD_NUMBER: _ClassVar[int]
    BARE_LATENESS_P99_US_FIELD_NUMBER: _ClassVar[int]
    BARE_LATENESS_MAX_US_FIELD_NUMBER: _ClassVar[int]
    REALTIME_FIELD_NUMBER: _ClassVar[int]
    GC_COLLECTIONS_FIELD_NUMBER: _ClassVar[int]
    GC_LONGEST_MS_FIELD_NUMBER: _ClassVar[int]
    VERDICTS_REFUSED_FIELD_NUMBER: _ClassVar[int]
    interface: str
    mode: str
    drives: _containers.RepeatedCompositeFieldContainer[DriveStatus]
    cycles: int
    late_cycles: int
    deadline_misses: int
    lateness_median_us: float
    lateness_p99_us: float
    reason: str
    plans_rejected: int
    last_rejection: str
    setpoints_clamped: int
    tracking_error_max_rad: float
    plan: str
    plan_to_first_setpoint_ms: float
    watchdog_holds: int
    samples_rejected: int
    frames_sent: int
    frames_received: int
    lateness_max_us: float
    estop: bool
    sync_period_s: float
    plans_done: int
    gate: str
    plan_sha256: str
    plans_waiting: int
    host_stalls: int
    host_stall_max_ms: float
    drive_waits: int
    drive_wait_max_ms: float
    skill: str
    phases: _containers.RepeatedCompositeFieldContainer[CyclePhase]
    bare_cycles: int
    bare_deadline_misses: int
    bare_lateness_median_us: float
    bare_lateness_p99_us: float
    bare_lateness_max_us: float
    realtime: str
    gc_collections: int
    gc_longest_ms: float
    verdicts_refused: int
    def __init__(self, interface: _Optional[str] = ..., mode: _Optional[str] = ..., drives: _Optional[_Iterable[_Union[DriveStatus, _Mapping]]] = ..., cycles: _Optional[int] = ..., late_cycles: _Optional[int] = ..., deadline_misses: _Optional[int] = ..., lateness_median_us: _Optional[float] = ..., lateness_p99_us: _Optional[float] = ..., reason: _Optional[str] = ..., plans_rejected: _Optional[int] = ..., last_rejection: _Optional[str] = ..., setpoints_clamped: _Optional[int] = ..., tracking_error_max_rad: _Optional[float] = ..., plan: _Optional[str] = ..., plan_to_first_setpoint_ms: _Optional[float] = ..., watchdog_holds: _Optional[int] = ..., samples_rejected: _Optional[int] = ..., frames_sent: _Optional[int] = ..., frames_received: _Optional[int] = ..., lateness_max_us: _Optional[float] = ..., estop: _Optional[bool] = ..., sync_period_s: _Optional[float] = ..., plans_done: _Optional[int] = ..., gate: _Optional[str] = ..., plan_sha256: _Optional[str] = ..., plans_waiting: _Optional[int] = ..., host_stalls: _Optional[int] = ..., host_stall_max_ms: _Optional[float] = ..., drive_waits: _Optional[int] = ..., drive_wait_max_ms: _Optional[float] = ..., skill: _Optional[str] = ..., phases: _Optional[_Iterable[_Union[CyclePhase, _Mapping]]] = ..., bare_cycles: _Optional[int] = ..., bare_deadline_misses: _Optional[int] = ..., bare_lateness_median_us: _Optional[float] = ..., bare_lateness_p99_us: _Optional[float] = ..., bare_lateness_max_us: _Optional[float] = ..., realtime: _Optional[str] = ..., gc_collections: _Optional[int] = ..., gc_longest_ms: _Optional[float] = ..., verdicts_refused: _Optional[int] = ...) -> None: ...

class CyclePhase(_message.Message):
    __slots__ = ("name", "median_us", "p99_us", "max_us")
    NAME_FIELD_NUMBER: _ClassVar[int]
    MEDIAN_US_FIELD_NUMBER: _ClassVar[int]
    P99_US_FIELD_NUMBER: _ClassVar[int]
    MAX_US_FIELD_NUMBER: _ClassVar[int]
    name: str
    median_us: float
    p99_us: float
    max_us: float
    def __init__(self, name: _Optional[str] = ..., median_us: _Optional[float] = ..., p99_us: _Optional[float] = ..., max_us: _Optional[float] = ...) -> None: ...

class EStop(_message.Message):
    __slots__ = ("engage", "reason")
    ENGAGE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    engage: bool
    reason: str
    def __init__(self, engage: _Optional[bool] = ..., reason: _Optional[str] = ...) -> None: ...

class Denial(_message.Message):
    __slots__ = ("identity", "action", "key", "via", "count", "last_ns")
    IDENTITY_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    VIA_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    LAST_NS_FIELD_NUMBER: _ClassVar[int]
    identity: str
    action: str
    key: str
    via: str
    count: int
    last_ns: int
    def __init__(self, identity: _Optional[str] = ..., action: _Optional[str] = ..., key: _Optional[str] = ..., via: _Optional[str] = ..., count: _Optional[int] = ..., last_ns: _Optional[int] = ...) -> None: ...

class SecurityAudit(_message.Message):
    __slots__ = ("access_control", "denied", "handshakes_refused", "denials", "last_handshake_error")
    ACCESS_CONTROL_FIELD_NUMBER: _ClassVar[int]
    DENIED_FIELD_NUMBER: _ClassVar[int]
    HANDSHAKES_REFUSED_FIELD_NUMBER: _ClassVar[int]
    DENIALS_FIELD_NUMBER: _ClassVar[int]
    LAST_HANDSHAKE_ERROR_FIELD_NUMBER: _ClassVar[int]
    access_control: bool
    denied: int
    handshakes_refused: int
    denials: _containers.RepeatedCompositeFieldContainer[Denial]
    last_handshake_error: str
    def __init__(self, access_control: _Optional[bool] = ..., denied: _Optional[int] = ..., handshakes_refused: _Optional[int] = ..., denials: _Optional[_Iterable[_Union[Denial, _Mapping]]] = ..., last_handshake_error: _Optional[str] = ...) -> None: ...

class EStopRelease(_message.Message):
    __slots__ = ("reason",)
    REASON_FIELD_NUMBER: _ClassVar[int]
    reason: str
    def __init__(self, reason: _Optional[str] = ...) -> None: ...

class CanFrame(_message.Message):
    __slots__ = ("arbitration_id", "is_extended_id", "data", "is_rx", "timestamp_s")
    ARBITRATION_ID_FIELD_NUMBER: _ClassVar[int]
    IS_EXTENDED_ID_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    IS_RX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_S_FIELD_NUMBER: _ClassVar[int]
    arbitration_id: int
    is_extended_id: bool
    data: bytes
    is_rx: bool
    timestamp_s: float
    def __init__(self, arbitration_id: _Optional[int] = ..., is_extended_id: _Optional[bool] = ..., data: _Optional[bytes] = ..., is_rx: _Optional[bool] = ..., timestamp_s: _Optional[float] = ...) -> None: ...

class CanFrames(_message.Message):
    __slots__ = ("channel", "frames")
    CHANNEL_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    channel: str
    frames: _containers.RepeatedCompositeFieldContainer[CanFrame]
    def __init__(self, channel: _Optional[str] = ..., frames: _Optional[_Iterable[_Union[CanFrame, _Mapping]]] = ...) -> None: ...

class ClockOffset(_message.Message):
    __slots__ = ("service", "host", "reference", "state", "offset_ns", "uncertainty_ns", "rtt_ns", "exchanges", "bursts", "unanswered", "measured_ns", "tolerance_ns")
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    HOST_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    OFFSET_NS_FIELD_NUMBER: _ClassVar[int]
    UNCERTAINTY_NS_FIELD_NUMBER: _ClassVar[int]
    RTT_NS_FIELD_NUMBER: _ClassVar[int]
    EXCHANGES_FIELD_NUMBER: _ClassVar[int]
    BURSTS_FIELD_NUMBER: _ClassVar[int]
    UNANSWERED_FIELD_NUMBER: _ClassVar[int]
    MEASURED_NS_FIELD_NUMBER: _ClassVar[int]
    TOLERANCE_NS_FIELD_NUMBER: _ClassVar[int]
    service: str
    host: str
    reference: str
    state: str
    offset_ns: int
    uncertainty_ns: int
    rtt_ns: int
    exchanges: int
    bursts: int
    unanswered: int
    measured_ns: int
    tolerance_ns: int
    def __init__(self, service: _Optional[str] = ..., host: _Optional[str] = ..., reference: _Optional[str] = ..., state: _Optional[str] = ..., offset_ns: _Optional[int] = ..., uncertainty_ns: _Optional[int] = ..., rtt_ns: _Optional[int] = ..., exchanges: _Optional[int] = ..., bursts: _Optional[int] = ..., unanswered: _Optional[int] = ..., measured_ns: _Optional[int] = ..., tolerance_ns: _Optional[int] = ...) -> None: ...

class ClockSyncRequest(_message.Message):
    __slots__ = ("t1_ns",)
    T1_NS_FIELD_NUMBER: _ClassVar[int]
    t1_ns: int
    def __init__(self, t1_ns: _Optional[int] = ...) -> None: ...

class ClockSyncReply(_message.Message):
    __slots__ = ("t1_ns", "t2_ns", "t3_ns", "host")
    T1_NS_FIELD_NUMBER: _ClassVar[int]
    T2_NS_FIELD_NUMBER: _ClassVar[int]
    T3_NS_FIELD_NUMBER: _ClassVar[int]
    HOST_FIELD_NUMBER: _ClassVar[int]
    t1_ns: int
    t2_ns: int
    t3_ns: int
    host: str
    def __init__(self, t1_ns: _Optional[int] = ..., t2_ns: _Optional[int] = ..., t3_ns: _Optional[int] = ..., host: _Optional[str] = ...) -> None: ...

class ServiceStatus(_message.Message):
    __slots__ = ("service", "state", "counters", "message")
    class CountersEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    COUNTERS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    service: str
    state: str
    counters: _containers.ScalarMap[str, int]
    message: str
    def __init__(self, service: _Optional[str] = ..., state: _Optional[str] = ..., counters: _Optional[_Mapping[str, int]] = ..., message: _Optional[str] = ...) -> None: ...

class RunSummary(_message.Message):
    __slots__ = ("fields",)
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    fields: _containers.ScalarMap[str, str]
    def __init__(self, fields: _Optional[_Mapping[str, str]] = ...) -> None: ...
