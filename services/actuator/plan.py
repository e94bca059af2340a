"""From a validated plan to one set-point per SYNC: the ramp-in, and the 4 ms resampling
(twin.trajectory.resample, the one the twin checks against the drives' limits too).
"""
from __future__ import annotations

import numpy as np

from twin.robot_config import RobotConfig
from twin.trajectory import minimum_jerk, minimum_jerk_duration


def ramp(start: np.ndarray, goal: np.ndarray, cfg: RobotConfig) -> np.ndarray:
    """Minimum-jerk move start -> goal whose peak speed/acceleration respect every joint's limits.

    Min-jerk peaks (twin.trajectory): v = 1.875 d/T, a = 5.7735 d/T^2; T is the longest any joint needs.
    """
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    goal = np.clip(goal, cfg.lo, cfg.hi)
    # 0.9: stay a little under the guard's limits so it passes the ramp through unchanged.
    T = minimum_jerk_duration(goal - start, 0.9 * cfg.vmax, 0.9 * cfg.amax)
    n = max(1, int(np.ceil(T / cfg.cycle_s)))
    return start + np.outer(minimum_jerk(np.arange(1, n + 1) / n), goal - start)
