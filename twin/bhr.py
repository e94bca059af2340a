"""Experiment 2 world (paper sections 3.1 and 4.2): the BHR upper body and a steering wheel.

Frame: x forward, y horizontal left (the paper's +y), z up; origin midway between the shoulders.
Joint conventions are twin.robot's (Table 3): shoulder and elbow pitch about +y, positive when the
arm rotates downwards; shoulder roll about +x on the left arm and -x on the right arm, so that it
is positive *away from the trunk* on both (the paper's Joint 2 quirk).

Zero pose (all joints 0): upper arms lifted 30° forward from hanging straight down, forearms
raised a further 70°, palms on the rim of the wheel. The wheel sits about 15 cm in front of the
chest, its plane tilted 30° from the vertical (top away from the robot, as in a car: the
column rises towards the driver), on a hinge limited to ±90°
whose positive direction is a left turn (counter-clockwise as the robot sees it).

The palms are not bolted to the wheel. As in the paper's V-REP IK group, the wheel turns so that
its two grip points (Tip 1, Tip 2) follow the palms (Target 1, Target 2): each control step it
takes the angle that minimises the summed squared palm-to-grip distance over the palms that are
in contact (within `grip_reach_m` of their grip), clamped to the hinge limit; with no palm in
contact it stays where it is. The residual distances are the paper's l_l and l_r.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.optimize import least_squares

from twin.robot import BHR_JOINTS, TABLE3_LIMITS_DEG, WHEEL_LIMIT_DEG


@dataclass
class BHRConfig:
    """BHR upper-body and wheel geometry (metres, degrees)."""
    shoulder_half_width_m: float = 0.15     # shoulder joint |y|; also the wheel radius (palms meet the rim)
    upper_arm_m: float = 0.32               # shoulder to elbow
    forearm_m: float = 0.22                 # elbow to palm point
    upper_arm_lift_deg: float = 30.0        # zero pose: upper arm lifted forward from hanging (paper 3.1)
    forearm_raise_deg: float = 70.0         # zero pose: forearm raised further, relative to the upper arm
    wheel_gap_m: float = 0.15               # chest front to wheel centre, along x ("about 15 cm", paper 3.1)
    chest_half_depth_m: float = 0.10        # chest box half depth (x)
    # Chest box half width (y): clear of both upper arms everywhere inside Table 3 (the shoulder roll
    # reaches -5 deg, towards the trunk), as a real robot's joint limits keep its arms off its body.
    # Wider boxes make arm-body contacts possible inside the limits (the plan gate's tests use one).
    chest_half_width_m: float = 0.085
    wheel_tilt_deg: float = 30.0            # wheel plane from the vertical, top away from the robot
    grip_reach_m: float = 0.05              # a palm closer than this to its grip turns the wheel
    timestep_s: float = 0.005               # physics step; the control period is a whole number of these
    kp: float = 300.0                       # position servo stiffness (N m / rad)
    kv: float = 12.0                        # servo damping (N m s / rad)


def _zero_pose_palm_rel(cfg: BHRConfig) -> np.ndarray:
    """Palm relative to its shoulder in the zero pose (x, 0, z)."""
    a1 = math.radians(cfg.upper_arm_lift_deg)
    a2 = math.radians(cfg.upper_arm_lift_deg + cfg.forearm_raise_deg)
    up = np.array([math.sin(a1), 0.0, -math.cos(a1)]) * cfg.upper_arm_m
    fo = np.array([math.sin(a2), 0.0, -math.cos(a2)]) * cfg.forearm_m
    return up, fo


def wheel_frame(cfg: BHRConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Wheel centre, hinge axis (positive = left turn) and radius."""
    up, fo = _zero_pose_palm_rel(cfg)
    centre = up + fo                      # midway between the two palms (shoulders at ±y)
    t = math.radians(cfg.wheel_tilt_deg)
    normal_forward = np.array([math.cos(t), 0.0, -math.sin(t)])
    return centre, -normal_forward, cfg.shoulder_half_width_m


