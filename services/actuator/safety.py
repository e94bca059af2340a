"""The one place set-points are made safe. Every path (ramp, plan, mirror, hold) ends in
`SetpointGuard.step`, and every plan passes `validate_plan` before anything moves.

Guarantees on what reaches the bus, per joint and per cycle:
  * position within [min_rad, max_rad] (Table 3 for BHR),
  * |velocity| <= max_vel and |acceleration| <= max_acc (in the finite-difference sense),
    except that the last hard position clamp may brake harder than max_acc.
The guard brakes ahead of each limit (v <= sqrt(2 a d)), so the clamp only bites on
pathological starts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas.gen import tsc_pb2 as tsc
from services.actuator.config import RobotConfig


class PlanRejected(ValueError):
    """A plan or stream sample that must not move the robot; the message says why."""


@dataclass
class ValidPlan:
    name: str
    joint_index: np.ndarray   # column j of positions drives joint joint_index[j] of the robot
    t_s: np.ndarray           # strictly increasing, starting at 0
    positions: np.ndarray     # (points, columns), rad, finite (not yet clamped)
    out_of_range_points: int  # points outside the joint limits (they get clamped)


MAX_PLAN_POINTS = 1_000_000
MAX_PLAN_DURATION_S = 3600.0


def validate_plan(traj: tsc.Trajectory, cfg: RobotConfig) -> ValidPlan:
    name = traj.name or "(unnamed)"
    names = list(traj.joint_names)
    if not names:
        raise PlanRejected(f"plan {name}: no joint_names")
    if len(set(names)) != len(names):
        raise PlanRejected(f"plan {name}: duplicate joint names {names}")
    known = {n: i for i, n in enumerate(cfg.joint_names)}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise PlanRejected(f"plan {name}: unknown joints {unknown} (this robot has {list(cfg.joint_names)})")
    if not traj.points:
        raise PlanRejected(f"plan {name}: no points")
    if len(traj.points) > MAX_PLAN_POINTS:
        raise PlanRejected(f"plan {name}: {len(traj.points)} points, more than {MAX_PLAN_POINTS}")
    bad_len = [i for i, p in enumerate(traj.points) if len(p.positions_rad) != len(names)]
    if bad_len:
        raise PlanRejected(f"plan {name}: point {bad_len[0]} has {len(traj.points[bad_len[0]].positions_rad)} "
                           f"positions for {len(names)} joints")
    t = np.array([p.t_s for p in traj.points], dtype=float)
    q = np.array([list(p.positions_rad) for p in traj.points], dtype=float).reshape(len(t), len(names))
    if not np.all(np.isfinite(t)):
        raise PlanRejected(f"plan {name}: non-finite time at point {int(np.flatnonzero(~np.isfinite(t))[0])}")
    bad = ~np.isfinite(q)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise PlanRejected(f"plan {name}: non-finite position {q[i, j]} at point {i}, joint {names[j]}")
    if len(t) > 1:
        dt = np.diff(t)
        if np.any(dt <= 0):
            i = int(np.flatnonzero(dt <= 0)[0])
            raise PlanRejected(f"plan {name}: times not increasing at point {i + 1} "
                               f"({t[i]:.6g} s then {t[i + 1]:.6g} s)")
    if t[-1] - t[0] > MAX_PLAN_DURATION_S:
        raise PlanRejected(f"plan {name}: lasts {t[-1] - t[0]:.0f} s, more than {MAX_PLAN_DURATION_S:.0f} s")
    idx = np.array([known[n] for n in names])
    lo = np.array([cfg.joints[i].min_rad for i in idx])
    hi = np.array([cfg.joints[i].max_rad for i in idx])
    outside = int(np.any((q < lo) | (q > hi), axis=1).sum())
    return ValidPlan(name, idx, t - t[0], q, outside)


def validate_sample(msg: JointStates, cfg: RobotConfig) -> dict[int, float]:
    """A mirror-stream sample -> {joint index: rad}; raises PlanRejected on bad content."""
    if len(msg.joints) == 0:
        raise PlanRejected("joint sample with no joints")
    known = {n: i for i, n in enumerate(cfg.joint_names)}
    out: dict[int, float] = {}
    for js in msg.joints:
        if js.name not in known:
            raise PlanRejected(f"joint sample names unknown joint {js.name!r}")
        if not math.isfinite(js.position):
            raise PlanRejected(f"joint sample: non-finite position {js.position} for {js.name}")
        out[known[js.name]] = js.position
    return out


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
