"""The actuator's safety, in one place. Every path (ramp, plan, mirror, hold, stopped) ends in
`SetpointGuard` (step, brake, follow: twin/setpoint_guard.py, whose guarantees it states; the
twin's gate runs the same guard over a plan), and every plan passes `validate_plan` (the rule set
of twin.plan_check, shared with the sim) before anything moves.
"""
from __future__ import annotations

from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas.gen import tsc_pb2 as tsc
from twin import plan_check
from twin.plan_check import MAX_PLAN_DURATION_S, MAX_PLAN_POINTS, PlanRejected, ValidPlan
from twin.robot_config import RobotConfig
from twin.setpoint_guard import SetpointGuard

__all__ = ["MAX_PLAN_DURATION_S", "MAX_PLAN_POINTS", "PlanRejected", "SetpointGuard", "ValidPlan",
           "validate_plan", "validate_sample"]


def validate_plan(traj: tsc.Trajectory, cfg: RobotConfig) -> ValidPlan:
    """The house's one plan rule (twin.plan_check) against this robot config's joints and limits.

    A point within one encoder count of a limit is on it, as the drive sees it, and is not counted
    as out of range (the twin's gate judges the same way: twin.plan_verifier.beyond_limits). The
    learner's float32 env lands plans ~1e-7 rad past a limit, and each `make up` warned of "70
    points outside the joint limits, clamped" for a plan the twin had found inside them."""
    return plan_check.validate_plan(traj, cfg.joint_names, cfg.lo - cfg.count_rad, cfg.hi + cfg.count_rad)


def validate_sample(msg: JointStates, cfg: RobotConfig) -> dict[int, float]:
    """A mirror-stream sample -> {joint index: rad} (twin.plan_check's rule); raises PlanRejected."""
    return plan_check.validate_sample(msg, cfg.joint_names)
