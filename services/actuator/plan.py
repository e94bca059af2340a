"""From a validated plan to one set-point per SYNC: ramp-in and 4 ms resampling.

Plans arrive at the learner's 0.125 s steps. They are resampled with scipy's PCHIP
interpolant: C1-smooth and, unlike a cubic spline, it never overshoots the points, so a plan
that stays inside the limits stays inside them after resampling too.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator

from services.actuator.config import RobotConfig
from twin.plan_check import ValidPlan
from twin.trajectory import minimum_jerk, minimum_jerk_duration


def resample(plan: ValidPlan, base: np.ndarray, dt: float) -> np.ndarray:
    """(cycles, all joints) set-points every dt; joints the plan doesn't name stay at `base`."""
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


def ramp(start: np.ndarray, goal: np.ndarray, cfg: RobotConfig) -> np.ndarray:
    """Minimum-jerk move start -> goal whose peak speed/acceleration respect every joint's limits.

    Min-jerk peaks (twin.trajectory): v = 1.875 d/T, a = 5.7735 d/T^2; T is the longest any joint needs.
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    lo = np.array([j.min_rad for j in cfg.joints])
    hi = np.array([j.max_rad for j in cfg.joints])
    goal = np.clip(goal, lo, hi)
    vmax = np.array([j.max_vel for j in cfg.joints])
    amax = np.array([j.max_acc for j in cfg.joints])
    # 0.9: stay a little under the guard's limits so it passes the ramp through unchanged.
    T = minimum_jerk_duration(goal - start, 0.9 * vmax, 0.9 * amax)
    n = max(1, int(np.ceil(T / cfg.cycle_s)))
    return start + np.outer(minimum_jerk(np.arange(1, n + 1) / n), goal - start)
