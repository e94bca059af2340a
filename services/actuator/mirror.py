"""Mirror mode's follower: the newest valid tsc/twin/joints sample -> this cycle's desired pose.

`MirrorFollower` keeps the newest valid sample and when it came, the source's liveliness and the
watchdog's holds (ActuatorCore reads and writes those), and makes one desired pose per cycle,
which ActuatorCore then passes through `SetpointGuard` (safety.py), the one safety guard.

Two ways of making that pose, chosen by the environment variable TSC_MIRROR_FOLLOWER:

  ruckig (default)  per joint, a constant-velocity Kalman filter of the samples gives position
                    and velocity; Ruckig's online trajectory generator, re-planned every cycle from
                    the set-point's own position, velocity and acceleration, then heads for where
                    that motion will be HORIZON_S from now, arriving with its velocity, within the
                    robot config's velocity and acceleration limits. Its set-points are ones the
                    guard lets through unchanged (`guard_bound` counts the cycles where it did not).
  linear            the old follower (before #31): the set-point runs linearly from where it was
                    to the newest sample over one smoothed sample interval, and the guard's
                    acceleration limit slews it.

Why: the shelf's frame vibrates (emulators/shelf.py: 0.3 deg at 8-14 Hz per channel) and its
potentiometers are noisy, and the Kalman-filtered joint angles still carry both. Following that
takes more than the drives' 500 deg/s^2: the linear follower, cut by the guard almost every cycle,
slews behind it and lags the shelf by 24.5 ms (median; p95 30 ms). Ruckig over a 64 ms horizon
gives up the vibration, which no drive under that limit can follow anyway, and aiming at where the
motion will be makes good the lag of that smoothing: 13.6 ms from shelf to drive command (median;
p95 23.5 ms), the guard never binding (BENCHMARKS.md, "Mirror latency: ruckig follower (#31)").

`TSC_MIRROR_FOLLOWER=linear make mirror` runs the old one, to measure against.
"""
from __future__ import annotations

import math
import os

import numpy as np

from twin import robot_config
from twin.robot_config import RobotConfig

FOLLOWER_ENV = "TSC_MIRROR_FOLLOWER"
FOLLOWERS = ("ruckig", "linear")

# Ruckig plans inside these fractions of the config's limits. The guard judges by finite
# differences of the set-points it sent, and those of a trajectory sampled every cycle stay within
# the trajectory's own bounds; the 1 % covers the guard's rounding (pos + v*dt) so that a
# trajectory right on a limit is not trimmed by a few ulps.
LIMIT_MARGIN = 0.99

# No jerk limit: max_jerk = inf, Ruckig's own default (InputParameter.max_jerk), for which it plans
# acceleration-limited (second-order) profiles. The robot config limits velocity and acceleration
# only, and so do SetpointGuard and the CSP drives; the motor (10 ms time constant) smooths the
# torque itself. A jerk limit costs lag directly: ramping the acceleration over one motor time
# constant (a_max / 10 ms, 50,000 deg/s^3) took shelf -> command from 12.5 to 32 ms in replays of
# three `make mirror` recordings, and over 2 ms (250,000 deg/s^3) still to 15 ms.
MAX_JERK = math.inf

# Each joint's plan lasts at least this long (Ruckig's minimum_duration) and aims at where the
# samples' motion will be by then. Shorter, and every cycle's plan is a bang-bang at full
# acceleration after the noise (the linear follower's lag again: 29 ms at 16 ms); longer, and the
# extrapolation over-reaches. 64 ms: 12.5 ms median lag in the replays (48-100 ms within 1 ms of it).
HORIZON_S = 0.064

# Samples further apart than this (on average) go to the linear follower instead. Aiming 64 ms
# past a sample is good for the shelf's 200 Hz; from a twin at the sim's default 8 Hz (125 ms
# apart) the velocity of two samples is a guess, and carried on for up to 190 ms it over-reached
# by up to 13 deg in a test (tests/test_mirror_follower.py), where the linear one stays a sample late.
SLOW_STREAM_S = 0.02

