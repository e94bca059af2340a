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
    """The house's one plan rule (twin.plan_check) against this robot config's joints and limits."""
    return plan_check.validate_plan(traj, cfg.joint_names, cfg.lo, cfg.hi)


def validate_sample(msg: JointStates, cfg: RobotConfig) -> dict[int, float]:
    """A mirror-stream sample -> {joint index: rad} (twin.plan_check's rule); raises PlanRejected."""
    return plan_check.validate_sample(msg, cfg.joint_names)
