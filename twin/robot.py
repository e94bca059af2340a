"""Joint names and limits of the robots, the one place every service takes them from.

BHR arm conventions (paper, section 4.2 and Table 3): Joint 1 (shoulder pitch) and Joint 3
(elbow pitch) are positive when the arm rotates downwards (right-hand rule, +y = horizontal
left). Joint 2 (shoulder roll) is positive *away from the trunk* on both arms — the paper's
admitted "historical" quirk, kept so demonstrations and plans mean the same numbers as there.
All joints and the wheel are 0 in the zero pose (upper arms lifted 30°, forearms raised 70°).
"""
from __future__ import annotations

import math

BHR_JOINTS: tuple[str, ...] = (
    "l_shoulder_pitch", "l_shoulder_roll", "l_elbow_pitch",
    "r_shoulder_pitch", "r_shoulder_roll", "r_elbow_pitch",
)

# Table 3, degrees: (min, max)
TABLE3_LIMITS_DEG: dict[str, tuple[float, float]] = {
    "l_shoulder_pitch": (-20.0, 20.0), "l_shoulder_roll": (-5.0, 10.0), "l_elbow_pitch": (-10.0, 60.0),
    "r_shoulder_pitch": (-20.0, 20.0), "r_shoulder_roll": (-5.0, 10.0), "r_elbow_pitch": (-10.0, 60.0),
}
WHEEL_LIMIT_DEG = (-90.0, 90.0)

# Experiment 1 planar arm O-A-B-C: joints at O (shoulder), A (elbow), B (wrist).
PLANAR_JOINTS: tuple[str, ...] = ("theta_o", "theta_a", "theta_b")


def limits_rad(name: str) -> tuple[float, float]:
    lo, hi = TABLE3_LIMITS_DEG[name]
    return math.radians(lo), math.radians(hi)
