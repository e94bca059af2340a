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
