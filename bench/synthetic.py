"""A realistic `make up` stream for the viewer's tests and benchmark, from a real MuJoCo model.

Every registered stream at its registered rate (events once), with the messages those services
send (SceneUpdate built from the MJCF's geoms, FrameTransforms from mj_kinematics, JointStates in
rad, TwinTask with reward terms, ShelfRaw counts through the shelf's own calibration, ...), without
starting them: the viewer's tests stay fast and its benchmark repeatable. `Run(mjcf=twin.bhr.mjcf(...),
sim_messages=True)` builds the scene and transforms with the sim's own twin/foxglove.py instead.
The demonstrator turns the wheel by 30 degrees.

    python -m bench.synthetic out.mcap --seconds 5     # write a recording in the recorder's layout
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import mujoco
import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.viewer.geometry import Geom, from_mujoco
from twin.recording import McapFile
from twin.robot import BHR_JOINTS

# A small BHR-like upper body: trunk, two 3-joint arms with capsule links and palms, a head mesh,
# and a steering wheel. Joint names are the project's (twin/robot.py).
MJCF = """
<mujoco model="bhr_viewer_test">
  <asset>
    <mesh name="head" vertex="0 0 0.12  0.08 0 0  -0.04 0.07 0  -0.04 -0.07 0"/>
  </asset>
  <worldbody>
    <body name="trunk" pos="0 0 1.0">
      <geom name="trunk" type="box" size="0.08 0.15 0.25" pos="0 0 0.1" rgba="0.6 0.6 0.7 1"/>
      <geom name="head" type="mesh" mesh="head" pos="0 0 0.4" rgba="0.8 0.7 0.6 1"/>
      <body name="l_upper_arm" pos="0 0.2 0.3">
        <joint name="l_shoulder_pitch" type="hinge" axis="0 1 0"/>
        <joint name="l_shoulder_roll" type="hinge" axis="-1 0 0"/>
        <geom type="capsule" fromto="0 0 0 0.2 0 -0.1" size="0.035" rgba="0.9 0.5 0.3 1"/>
        <body name="l_forearm" pos="0.2 0 -0.1">
          <joint name="l_elbow_pitch" type="hinge" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0.22 0 0.08" size="0.03" rgba="0.9 0.6 0.3 1"/>
          <body name="l_palm" pos="0.22 0 0.08"><geom type="sphere" size="0.04" rgba="0.9 0.8 0.6 1"/></body>
        </body>
      </body>
      <body name="r_upper_arm" pos="0 -0.2 0.3">
        <joint name="r_shoulder_pitch" type="hinge" axis="0 1 0"/>
        <joint name="r_shoulder_roll" type="hinge" axis="1 0 0"/>
        <geom type="capsule" fromto="0 0 0 0.2 0 -0.1" size="0.035" rgba="0.3 0.5 0.9 1"/>
        <body name="r_forearm" pos="0.2 0 -0.1">
          <joint name="r_elbow_pitch" type="hinge" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0.22 0 0.08" size="0.03" rgba="0.3 0.6 0.9 1"/>
          <body name="r_palm" pos="0.22 0 0.08"><geom type="sphere" size="0.04" rgba="0.6 0.8 0.9 1"/></body>
        </body>
      </body>
    </body>
    <body name="wheel" pos="0.5 0 1.25" euler="0 -60 0">
      <joint name="wheel" type="hinge" axis="0 0 1"/>
      <geom type="cylinder" size="0.17 0.01" rgba="0.2 0.2 0.2 1"/>
      <geom type="ellipsoid" size="0.03 0.03 0.015" pos="0 0 0.02" rgba="0.4 0.4 0.4 1"/>
    </body>
  </worldbody>
