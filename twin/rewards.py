"""The task rewards of both experiments, one function per term, beside the paper's equations.

The TSC term r_p (eq. 6 / 12 / 16) is `twin.tsc.tsc_reward`; the envs (twin/envs.py) and the sim
service's task stream call these, so a term is written once.

Experiment 1 (planar arm, section 4.1):
    R = r_o + r_d + r_p                                   eq. 8
Experiment 2 (BHR steering wheel, section 4.2):
    R = r1 + r2 + r3                                      eq. 13 (r3 is r_p)
    r1 = -α |θs - θt|                                     eq. 14 (degrees)
    r2 = -β ln[100 (l_l + l_r)]                           eq. 15
Both: the commanded joint angle is the sum of the actions, θ_i = Σ_t a_it   eq. 7.
"""
from __future__ import annotations

import math

import numpy as np


def accumulate_action(theta_rad: np.ndarray, action: np.ndarray, max_step_rad: float,
                      lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Eq. 7, one step: θ <- θ + a, each increment bounded by max_step and θ by the joint limits."""
    return np.clip(theta_rad + np.clip(action, -max_step_rad, max_step_rad), lo, hi)


# ---- experiment 1 (eq. 8) -----------------------------------------------------------------------

def distance_reward(dist_m: float, reach_m: float, coef: float = 1.0) -> float:
    """r_o of eq. 8: minus the fingertip-to-target distance |C - T|, in units of the arm's reach."""
    return -coef * dist_m / reach_m


def dwell_reward(on_target: bool, reward: float = 1.0) -> float:
    """r_d of eq. 8: paid each step the fingertip stays within the target's radius."""
    return reward if on_target else 0.0


def exp1_reward(r_o: float, r_d: float, r_p: float = 0.0) -> float:
    """Eq. 8: R = r_o + r_d + r_p (r_p = 0 for vanilla DDPG)."""
    return r_o + r_d + r_p


# ---- experiment 2 (eqs. 13-15) ------------------------------------------------------------------

def wheel_reward(wheel_rad: float, target_rad: float, alpha: float = 0.5) -> float:
    """r1, eq. 14: -α |θs - θt| with the angles in degrees."""
    return -alpha * abs(math.degrees(wheel_rad - target_rad))


def palm_reward(l_left_m: float, l_right_m: float, beta: float = 0.5, floor_m: float = 1e-3) -> float:
    """r2, eq. 15: -β ln[100 (l_l + l_r)]; the sum is floored (task `dist_floor_m`) so that palms
    exactly on the grips give a finite reward, -β ln(100 floor)."""
    return -beta * math.log(100.0 * max(l_left_m + l_right_m, floor_m))


# Array forms for many agents at once (twin.vec_bhr): element for element the bits of the scalar
# functions above. np.degrees is the same one multiplication by 180/pi as math.degrees, but the
# logarithm stays libm's math.log per element: numpy's SIMD log loops need not round alike.

def wheel_reward_batch(wheel_rad: np.ndarray, target_rad: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """r1, eq. 14, per agent: -α |θs - θt| in degrees (as wheel_reward)."""
    return -alpha * np.abs(np.degrees(wheel_rad - target_rad))


def palm_reward_batch(l_left_m: np.ndarray, l_right_m: np.ndarray, beta: np.ndarray,
                      floor_m: np.ndarray) -> np.ndarray:
    """r2, eq. 15, per agent: -β ln[100 max(l_l + l_r, floor)] (as palm_reward)."""
    x = 100.0 * np.maximum(l_left_m + l_right_m, floor_m)
    return -beta * np.array([math.log(v) for v in x.tolist()])


def exp2_reward(r1: float, r2: float, r3: float = 0.0) -> float:
    """Eq. 13: R = r1 + r2 + r3 (r3 = 0 for vanilla DDPG)."""
    return r1 + r2 + r3