# The samples' Kalman filter (constant velocity per joint). Its job is the velocity: the position
# it gives stays close to the sample. The measurement noise is what the shelf's own filter leaves
# (~0.07 deg, measured on `make mirror` recordings); the process noise is high on purpose, so the
# velocity follows the demonstrator within a few samples (1,000-5,000 deg/s^2 lagged 15-25 ms,
# 40,000 let the noise through and doubled it).
KF_ACC_STD_DEG_S2 = 10000.0
KF_MEAS_STD_DEG = 0.07
KF_INIT_VEL_STD_DEG_S = 30.0
# A sample further from the filter's prediction than JUMP_DEG, plus what JUMP_DEG_S would move
# since the last one, is the source jumping (the twin re-anchored, a resume at another pose), not
# motion (the drives' 60 deg/s move 0.3 deg between 200 Hz samples): the filter restarts there at
# rest instead of reading the jump as a huge velocity and over-reaching by it. The per-second part
# keeps a slow twin (the sim's 8 Hz, 125 ms apart) from reading its fast moves as jumps.
JUMP_DEG = 1.0
JUMP_DEG_S = 60.0


def follower_kind() -> str:
    """TSC_MIRROR_FOLLOWER: "ruckig" (the default) or "linear"."""
    kind = os.environ.get(FOLLOWER_ENV, "").strip().lower() or "ruckig"
    if kind not in FOLLOWERS:
        raise ValueError(f"{FOLLOWER_ENV}={kind!r}: expected one of {', '.join(FOLLOWERS)}")
    return kind


class JointKalman:
    """One joint's samples -> (position, velocity): a constant-velocity Kalman filter, stepped at
    each sample's arrival (the twin publishes on a clock of its own, so dt varies)."""

    def __init__(self, x: float, t: float):
        self.restart(x, t)

    def restart(self, x: float, t: float) -> None:
        self.x, self.v, self.t = x, 0.0, t
        self.P = np.diag([math.radians(KF_MEAS_STD_DEG) ** 2, math.radians(KF_INIT_VEL_STD_DEG_S) ** 2])

    def update(self, z: float, t: float) -> None:
        dt = t - self.t
        if dt <= 0.0:
            self.x = z   # two samples in one instant: keep the newer, nothing to learn on velocity
            return
        self.t = t
        # predict
        x, v = self.x + self.v * dt, self.v
        if abs(z - x) > math.radians(JUMP_DEG + JUMP_DEG_S * dt):
            self.restart(z, t)
            return
        q = math.radians(KF_ACC_STD_DEG_S2) ** 2
        P = self.P
        p00 = P[0, 0] + dt * (P[0, 1] + P[1, 0]) + dt * dt * P[1, 1] + q * dt ** 4 / 4
        p01 = P[0, 1] + dt * P[1, 1] + q * dt ** 3 / 2
        p11 = P[1, 1] + q * dt * dt
        # update with the sample
        s = p00 + math.radians(KF_MEAS_STD_DEG) ** 2
        k0, k1 = p00 / s, p01 / s
        y = z - x
        self.x, self.v = x + k0 * y, v + k1 * y
        self.P = np.array([[(1 - k0) * p00, (1 - k0) * p01], [(1 - k0) * p01, p11 - k1 * p01]])


