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

import time

import numpy as np

from learning.train import scalar_info, twin_info
from schemas.gen import tsc_pb2 as tsc
from twin import robot_config
from twin.plan_check import validate_plan
from twin.envs import follow_demo
from twin.robot import BHR_JOINTS
from twin.trajectory import smooth_chatter, stretch_for_limits


def rollout_path(rollout: dict, start_rad: np.ndarray | None = None) -> np.ndarray:
    """(points, joints) of a deterministic rollout: the start pose, where known, then the env's
    joints after each step."""
    joints = np.asarray(rollout["joints_rad"], dtype=float).reshape(-1, len(BHR_JOINTS))
    return joints if start_rad is None else np.vstack([np.asarray(start_rad, dtype=float), joints])


def plan_timing(env) -> tuple[float, np.ndarray | None]:
    """(seconds between plan points, the start pose or None) of the env a rollout ran in: its control
    period (gymnasium's dt, else exp2's 0.125 s), and its start joints where it has them."""
    u = env.unwrapped
    period = float(getattr(u, "control_period_s", None) or getattr(u, "dt", None) or 0.125)
    start = getattr(u, "start_joints_rad", None)
    return period, None if start is None else np.asarray(start)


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


class GateCheck:
    """The acceptance test training stops on (issue #29, point 5): each agent's noise-free rollout,
    made into the plan the service would publish (smoothed, stretched to the drives' limits), through
    the twin's own gate (twin.plan_verifier.PlanVerifier: limits, drives, contacts, the task's success
    criteria). Called by Trainer.run(accept=...): agents mask -> passed mask. The rollouts and verdicts
    of the last call are kept, so the plan of a passing agent is at hand without another rollout.

    `envs` are the check's own, one per agent (the training envs are in the middle of episodes)."""

    def __init__(self, trainer, envs: list, verifier, robot: robot_config.RobotConfig, name: str = "check",
                 skill: tsc.SkillRef | None = None, smooth: bool = True):
        self.trainer, self.envs, self.verifier, self.robot = trainer, envs, verifier, robot
        self.name, self.skill, self.smooth = name, skill, smooth
        self.period, self.start = plan_timing(envs[0])
        self.rollouts: list[dict] = []
        self.plans: dict[int, tsc.Trajectory] = {}
        self.verdicts: dict[int, tsc.PlanVerdict] = {}
        self.checks = 0
        self.check_s = 0.0

    def plan_of(self, rollout: dict, agent: int) -> tsc.Trajectory:
        traj = plan_message(rollout, self.name, f"{self.name}:seed{self.trainer.specs[agent].seed}",
                            self.period, self.start, smooth=self.smooth)
        if self.skill is not None:
            traj.skill.CopyFrom(self.skill)
        keep_drive_limits(traj, self.robot)
        return traj

    def __call__(self, agents: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        self.rollouts = self.trainer.evaluate(envs=self.envs, agents=agents)
        passed = np.zeros(len(agents), dtype=bool)
        self.plans, self.verdicts = {}, {}
        for i in np.flatnonzero(agents):
            traj = self.plan_of(self.rollouts[i], int(i))
            v = self.verifier.verify(traj).verdict
            self.plans[int(i)], self.verdicts[int(i)] = traj, v
            passed[i] = v.approved
        self.checks += 1
        self.check_s += time.perf_counter() - t0
        return passed

    def best_passing(self) -> int | None:
        """Of the agents that passed at the last check, the one whose rollout earned the most."""
        ok = [i for i, v in self.verdicts.items() if v.approved]
        return max(ok, key=lambda i: self.rollouts[i]["return"]) if ok else None


def take_rollout(env, demo) -> dict:
    """The take itself as a rollout, open loop (twin.envs.follow_demo): the trivial planner every
    learned plan is measured against, and `--plan-from take` in the learner service. The same dict
    Trainer.evaluate gives per agent (joints_rad, rewards, return, final)."""
    out = {"rewards": [], "actions": [], "joints_rad": [], "info": []}
    for _, action, reward, _, _, _, info in follow_demo(env, demo):
        out["rewards"].append(float(reward))
        out["actions"].append(np.asarray(action).tolist())
        out["joints_rad"].append(list(twin_info(info).joints_rad))
        out["info"].append(scalar_info(info))
    out["return"] = float(np.sum(out["rewards"]))
    out["steps"] = len(out["rewards"])
    out["final"] = out["info"][-1] if out["info"] else {}
    return out