def mjcf(cfg: BHRConfig) -> str:
    up, fo = _zero_pose_palm_rel(cfg)
    s = cfg.shoulder_half_width_m
    centre, axis, radius = wheel_frame(cfg)
    lo_w, hi_w = WHEEL_LIMIT_DEG

    def arm(side: str, sign: int) -> str:
        lim = {j: TABLE3_LIMITS_DEG[f"{side}_{j}"] for j in ("shoulder_pitch", "shoulder_roll", "elbow_pitch")}
        return f"""
    <body name="{side}_shoulder" pos="0 {sign * s} 0" gravcomp="1">
      <joint name="{side}_shoulder_pitch" axis="0 1 0" range="{lim['shoulder_pitch'][0]} {lim['shoulder_pitch'][1]}"/>
      <geom name="{side}_shoulder_ball" type="sphere" size="0.045" rgba="0.35 0.35 0.4 1"/>
      <body name="{side}_upper_arm" gravcomp="1">
        <joint name="{side}_shoulder_roll" axis="{sign} 0 0" range="{lim['shoulder_roll'][0]} {lim['shoulder_roll'][1]}"/>
        <geom name="{side}_upper_arm" type="capsule" fromto="0 0 0 {up[0]} 0 {up[2]}" size="0.035" rgba="0.7 0.7 0.75 1"/>
        <body name="{side}_forearm" pos="{up[0]} 0 {up[2]}" gravcomp="1">
          <joint name="{side}_elbow_pitch" axis="0 1 0" range="{lim['elbow_pitch'][0]} {lim['elbow_pitch'][1]}"/>
          <geom name="{side}_forearm" type="capsule" fromto="0 0 0 {fo[0]} 0 {fo[2]}" size="0.03" rgba="0.7 0.7 0.75 1"/>
          <site name="{side}_palm" pos="{fo[0]} 0 {fo[2]}" size="0.01"/>
        </body>
      </body>
    </body>"""

    n_seg = 16
    rim = []
    for i in range(n_seg):
        a0, a1 = 2 * math.pi * i / n_seg, 2 * math.pi * (i + 1) / n_seg
        rim.append(f'<geom name="rim{i}" type="capsule" fromto="{radius * math.cos(a0):.6f} {radius * math.sin(a0):.6f} 0 '
                   f'{radius * math.cos(a1):.6f} {radius * math.sin(a1):.6f} 0" size="0.012" rgba="0.15 0.15 0.15 1"/>')
    rim_xml = "\n        ".join(rim)
    joints = " ".join(BHR_JOINTS)
    acts = "\n    ".join(f'<position name="{j}" joint="{j}" kp="{cfg.kp}" kv="{cfg.kv}"/>' for j in joints.split())
    return f"""
<mujoco model="tsc_bhr_steer">
  <compiler angle="degree"/>
  <option timestep="{cfg.timestep_s}" integrator="implicitfast"/>
  <default><geom contype="0" conaffinity="0" density="1000"/><joint limited="true" armature="0.01" damping="0.5"/></default>
  <visual><headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/></visual>
  <worldbody>
    <light pos="0.5 0 1.5" dir="-0.3 0 -1"/>
    <light pos="1.5 -1 1" dir="-1 0.7 -0.6"/>
    <camera name="view" pos="1.1 -0.75 0.45" mode="targetbody" target="wheel"/>
    <geom name="chest" type="box" pos="{centre[0] - cfg.wheel_gap_m - cfg.chest_half_depth_m} 0 -0.2" size="{cfg.chest_half_depth_m} {cfg.chest_half_width_m} 0.25" rgba="0.25 0.25 0.3 1"/>
    <geom name="head" type="sphere" pos="0 0 0.16" size="0.1" rgba="0.3 0.3 0.35 1"/>
    {arm("l", 1)}
    {arm("r", -1)}
    <body name="wheel" pos="{centre[0]} {centre[1]} {centre[2]}" zaxis="{axis[0]} {axis[1]} {axis[2]}">
      <joint name="wheel" axis="0 0 1" range="{lo_w} {hi_w}" damping="0"/>
      <geom name="hub" type="cylinder" size="0.03 0.02" rgba="0.2 0.2 0.2 1"/>
      <geom name="spoke_l" type="capsule" fromto="0 0 0 0 {radius} 0" size="0.008" rgba="0.3 0.3 0.3 1"/>
      <geom name="spoke_r" type="capsule" fromto="0 0 0 0 {-radius} 0" size="0.008" rgba="0.3 0.3 0.3 1"/>
      <geom name="spoke_b" type="capsule" fromto="0 0 0 {radius} 0 0" size="0.008" rgba="0.3 0.3 0.3 1"/>
        {rim_xml}
      <site name="l_grip" pos="0 {radius} 0" size="0.01"/>
      <site name="r_grip" pos="0 {-radius} 0" size="0.01"/>
    </body>
  </worldbody>
  <actuator>
    {acts}
  </actuator>
</mujoco>
"""


