"""The one place set-points are made safe. Every path (ramp, plan, mirror, hold, stopped) ends in
`SetpointGuard` (step, brake, follow), and every plan passes `validate_plan` (the rule set of
twin.plan_check, shared with the sim) before anything moves.

Guarantees on what reaches the bus, per joint and per cycle:
  * position within [min_rad, max_rad] (Table 3 for BHR),
  * |velocity| <= max_vel and |acceleration| <= max_acc (in the finite-difference sense),
    except that the last hard position clamp may brake harder than max_acc;
  * while the drives are stopped (quick stop, fault, enabling) they ignore the target, and
    `follow` moves it to their actual position still within |velocity| <= max_vel, so from
    one cycle to the next no target ever moves more than max_vel * cycle, whatever the mode.
The guard brakes ahead of each limit (v <= sqrt(2 a d)), so the clamp only bites on
pathological starts.
"""
from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas.gen import tsc_pb2 as tsc
from twin import plan_check
from twin.plan_check import MAX_PLAN_DURATION_S, MAX_PLAN_POINTS, PlanRejected, ValidPlan
from twin.robot_config import RobotConfig

__all__ = ["MAX_PLAN_DURATION_S", "MAX_PLAN_POINTS", "PlanRejected", "SetpointGuard", "ValidPlan",
           "validate_plan", "validate_sample"]


def _limits(cfg: RobotConfig) -> tuple[list[float], list[float]]:
    return [j.min_rad for j in cfg.joints], [j.max_rad for j in cfg.joints]


def validate_plan(traj: tsc.Trajectory, cfg: RobotConfig) -> ValidPlan:
    """The house's one plan rule (twin.plan_check) against this robot config's joints and limits."""
    return plan_check.validate_plan(traj, cfg.joint_names, *_limits(cfg))


def validate_sample(msg: JointStates, cfg: RobotConfig) -> dict[int, float]:
    """A mirror-stream sample -> {joint index: rad} (twin.plan_check's rule); raises PlanRejected."""
    return plan_check.validate_sample(msg, cfg.joint_names)


class SetpointGuard:
    """Turns any desired pose into the next safe set-point (position, velocity, acceleration)."""

    def __init__(self, cfg: RobotConfig, position: np.ndarray):
        self.dt = cfg.cycle_s
        self.lo = np.array([j.min_rad for j in cfg.joints])
        self.hi = np.array([j.max_rad for j in cfg.joints])
        self.vmax = np.array([j.max_vel for j in cfg.joints])
        self.amax = np.array([j.max_acc for j in cfg.joints])
        self.clamped = 0          # cycles in which the desired pose was outside the limits
        self.limited = 0          # cycles in which velocity/acceleration limits changed the set-point
        self.reset(position)

    def reset(self, position: np.ndarray) -> None:
        """Re-anchor at a measured pose with zero velocity (after estop, fault, bring-up)."""
        self.pos = np.asarray(position, dtype=float).copy()
        self.vel = np.zeros_like(self.pos)
        self._prev_desired: np.ndarray | None = None

    def step(self, desired: np.ndarray) -> np.ndarray:
        dt = self.dt
        desired = np.asarray(desired, dtype=float)
        desired = np.where(np.isfinite(desired), desired, self.pos)  # belt and braces: never NaN
        inside = np.clip(desired, self.lo, self.hi)
        if np.any(inside != desired):
            self.clamped += 1
        # Feed-forward the reference's own velocity (so a feasible trajectory passes unchanged)
        # plus a braking-distance-limited correction (so a jump is approached without overshoot).
        if self._prev_desired is None:
            v_ref = np.zeros_like(inside)
        else:
            v_ref = np.clip((inside - self._prev_desired) / dt, -self.vmax, self.vmax)
        self._prev_desired = inside
        err = inside - self.pos
        corr = np.sign(err) * np.minimum(np.abs(err) / dt, self._stoppable(np.abs(err)))
        v_want = v_ref + corr
        # Where the reference is reachable this very cycle, land on it exactly.
        reachable = (np.abs(err) <= self.vmax * dt) & (np.abs(err / dt - self.vel) <= self.amax * dt)
        v_want = np.where(reachable, err / dt, v_want)
        v = np.clip(v_want, -self.vmax, self.vmax)
        v = np.clip(v, self.vel - self.amax * dt, self.vel + self.amax * dt)
        # Brake ahead of the limits: never faster than what can stop before the limit.
        room_up = np.maximum(self.hi - self.pos, 0.0)
        room_down = np.maximum(self.pos - self.lo, 0.0)
        v = np.minimum(v, self._stoppable(room_up))
        v = np.maximum(v, -self._stoppable(room_down))
        if np.any(np.abs(v - v_want) > 1e-9):
            self.limited += 1
        new = self.pos + v * dt
        # Hard clamp; a start outside the limits only ever moves back inside.
        new = np.clip(new, np.minimum(self.lo, self.pos), np.maximum(self.hi, self.pos))
        self.vel = (new - self.pos) / dt
        self.pos = new
        return new.copy()

    def _stoppable(self, room: np.ndarray) -> np.ndarray:
        """Fastest speed from which a stop in whole cycles at max_acc stays within `room`:
        v*dt (this cycle) + v*dt/2 + v^2/(2a) (the discrete braking run) <= room."""
        a, dt = self.amax, self.dt
        return a * (np.sqrt(2.25 * dt * dt + 2.0 * room / a) - 1.5 * dt)

    @property
    def last_desired(self) -> np.ndarray | None:
        """The last desired pose `step` was given (clamped), None after brake/follow/reset."""
        return self._prev_desired

    def follow(self, target: np.ndarray) -> np.ndarray:
        """Drives stopped (they ignore the target): move toward their measured pose at most
        max_vel * dt per cycle, at rest afterwards (velocity 0), so that enabling them again
        starts from where they are without a jump on the wire."""
        dt = self.dt
        target = np.asarray(target, dtype=float)
        target = np.where(np.isfinite(target), target, self.pos)
        self.pos = self.pos + np.clip(target - self.pos, -self.vmax * dt, self.vmax * dt)
        self.vel = np.zeros_like(self.pos)
        self._prev_desired = None
        return self.pos.copy()

    def brake(self) -> np.ndarray:
        """Hold: decelerate to zero velocity under max_acc, then stay put."""
        dt = self.dt
        dv = np.minimum(np.abs(self.vel), self.amax * dt)
        v = self.vel - np.sign(self.vel) * dv
        new = np.clip(self.pos + v * dt, np.minimum(self.lo, self.pos), np.maximum(self.hi, self.pos))
        self.vel = (new - self.pos) / dt
        self.pos = new
        self._prev_desired = None
        return new.copy()
