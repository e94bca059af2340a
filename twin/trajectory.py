"""Minimum-jerk motion, the one copy: the shelf emulator's demonstrator, the demo maker and the
actuator's ramp-in all use it. And the one resampling of a plan to the drives' cycle, which the
actuator plays and the twin checks against the drives' limits: both see the same set-points.

    s(u) = 10 u^3 - 15 u^4 + 6 u^5,  u = t / T in [0, 1]                       (Flash & Hogan 1985)

It starts and ends at rest with zero acceleration. Its peaks over a move of distance d in time T:
    |v|max = 1.875 d / T            (at u = 1/2)
    |a|max = 5.7735 d / T^2         (10 / sqrt(3), at u = 1/2 -+ sqrt(3)/6)

And the one retiming of a plan to the drives' limits (`stretch_for_limits`), which the learner
applies before it publishes: a plan is its path in time, and played k times slower the same path
asks 1/k of the velocity and 1/k^2 of the acceleration (MoveIt's time parameterization does this
per segment; one uniform stretch keeps the learner's even period and is enough here).
`time_optimal_for_limits` is the per-segment alternative, by toppra (Pham & Pham 2018): the time-
optimal tempo along the same path, slowed only where the path asks too much; BENCHMARKS.md, "Plan
timing: uniform stretch vs toppra (#31)", compares the two on the committed plans.

Before that stretch, the learner takes the chatter out of its rollout (`smooth_chatter`): a DDPG
actor can learn to flip its action every step, and the path then zigzags by a degree or two every
0.125 s. The drives could only play that ~5x slower (seen in one `make up` of ~20: a 131 s plan,
over the task's 120 s, that the twin rightly refused), though the zigzag does nothing for the task.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import PchipInterpolator

from twin.plan_check import ValidPlan

PEAK_VELOCITY = 1.875            # |v|max * T / d
PEAK_ACCELERATION = 5.7735       # |a|max * T^2 / d  (10 / sqrt(3))
# How much slower than the bare 1/k, 1/k^2 estimate each retry stretches: the set-points are sampled
# at the drives' cycle, so a stretched plan's finite-difference peaks shift by a little more.
STRETCH_MARGIN = 1.002
MAX_STRETCH = 10.0               # a plan that needs more is no plan the drives should play slowly
# toppra is held to this share of each limit: its tempo is optimal for the PCHIP curve through the
# plan's own times, and the set-points are PCHIP through the retimed times, a slightly other curve.
TOPPRA_MARGIN = 0.97
# time_optimal_for_limits' cap on ds/dt where it is given none. Not toppra's: the set-points are PCHIP
# through the retimed points, and the faster a stretch of the plan plays, the closer its points crowd
# (32x the learner's 0.125 s is one 4 ms cycle a segment) and the further that curve strays from
# the one toppra timed. Caps 1, 2, 4, ... up to it are tried; the shortest plan that keeps the limits wins.
MAX_SPEEDUP = 32.0
END_SPEED_SHARE = 0.999          # of the largest speed toppra allows at each end: off its numerical edge
CLOCK_ACC_LIMIT = 1e6            # the clock column's "acceleration" d2s/dt2: no limit, numerically
TOPPRA_GRID = 4                  # toppra's grid: each plan segment cut in this many stages
SMOOTHING_KERNEL = (0.25, 0.5, 0.25)   # binomial [1, 2, 1] / 4: gain cos^2(pi f / fs), 0 at the step-to-step flip


def minimum_jerk(u) -> np.ndarray:
    """Shape s(u) from 0 to 1; u is clipped to [0, 1], so before/after the move it holds."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


def minimum_jerk_duration(distance, max_vel, max_acc) -> float:
    """Shortest T for which a minimum-jerk move of each |distance| keeps every peak within
    its max_vel / max_acc (arrays broadcast; the slowest joint sets T)."""
    d = np.abs(np.asarray(distance, dtype=float))
    return float(np.max(np.maximum(PEAK_VELOCITY * d / np.asarray(max_vel, dtype=float),
                                   np.sqrt(PEAK_ACCELERATION * d / np.asarray(max_acc, dtype=float)))))