class MirrorFollower:
    """Mirror mode: the newest valid sample and when it came, the source's liveliness, and the
    desired pose each cycle (ruckig, or the old linear interpolation: the module's docstring).

    `cfg`: the robot config whose limits ruckig plans within (ActuatorCore passes its own); None:
    the default one (twin/robots/bhr.json). Whatever ruckig plans, the guard holds the drives to
    the config they run."""

    def __init__(self, cycle_s: float, cfg: RobotConfig | None = None, kind: str | None = None):
        self.cycle_s = cycle_s
        self.kind = kind or follower_kind()
        self._target: dict[int, float] = {}
        self.rx = 0.0                  # monotonic time of the last valid sample
        self.fresh = False
        self._seq = 0                  # valid samples so far
        self._used = 0                 # the sample the interpolation runs toward (linear)
        self._interval = 0.0           # smoothed time between samples
        self._from = self._to = self._cur = None
        self._t0 = 0.0
        self.source_alive = True
        self.twin_holds = ""           # the twin's reason for holding poses back (tsc/twin/gate), or ""
        self.samples_rejected = 0
        self.holds = 0
        # (decided at, last valid sample at, that cycle's lateness, stream silent?) per hold
        self.hold_events: list[tuple[float, float, float, bool]] = []
        # ruckig only
        self.guard_bound = 0           # cycles where the set-point sent was not ruckig's last one
        self.ruckig_errors = 0         # cycles where ruckig found no trajectory (the sample went to the guard)
        self._kf: dict[int, JointKalman] = {}
        self._ruckig_on = self.kind == "ruckig"
        if self._ruckig_on:
            self._init_ruckig(cfg or robot_config.load())

    # ---- the interface ActuatorCore uses ---------------------------------------------------
    def accept(self, target: dict[int, float], now: float) -> None:
        self._target.update(target)
        gap = now - self.rx
        if gap < 1.0:
            self._interval = gap if not self._interval else 0.7 * self._interval + 0.3 * gap
        self.rx = now
        self.fresh = True
        self._seq += 1
        if self._ruckig_on:
            for i, x in target.items():
                kf = self._kf.get(i)
                if kf is None or now - kf.t > 1.0:   # new, or silent so long its velocity says nothing
                    self._kf[i] = JointKalman(x, now)
                else:
                    kf.update(x, now)

    def silent(self, now: float, watchdog_s: float) -> bool:
        return now - self.rx > watchdog_s

    def hold(self, now: float, last_late: float, silent: bool) -> None:
        """The watchdog held the drives: record it, forget the interpolation (the guard brakes;
        on resuming, ruckig starts again from wherever the brake left the set-point, and the
        samples' velocity from the first new sample)."""
        self.holds += 1
        self.hold_events.append((now, self.rx, last_late, silent))
        self.fresh = False
        self._cur = self._from = self._to = None
        self._kf.clear()
        if self._ruckig_on:
            self._last_out = self._last_pos = None

    def desired(self, now: float, pos: np.ndarray) -> np.ndarray | None:
        """This cycle's desired pose; `pos` is the set-point the guard sent last cycle. None (ruckig,
        on its first cycle after starting or a hold): brake this cycle (ActuatorCore._desired)."""
        if self._ruckig_on and self._interval <= SLOW_STREAM_S:
            self._cur = self._to = None    # the linear follower starts afresh if the stream slows
            return self._ruckig(now, np.asarray(pos, dtype=float))
        if self._ruckig_on:   # a slow stream: the linear follower, ruckig ready to take over from here
            self._last_out, self._last_pos = None, np.asarray(pos, dtype=float).copy()
        return self._linear(now, pos)

    # ---- the old follower --------------------------------------------------------------------
    def _linear(self, now: float, pos: np.ndarray) -> np.ndarray:
        if self._cur is None:
            self._cur = pos.copy()
        if self._seq != self._used:
            self._used = self._seq
            self._from = self._cur.copy()
            self._to = self._cur.copy()
            for i, x in self._target.items():
                self._to[i] = x
            self._t0 = self.rx
        if self._to is not None:
            span = min(max(self._interval, self.cycle_s), 0.5)
            s = min(max((now - self._t0) / span, 0.0), 1.0)
            self._cur = self._from + (self._to - self._from) * s
        return self._cur.copy()

    # ---- ruckig ------------------------------------------------------------------------------
    def _init_ruckig(self, cfg: RobotConfig) -> None:
        import ruckig   # only this follower needs it

        self._rk = ruckig
        n = len(cfg.joints)
        self.lo, self.hi = cfg.lo, cfg.hi
        self.vmax = cfg.vmax * LIMIT_MARGIN
        self.amax = cfg.amax * LIMIT_MARGIN
        # One generator per joint: a mirrored joint must not wait for the slowest one (Ruckig
        # would synchronise the joints of one generator), and each keeps its own horizon.
        self._otg, self._inp, self._out = [], [], []
        for j in range(n):
            self._otg.append(ruckig.Ruckig(1, self.cycle_s))
            inp = ruckig.InputParameter(1)
            inp.max_velocity = [float(self.vmax[j])]
            inp.max_acceleration = [float(self.amax[j])]
            inp.max_jerk = [MAX_JERK]
            inp.minimum_duration = HORIZON_S
            self._inp.append(inp)
            self._out.append(ruckig.OutputParameter(1))
        self._last_out: np.ndarray | None = None   # what ruckig asked last cycle
        self._last_pos: np.ndarray | None = None   # the set-point sent the cycle before that
        self.planned_s = np.zeros(n)               # each joint's trajectory duration, as last planned

    def goal(self, now: float, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where ruckig heads this cycle, and with which velocity: each sampled joint's motion
        (the Kalman filter's) carried on to HORIZON_S from now; the others stay where they are."""
        goal, vgoal = pos.copy(), np.zeros(len(pos))
        for i, kf in self._kf.items():
            goal[i] = kf.x + kf.v * (max(now - kf.t, 0.0) + HORIZON_S)
            vgoal[i] = kf.v
        goal = np.clip(goal, self.lo, self.hi)
        # Arrive no faster than can still stop inside the joint's range (a goal on a limit: at rest).
        vgoal = np.clip(vgoal, -self.vmax, self.vmax)
        vgoal = np.clip(vgoal, -np.sqrt(2 * self.amax * (goal - self.lo)), np.sqrt(2 * self.amax * (self.hi - goal)))
        return goal, vgoal

    def _ruckig(self, now: float, pos: np.ndarray) -> np.ndarray | None:
        n = len(pos)
        if self._last_pos is None:
            # The first cycle, or the first after a hold: how fast the set-point moves (the guard
            # may still be braking) is not known from one pose. None: ActuatorCore has the guard
            # brake one more cycle, and next cycle the two poses tell the velocity.
            self._last_out, self._last_pos = None, pos
            return None
        if self._last_out is None or np.max(np.abs(pos - self._last_out)) > 1e-9:
            # (Re)start from the set-point actually sent: its velocity from the last two set-points.
            # After the first cycle, this means the guard changed ruckig's set-point.
            if self._last_out is not None:
                self.guard_bound += 1
            vel = np.clip((pos - self._last_pos) / self.cycle_s, -self.vmax, self.vmax)
            for j, inp in enumerate(self._inp):
                inp.current_position = [float(pos[j])]
                inp.current_velocity = [float(vel[j])]
                inp.current_acceleration = [0.0]
        goal, vgoal = self.goal(now, pos)
        new = np.empty(n)
        for j in range(n):
            inp, out = self._inp[j], self._out[j]
            inp.target_position = [float(goal[j])]
            inp.target_velocity = [float(vgoal[j])]
            try:
                res = self._otg[j].update(inp, out)
            except Exception:   # noqa: BLE001 (ruckig raises RuckigError for some inputs instead of returning one)
                res = self._rk.Result.Error
            if res not in (self._rk.Result.Working, self._rk.Result.Finished):
                # No trajectory: hand the guard the goal, which it approaches within the limits,
                # and start ruckig afresh next cycle from the set-point the guard made of it.
                self.ruckig_errors += 1
                self._last_out, self._last_pos = None, pos
                return goal
            if out.new_calculation:
                self.planned_s[j] = out.trajectory.duration
            new[j] = out.new_position[0]
            out.pass_to_input(inp)
        self._last_out, self._last_pos = new, pos
        return new
