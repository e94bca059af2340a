"""The jobs of the sim service: lock-step envs, mirroring the shelf, the plan gate and the watch.

Each publishes the twin through `TwinPublisher` (joints, body poses, geometry, task state) so a
recording shows whichever twin is active in Foxglove and Rerun. Bad input (unknown env, wrong
action length, NaN angles, malformed plans) is answered with an error / logged and counted in
`counters`; the service keeps running.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock
from services.bus import Bus
from services.signing import VerdictSigner
from twin import bhr as bhr_world
from twin import foxglove as fx
from twin import rewards
from twin.bhr import BHRWorld
from twin.contract import EnvSpec, step_info
from twin.demo import Demo
# importing twin.envs registers tsc/PlanarTrack-v0 and tsc/BHRSteer-v0 with gymnasium
from twin.envs import BHR_ID, PLANAR_ID, BHRSteerEnv, PlanarTrackEnv, _config, is_twin_env
from twin.robot import BHR_JOINTS
from twin.plan_check import PlanRejected, validate_sample
from twin.plan_verifier import ContactCheck, PlanVerifier, Verified, beyond_limits
from twin.robot_config import RobotConfig
from twin.task import Task, TaskError

log = logging.getLogger("tsc.sim")


def _geometry_signature(model: mujoco.MjModel) -> bytes:
    return b"".join((bytes(model.names), model.geom_size.tobytes(), model.geom_pos.tobytes(),
                     model.body_pos.tobytes(), model.geom_rgba.tobytes()))


class TwinPublisher:
    """Publishes one MuJoCo twin: tsc/twin/{joints,tf,task}, and tsc/twin/scene on change."""

    def __init__(self, bus: Bus, publish_hz: float):
        self.bus = bus
        self.period = 1.0 / publish_hz if publish_hz > 0 else 0.0
        self.joints = bus.publisher(topics.TWIN_JOINTS)
        self.tf = bus.publisher(topics.TWIN_TF)
        self.task = bus.publisher(topics.TWIN_TASK)
        self.scene = bus.publisher(topics.TWIN_SCENE)
        self._model: mujoco.MjModel | None = None
        self._bodies: list[int] = []
        self._scene_msg = None
        self._scene_sig = b""
        self._last = 0.0
        self._lock = threading.Lock()

    def due(self) -> bool:
        return time.monotonic() - self._last >= self.period

    def publish(self, model, data, joint_names, joints_rad, task: tsc.TwinTask, joints: bool = True) -> None:
        with self._lock:
            self._last = time.monotonic()
            if model is not self._model:
                self._model = model
                self._bodies = fx.moving_bodies(model)
                # two twins of the same world (mirror + lock-step) take turns: resend only on a new world
                sig = _geometry_signature(model)
                if sig != self._scene_sig:
                    self._scene_sig = sig
                    self._scene_msg = fx.scene_update(model)
                    self.scene.put(self._scene_msg)
            now = clock.now_ns()
            if joints:
                self.joints.put(fx.joint_states(joint_names, joints_rad, now), now)
            self.tf.put(fx.frame_transforms(model, data, now, self._bodies), now)
            self.task.put(task, now)

    def republish_scene(self) -> None:
        """For late joiners (and recorders started after us)."""
        with self._lock:
            if self._scene_msg is not None:
                stamp = clock.now_ns()
                for e in self._scene_msg.entities:
                    e.timestamp.FromNanoseconds(stamp)
                self.scene.put(self._scene_msg, stamp)


def bhr_task_msg(world: BHRWorld, task: Task, mode: str, **fields) -> tsc.TwinTask:
    d = world.palm_distances()
    target = math.radians(float(task.target["wheel_deg"]))
    rw = task.reward
    r1 = rewards.wheel_reward(world.wheel, target, float(rw.get("alpha", 0.5)))                  # eq. 14
    r2 = rewards.palm_reward(float(d[0]), float(d[1]), float(rw.get("beta", 0.5)),
                             float(rw.get("dist_floor_m", 1e-3)))                               # eq. 15
    msg = tsc.TwinTask(task=task.name, wheel_rad=world.wheel, wheel_target_rad=target, palm_dist_left_m=float(d[0]),
                       palm_dist_right_m=float(d[1]), mode=mode, joints_rad=world.joints.tolist(), **fields)
    msg.reward_terms.update({"r1": r1, "r2": r2})
    return msg


# ---- lock-step ---------------------------------------------------------------------------

@dataclass
class Session:
    env: gym.Env
    key: str
    episode: int = 0
    step: int = 0
    action_size: int = 0


class LockStep:
    """tsc/sim/reset and tsc/sim/step: one env per client session, stepped one request at a time."""

    def __init__(self, bus: Bus, out: TwinPublisher, counters: Counter, max_sessions: int = 64,
                 publish_joints: bool = False):
        self.bus, self.out, self.counters = bus, out, counters
        # tsc/twin/joints is what a mirroring actuator follows: exploration noise must not reach drives
        self.publish_joints = publish_joints
        self.sessions: OrderedDict[str, Session] = OrderedDict()   # least recently reset first
        self.max_sessions = max_sessions
        self._lock = threading.Lock()

    def reset(self, req: tsc.SimResetRequest) -> tsc.SimResetReply:
        try:
            kwargs = json.loads(req.options_json) if req.options_json else {}
            if not isinstance(kwargs, dict):
                raise ValueError("options_json must be a JSON object of env kwargs")
            reset_options = kwargs.pop("reset_options", None)
            if req.task:
                kwargs["task"] = req.task
            if not is_twin_env(req.env_id):
                raise ValueError(f"env_id {req.env_id!r} is not a twin env ({PLANAR_ID}, {BHR_ID})")
            key = req.env_id + json.dumps(kwargs, sort_keys=True)
            if req.HasField("demo"):
                # the demonstration itself came with the request: same content, same env
                key += hashlib.sha256(req.demo.SerializeToString(deterministic=True)).hexdigest()
                kwargs["demo"] = Demo.from_proto(req.demo)
            with self._lock:
                s = self.sessions.get(req.session)
                if s is None or s.key != key:
                    env = gym.make(req.env_id, **kwargs)   # raises on a bad id/task: nothing lost yet
                    if s is not None:
                        s.env.close()
                    elif len(self.sessions) >= self.max_sessions:
                        # clients that went away never say so: the least recently reset session goes
                        _, old = self.sessions.popitem(last=False)
                        old.env.close()
                        self.counters["sessions_evicted"] += 1
                    s = Session(env, key, action_size=int(np.prod(env.action_space.shape)))
                    self.sessions[req.session] = s
                self.sessions.move_to_end(req.session)
                obs, info = s.env.reset(seed=None if req.seed < 0 else int(req.seed), options=reset_options)
                s.episode += 1
                s.step = 0
                self.counters["resets"] += 1
                self._publish(s, info, force=True)
            reply = tsc.SimResetReply(observation=np.asarray(obs, dtype=np.float64).tolist())
            step_info(info).to_proto(reply.info)
            EnvSpec.of(s.env).to_proto(reply.spec)
            return reply
        except (ValueError, KeyError, TypeError, OSError, TaskError, gym.error.Error) as e:
            self.counters["reset_errors"] += 1
            self.bus.log(logging.WARNING, f"sim/reset rejected ({req.env_id!r}, task {req.task!r}): {e}")
            return tsc.SimResetReply(error=f"{type(e).__name__}: {e}")

    def step(self, req: tsc.SimStepRequest) -> tsc.SimStepReply:
        with self._lock:
            s = self.sessions.get(req.session)
            if s is None:
                self.counters["step_errors"] += 1
                return tsc.SimStepReply(error=f"no env for session {req.session!r}: send tsc/sim/reset first")
            shape = s.env.action_space.shape
            if len(req.action) != s.action_size:
                self.counters["step_errors"] += 1
                return tsc.SimStepReply(error=f"action has {len(req.action)} values, the env needs {shape}")
            action = np.asarray(req.action, dtype=np.float64).reshape(shape)
            try:
                obs, reward, terminated, truncated, info = s.env.step(action)
            except (ValueError, RuntimeError, gym.error.Error) as e:
                self.counters["step_errors"] += 1
                return tsc.SimStepReply(error=f"{type(e).__name__}: {e}")
            s.step += 1
            self.counters["steps"] += 1
            if self.out.due():
                self._publish(s, info)
        reply = tsc.SimStepReply(observation=obs.tolist(), reward=float(reward), terminated=bool(terminated),
                                 truncated=bool(truncated))
        step_info(info).to_proto(reply.info)
        return reply

    def _publish(self, s: Session, info: dict, force: bool = False) -> None:
        u = s.env.unwrapped
        si = step_info(info)
        terms = si.reward_terms
        if isinstance(u, BHRSteerEnv):
            msg = bhr_task_msg(u.world, u.task, "lockstep", episode=s.episode, step=s.step,
                               sim_time_s=s.step * u.period_s)
            msg.reward_terms.clear()
            msg.reward_terms.update(terms)
            self.out.publish(u.model, u.data, u.joint_names, u.world.joints, msg, self.publish_joints)
        elif isinstance(u, PlanarTrackEnv):
            tip, target = si.fingertip, si.target
            msg = tsc.TwinTask(task=u.task.name, episode=s.episode, step=s.step, fingertip_x=tip[0],
                               fingertip_y=tip[1], target_x=target[0], target_y=target[1],
                               track_point=int(si.track_point), mode="lockstep", joints_rad=list(u.theta))
            msg.reward_terms.update(terms)
            self.out.publish(u.model, u.data, u.joint_names, u.theta, msg, self.publish_joints)


# ---- mirror -----------------------------------------------------------------------------

class Mirror:
    """The twin follows tsc/shelf/joints (kinematically: the shelf is the truth); the wheel follows.

    The twin is the gate of mirror mode too: a pose outside the robot config's limits, or one in
    which the arms touch (twin.plan_verifier.ContactCheck), is not forwarded on tsc/twin/joints (the
    actuator follows that topic), and tsc/twin/gate says why, so the drives hold with the reason.
    Every pose that passes is forwarded at once (at the shelf's rate: one sample of delay at most
    on the way to the drives); tf and task go out at the publish rate.
    """

    def __init__(self, bus: Bus, out: TwinPublisher, task: Task, counters: Counter, robot: RobotConfig,
                 forward_hz: float = 0.0):
        self.bus, self.out, self.task, self.counters = bus, out, task, counters
        self.forward_period = 1.0 / forward_hz if forward_hz > 0 else 0.0   # 0: every sample
        self._forwarded_at = 0.0
        self.world = BHRWorld(_config(bhr_world.BHRConfig, task.world_config))
        self.world.reset()
        self.contacts = ContactCheck(self.world.model)
        self.robot = robot
        self.q = np.zeros(6)
        self.index = {n: i for i, n in enumerate(BHR_JOINTS)}
        self.gate_pub = bus.publisher(topics.TWIN_GATE)
        self._lock = threading.Lock()
        self._dirty = True
        self._warned_at = 0.0
        self._gate_what: tuple = ()   # what held the drives at the last sample (joints or contacts; () = nothing)
        self._gate_sent_at = 0.0

    def on_joints(self, msg, meta) -> None:
        # the house's one sample rule (twin.plan_check): BHR joints only, none twice, finite
        try:
            known = validate_sample(msg, BHR_JOINTS).items()
            bad = None
        except PlanRejected as e:
            bad = str(e)
        if bad:
            self.counters["mirror_rejected"] += 1
            now = time.monotonic()
            if now - self._warned_at > 1.0:
                self._warned_at = now
                self.bus.log(logging.WARNING, f"mirror: rejected {meta.key} sample ({bad}); "
                                              f"{self.counters['mirror_rejected']} rejected so far")
            return
        with self._lock:
            for i, v in known:
                self.q[i] = v
            self.world.set_joints_kinematic(self.q)   # clamped at Table 3: the twin shows where the arms stop
            self._dirty = True
            self.counters["mirror_samples"] += 1
            now = time.monotonic()
            if now - self._forwarded_at < self.forward_period:
                return   # between forwards (--mirror-hz): the twin moves, nothing is judged or sent
            self._forwarded_at = now
            what, why = self._why_not(self.q)
            if why:
                self.counters["mirror_gated"] += 1
            else:
                stamp = clock.now_ns()
                self.out.joints.put(fx.joint_states(BHR_JOINTS, self.q, stamp), stamp)
            self._set_gate(what, why)

    def _why_not(self, q: np.ndarray) -> tuple[tuple, str]:
        """Which joints or contacts keep this pose from the drives, and the words for it (empty: none)."""
        out = np.flatnonzero(beyond_limits(q, self.robot)).tolist()
        if out:
            lo, hi = self.robot.lo, self.robot.hi
            return tuple(out), "; ".join(f"{BHR_JOINTS[j]} at {math.degrees(q[j]):.1f} deg is outside "
                                         f"[{math.degrees(lo[j]):g}, {math.degrees(hi[j]):g}] deg" for j in out)
        touching = [(what, a, b) for what, a, b, _ in self.contacts.touching(self.world.data)]
        return tuple(touching), "; ".join(f"{what} {a} touches {b}" for what, a, b in touching)

    def _set_gate(self, what: tuple, why: str) -> None:
        """Under the lock: tsc/twin/gate on every change of what holds the drives (and once a second)."""
        now = time.monotonic()
        changed = what != self._gate_what
        self._gate_what = what
        if not changed and now - self._gate_sent_at < 1.0:
            return
        if changed:
            self.bus.log(logging.WARNING if why else logging.INFO,
                         f"mirror: {'holding the drives: ' + why if why else 'poses pass the twin again'}")
        self._gate_sent_at = now
        self.gate_pub.put(tsc.MirrorGate(open=not why, reason=why, rejected=self.counters["mirror_gated"]))

    def publish_if_dirty(self) -> None:
        with self._lock:
            if not self._dirty:
                return
            self._dirty = False
            self.out.publish(self.world.model, self.world.data, BHR_JOINTS, self.world.joints,
                             bhr_task_msg(self.world, self.task, "mirror"), joints=False)


# ---- the plan gate ----------------------------------------------------------------------

class VerdictService:
    """Verifies each tsc/plan/candidate flat out (twin.plan_verifier) and publishes the verdict on
    tsc/plan/verdict; the twin's final state of the plan goes out on tsc/twin/task ("verified")."""

    def __init__(self, bus: Bus, out: TwinPublisher, verifier: PlanVerifier, counters: Counter,
                 signer: VerdictSigner | None = None):
        self.bus, self.out, self.verifier, self.counters, self.signer = bus, out, verifier, counters, signer
        self.verdicts = bus.publisher(topics.PLAN_VERDICT)
        self.approved: OrderedDict[str, Verified] = OrderedDict()   # digest -> what the twin saw
        self._queue: list[tsc.Trajectory] = []
        self._cv = threading.Condition()
        self._stop = False
        self.thread = threading.Thread(target=self._run, name="plan-verify", daemon=True)
        self.thread.start()

    def on_plan(self, traj: tsc.Trajectory, meta) -> None:
        with self._cv:     # off the subscriber's thread: a verification takes tens of milliseconds
            self._queue.append(traj)
            self._cv.notify()

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                traj = self._queue.pop(0)
            try:
                self.verify(traj)
            except Exception:  # one plan that breaks the checker must not end plan checking
                log.exception("verifying plan %s failed", traj.name)
                self.counters["plan_errors"] += 1

    def verify(self, traj: tsc.Trajectory) -> tsc.PlanVerdict:
        checked = self.verifier.verify(traj)
        v = checked.verdict
        self.counters["plans_checked"] += 1
        if v.approved:
            self.counters["plans_approved"] += 1
            self.approved[v.plan_sha256] = checked
            while len(self.approved) > 16:
                self.approved.popitem(last=False)
        else:
            self.counters["plans_rejected"] += 1
        # Bus time (services/clock.py): the actuator on another host ages the approval against its own
        v.issued_unix_ns = clock.now_ns()
        if self.signer is not None:   # last: the signature covers every field above
            self.signer.sign(v)
        self.verdicts.put(v)
        w = self.verifier.world   # left at the plan's end by the verification
        try:
            task = self.verifier.task_of(traj)   # a skill's plan: its own target
        except TaskError:
            task = self.verifier.task
        done = bhr_task_msg(w, task, "verified", plan_name=v.plan_name, plan_points=len(traj.points),
                            max_palm_dist_m=v.max_palm_dist_m, step=max(len(traj.points) - 1, 0),
                            sim_time_s=v.plan_duration_s)
        done.wheel_final_error_rad = done.wheel_rad - done.wheel_target_rad
        self.out.publish(w.model, w.data, BHR_JOINTS, w.joints, done, joints=False)
        skill = f", skill {v.skill.name}" if v.skill.name else ""
        head = (f"plan {v.plan_name!r} ({v.plan_sha256[:12]}, {len(traj.points)} points, {v.plan_duration_s:.1f} s"
                f"{skill}) verified in {v.verify_s * 1000:.0f} ms: ")
        if v.approved:
            self.bus.log(logging.INFO, head + f"APPROVED: wheel {math.degrees(v.final_wheel_rad):.2f} deg (target "
                                              f"{math.degrees(v.wheel_target_rad):g}), worst l_l+l_r "
                                              f"{v.max_palm_dist_m * 1000:.1f} mm")
        else:
            self.bus.log(logging.WARNING, head + "REJECTED: " + "; ".join(v.reasons))
        return v


