"""Minimum-jerk motion, the one copy: the shelf emulator's demonstrator, the demo maker and the
actuator's ramp-in all use it. And the one resampling of a plan to the drives' cycle, which the
actuator plays and the twin checks against the drives' limits: both see the same set-points.

    s(u) = 10 u^3 - 15 u^4 + 6 u^5,  u = t / T in [0, 1]                       (Flash & Hogan 1985)

It starts and ends at rest with zero acceleration. Its peaks over a move of distance d in time T:
    |v|max = 1.875 d / T            (at u = 1/2)
    |a|max = 5.7735 d / T^2         (10 / sqrt(3), at u = 1/2 -+ sqrt(3)/6)
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator

from twin.plan_check import ValidPlan

PEAK_VELOCITY = 1.875            # |v|max * T / d
PEAK_ACCELERATION = 5.7735       # |a|max * T^2 / d  (10 / sqrt(3))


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
