"""Experiment 1 world (paper section 4.1): the planar 3-DOF arm O-A-B-C and its B-spline track.

Angle conventions are the paper's (Figure 16): theta_o is measured from the negative x-axis to
the upper arm OA, theta_a from the OA extension to the forearm AB, theta_b from the AB extension
to the hand BC, all growing clockwise, so that equations 9-11 hold:

    A = O + l1 (cos(180° - θo),            sin θo)
    B = A + l2 (cos(180° - (θo+θa)),       sin(θo+θa))
    C = B + l3 (cos(180° - (θo+θa+θb)),    sin(θo+θa+θb))

In MuJoCo that is a chain of hinges about -z whose links point along -x at zero angle.

The track: a cubic interpolating B-spline (scipy) in (x_C, y_C, orientation of BC) through the
fingertip poses of Table 1's rows T1 and T2, about five via points on an arc over the shoulder,
and Table 1's row T50. Curve parameter u = track index, so the 50 samples T1..T50 land exactly on
those poses. The demonstration (joint angles per track point) is the inverse kinematics of the
same samples (elbow-positive branch, as every Table 1 row has θa > 0), so it passes through
Table 1's T1, T2 and T50 rows exactly, before the paper's Gaussian noise (σ² = 2 deg²) is added.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import make_interp_spline

from twin.demo import Demo
from twin.robot import PLANAR_JOINTS

# Table 1 of the paper, degrees (θo, θa, θb)
TABLE1_T1 = (-50.0, 84.0, 51.0)
TABLE1_T2 = (-45.7, 89.9, 40.8)
TABLE1_T50 = (130.0, 91.0, 79.0)


@dataclass
class PlanarConfig:
    """Geometry and track of experiment 1 (lengths in metres, angles in degrees)."""
    link_lengths_m: tuple[float, float, float] = (0.30, 0.25, 0.10)  # l1 (OA), l2 (AB), l3 (BC)
    origin_m: tuple[float, float] = (0.0, 0.0)       # O; the paper lets it be anywhere
    n_points: int = 50                               # K, track points T1..TK
    # via points between T2 and TK: (track index, polar angle of C about O in deg, radius in m);
    # an arc over the shoulder from T1 (left) to T50 (right)
    via_points: tuple[tuple[int, float, float], ...] = (
        (8, 150.0, 0.42), (16, 120.0, 0.44), (24, 90.0, 0.45), (32, 60.0, 0.44), (40, 30.0, 0.40))
    joint_range_deg: tuple[float, float] = (-180.0, 180.0)  # every joint's limit (the paper gives none)
    noise_var_deg2: float = 2.0                      # σ² of the demonstration's Gaussian noise (paper)
    demo_period_s: float = 0.1                       # nominal time between demo samples (for t_s only)


def fk(theta_rad: np.ndarray, lengths, origin=(0.0, 0.0)) -> np.ndarray:
    """Equations 9-11: (3, 2) array of A, B, C for joint angles (θo, θa, θb) in radians."""
    cum = np.cumsum(np.asarray(theta_rad, dtype=float))
    steps = np.stack([np.cos(math.pi - cum), np.sin(cum)], axis=1) * np.asarray(lengths, dtype=float)[:, None]
    return np.cumsum(steps, axis=0) + np.asarray(origin, dtype=float)


def ik(c_xy, orient_sum_rad: float, lengths, origin=(0.0, 0.0)) -> np.ndarray:
    """Joint angles putting C at c_xy with θo+θa+θb = orient_sum_rad (θa > 0 branch)."""
    l1, l2, l3 = lengths
    bx = c_xy[0] - origin[0] - l3 * math.cos(math.pi - orient_sum_rad)
    by = c_xy[1] - origin[1] - l3 * math.sin(orient_sum_rad)
    r2 = bx * bx + by * by
    cos_a = (r2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    if abs(cos_a) > 1.0 + 1e-9:
        raise ValueError(f"wrist point ({bx:.3f}, {by:.3f}) out of reach for links {lengths}")
    # in standard (counter-clockwise) angles: φ1 = π - θo, φ2 = φ1 - θa
    ta = math.acos(max(-1.0, min(1.0, cos_a)))
    phi_b = math.atan2(by, bx)
    phi1 = phi_b + math.atan2(l2 * math.sin(ta), l1 + l2 * math.cos(ta))
    to = math.pi - phi1
    to = (to + math.pi) % (2 * math.pi) - math.pi
    if to < -math.pi / 2:  # keep the shoulder continuous over the arc (Table 1 runs -50° .. 130°)
        to += 2 * math.pi
    tb = orient_sum_rad - to - ta
    tb = (tb + math.pi) % (2 * math.pi) - math.pi
    return np.array([to, ta, tb])


@dataclass
class Track:
    points: np.ndarray            # (K, 2) target centres T1..TK (m)
    demo_rad: np.ndarray          # (K, 3) noise-free demonstrated joint angles per track point
    orient_rad: np.ndarray        # (K,) θo+θa+θb along the track
    config: PlanarConfig = field(default_factory=PlanarConfig)


def make_track(cfg: PlanarConfig) -> Track:
    lengths, origin = cfg.link_lengths_m, cfg.origin_m
    K = cfg.n_points
    idx = [int(v[0]) for v in cfg.via_points]
    if idx != sorted(set(idx)) or (idx and (idx[0] <= 1 or idx[-1] >= K - 1)):
        raise ValueError(f"via point track indices {idx} must increase strictly inside (1, {K - 1})")
    rows = [(0, TABLE1_T1), (1, TABLE1_T2)]
    knots_u, poses = [], []
    for u, row in rows:
        th = np.radians(row)
        knots_u.append(u)
        poses.append([*fk(th, lengths, origin)[2], th.sum()])
    s0, s1 = np.radians(sum(TABLE1_T1)), np.radians(sum(TABLE1_T50))
    for u, ang, rad in cfg.via_points:
        a = math.radians(ang)
        knots_u.append(u)
        poses.append([origin[0] + rad * math.cos(a), origin[1] + rad * math.sin(a),
                      s0 + (s1 - s0) * u / (K - 1)])
    th50 = np.radians(TABLE1_T50)
    knots_u.append(K - 1)
    poses.append([*fk(th50, lengths, origin)[2], th50.sum()])
    spline = make_interp_spline(np.array(knots_u, dtype=float), np.array(poses), k=3)
    samples = spline(np.arange(K, dtype=float))
    demo = np.array([ik(p[:2], p[2], lengths, origin) for p in samples])
    return Track(points=samples[:, :2].copy(), demo_rad=demo, orient_rad=samples[:, 2].copy(), config=cfg)


def track_demo(track: Track, noise_var_deg2: float = 0.0, seed: int | None = 0, name: str = "exp1_arc") -> Demo:
    """The exp1 demonstration in the shared format: one sample per track point (radians)."""
    pos = track.demo_rad.copy()
    if noise_var_deg2 > 0:
        rng = np.random.default_rng(seed)
        pos = pos + np.radians(rng.normal(0.0, math.sqrt(noise_var_deg2), size=pos.shape))
    t = np.arange(len(pos)) * track.config.demo_period_s
    return Demo(name=name, joint_names=list(PLANAR_JOINTS), t_s=t, positions_rad=pos,
                source="bspline:exp1", metadata={"noise_var_deg2": str(noise_var_deg2), "seed": str(seed)})


def mjcf(cfg: PlanarConfig, target_radius_m: float = 0.02) -> str:
    """The arm as MJCF: hinges about -z, links along -x at zero angle (so MuJoCo = eqs 9-11)."""
    l1, l2, l3 = cfg.link_lengths_m
    ox, oy = cfg.origin_m
    lo, hi = cfg.joint_range_deg
    r = 0.012
    return f"""