class ExecutionWatch:
    """While the drives play a plan, the twin predicts where they must be and compares.

    The prediction: the set-points the actuator sends (tsc/actuator/command), through the robot
    config's first-order drive response (motor_time_constant_s), each latched by the SYNC after it
    and reported by the TPDO after that: the feedback of cycle n answers the set-point of cycle
    n-2. A joint whose feedback (tsc/actuator/feedback, same stamp as its cycle's command) leaves
    the prediction by more than the tolerance is a drive the twin does not understand (jammed,
    silent, slipping): the twin sends tsc/actuator/estop with the reason, once per plan. The twin
    itself follows the prediction on tsc/twin/{tf,task} (mode "watch").
    """

    def __init__(self, bus: Bus, out: TwinPublisher, world: BHRWorld, task: Task, robot: RobotConfig,
                 approved: OrderedDict, counters: Counter, tolerance_rad: float, publish_hz: float = 50.0):
        self.bus, self.out, self.world, self.task, self.robot = bus, out, world, task, robot
        self.approved, self.counters, self.tol = approved, counters, tolerance_rad
        self.period_ns = robot.cycle_s * 1e9
        self.alpha = 1.0 - math.exp(-robot.cycle_s / max(robot.motor_time_constant_s, 1e-6))
        self.names = list(robot.joint_names)
        self.watch_pub = bus.publisher(topics.TWIN_WATCH)
        self.estop_pub = bus.publisher(topics.ESTOP)
        self.publish_period_ns = 1e9 / publish_hz
        self._lock = threading.Lock()
        self.state = "idle"
        self._reset("", "")

    def _reset(self, name: str, digest: str) -> None:
        self.plan, self.digest = name, digest
        self.cmds: OrderedDict[int, np.ndarray] = OrderedDict()   # stamp -> set-points
        self.pred: np.ndarray | None = None
        self.last_ns = 0
        self.max_div = 0.0
        self.samples = 0
        self.last_pub_ns = 0
        self.reason = ""

    def _order(self, msg) -> np.ndarray | None:
        """A JointStates in robot-config order (None: not this robot's joints)."""
        by = {j.name: j.position for j in msg.joints}
        if set(by) != set(self.names):
            return None
        q = np.array([by[n] for n in self.names])
        return q if np.all(np.isfinite(q)) else None

    def on_status(self, st: tsc.ActuatorStatus, meta) -> None:
        with self._lock:
            playing = st.mode in ("ramp", "plan")
            if playing and (self.state not in ("watching", "diverged") or st.plan_sha256 != self.digest):
                self._reset(st.plan, st.plan_sha256)
                self.state = "watching"
                self.counters["plans_watched"] += 1
                known = st.plan_sha256 in self.approved
                self.bus.log(logging.INFO, f"watch: plan {st.plan!r} playing ({st.plan_sha256[:12] or 'no digest'}"
                                           f"{'' if known else ', not approved by this twin'}); tolerance "
                                           f"{math.degrees(self.tol):.1f} deg")
            elif self.state == "watching" and not playing:
                self.state = "done" if st.mode == "done" else f"ended ({st.mode}: {st.reason})"
                self._publish(self.last_ns, None, None, force=True)
                self.bus.log(logging.INFO, f"watch: plan {self.plan!r} {self.state}; largest divergence "
                                           f"{math.degrees(self.max_div):.2f} deg over {self.samples} samples")

    def on_command(self, msg, meta) -> None:
        with self._lock:
            if self.state != "watching":
                return
            q = self._order(msg)
            if q is not None:
                self.cmds[meta.stamp_ns] = q
                while len(self.cmds) > 64:
                    self.cmds.popitem(last=False)

    def _in_force(self, stamp_ns: int) -> np.ndarray | None:
        """The set-point the drives answered in the feedback stamped `stamp_ns`: two cycles earlier
        (the newest at or before stamp - 1.5 periods; a lost sample falls back to the one before)."""
        limit = stamp_ns - 1.5 * self.period_ns
        best = None
        for s, q in self.cmds.items():
            if s <= limit:
                best = q
        return best

    def on_feedback(self, msg, meta) -> None:
        estop = None
        with self._lock:
            if self.state != "watching":
                return
            actual = self._order(msg)
            if actual is None:
                return
            s = meta.stamp_ns
            if self.pred is None:
                self.pred, self.last_ns = actual.copy(), s   # the drives are where they say at the start
                return
            if s <= self.last_ns:
                return
            cmd = self._in_force(s)
            if cmd is not None:
                n = max(1, round((s - self.last_ns) / self.period_ns))
                self.pred = cmd + (self.pred - cmd) * (1.0 - self.alpha) ** n
            self.last_ns = s
            self.samples += 1
            div = np.abs(actual - self.pred)
            self.max_div = max(self.max_div, float(div.max()))
            if div.max() > self.tol:
                j = int(div.argmax())
                self.state = "diverged"
                self.reason = (f"twin: {self.names[j]} is {math.degrees(actual[j]):.2f} deg, the twin predicts "
                               f"{math.degrees(self.pred[j]):.2f} deg ({math.degrees(div[j]):.2f} deg apart, tolerance "
                               f"{math.degrees(self.tol):.1f} deg) during plan {self.plan}")
                self.counters["watch_estops"] += 1
                estop = self.reason
            self._publish(s, actual, div, force=estop is not None)
        if estop:
            self.estop_pub.put(tsc.EStop(engage=True, reason=estop))
            self.bus.log(logging.ERROR, f"watch: {estop}; e-stop sent")

    def _publish(self, stamp_ns: int, actual, div, force: bool = False) -> None:
        if not force and stamp_ns - self.last_pub_ns < self.publish_period_ns:
            return
        self.last_pub_ns = stamp_ns
        msg = tsc.TwinWatch(plan_name=self.plan, plan_sha256=self.digest, state=self.state,
                            feedback_unix_ns=stamp_ns, tolerance_rad=self.tol, max_divergence_rad=self.max_div,
                            reason=self.reason, samples=self.samples)
        if self.pred is not None:
            msg.predicted_rad.extend(self.pred.tolist())
        if actual is not None:
            msg.actual_rad.extend(actual.tolist())
            msg.divergence_rad.extend(div.tolist())
        self.watch_pub.put(msg, stamp_ns)
        if self.pred is not None:
            w = self.world
            w.set_joints_kinematic(self.pred)
            self.out.publish(w.model, w.data, BHR_JOINTS, w.joints,
                             bhr_task_msg(w, self.task, "watch", plan_name=self.plan, step=self.samples), joints=False)
