"""The twin's verdict on a candidate plan: the gate between a planner and the drives.

`PlanVerifier.verify` runs every check, flat out (not at playback speed), and reports each one, so a
rejection names every reason, not only the first:

  structure     twin.plan_check.validate_plan: joint names, point sizes, finite values, increasing times
  timing        at least two points, no gap between points over `max_point_gap_s`, a duration
                within the task's `success.max_duration_s`
  joint_limits  every point inside the robot config's limits (Table 3 for BHR). The actuator would
                clamp such a point; the verifier does not pass a plan that needs clamping.
  drive_limits  the set-points the actuator will send (twin.trajectory.resample at the drives'
                cycle, the same PCHIP) within every drive's max_vel and max_acc, or, where they
                ask for more, followed by the drives (the actuator's own SetpointGuard) within
                FOLLOW_TOLERANCE_DEG of the plan
  contacts      played through the position-servoed MuJoCo twin: no arm touching the other arm, the
                body (chest, head), or the wheel anywhere but at its own grip (`contact_pairs`),
                deeper than CONTACT_DEPTH_M
  task          the task file's `success` criteria: the final wheel angle within `wheel_tol_deg` of
                the target; l_l + l_r within `palm_along_m` at every point; each palm within
                `palm_end_m` of its grip at the end

The approval names the candidate by `plan_digest` (its content), so a copy changed anywhere is
another plan that has no approval. The actuator's own ramp from wherever the drives stand to the
plan's first point is the actuator's business: it is limited there, not checked here.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from schemas.gen import tsc_pb2 as tsc
from twin import bhr as bhr_world
from twin.bhr import BHRWorld
from twin.plan_check import PlanRejected, ValidPlan, plan_digest, validate_plan
from twin.robot import BHR_JOINTS
from twin.robot_config import RobotConfig
from twin.setpoint_guard import SetpointGuard
from twin.task import Task, TaskError, load_task
from twin.trajectory import limit_ratios, resample

# Defaults of a task's "success" section (twin/tasks/*.json may set each).
SUCCESS_DEFAULTS = {
    "wheel_tol_deg": 5.0,     # final wheel angle within this of the target
    "palm_along_m": 0.08,     # l_l + l_r at every plan point (the wheel follows palms within grip_reach_m)
    "palm_end_m": 0.03,       # each palm this close to its grip at the end
    "max_duration_s": 120.0,  # a plan longer than this is no plan of this task
}


def success_criteria(task: Task) -> dict:
    """The criteria the gate holds a plan of `task` to: its "success" section over SUCCESS_DEFAULTS."""
    return {**SUCCESS_DEFAULTS, **task.success}
FOLLOW_WINDOW_S = 0.5         # the guard is played this long either side of a cycle over a limit
FOLLOW_TOLERANCE_DEG = 1.0    # how far the drives, under their limits, may leave the plan they were sent
MAX_POINT_GAP_S = 1.0         # points further apart leave the interpolation to guess what happens between
LIMIT_SLACK = 1e-6            # relative, on velocity and acceleration: float round-off at a limit
GRIP_ZONE_M = 0.065           # rim/spoke geometry this close to a palm's own grip is where it holds the wheel
# The capsules and boxes are proxies of the robot's shells, good to a few millimetres: the shipped
# demonstration itself grazes the chest box by 0.3 mm at the end of its turn. Deeper than this is
# a contact (the deepest the arms can reach inside Table 3: 7.5 mm into the chest, 20 mm into the rim).
CONTACT_DEPTH_M = 0.002


def contact_pairs(model: mujoco.MjModel) -> list[tuple[int, int, str]]:
    """(geom, geom, what) pairs that must never touch: arm-arm, arm-body, arm-wheel away from the grips.

    A forearm ends in its palm, on the rim at its grip: the rim segments and the spoke within
    GRIP_ZONE_M of that grip (in the wheel's own frame, so they turn with it) are its grip, not a
    contact. Geoms of one arm touch each other at their joints and are no pair.
    """
    name = [model.geom(i).name for i in range(model.ngeom)]
    gid = {n: i for i, n in enumerate(name)}
    arm = {side: [n for n in name if n.startswith(f"{side}_")] for side in ("l", "r")}
    wheel_body = model.body("wheel").id
    wheel_geoms = [n for n in name if model.geom_bodyid[gid[n]] == wheel_body]
    grip_local = {side: model.site_pos[model.site(f"{side}_grip").id] for side in ("l", "r")}
    pairs = []
    for a in arm["l"]:
        pairs += [(gid[a], gid[b], "arm-arm") for b in arm["r"]]
    for side in ("l", "r"):
        for a in arm[side]:
            pairs += [(gid[a], gid[b], "arm-body") for b in ("chest", "head")]
            for w in wheel_geoms:
                if a.endswith("forearm") and _near_grip(model, gid[w], grip_local[side]):
                    continue
                pairs.append((gid[a], gid[w], "arm-wheel"))
    return pairs


def _near_grip(model: mujoco.MjModel, g: int, grip: np.ndarray) -> bool:
    """Whether capsule/geom g (wheel-local) comes within GRIP_ZONE_M of the grip point."""
    pos = model.geom_pos[g]
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        q = model.geom_quat[g]
        axis = np.zeros(3)
        mujoco.mju_rotVecQuat(axis, np.array([0.0, 0.0, 1.0]), q)
        half = model.geom_size[g][1]
        u = np.clip(np.dot(grip - pos, axis), -half, half)
        return float(np.linalg.norm(pos + u * axis - grip)) < GRIP_ZONE_M
    return float(np.linalg.norm(pos - grip)) < GRIP_ZONE_M


class ContactCheck:
    """The pairs of `contact_pairs` that touch deeper than CONTACT_DEPTH_M in a world's current pose."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.pairs = contact_pairs(model)
        self._fromto = np.zeros(6)

    def touching(self, data: mujoco.MjData) -> list[tuple[str, str, str, float]]:
        """(what, geom, geom, distance < 0) for each pair in contact."""
        m, out = self.model, []
        for a, b, what in self.pairs:
            dist = mujoco.mj_geomDistance(m, data, a, b, 0.01, self._fromto)
            if dist < -CONTACT_DEPTH_M:
                out.append((what, m.geom(a).name, m.geom(b).name, dist))
        return out


def beyond_limits(q: np.ndarray, robot: RobotConfig) -> np.ndarray:
    """Where q (a pose, or points x joints) is past the robot's joint limits by more than one encoder
    count: a point closer than that is on its limit, as the drive sees it (the learner's float32 env
    lands plans 4e-7 rad past -5 deg; one count is 1.2e-5 rad)."""
    return (q < robot.lo - robot.count_rad) | (q > robot.hi + robot.count_rad)


@dataclass
class Verified:
    """A verdict and what the twin saw: its joints at every plan point (rad)."""
    verdict: tsc.PlanVerdict
    path: np.ndarray


class PlanVerifier:
    """Verifies candidates against one robot config and one task, in its own MuJoCo world."""

    def __init__(self, robot: RobotConfig, task: Task, world_config: bhr_world.BHRConfig, valid_for_s: float = 60.0):
        if tuple(robot.joint_names) != tuple(BHR_JOINTS):
            raise ValueError(f"robot config {robot.name!r} drives {robot.joint_names}, the BHR twin has {BHR_JOINTS}")
        self.robot, self.task, self.valid_for_s = robot, task, valid_for_s
        self.world = BHRWorld(world_config)
        self.contacts = ContactCheck(self.world.model)
        self.success = success_criteria(task)
        self.lo, self.hi, self.vmax, self.amax = robot.lo, robot.hi, robot.vmax, robot.amax
        self.follow_tolerance_rad = math.radians(FOLLOW_TOLERANCE_DEG)
        self.last_follow_error_rad = 0.0   # of the last verify: how far the drives would leave the plan

    def task_of(self, traj: tsc.Trajectory) -> Task:
        """The task a candidate is held to: the verifier's own, or, for a plan that performs a skill,
        the skill's template task (shipped, so its criteria are this twin's, not the sender's) with
        the skill's target. Raises TaskError for a skill that names no task this twin can check."""
        if not traj.HasField("skill"):
            return self.task
        s = traj.skill
        base = load_task(s.template) if s.template else self.task
        if base.world != "bhr":
            raise TaskError(f"skill {s.name!r}: template {base.name!r} is a {base.world!r} task, not BHR's")
        limit = math.degrees(self.world.cfg.wheel_limit_rad) if hasattr(self.world.cfg, "wheel_limit_rad") else 90.0
        if not math.isfinite(s.wheel_target_deg) or abs(s.wheel_target_deg) > limit:
            raise TaskError(f"skill {s.name!r}: wheel target {s.wheel_target_deg} deg is not within +-{limit:g} deg")
        return dataclasses.replace(base, name=s.name, target={**base.target, "wheel_deg": s.wheel_target_deg})

    def verify(self, traj: tsc.Trajectory) -> Verified:
        t0 = time.perf_counter()
        v = tsc.PlanVerdict(plan_name=traj.name, plan_sha256=plan_digest(traj), task=self.task.name,
                            robot=self.robot.name, valid_for_s=self.valid_for_s)
        if traj.HasField("skill"):
            v.skill.CopyFrom(traj.skill)
        path = np.zeros((0, len(BHR_JOINTS)))
        try:
            task = self.task_of(traj)
        except TaskError as e:
            self._add(v, "task", [str(e)])
            task = None
        else:
            v.task = task.name
            v.wheel_target_rad = math.radians(float(task.target["wheel_deg"]))
            self.success = success_criteria(task)
        try:
            if task is None:
                raise PlanRejected("not checked: no task to hold it to")
            plan = validate_plan(traj, self.robot.joint_names)
        except PlanRejected as e:
            self._add(v, "structure", [str(e)])
        else:
            self._add(v, "structure", [])
            v.plan_duration_s = float(plan.t_s[-1])
            q = self._full(plan)
            self._add(v, "timing", self._timing(plan))
            self._add(v, "joint_limits", self._joint_limits(q, plan.t_s))
            self._add(v, "drive_limits", self._drive_limits(plan))
            contacts, task, path = self._play(v, plan.t_s, q)
            self._add(v, "contacts", contacts)
            self._add(v, "task", task)
            v.verified.CopyFrom(tsc.Trajectory(name=traj.name, source="twin", joint_names=list(BHR_JOINTS),
                                               period_s=traj.period_s))
            for t, row in zip(plan.t_s, path):
                v.verified.points.add(t_s=float(t), positions_rad=row.tolist())
        v.approved = all(c.passed for c in v.checks)
        v.verify_s = time.perf_counter() - t0
        v.issued_unix_ns = time.time_ns()
        return Verified(v, path)

    @staticmethod
    def _add(v: tsc.PlanVerdict, check: str, reasons: list[str]) -> None:
        v.checks.add(check=check, passed=not reasons, reasons=reasons)
        v.reasons.extend(f"{check}: {r}" for r in reasons)

    def _full(self, plan: ValidPlan) -> np.ndarray:
        """(points, 6) joints: a joint the plan does not name holds the twin's start pose (zero)."""
        q = np.zeros((len(plan.t_s), len(BHR_JOINTS)))
        q[:, plan.joint_index] = plan.positions
        return q

    def _timing(self, plan: ValidPlan) -> list[str]:
        out = []
        if len(plan.t_s) < 2:
            out.append(f"{len(plan.t_s)} point: a plan needs a start and an end")
        else:
            gap = np.diff(plan.t_s)
            if gap.max() > MAX_POINT_GAP_S:
                i = int(gap.argmax())
                out.append(f"{gap[i]:.2f} s between points {i} and {i + 1}, more than {MAX_POINT_GAP_S:g} s")
        if plan.t_s[-1] > self.success["max_duration_s"]:
            out.append(f"lasts {plan.t_s[-1]:.1f} s, more than the task's {self.success['max_duration_s']:g} s")
        return out

    def _joint_limits(self, q: np.ndarray, t: np.ndarray) -> list[str]:
        out, beyond = [], beyond_limits(q, self.robot)
        for j, name in enumerate(BHR_JOINTS):
            bad = np.flatnonzero(beyond[:, j])
            if len(bad):
                k = bad[np.argmax(np.abs(q[bad, j]))]
                out.append(f"{name} at {math.degrees(q[k, j]):.2f} deg (t {t[k]:.3f} s), outside "
                           f"[{math.degrees(self.lo[j]):g}, {math.degrees(self.hi[j]):g}] deg at {len(bad)} point(s)")
        return out

    def _drive_limits(self, plan: ValidPlan) -> list[str]:
        """The set-points the actuator will send, against the drives' limits. Where they ask for more
        (a learned plan that stops at a joint limit bends sharply: 600 deg/s² for a few ms against
        500), the drives follow them through the actuator's own SetpointGuard, which keeps the
        limits and leaves the plan a little: that is played here too, and only a plan the drives
        would leave by more than `follow_tolerance_rad` is one they can't follow."""
        self.last_follow_error_rad = 0.0
        dt = self.robot.cycle_s
        sp = resample(plan, np.zeros(len(BHR_JOINTS)), dt)
        if len(sp) < 3:
            return []
        # (cycles, joints) over a limit; row k of vel is the step into set-point k + 1, of acc into k + 2
        rv, ra = limit_ratios(sp, dt, self.vmax, self.amax)
        over_vel, over_acc = rv > 1 + LIMIT_SLACK, ra > 1 + LIMIT_SLACK
        over = []
        for what, ratio, bad, lim, unit in (("velocity", rv, over_vel, self.vmax, "deg/s"),
                                            ("acceleration", ra, over_acc, self.amax, "deg/s^2")):
            for j in np.flatnonzero(bad.any(axis=0)):
                k = int(ratio[:, j].argmax())
                over.append((j, f"{BHR_JOINTS[j]} {what} {math.degrees(ratio[k, j] * lim[j]):.1f} {unit} at t {k * dt:.3f} s, "
                                f"the drive's limit is {math.degrees(lim[j]):g} {unit}"))
        if not over:
            return []   # within every limit: the guard passes such set-points through unchanged
        cycles = np.zeros(len(sp), dtype=bool)
        cycles[1:] |= over_vel.any(axis=1)
        cycles[2:] |= over_acc.any(axis=1)
        off = self._followed_off(sp, cycles)
        self.last_follow_error_rad = float(off.max())
        return [f"{why}: the drives would leave the plan by {math.degrees(off[j]):.2f} deg "
                f"(tolerance {math.degrees(self.follow_tolerance_rad):g} deg)"
                for j, why in over if off[j] > self.follow_tolerance_rad]

    def _followed_off(self, sp: np.ndarray, bad: np.ndarray) -> np.ndarray:
        """Per joint, how far the guard's set-points leave `sp`. The guard is played only around the
        cycles that ask more than a limit (`bad`, FOLLOW_WINDOW_S either side, merged): elsewhere it
        follows exactly, so each window starts as if it had tracked the plan up to there."""
        w = int(FOLLOW_WINDOW_S / self.robot.cycle_s)
        near = np.convolve(bad, np.ones(2 * w + 1), "same") > 0
        off = np.zeros(sp.shape[1])
        guard = SetpointGuard(self.robot, sp[0])
        k = 0
        while k < len(sp):
            if not near[k]:
                k += 1
                continue
            start = max(k, 1)
            guard.tracking(sp[max(start - 2, 0)], sp[start - 1])
            while k < len(sp) and near[k]:
                off = np.maximum(off, np.abs(guard.step(sp[k]) - sp[k]))
                k += 1
        return off

    def _play(self, v: tsc.PlanVerdict, t: np.ndarray, q: np.ndarray) -> tuple[list[str], list[str], np.ndarray]:
        """Through the servoed twin point by point: contacts and palm distances at every point."""
        w, s = self.world, self.success
        w.reset()
        path = np.zeros_like(q)
        worst, worst_at = 0.0, 0
        first_contact: dict[tuple[str, str], tuple[float, float, str]] = {}
        for k in range(len(t)):
            if k == 0:
                w.set_joints_kinematic(q[0])
            else:
                w.step_servo(q[k], max(1, round((t[k] - t[k - 1]) / w.model.opt.timestep)))
            path[k] = w.joints
            pd = float(w.palm_distances().sum())
            if pd > worst:
                worst, worst_at = pd, k
            for what, a, b, dist in self.contacts.touching(w.data):
                first_contact.setdefault((a, b), (float(t[k]), -dist, what))
        contacts = [f"{what} {a} touches {b} at t {at:.3f} s ({depth * 1000:.1f} mm deep)"
                    for (a, b), (at, depth, what) in first_contact.items()]
        d_end = w.palm_distances()
        v.final_wheel_rad, v.max_palm_dist_m = w.wheel, worst
        v.final_palm_dist_left_m, v.final_palm_dist_right_m = float(d_end[0]), float(d_end[1])
        task = []
        err = math.degrees(w.wheel - v.wheel_target_rad)
        if abs(err) > s["wheel_tol_deg"]:
            task.append(f"final wheel {math.degrees(w.wheel):.2f} deg, {err:+.2f} deg from the target "
                        f"{math.degrees(v.wheel_target_rad):g} deg (tolerance {s['wheel_tol_deg']:g} deg)")
        if worst > s["palm_along_m"]:
            task.append(f"palms {worst * 1000:.0f} mm off the grips (l_l + l_r) at t {t[worst_at]:.3f} s "
                        f"(tolerance {s['palm_along_m'] * 1000:.0f} mm)")
        for side, dist in zip(("left", "right"), d_end):
            if dist > s["palm_end_m"]:
                task.append(f"{side} palm {dist * 1000:.0f} mm from its grip at the end "
                            f"(tolerance {s['palm_end_m'] * 1000:.0f} mm)")
        return contacts, task, path
