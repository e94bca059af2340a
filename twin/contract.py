"""The twin/learner contract: what a twin env reports each step, typed, and its wire form.

Gymnasium wants `info` to be a dict, so a twin env's info is one entry, `info["twin"]`, holding a
`StepInfo`; everything the TSC wrapper, the learner and the sim service read comes from there:

    obs, r, terminated, truncated, info = env.step(a)
    si = step_info(info)                 # twin.contract.StepInfo
    si.theta_cmd_rad, si.demo_index      # eq. 7 and the demo sample this step meets (TSC)
    si.reward_terms["r1"], si.wheel_deg  # the task's own terms and figures

Over the bus the same structure is `tsc.TwinStepInfo` (schemas/proto/tsc.proto), and the env's
spaces travel as `tsc.TwinEnvSpec` in the reset reply: typed fields, float64 throughout, so a remote
twin (twin.remote.RemoteEnv) reports bit-identical values. Figures a world does not have (the
wheel in exp1, the fingertip in exp2) are None here and unset on the wire.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.gen import tsc_pb2 as tsc

INFO_KEY = "twin"


def _tuple(v) -> tuple[float, ...]:
    """Immutable float tuple (comparable with ==, unlike arrays); fast for what arrives on the hot path."""
    if type(v) is tuple:
        return v
    if isinstance(v, np.ndarray):
        return tuple(v.astype(float, copy=False).ravel().tolist())
    return tuple(float(x) for x in v)


@dataclass
class StepInfo:
    """One step (or reset) of a twin env; angles in radians in the env's joint order."""
    step: int                                   # steps since reset (0 at reset)
    sim_time_s: float
    joints_rad: tuple[float, ...]               # measured joint angles
    theta_cmd_rad: tuple[float, ...]            # commanded angles theta_i = sum of actions (eq. 7)
    demo_index: int                             # the demonstration sample this step is compared with
    reward_terms: dict[str, float] = field(default_factory=dict)   # r1, r2, r3 / r_o, r_d, r_p
    # exp2 (BHR steering wheel)
    wheel_deg: float | None = None
    target_wheel_deg: float | None = None
    palm_dist_left_m: float | None = None       # l_l
    palm_dist_right_m: float | None = None      # l_r
    # exp1 (planar arm)
    fingertip: tuple[float, ...] = ()           # C (x, y), m
    target: tuple[float, ...] = ()              # T_k (x, y), m
    track_point: int | None = None              # k, 0-based
    points_reached: int | None = None

    def __post_init__(self) -> None:
        self.joints_rad, self.theta_cmd_rad = _tuple(self.joints_rad), _tuple(self.theta_cmd_rad)
        self.fingertip, self.target = _tuple(self.fingertip), _tuple(self.target)

    @property
    def palm_dist_m(self) -> float | None:
        """l_l + l_r, the distance eq. 15 rewards."""
        if self.palm_dist_left_m is None or self.palm_dist_right_m is None:
            return None
        return self.palm_dist_left_m + self.palm_dist_right_m

    _FIGURES = ("wheel_deg", "palm_dist_left_m", "palm_dist_right_m", "track_point", "points_reached")

    def figures(self) -> dict[str, float]:
        """The scalar task figures this world has (what the learner keeps per episode)."""
        out = {k: float(getattr(self, k)) for k in self._FIGURES if getattr(self, k) is not None}
        if self.palm_dist_m is not None:
            out["palm_dist_m"] = self.palm_dist_m
        return out

    # wire form
    _OPTIONAL = ("wheel_deg", "target_wheel_deg", "palm_dist_left_m", "palm_dist_right_m", "track_point",
                 "points_reached")

    def to_proto(self, msg: tsc.TwinStepInfo | None = None) -> tsc.TwinStepInfo:
        msg = tsc.TwinStepInfo() if msg is None else msg
        msg.step, msg.sim_time_s, msg.demo_index = self.step, self.sim_time_s, self.demo_index
        msg.joints_rad.extend(self.joints_rad)
        msg.theta_cmd_rad.extend(self.theta_cmd_rad)
        msg.fingertip.extend(self.fingertip)
        msg.target.extend(self.target)
        msg.reward_terms.update(self.reward_terms)
        for k in self._OPTIONAL:
            v = getattr(self, k)
            if v is not None:
                setattr(msg, k, v)
        return msg

    @classmethod
    def from_proto(cls, msg: tsc.TwinStepInfo) -> "StepInfo":
        return cls(step=msg.step, sim_time_s=msg.sim_time_s, joints_rad=tuple(msg.joints_rad),
                   theta_cmd_rad=tuple(msg.theta_cmd_rad), demo_index=msg.demo_index,
                   reward_terms=dict(msg.reward_terms), fingertip=tuple(msg.fingertip), target=tuple(msg.target),
                   **{k: getattr(msg, k) for k in cls._OPTIONAL if msg.HasField(k)})


def step_info(info: dict) -> StepInfo:
    """The typed step info inside a twin env's info dict (KeyError for a non-twin env)."""
    return info[INFO_KEY]


def make_info(si: StepInfo) -> dict:
    return {INFO_KEY: si}


@dataclass
class EnvSpec:
    """What a client needs to know of a remote env: its spaces, control period and start pose."""
    obs_low: np.ndarray
    obs_high: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray
    control_period_s: float | None = None
    start_joints_rad: np.ndarray | None = None

    @classmethod
    def of(cls, env) -> "EnvSpec":
        u = env.unwrapped
        start = getattr(u, "start_joints_rad", None)
        return cls(u.observation_space.low, u.observation_space.high, u.action_space.low, u.action_space.high,
                   getattr(u, "control_period_s", None), None if start is None else np.asarray(start, dtype=float))

    def to_proto(self, msg: tsc.TwinEnvSpec) -> tsc.TwinEnvSpec:
        for k in ("obs_low", "obs_high", "act_low", "act_high"):
            getattr(msg, k).extend(np.asarray(getattr(self, k), dtype=float).tolist())
        if self.control_period_s is not None:
            msg.control_period_s = float(self.control_period_s)
        if self.start_joints_rad is not None:
            msg.start_joints_rad.extend(np.asarray(self.start_joints_rad, dtype=float).tolist())
        return msg

    @classmethod
    def from_proto(cls, msg: tsc.TwinEnvSpec) -> "EnvSpec":
        return cls(np.array(msg.obs_low), np.array(msg.obs_high), np.array(msg.act_low), np.array(msg.act_high),
                   msg.control_period_s if msg.HasField("control_period_s") else None,
                   np.array(msg.start_joints_rad) if msg.start_joints_rad else None)
