"""A trained actor as a plan: its noise-free rollout becomes the tsc.Trajectory the twin verifies.

The learner service (services/learner) trains on a demonstration, picks the best actor and
publishes what these functions make of its rollout as tsc/plan/candidate. The shaping here only
ever changes the plan's tempo and takes out the chatter, never where it goes:
  - smooth_chatter: the every-step flip an actor can learn, taken out by a zero-phase [1, 2, 1]/4
    pass (twin.trajectory);
  - keep_drive_limits: the times stretched, where they must be, until the set-points the drives will
    play keep the robot config's velocity and acceleration limits (the ones the twin checks).
"""
from __future__ import annotations

import numpy as np

from schemas.gen import tsc_pb2 as tsc
from twin import robot_config
from twin.plan_check import validate_plan
from twin.robot import BHR_JOINTS
from twin.trajectory import smooth_chatter, stretch_for_limits


def rollout_path(rollout: dict, start_rad: np.ndarray | None = None) -> np.ndarray:
    """(points, joints) of a deterministic rollout: the start pose, where known, then the env's
    joints after each step."""
    joints = np.asarray(rollout["joints_rad"], dtype=float).reshape(-1, len(BHR_JOINTS))
    return joints if start_rad is None else np.vstack([np.asarray(start_rad, dtype=float), joints])


def plan_message(rollout: dict, name: str, source: str, period_s: float,
                 start_rad: np.ndarray | None = None, smooth: bool = True) -> tsc.Trajectory:
    """tsc.Trajectory of a deterministic rollout: the start pose at t=0, then one point per step,
    with the chatter taken out (twin.trajectory.smooth_chatter) unless `smooth` is False."""
    traj = tsc.Trajectory(name=name, source=source, joint_names=list(BHR_JOINTS), period_s=period_s)
    joints = rollout_path(rollout, start_rad)
    if smooth:
        joints = smooth_chatter(joints)
    offset = 0 if start_rad is not None else 1
    for k, q in enumerate(joints):
        traj.points.add(t_s=(k + offset) * period_s, positions_rad=q.tolist())
    return traj


def keep_drive_limits(traj: tsc.Trajectory, robot: robot_config.RobotConfig) -> float:
    """Stretches the plan's times (and period) in place by the least factor >= 1 for which the
    drives' set-points keep their limits; returns the factor. The path is the policy's; only its
    tempo changes, so a twin that approves the path approves it played this much slower."""
    plan = validate_plan(traj, robot.joint_names)
    base = np.zeros(len(robot.joint_names))
    k = stretch_for_limits(plan, base, robot.cycle_s, robot.vmax, robot.amax)
    if k != 1.0:
        for p in traj.points:
            p.t_s *= k
        traj.period_s *= k
    return k


def best_agent(rollouts: list[dict]) -> int:
    """The plan is the actor whose noise-free rollout earned the most (first on ties)."""
    return int(np.argmax([r["return"] for r in rollouts]))
