"""Minimum-jerk motion, the one copy: the shelf emulator's demonstrator, the demo maker and the
actuator's ramp-in all use it.

    s(u) = 10 u^3 - 15 u^4 + 6 u^5,  u = t / T in [0, 1]                       (Flash & Hogan 1985)

It starts and ends at rest with zero acceleration. Its peaks over a move of distance d in time T:
    |v|max = 1.875 d / T            (at u = 1/2)
    |a|max = 5.7735 d / T^2         (10 / sqrt(3), at u = 1/2 -+ sqrt(3)/6)
"""
from __future__ import annotations

import numpy as np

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
