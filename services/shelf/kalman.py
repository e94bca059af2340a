"""Kalman smoothing of the shelf's joint angles (paper, section 3.2 and Figure 18).

One filterpy KalmanFilter over all mapped joints with a constant-velocity model per joint
(state [p0, v0, p1, v1, ...], white-noise acceleration), so one predict/update per frame costs
the same whether the shelf drives 3 joints or 6. A joint whose reading was rejected (worn
track, out of range) is left out of that frame's update: the filter coasts on its prediction.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter


@dataclass(frozen=True)
class FilterConfig:
    """Kalman settings; saved inside every take (Demonstration.filter_json)."""
    accel_std_deg_s2: float = 80.0    # process noise: std of the demonstrator's joint acceleration
    meas_std_deg: float = 0.6         # measurement noise R: potentiometer noise + vibration, std
    init_vel_std_deg_s: float = 30.0  # velocity uncertainty when a joint (re)starts
    reset_gap_s: float = 0.5          # after a silence longer than this, restart from the next reading

    def to_dict(self) -> dict:
        return {"model": "constant-velocity (filterpy.kalman.KalmanFilter)", **asdict(self)}


class JointFilter:
    def __init__(self, n_joints: int, cfg: FilterConfig):
        self.n, self.cfg = n_joints, cfg
        self.kf = KalmanFilter(dim_x=2 * n_joints, dim_z=n_joints)
        self.kf.H = np.zeros((n_joints, 2 * n_joints))
        self.kf.H[np.arange(n_joints), 2 * np.arange(n_joints)] = 1.0
        self.r = math.radians(cfg.meas_std_deg) ** 2
        self.kf.R = np.eye(n_joints) * self.r
        self._q_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.started = np.zeros(n_joints, dtype=bool)

    def reset(self) -> None:
        self.started[:] = False

    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        key = round(dt * 1e6)  # frames come on a fixed clock: a handful of distinct dts
        if key not in self._q_cache:
            f1 = np.array([[1.0, dt], [0.0, 1.0]])
            F = np.kron(np.eye(self.n), f1)
            Q = Q_discrete_white_noise(dim=2, dt=dt, var=math.radians(self.cfg.accel_std_deg_s2) ** 2,
                                       block_size=self.n)
            if len(self._q_cache) > 256:
                self._q_cache.clear()
            self._q_cache[key] = (F, Q)
        return self._q_cache[key]

    def step(self, dt: float, z: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame: predict by dt seconds, update with the valid readings -> (positions, velocities)."""
        kf = self.kf
        if dt > self.cfg.reset_gap_s or dt <= 0:
            self.started[:] = False
        fresh = valid & ~self.started
        if self.started.any():
            F, Q = self._model(dt)
            kf.predict(F=F, Q=Q)
        if fresh.any():
            i = np.flatnonzero(fresh)
            kf.x[2 * i, 0] = z[i]
            kf.x[2 * i + 1, 0] = 0.0
            for j in i:
                kf.P[2 * j, :] = kf.P[:, 2 * j] = 0.0
                kf.P[2 * j + 1, :] = kf.P[:, 2 * j + 1] = 0.0
                kf.P[2 * j, 2 * j] = self.r
                kf.P[2 * j + 1, 2 * j + 1] = math.radians(self.cfg.init_vel_std_deg_s) ** 2
            self.started |= fresh
        use = valid & self.started & ~fresh
        if use.all():
            kf.update(z.reshape(-1, 1))
        elif use.any():
            i = np.flatnonzero(use)
            kf.update(z[i].reshape(-1, 1), R=np.eye(len(i)) * self.r, H=kf.H[i])
        return kf.x[0::2, 0].copy(), kf.x[1::2, 0].copy()
