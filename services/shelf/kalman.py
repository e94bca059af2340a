"""Kalman smoothing of the shelf's joint angles (paper, section 3.2 and Figure 18).

A constant-velocity model per joint with white-noise acceleration. The joints are independent
(diagonal R, block-diagonal Q and P), so the 2n-state filter is n two-state filters, vectorised
over the joints in numpy: one predict/update per frame is a handful of array operations whether
the shelf drives 3 joints or 6. (filterpy's 12-state KalmanFilter did the same sums as 12x12
matrix products, and importing it pulled in scipy.stats: 1.1 s of CPU at every start.) A joint
whose reading was rejected (worn track, out of range) is left out of that frame's update: it
coasts on its prediction.

Per joint, state x = [p, v], covariance P = [[a, b], [b, c]], measurement z of p:

    predict   x = F x,  P = F P F' + Q,   F = [[1, dt], [0, 1]],
              Q = q [[dt^4/4, dt^3/2], [dt^3/2, dt^2]],  q = accel_std^2          (1)
    update    S = a + r,  K = [a, b] / S,  x += K (z - p),  P = (I - K H) P,  H = [1, 0]   (2)
    (re)start x = [z, 0],  P = diag(r, init_vel_std^2)                                  (3)
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class FilterConfig:
    """Kalman settings; saved inside every take (Demonstration.filter_json)."""
    accel_std_deg_s2: float = 80.0    # process noise: std of the demonstrator's joint acceleration
    meas_std_deg: float = 0.6         # measurement noise R: potentiometer noise + vibration, std
    init_vel_std_deg_s: float = 30.0  # velocity uncertainty when a joint (re)starts
    reset_gap_s: float = 0.5          # after a silence longer than this, restart from the next reading

    def to_dict(self) -> dict:
        return {"model": "constant-velocity per joint, white-noise acceleration (services.shelf.kalman)",
                **asdict(self)}


class JointFilter:
    def __init__(self, n_joints: int, cfg: FilterConfig):
        self.n, self.cfg = n_joints, cfg
        self.r = math.radians(cfg.meas_std_deg) ** 2
        self.q = math.radians(cfg.accel_std_deg_s2) ** 2
        self.v0 = math.radians(cfg.init_vel_std_deg_s) ** 2
        self.p = np.zeros(n_joints)     # positions (rad)
        self.v = np.zeros(n_joints)     # velocities (rad/s)
        self.a = np.zeros(n_joints)     # var(p)
        self.b = np.zeros(n_joints)     # cov(p, v)
        self.c = np.zeros(n_joints)     # var(v)
        self.started = np.zeros(n_joints, dtype=bool)

    def reset(self) -> None:
        self.started[:] = False

    def step(self, dt: float, z: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame: predict by dt seconds, update with the valid readings -> (positions, velocities)."""
        if dt > self.cfg.reset_gap_s or dt <= 0:
            self.started[:] = False
        fresh = valid & ~self.started
        if self.started.any():  # (1); joints not started are overwritten at their (re)start
            q, b, c = self.q, self.b, self.c
            self.p += dt * self.v
            self.a += dt * (2 * b + dt * c) + q * dt**4 / 4
            self.b = b + dt * c + q * dt**3 / 2
            self.c = c + q * dt**2
        if fresh.any():  # (3)
            self.p[fresh] = z[fresh]
            self.v[fresh] = 0.0
            self.a[fresh], self.b[fresh], self.c[fresh] = self.r, 0.0, self.v0
            self.started |= fresh
        use = valid & self.started & ~fresh
        if use.all():  # (2) for every joint: the common frame, without index arrays
            self._update(slice(None), z)
        elif use.any():  # (2) for the joints with a reading this frame
            self._update(np.flatnonzero(use), z)
        return self.p.copy(), self.v.copy()

    def _update(self, i, z: np.ndarray) -> None:
        a, b = self.a[i], self.b[i]
        s = a + self.r
        k0, k1 = a / s, b / s
        y = z[i] - self.p[i]
        self.p[i] += k0 * y
        self.v[i] += k1 * y
        self.c[i] -= k1 * b
        self.a[i] = (1 - k0) * a
        self.b[i] = (1 - k0) * b