<mujoco model="tsc_planar_arm">
  <compiler angle="degree"/>
  <option timestep="0.01" gravity="0 0 0"/>
  <default><geom contype="0" conaffinity="0"/><joint limited="true" range="{lo} {hi}" damping="1"/></default>
  <visual><headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <camera name="view" pos="0 0.1 1.4" quat="1 0 0 0" fovy="50"/>
    <geom name="floor" type="plane" size="1 1 0.01" pos="0 0 -0.05" rgba="0.9 0.9 0.9 1"/>
    <body name="upper_arm" pos="{ox} {oy} 0">
      <joint name="theta_o" type="hinge" axis="0 0 -1"/>
      <geom name="OA" type="capsule" fromto="0 0 0 {-l1} 0 0" size="{r}" rgba="0.2 0.4 0.8 1"/>
      <body name="forearm" pos="{-l1} 0 0">
        <joint name="theta_a" type="hinge" axis="0 0 -1"/>
        <geom name="AB" type="capsule" fromto="0 0 0 {-l2} 0 0" size="{r * 0.85}" rgba="0.2 0.6 0.8 1"/>
        <body name="hand" pos="{-l2} 0 0">
          <joint name="theta_b" type="hinge" axis="0 0 -1"/>
          <geom name="BC" type="capsule" fromto="0 0 0 {-l3} 0 0" size="{r * 0.7}" rgba="0.2 0.8 0.8 1"/>
          <site name="fingertip" pos="{-l3} 0 0" size="0.008"/>
        </body>
      </body>
    </body>
    <body name="target" mocap="true" pos="0 0 0">
      <geom name="target_box" type="box" size="{target_radius_m} {target_radius_m} 0.002" rgba="0.1 0.8 0.1 0.5"/>
    </body>
  </worldbody>
  <actuator>
    <position name="theta_o" joint="theta_o" kp="50"/>
    <position name="theta_a" joint="theta_a" kp="50"/>
    <position name="theta_b" joint="theta_b" kp="50"/>
  </actuator>
</mujoco>
"""