class BHRWorld:
    """The MuJoCo model plus the wheel-follows-palms rule and the l_l / l_r read-out."""

    def __init__(self, cfg: BHRConfig | None = None):
        self.cfg = cfg or BHRConfig()
        self.model = mujoco.MjModel.from_xml_string(mjcf(self.cfg))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in BHR_JOINTS])
        self.arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in BHR_JOINTS])
        self.wheel_qpos = m.jnt_qposadr[m.joint("wheel").id]
        self.wheel_dof = m.jnt_dofadr[m.joint("wheel").id]
        self.palm_site = [m.site("l_palm").id, m.site("r_palm").id]
        self.grip_site = [m.site("l_grip").id, m.site("r_grip").id]
        self.lo = np.radians([TABLE3_LIMITS_DEG[j][0] for j in BHR_JOINTS])
        self.hi = np.radians([TABLE3_LIMITS_DEG[j][1] for j in BHR_JOINTS])
        self.wheel_lim = np.radians(WHEEL_LIMIT_DEG)
        centre, axis, radius = wheel_frame(self.cfg)
        self.centre, self.radius = centre, radius
        mujoco.mj_forward(m, self.data)
        # wheel body orientation at angle 0 (world <- local), grips at local angle ±90°
        self.wheel_rot0 = self.data.xmat[m.body("wheel").id].reshape(3, 3).copy()
        self.grip_local_angle = np.array([math.pi / 2, -math.pi / 2])

    # --- state
    def reset(self, joints_rad: np.ndarray | None = None, wheel_rad: float = 0.0) -> None:
        mujoco.mj_resetData(self.model, self.data)
        q = np.zeros(6) if joints_rad is None else np.clip(joints_rad, self.lo, self.hi)
        self.data.qpos[self.arm_qpos] = q
        self.data.ctrl[:] = q
        self.data.qpos[self.wheel_qpos] = wheel_rad
        mujoco.mj_forward(self.model, self.data)

    @property
    def joints(self) -> np.ndarray:
        return self.data.qpos[self.arm_qpos].copy()

    @property
    def wheel(self) -> float:
        return float(self.data.qpos[self.wheel_qpos])

    def palms(self) -> np.ndarray:
        return self.data.site_xpos[self.palm_site].copy()

    def grips(self, wheel_rad: float | np.ndarray | None = None) -> np.ndarray:
        """Tip 1 and Tip 2 (2, 3) for a wheel angle; for an array of angles (n,), (n, 2, 3)."""
        ang = np.add.outer(self.wheel if wheel_rad is None else wheel_rad, self.grip_local_angle)
        local = np.empty(ang.shape + (3,))     # (cos, sin, 0) r: the grips in the wheel's own frame
        local[..., 0] = np.cos(ang)
        local[..., 1] = np.sin(ang)
        local[..., 2] = 0.0
        local *= self.radius
        return self.centre + local @ self.wheel_rot0.T

    def palm_distances(self) -> np.ndarray:
        """(l_l, l_r) in metres at the current state."""
        return np.linalg.norm(self.palms() - self.grips(), axis=1)

    # --- the IK-group rule
    def follow_palms(self, palms: np.ndarray | None = None) -> float:
        """Turn the wheel so the grips of the palms in contact follow them; returns the new angle."""
        palms = self.palms() if palms is None else palms
        w, moved = self.follow_angles(np.asarray(palms)[None], np.array([self.wheel]))
        if not moved[0]:
            return float(w[0])
        self.data.qpos[self.wheel_qpos] = w[0]
        self.data.qvel[self.wheel_dof] = 0.0
        return float(w[0])

    def follow_angles(self, palms: np.ndarray, wheel_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rule of follow_palms for n wheels of this geometry at once, touching no MjData.

        palms (n, 2, 3) and the wheel angles before (n,) in; the new angles (n,) and whether any palm
        of that wheel was in contact (n,; where not, the angle given) out. follow_palms is this with
        n = 1 and twin.vec_bhr calls it for many worlds, so the two compute the same bits. The sums
        over the two palms are written out, left + right (the BLAS dot the one-wheel rule used to
        call gave the same bits, checked with this build's OpenBLAS), and the angle stays libm's
        math.atan2 per wheel.
        """
        wheel_rad = np.asarray(wheel_rad, dtype=float)
        in_contact = np.linalg.norm(palms - self.grips(wheel_rad), axis=-1) < self.cfg.grip_reach_m
        moved = in_contact.any(axis=-1)
        if not moved.any():
            return wheel_rad.copy(), moved
        q = (palms - self.centre) @ self.wheel_rot0          # palms in the wheel's local frame
        psi = np.arctan2(q[..., 1], q[..., 0]) - self.grip_local_angle
        rho = np.hypot(q[..., 0], q[..., 1]) * in_contact
        sin, cos = np.sin(psi), np.cos(psi)
        # the least-squares angle: the palms' polar angles averaged with their radii as weights
        y = rho[..., 0] * sin[..., 0] + rho[..., 1] * sin[..., 1]
        x = rho[..., 0] * cos[..., 0] + rho[..., 1] * cos[..., 1]
        w = np.clip([math.atan2(a, b) for a, b in zip(y.tolist(), x.tolist())], *self.wheel_lim)
        return np.where(moved, w, wheel_rad), moved

    def set_joints_kinematic(self, joints_rad: np.ndarray, follow: bool = True) -> None:
        """Place the arms exactly (no dynamics): mirror mode, IK and tests."""
        q = np.clip(joints_rad, self.lo, self.hi)
        self.data.qpos[self.arm_qpos] = q
        self.data.qvel[:] = 0.0
        self.data.ctrl[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        if follow:
            self.follow_palms()
            mujoco.mj_kinematics(self.model, self.data)

    def step_servo(self, target_rad: np.ndarray, n_substeps: int) -> None:
        """Position-controlled arms for one control period, then the wheel follows."""
        self.data.ctrl[:] = np.clip(target_rad, self.lo, self.hi)
        mujoco.mj_step(self.model, self.data, nstep=n_substeps)
        mujoco.mj_kinematics(self.model, self.data)
        self.follow_palms()
        mujoco.mj_kinematics(self.model, self.data)


def palm_positions(world: BHRWorld, joints_rad: np.ndarray) -> np.ndarray:
    """Forward kinematics of both palms for given joints (wheel untouched)."""
    d = world.data
    saved = d.qpos.copy()
    d.qpos[world.arm_qpos] = joints_rad
    mujoco.mj_kinematics(world.model, d)
    out = d.site_xpos[world.palm_site].copy()
    d.qpos[:] = saved
    mujoco.mj_kinematics(world.model, d)
    return out


def solve_grip_ik(world: BHRWorld, wheel_rad: float, x0: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Joint angles inside Table 3 putting both palms on the grips of a wheel at `wheel_rad`.

    Returns (joints_rad, l_l + l_r). Bounded least squares (scipy), warm-started from x0.
    """
    grips = world.grips(wheel_rad)
    x0 = np.zeros(6) if x0 is None else np.clip(x0, world.lo + 1e-9, world.hi - 1e-9)

    def resid(q):
        return (palm_positions(world, q) - grips).ravel()

    sol = least_squares(resid, x0, bounds=(world.lo, world.hi), xtol=1e-12, ftol=1e-12, gtol=1e-12)
    d = np.linalg.norm(palm_positions(world, sol.x) - grips, axis=1)
    return sol.x, float(d.sum())