</mujoco>
"""

WHEEL_TARGET_RAD = math.radians(30.0)


def write_model(path: Path) -> Path:
    path.write_text(MJCF)
    return path


def scene_update(bodies: dict[str, list[Geom]], stamp_ns: int) -> SceneUpdate:
    """The sim's scene message: one entity per body, primitives in the body frame.

    Foxglove has no capsule primitive: a capsule becomes a cylinder and two end spheres.
    """
    from scipy.spatial.transform import Rotation

    msg = SceneUpdate()
    for body, geoms in bodies.items():
        ent = msg.entities.add(frame_id=body, id=body, frame_locked=True)
        ent.timestamp.FromNanoseconds(stamp_ns)
        for g in geoms:
            def pose(p, pos, quat=g.quat_xyzw):
                p.pose.position.x, p.pose.position.y, p.pose.position.z = map(float, pos)
                p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w = map(float, quat)
                p.color.r, p.color.g, p.color.b, p.color.a = (c / 255 for c in g.rgba)
                return p
            if g.kind == "box":
                c = pose(ent.cubes.add(), g.pos)
                c.size.x, c.size.y, c.size.z = map(float, 2 * g.size)
            elif g.kind in ("sphere", "ellipsoid"):
                s = pose(ent.spheres.add(), g.pos)
                half = np.repeat(g.size[0], 3) if g.kind == "sphere" else g.size
                s.size.x, s.size.y, s.size.z = map(float, 2 * half)
            elif g.kind in ("capsule", "cylinder"):
                c = pose(ent.cylinders.add(), g.pos)
                c.size.x = c.size.y = float(2 * g.size[0])
                c.size.z = float(2 * g.size[1])
                c.bottom_scale = c.top_scale = 1.0
                if g.kind == "capsule":
                    axis = Rotation.from_quat(g.quat_xyzw).apply([0.0, 0.0, g.size[1]])
                    for end in (g.pos + axis, g.pos - axis):
                        s = pose(ent.spheres.add(), end)
                        s.size.x = s.size.y = s.size.z = float(2 * g.size[0])
            elif g.kind == "mesh":
                t = pose(ent.triangles.add(), g.pos)
                for v in g.vertices:
                    t.points.add(x=float(v[0]), y=float(v[1]), z=float(v[2]))
                t.indices.extend(int(i) for i in g.faces.reshape(-1))
    return msg


@dataclass
class Run:
    """A synthetic run: `seconds` of every stream, stamped from `start_ns`."""
    seconds: float = 5.0
    start_ns: int = 1_800_000_000_000_000_000
    joints: tuple[str, ...] = BHR_JOINTS
    mjcf: str = MJCF            # the arm; twin.bhr.mjcf(...) for the real twin
    sim_messages: bool = False  # scene and transforms from the sim's own twin/foxglove.py instead of ours

    def __post_init__(self) -> None:
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.data = mujoco.MjData(self.model)
        self.bodies = {b: g for b, g in from_mujoco(self.model).items() if b != "world"}

    def pose(self, t: float) -> np.ndarray:
        """Demonstrated joint angles (rad) at t: both arms push the wheel round by 30 degrees.

        No two joints move alike, so a test can tell which joint landed on which plot."""
        s = 0.5 - 0.5 * math.cos(math.pi * min(t / max(self.seconds, 1e-9), 1.0))
        return np.radians(np.array([10 * s, 5 * s, 30 * s, -10 * s, 7 * s, 20 * s]))

    def _joint_states(self, stamp: int, q) -> JointStates:
        msg = JointStates()
        msg.timestamp.FromNanoseconds(stamp)
        for name, v in zip(self.joints, q):
            msg.joints.add(name=name, position=float(v))
        return msg

    def _tf(self, stamp: int, q, wheel: float) -> FrameTransforms:
        for name, v in zip(self.joints, q):
            self.data.qpos[self.model.joint(name).qposadr[0]] = v
        self.data.qpos[self.model.joint("wheel").qposadr[0]] = wheel
        mujoco.mj_kinematics(self.model, self.data)
        if self.sim_messages:
            from twin.foxglove import frame_transforms
            return frame_transforms(self.model, self.data, stamp)
        msg = FrameTransforms()
        for b in range(1, self.model.nbody):
            tf = msg.transforms.add(parent_frame_id="world", child_frame_id=self.model.body(b).name)
            tf.timestamp.FromNanoseconds(stamp)
            tf.translation.x, tf.translation.y, tf.translation.z = map(float, self.data.xpos[b])
            w, x, y, z = map(float, self.data.xquat[b])
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = x, y, z, w
        return msg

    def _counts_from_robot(self):
        """Robot angles -> (shelf id, A/D counts) through the shelf's default config (inverse of its
        calibration), so raw and filtered angles agree; a plain linear map if the shelf is absent."""
        try:
            from twin.shelf_model import Calibration, ShelfConfig
            config = ShelfConfig.load("default")
            cal = Calibration.nominal(config)
        except (ImportError, OSError, ValueError, KeyError):
            return lambda q: ("emu", [int(2048 + 600 * v) for v in q])
        by_joint = {c.joint: c for c in config.mapped}

        def to_counts(q):
            counts = [int(z) for z in cal.zero_count]
            for name, v in zip(self.joints, q):
                c = by_joint.get(name)
                if c is not None:
                    shelf_deg = (math.degrees(v) - c.offset_deg) / c.sign
                    counts[c.channel] = int(round(cal.zero_count[c.channel] + shelf_deg /
                                                  (cal.direction[c.channel] * cal.gain_deg_per_count[c.channel])))
            return config.shelf_id, counts
        return to_counts

    def messages(self) -> Iterator[tuple[str, Message, int]]:
        """(key, message, stamp ns) in stamp order, every registered stream at its rate."""
        events: list[tuple[int, int, str, Message]] = []  # (stamp, order, key, msg)
        order = 0

        def at(t: float, key: str, msg: Message) -> None:
            nonlocal order
            topics.topic(key)  # only registered keys
            events.append((self.start_ns + int(round(t * 1e9)), order, key, msg))
            order += 1

        def every(hz: float):
            n = int(self.seconds * hz)
            return [(i / hz) for i in range(n)]

        if self.sim_messages:
            from twin.foxglove import scene_update as sim_scene_update
            at(0.0, topics.TWIN_SCENE, sim_scene_update(self.model, self.start_ns))
        else:
            at(0.0, topics.TWIN_SCENE, scene_update(self.bodies, self.start_ns))
        at(0.0, topics.log_key("sim"), Log(level=Log.INFO, message="twin up: bhr_viewer_test", name="sim"))
        to_counts = self._counts_from_robot()
        for t in every(200.0):
            q = self.pose(t)
            shelf_id, counts = to_counts(q + 0.01 * math.sin(90 * t))  # raw: noisier than the filtered joints
            raw = tsc.ShelfRaw(shelf_id=shelf_id, device_seq=int(t * 200) & 0xFFFF, device_time_us=int(t * 1e6),
                               counts=counts)
            at(t, topics.SHELF_RAW, raw)
            at(t, topics.SHELF_JOINTS, self._joint_states(self.start_ns + int(t * 1e9), q + 0.002 * math.sin(40 * t)))
        for t in every(8.0):
            q, stamp = self.pose(t) * 0.97, self.start_ns + int(t * 1e9)
            wheel = WHEEL_TARGET_RAD * min(t / max(self.seconds, 1e-9), 1.0)
            at(t, topics.TWIN_TASK, tsc.TwinTask(
                task="steer", sim_time_s=t, episode=0, step=int(t * 8), wheel_rad=wheel,
                wheel_target_rad=WHEEL_TARGET_RAD, palm_dist_left_m=0.01 * (1 - t / self.seconds),
                palm_dist_right_m=0.012 * (1 - t / self.seconds), mode="mirror",
                reward_terms={"r1": -abs(WHEEL_TARGET_RAD - wheel), "r2": -0.1 * t, "r3": 0.5}))
            # a second twin at the same moments (the watch of a playing plan): its wheel stands elsewhere
            at(t, topics.TWIN_TASK, tsc.TwinTask(task="steer", sim_time_s=t, wheel_rad=wheel / 2,
                                                 wheel_target_rad=WHEEL_TARGET_RAD, mode="watch", plan_name="p"))
            at(t, topics.TWIN_JOINTS, self._joint_states(stamp, q))
            at(t, topics.TWIN_TF, self._tf(stamp, q, wheel))
        for t in every(50.0):
            at(t, topics.LEARNER_STEP, tsc.LearnerStep(
                run="viewer-test", agent=0, variant="tsc", seed=7, global_step=int(t * 50), episode=int(t),
                reward=-1 + t / self.seconds,
                reward_terms={"r1": -0.5, "r2": -0.3, "r3": 0.1 * t, "r_o": -0.2, "r_d": 0.1, "r_p": 0.3},
                critic_loss=1 / (1 + t), actor_loss=-t, steps_per_s=900.0))
        for t in every(1.0):
            at(t, topics.LEARNER_EPISODE, tsc.LearnerEpisode(run="viewer-test", agent=0, variant="tsc", seed=7,
                                                            episode=int(t),
                                                            episode_return=-10 + 2 * t, steps=25, wall_s=0.5,
                                                            final_wheel_deg=20 + t, final_palm_dist_m=0.01))
            at(t, topics.SHELF_STATUS, tsc.ShelfStatus(shelf_id="emu", port="/dev/pts/9", connected=True,
                                                      frames_good=int(200 * t), rate_hz=200.0))
            for status in topics.TOPICS:  # every service heartbeat in the registry (recorder, sim, ...)
                if status.msg is tsc.ServiceStatus and status.key != topics.VIEWER_STATUS:
                    service = status.key.split("/")[1]
                    at(t, status.key, tsc.ServiceStatus(service=service, state="running",
                                                        counters={"messages": int(1200 * t)}))
        plan = tsc.Trajectory(name="steer-plan", source="viewer-test", joint_names=list(self.joints), period_s=0.125)
        for k in range(17):
            plan.points.add(t_s=k * 0.125, positions_rad=self.pose(k / 16 * self.seconds).tolist())
        at(0.05, topics.PLAN_CANDIDATE, plan)
        verdict = tsc.PlanVerdict(plan_name=plan.name, plan_sha256="0" * 64, approved=True, task="steer_left_30",
                                  robot="synthetic", valid_for_s=60.0, verify_s=0.01, plan_duration_s=2.0,
                                  issued_unix_ns=self.start_ns + 60_000_000, final_wheel_rad=0.5,
                                  wheel_target_rad=0.52, max_palm_dist_m=0.01)
        for check in ("structure", "timing", "joint_limits", "drive_limits", "contacts", "task"):
            verdict.checks.add(check=check, passed=True)
        verdict.verified.CopyFrom(plan)
        for p in verdict.verified.points:
            p.positions_rad[:] = [x + 0.002 for x in p.positions_rad]   # the twin's servo lags a little
        at(0.06, topics.PLAN_VERDICT, verdict)
        for t in every(50.0):
            q, stamp = self.pose(t), self.start_ns + int(t * 1e9)
            at(t, topics.TWIN_WATCH, tsc.TwinWatch(plan_name=plan.name, plan_sha256=verdict.plan_sha256,
                                                   state="watching", feedback_unix_ns=stamp, tolerance_rad=0.05,
                                                   predicted_rad=q.tolist(), actual_rad=(q - 0.001).tolist(),
                                                   divergence_rad=[0.001] * len(q), max_divergence_rad=0.001))
        for t in every(1.0):
            at(t, topics.TWIN_GATE, tsc.MirrorGate(open=True))
        demo = tsc.Demonstration(name="take-1", source="shelf:emu", joint_names=list(self.joints))
        for k in range(50):
            demo.samples.add(t_s=k * 0.02, positions_rad=self.pose(k / 49 * self.seconds).tolist())
        at(0.02, topics.demo_key("take-1"), demo)
        at(0.025, topics.ESTOP, tsc.EStop(engage=True, reason="synthetic run: stop pressed"))
        at(0.03, topics.ESTOP_RELEASE, tsc.EStopRelease(reason="synthetic run: drives released"))
        refused = tsc.Denial(identity="viewer", action="Put", key=topics.ESTOP_RELEASE, via="eth0", count=1,
                             last_ns=self.start_ns)
        for t in every(2.0):   # across hosts: the conductor is the reference, the sim's clock runs 200 ms ahead
            at(t, topics.clock_key("launch"), tsc.ClockOffset(service="launch", host="robot", state="reference",
                                                              reference="launch@robot"))
            at(t, topics.clock_key("sim"), tsc.ClockOffset(
                service="sim", host="trainer", reference="launch@robot", state="measured",
                offset_ns=-200_000_000 + int(t * 10_000), uncertainty_ns=150_000 + int(t * 1_000), rtt_ns=300_000,
                exchanges=8, bursts=1 + int(t / 2)))
        for t in every(1.0):   # a TLS run's audit: one refused release
            at(t, topics.AUDIT_STATUS, tsc.SecurityAudit(access_control=True, denied=1, denials=[refused]))
        for t in every(250.0):
            q, stamp = self.pose(t), self.start_ns + int(t * 1e9)
            at(t, topics.ACTUATOR_COMMAND, self._joint_states(stamp, q))
            at(t, topics.ACTUATOR_FEEDBACK, self._joint_states(stamp, q - 0.001))
            frames = tsc.CanFrames(channel="virtual:tsc")
            for node in range(1, 7):
                frames.frames.add(arbitration_id=0x200 + node, data=b"\x0f\x00\x00\x10\x00\x00", timestamp_s=t)
            frames.frames.add(arbitration_id=0x80, data=b"", timestamp_s=t)
            at(t, topics.CAN_FRAMES, frames)
        for t in every(2.0):
            # the ramp to the plan's first point, then the plan (approved at 0.06 s)
            status = tsc.ActuatorStatus(interface="virtual:tsc", mode="plan" if t >= 0.25 else "ramp",
                                        plan="steer-plan", cycles=int(t * 250), late_cycles=1,
                                        lateness_median_us=80, lateness_p99_us=400, tracking_error_max_rad=0.001)
            for i, name in enumerate(self.joints):
                status.drives.add(node_id=i + 1, joint=name, state="OPERATION ENABLED",
                                  position_rad=float(self.pose(t)[i]))
            at(t, topics.ACTUATOR_STATUS, status)
        at(self.seconds, topics.RUN_SUMMARY, tsc.RunSummary(fields={"final_wheel_deg": "30.0", "frames": "n/a"}))
        events.sort(key=lambda e: (e[0], e[1]))
        for stamp, _, key, msg in events:
            yield key, msg, stamp


def write_mcap(path: Path, messages, log_delay_ns: int = 200_000, chunk_size: int = 1 << 20) -> int:
    """Write (key, msg, stamp) in the recorder's layout, through its writer; returns the number of messages."""
    out = McapFile(path, chunk_size=chunk_size, library="tsc-twin synthetic run")
    seq: dict[str, int] = {}
    n = 0
    for key, msg, stamp in messages:
        s = seq.get(key, 0)
        seq[key] = s + 1
        out.write(key, topics.topic(key), msg.SerializeToString(), log_time=stamp + log_delay_ns,
                  publish_time=stamp, sequence=s)
        n += 1
    out.close()
    return n


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m bench.synthetic", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", help="MCAP file to write")
    parser.add_argument("--seconds", type=float, default=5.0, help="length of the synthetic run (default %(default)s)")
    return parser


def main(args: argparse.Namespace) -> int:
    n = write_mcap(Path(args.out), Run(seconds=args.seconds).messages())
    print(f"wrote {n} messages ({args.seconds} s of every stream) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
