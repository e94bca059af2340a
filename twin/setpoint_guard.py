"""The one place set-points are made safe: `SetpointGuard` turns any desired pose into the next
set-point a drive may be sent. The actuator sends every set-point through it (services/actuator/
safety.py); the twin's gate runs it over a plan to see how far the drives would leave the plan
where the plan asks more than their limits (twin/plan_verifier.py), so both judge by the same code.

Guarantees on what it returns, per joint and per cycle:
  * position within [min_rad, max_rad] (Table 3 for BHR),
  * |velocity| <= max_vel and |acceleration| <= max_acc (in the finite-difference sense),
    except that the last hard position clamp may brake harder than max_acc;
  * `follow` (drives stopped: quick stop, fault, enabling) moves the target to their actual
    position still within |velocity| <= max_vel, so from one cycle to the next no target ever
    moves more than max_vel * cycle, whatever the mode.
It brakes ahead of each limit (v <= sqrt(2 a d)), so the clamp only bites on pathological starts.
"""
from __future__ import annotations

import numpy as np

from twin.robot_config import RobotConfig


class SetpointGuard:
    """Turns any desired pose into the next safe set-point (position, velocity, acceleration)."""

    def __init__(self, cfg: RobotConfig, position: np.ndarray):
        self.dt = cfg.cycle_s
        self.lo, self.hi, self.vmax, self.amax = cfg.lo, cfg.hi, cfg.vmax, cfg.amax
        self.clamped = 0          # cycles in which the desired pose was outside the limits
        self.limited = 0          # cycles in which velocity/acceleration limits changed the set-point
        self.reset(position)

    def reset(self, position: np.ndarray) -> None:
        """Re-anchor at a measured pose with zero velocity (after estop, fault, bring-up)."""
        self.pos = np.asarray(position, dtype=float).copy()
        self.vel = np.zeros_like(self.pos)
        self._prev_desired: np.ndarray | None = None

    def tracking(self, previous: np.ndarray, current: np.ndarray) -> None:
        """Re-anchor as if it had just followed a reference exactly through `previous` to `current`
        (one cycle apart): where it is, how fast it goes, and what it was last asked."""
        self.pos = np.asarray(current, dtype=float).copy()
        self.vel = (self.pos - np.asarray(previous, dtype=float)) / self.dt
        self._prev_desired = self.pos.copy()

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
