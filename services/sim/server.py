"""The three jobs of the sim service: lock-step envs, mirroring the shelf, checking plans.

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
from services.bus import Bus
from twin import bhr as bhr_world
from twin import foxglove as fx
from twin import rewards
from twin.bhr import BHRWorld
from twin.contract import EnvSpec, step_info
from twin.demo import Demo
# importing twin.envs registers tsc/PlanarTrack-v0 and tsc/BHRSteer-v0 with gymnasium
from twin.envs import BHR_ID, PLANAR_ID, BHRSteerEnv, PlanarTrackEnv, _config, is_twin_env
from twin.robot import BHR_JOINTS
from twin.plan_check import PlanRejected, validate_plan, validate_sample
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
            now = time.time_ns()
            if joints:
                self.joints.put(fx.joint_states(joint_names, joints_rad, now), now)
            self.tf.put(fx.frame_transforms(model, data, now, self._bodies), now)
            self.task.put(task, now)

    def republish_scene(self) -> None:
        """For late joiners (and recorders started after us)."""
        with self._lock:
            if self._scene_msg is not None:
                stamp = time.time_ns()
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
    """The twin follows tsc/shelf/joints (kinematically: the shelf is the truth); the wheel follows."""

    def __init__(self, bus: Bus, out: TwinPublisher, task: Task, counters: Counter):
        self.bus, self.out, self.task, self.counters = bus, out, task, counters
        self.world = BHRWorld(_config(bhr_world.BHRConfig, task.world_config))
        self.world.reset()
        self.q = np.zeros(6)
        self.index = {n: i for i, n in enumerate(BHR_JOINTS)}
        self._lock = threading.Lock()
        self._dirty = True
        self._warned_at = 0.0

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
            if np.any(self.q < self.world.lo) or np.any(self.q > self.world.hi):
                self.counters["mirror_clamped"] += 1     # the twin stops at Table 3; the shelf may not
            self.world.set_joints_kinematic(self.q)
            self._dirty = True
            self.counters["mirror_samples"] += 1

    def publish_if_dirty(self) -> None:
        with self._lock:
            if not self._dirty:
                return
            self._dirty = False
            self.out.publish(self.world.model, self.world.data, BHR_JOINTS, self.world.joints,
                             bhr_task_msg(self.world, self.task, "mirror"))


# ---- plan check -------------------------------------------------------------------------

class PlanCheck:
    """Plays each tsc/plan/trajectory through a position-servoed twin, then reports "plan_done"."""

    def __init__(self, bus: Bus, out: TwinPublisher, task: Task, counters: Counter, speed: float):
        self.bus, self.out, self.task, self.counters, self.speed = bus, out, task, counters, speed
        self.world = BHRWorld(_config(bhr_world.BHRConfig, task.world_config))
        self._queue: list[tsc.Trajectory] = []
        self._cv = threading.Condition()
        self._stop = False
        self.thread = threading.Thread(target=self._run, name="plan-check", daemon=True)
        self.thread.start()

    def validate(self, traj: tsc.Trajectory) -> str | None:
        """Why the plan must not be checked (twin.plan_check's rule, the actuator's too), or None.
        A plan may name a subset of the BHR joints: the others hold where the twin starts."""
        try:
            validate_plan(traj, BHR_JOINTS)
        except PlanRejected as e:
            return str(e)
        return None

    def on_plan(self, traj: tsc.Trajectory, meta) -> None:
        why = self.validate(traj)
        if why:
            self.counters["plans_rejected"] += 1
            self.bus.log(logging.WARNING, f"plan check: rejected plan {traj.name!r}: {why}; "
                                          f"{self.counters['plans_rejected']} rejected so far")
            return
        with self._cv:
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
                self.play(traj)
            except Exception:  # one bad plan must not end plan checking
                log.exception("plan check of %s failed", traj.name)
                self.counters["plan_errors"] += 1

    def play(self, traj: tsc.Trajectory) -> tsc.TwinTask:
        w = self.world
        valid = validate_plan(traj, BHR_JOINTS)
        w.reset()
        pts = []
        for t, row in zip(valid.t_s, valid.positions):
            q = w.joints.copy() if not pts else pts[-1][1].copy()   # unnamed joints hold the start pose
            q[valid.joint_index] = row
            pts.append((float(t), q))
        clamped, worst = 0, 0.0
        t0, wall0 = pts[0][0], time.monotonic()
        for k, (t, q) in enumerate(pts):
            if np.any(q < w.lo - 1e-9) or np.any(q > w.hi + 1e-9):
                clamped += 1
            if k == 0:
                w.set_joints_kinematic(q)
            else:
                dt = t - pts[k - 1][0]
                w.step_servo(q, max(1, round(dt / w.model.opt.timestep)))
            worst = max(worst, float(w.palm_distances().sum()))
            if self.speed > 0:
                delay = wall0 + (t - t0) / self.speed - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if self.speed > 0 or self.out.due() or k == len(pts) - 1:
                self.out.publish(w.model, w.data, BHR_JOINTS, w.joints,
                                 bhr_task_msg(w, self.task, "plan", plan_name=traj.name, plan_points=k + 1,
                                              max_palm_dist_m=worst, clamped_points=clamped, step=k,
                                              sim_time_s=t - t0))
        done = bhr_task_msg(w, self.task, "plan_done", plan_name=traj.name, plan_points=len(pts),
                            max_palm_dist_m=worst, clamped_points=clamped, step=len(pts) - 1,
                            sim_time_s=pts[-1][0] - t0)
        done.wheel_final_error_rad = done.wheel_rad - done.wheel_target_rad
        self.out.publish(w.model, w.data, BHR_JOINTS, w.joints, done)
        self.counters["plans_checked"] += 1
        self.bus.log(logging.INFO, f"plan check {traj.name!r}: {len(pts)} points, wheel "
                                   f"{math.degrees(done.wheel_rad):.2f} deg (target "
                                   f"{math.degrees(done.wheel_target_rad):.1f}), palms "
                                   f"{done.palm_dist_left_m * 1000:.1f}/{done.palm_dist_right_m * 1000:.1f} mm, "
                                   f"worst l_l+l_r {worst * 1000:.1f} mm, {clamped} clamped")
        return done