def resample(plan: ValidPlan, base: np.ndarray, dt: float) -> np.ndarray:
    """(cycles, all joints) set-points every dt; joints the plan doesn't name stay at `base`.

    Plans arrive at the learner's 0.125 s steps. scipy's PCHIP interpolant is C1-smooth and, unlike
    a cubic spline, never overshoots the points: a plan inside the limits stays inside them.
    """
    n = int(np.floor(plan.t_s[-1] / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    out = np.tile(np.asarray(base, dtype=float), (n, 1))
    if len(plan.t_s) == 1:
        out[:, plan.joint_index] = plan.positions[0]
    else:
        out[:, plan.joint_index] = PchipInterpolator(plan.t_s, plan.positions, axis=0)(t)
    if out.shape[0] and not np.isclose(t[-1], plan.t_s[-1]):
        # make sure the plan's last point is reached
        last = out[-1].copy()
        last[plan.joint_index] = plan.positions[-1]
        out = np.vstack([out, last])
    return out


def smooth_chatter(positions) -> np.ndarray:
    """(points, joints) path with each interior point replaced by SMOOTHING_KERNEL over it and its
    two neighbours; the first and last points are kept (the start pose and the pose the task ends in).

    Zero-phase, so nothing shifts in time. At the learner's 8 Hz steps its gain is 0 at 4 Hz (a
    point-to-point zigzag vanishes), 0.5 at 2 Hz and 0.96 at 0.5 Hz: the second-long motions a
    task is made of pass nearly untouched. The twin verifies the smoothed plan, as any other."""
    q = np.asarray(positions, dtype=float)
    out = q.copy()
    if len(q) > 2:
        a, b, c = SMOOTHING_KERNEL
        out[1:-1] = a * q[:-2] + b * q[1:-1] + c * q[2:]
    return out


def limit_ratios(sp: np.ndarray, dt: float, vmax: np.ndarray, amax: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cycles-1, joints) |velocity| / max_vel and (cycles-2, joints) |acceleration| / max_acc of
    set-points `sp` every dt, in the finite-difference sense the actuator's guard keeps.
    Row k of the first is the step into set-point k + 1, of the second into k + 2."""
    vel = np.diff(sp, axis=0) / dt
    acc = np.diff(vel, axis=0) / dt
    return np.abs(vel) / vmax, np.abs(acc) / amax


def stretch_for_limits(plan: ValidPlan, base: np.ndarray, dt: float, vmax: np.ndarray, amax: np.ndarray,
                       slack: float = 0.0) -> float:
    """Smallest uniform stretch k >= 1 of the plan's times (to STRETCH_MARGIN) for which its
    set-points (`resample` at dt, the actuator's and the gate's) keep every max_vel and max_acc
    (`vmax`/`amax` for all joints, in `base`'s order). 1.0 for a plan already within them.

    A learned plan that runs into a joint limit stops there within one 0.125 s step: PCHIP's
    bend there asks ~600 deg/s^2 of drives that allow 500, while the rest of the plan is slow.
    Raises ValueError past MAX_STRETCH (a plan that fast is a fault, not a tempo)."""
    k = 1.0
    for _ in range(64):
        stretched = ValidPlan(plan.name, plan.joint_index, plan.t_s * k, plan.positions, plan.out_of_range_points)
        sp = resample(stretched, base, dt)
        if len(sp) < 3:
            return k
        rv, ra = limit_ratios(sp, dt, vmax, amax)
        worst = max(float(rv.max()), math.sqrt(float(ra.max())))
        if worst <= 1.0 + slack:
            return k
        k *= worst * STRETCH_MARGIN
        if k > MAX_STRETCH:
            raise ValueError(f"plan {plan.name!r} would need {k:.1f}x its time to keep the drives' limits "
                             f"(at most {MAX_STRETCH:g}x)")
    raise ValueError(f"plan {plan.name!r}: no stretch within the drives' limits found")


class _PlanPath:
    """The plan's path for toppra (its AbstractGeometricPath, by duck typing): q(s), s being the plan's own time, by the same PCHIP `resample`
    plays it with, and one more column, the clock q = s: its velocity limit caps ds/dt, so toppra
    plays no stretch of the path faster than that many times its own tempo. It also keeps ds/dt
    finite where the plan stands still (q'(s) = 0 there bounds nothing else)."""

    def __init__(self, plan: ValidPlan):
        self.s = plan.t_s
        self.q = PchipInterpolator(plan.t_s, plan.positions, axis=0)
        self.dq, self.ddq = self.q.derivative(1), self.q.derivative(2)

    def __call__(self, s, order=0):
        s = np.asarray(s, dtype=float)
        clock = s if order == 0 else np.full_like(s, 1.0 if order == 1 else 0.0)
        return np.concatenate([(self.q, self.dq, self.ddq)[order](s), clock[..., None]], axis=-1)

    @property
    def dof(self) -> int:
        return self.q.c.shape[-1] + 1

    @property
    def path_interval(self):
        return np.array([self.s[0], self.s[-1]])


def _toppra_times(plan: ValidPlan, vmax: np.ndarray, amax: np.ndarray, max_speedup: float | None) -> np.ndarray:
    """New times of the plan's points by toppra, or raises ValueError where it finds none.

    toppra works in x = (ds/dt)^2 along the grid s_0 < ... < s_N, each stage at a constant path
    acceleration u (x_{i+1} = x_i + 2 u_i (s_{i+1} - s_i)): each joint's q'(s) sd and q''(s) sd^2 + q'(s) u
    within its limits is linear in (x, u), and one backward pass (the largest x each s can still
    brake from) and one forward pass (the largest x it may take) give the fastest tempo. A stage then
    takes dt_i = 2 (s_{i+1} - s_i) / (sd_i + sd_{i+1}).
    """
    # imported here: toppra brings matplotlib (0.3 s), which the actuator and the sim need not load
    import toppra.algorithm
    import toppra.constraint
    path = _PlanPath(plan)
    # the clock column: |ds/dt| <= the speed-up; its acceleration (u) left free
    vlim = np.append(vmax * TOPPRA_MARGIN, MAX_SPEEDUP if max_speedup is None else max_speedup)
    alim = np.append(amax * TOPPRA_MARGIN, CLOCK_ACC_LIMIT)
    vel = toppra.constraint.JointVelocityConstraint(np.column_stack([-vlim, vlim]))
    acc = toppra.constraint.JointAccelerationConstraint(np.column_stack([-alim, alim]))
    # the plan's own points are grid points (their times are what we want), each segment cut in
    # TOPPRA_GRID stages so that the bends between them are seen too
    t = plan.t_s
    grid = np.concatenate([np.linspace(a, b, TOPPRA_GRID, endpoint=False) for a, b in zip(t[:-1], t[1:])] + [t[-1:]])
    algo = toppra.algorithm.TOPPRA([vel, acc], path, gridpoints=grid, solver_wrapper="seidel")
    # Neither end need be at rest (the actuator ramps to the first point, and the resampled set-points
    # start and end at whatever speed PCHIP gives them): start as fast as still lets the plan stop at
    # its end, which is always reachable, then end as fast as that start reaches, where toppra can.
    K = algo.compute_controllable_sets(0.0, 0.0)
    if K is None or np.isnan(K).any():
        raise ValueError("toppra: path not controllable")
    sd_start = math.sqrt(max(float(K[0, 1]), 0.0)) * END_SPEED_SHARE
    L = algo.compute_reachable_sets(sd_start, sd_start)
    sd = None
    if L is not None and not np.isnan(L[-1]).any():
        _, sd, _ = algo.compute_parameterization(sd_start, math.sqrt(max(float(L[-1, 1]), 0.0)) * END_SPEED_SHARE)
    if sd is None or np.isnan(sd).any():
        _, sd, _ = algo.compute_parameterization(sd_start, 0.0)
    if sd is None or np.isnan(sd).any():
        raise ValueError("toppra: no parameterisation")
    sd = np.maximum(sd, 0.0)
    mean = (sd[:-1] + sd[1:]) / 2.0
    if np.any(mean <= 0.0):
        raise ValueError("toppra: a stage at a standstill")
    tg = np.concatenate([[0.0], np.cumsum(np.diff(grid) / mean)])
    return tg[::TOPPRA_GRID]


def time_optimal_for_limits(plan: ValidPlan, base: np.ndarray, dt: float, vmax: np.ndarray, amax: np.ndarray,
                            max_speedup: float | None = None) -> ValidPlan:
    """The plan's points (the same positions, in the same order) at new times, the shortest toppra
    finds for which the set-points (`resample` at dt) keep every max_vel and max_acc (`vmax`/`amax`
    for all joints, in `base`'s order). Unlike `stretch_for_limits` it slows the plan only where the
    path asks too much, and, unless `max_speedup` caps it (1.0: never faster than the plan's own
    tempo), speeds it up wherever the path asks little.

    toppra is held to TOPPRA_MARGIN of each limit, and its result is checked the way the gate does
    (`limit_ratios` of the resampled set-points): a retiming that misses by a little is stretched
    uniformly on top; where toppra fails, or its result is slower than the uniform stretch of the plan
    itself, that stretch is the answer. A plan with `max_speedup` 1 already within the limits keeps its
    times. Raises ValueError where neither keeps the limits within MAX_STRETCH."""
    limit = MAX_SPEEDUP if max_speedup is None else max_speedup
    def at(t_s) -> ValidPlan:
        return ValidPlan(plan.name, plan.joint_index, t_s, plan.positions, plan.out_of_range_points)

    try:
        k = stretch_for_limits(plan, base, dt, vmax, amax)
        uniform, error = at(plan.t_s * k), None
    except ValueError as e:
        uniform, error = None, e
    if uniform is not None and (len(plan.t_s) < 3 or (max_speedup is not None and max_speedup <= 1.0 and k == 1.0)):
        return uniform
    best = uniform
    cap = 1.0
    while True:
        try:
            t = _toppra_times(plan, np.asarray(vmax, dtype=float)[plan.joint_index],
                              np.asarray(amax, dtype=float)[plan.joint_index], min(cap, limit))
            if not np.all(np.diff(t) > 0):
                raise ValueError("toppra: times not increasing")
            # what toppra timed is PCHIP through the plan's own times; the set-points are PCHIP through
            # these: where that other curve asks more than the margin left, a uniform stretch on top
            retimed = at(t * stretch_for_limits(at(t), base, dt, vmax, amax))
            if best is None or retimed.t_s[-1] < best.t_s[-1]:
                best = retimed
        except ValueError:
            pass
        if cap >= limit:
            break
        cap *= 2.0
    if best is None:
        raise error
    return best
