"""Gymnasium envs of both experiments; importing this module registers them.

    import gymnasium as gym, twin.envs
    env = gym.make("tsc/BHRSteer-v0", task="steer_left_30", tsc=True, demo=None)   # exp2
    env = gym.make("tsc/PlanarTrack-v0", task="exp1_arc", tsc=False)              # exp1

Common make kwargs: task (name in twin/tasks/ or a path), tsc (add the TSC reward r_p), shaping
("pbrs": potential-based shaping with the TSC term as potential instead, twin.tsc.PotentialShaping,
with `shaping_gamma`), success_hold_steps (exp2, below),
demo (a twin.demo.Demo, a .demo.pb or a .csv path; None: the task's default demonstration),
tsc_lambda / tsc_eta / tsc_eps (override the task's λ, η and ε), render_mode (None or "rgb_array").

`info["twin"]` is a typed twin.contract.StepInfo (joints, eq. 7's commanded angles, the demo
index, reward terms and the task figures); `twin.contract.step_info(info)` returns it.

Actions are joint-angle increments in RADIANS per step (eq. 7), bounded by the task's
`episode.max_step_deg` (2° by default: Box(-0.0349, 0.0349)); the commanded angle θ = Σ a is
clipped to the joint limits. Observations are float64 (so a remote twin is bit-identical).

BHRSteer-v0 (exp2). obs (10): six joint angles (rad, measured), wheel angle (rad), l_l, l_r (m),
step / steps. Arms are position-servoed in MuJoCo for one control period (0.125 s) per step; the
wheel follows the palms (twin.bhr). reward = r1 + r2 (+ r3 with tsc), eqs. 13-15 (twin/rewards.py):
    r1 = -α |θs - θt| (degrees),  r2 = -β ln(100 max(l_l + l_r, dist_floor_m)).
The episode is truncated after `episode.steps` steps (200). With `success_hold_steps` K > 0 (make
kwarg, or the task's `episode.success_hold_steps`; 0 by default, as in the paper's runs) it also
terminates on success: the wheel within `episode.success_wheel_tol_deg` (0.5) of its target and
l_l + l_r within `episode.success_palm_m` (0.004) for K steps in a row, so steps and time to the
goal can differ between methods (the paper's exp2 figures).

PlanarTrack-v0 (exp1). obs (13, the paper's state): A, B, C (m), T-A, T-B, T-C (m), I (1 when C
is on the target). reward = r_o + r_d (+ r_p with tsc), eq. 8 (twin/rewards.py): r_o = -distance_coef |C - T| / reach,
r_d = dwell_reward while C is within on_target_radius_m of T. A track point is done after
dwell_steps consecutive steps on it or max_steps_per_point steps; the episode terminates after
the last point. The arm is kinematic (as the paper's own Python script); MuJoCo gives the poses.
An episode starts in Table 1's T1 pose (the demo's first sample), so θ = θ(T1) + Σ a there; BHR
episodes start in the zero pose, θ = Σ a exactly. `reset(options={"init_noise_deg": s})` adds
seeded Gaussian noise to the start pose (both envs).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from twin import bhr, planar, rewards
from twin.contract import StepInfo, make_info
from twin.robot import BHR_JOINTS, PLANAR_JOINTS
from twin.demo import resolve_demo
from twin.task import Task, load_task
from twin.tsc import PotentialShaping, TSCReward

# Gymnasium ids in the namespace "tsc" (env ids, not bus keys).
GYM_NAMESPACE = "tsc"
PLANAR_ID = "tsc/PlanarTrack-v0"
BHR_ID = "tsc/BHRSteer-v0"


def is_twin_env(env_id: str) -> bool:
    """True for the twin's own envs (which take task/tsc/demo kwargs), False for gymnasium's."""
    return env_id.partition("/")[0] == GYM_NAMESPACE and "/" in env_id


def _config(cls, overrides: dict):
    names = {f.name for f in fields(cls)}
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s): {', '.join(sorted(unknown))}")
    return cls(**{k: tuple(map(tuple, v)) if k == "via_points" else (tuple(v) if isinstance(v, list) else v)
                  for k, v in overrides.items()})


class _Renderable:
    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def _init_render(self, render_mode):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.render_mode = render_mode
        self._renderer = None

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, 240, 320)
        mujoco.mj_camlight(self.model, self.data)   # poses come from mj_kinematics, which skips cameras
        self._renderer.update_scene(self.data, camera="view")
        return self._renderer.render()

    def close(self):
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None


class BHRSteerEnv(_Renderable, gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, task: str | Task = "steer_left_30", render_mode: str | None = None,
                 success_hold_steps: int | None = None):
        self.task = load_task(task)
        if self.task.world != "bhr":
            raise ValueError(f"task {self.task.name!r} is a {self.task.world!r} task, not a BHR one")
        self._init_render(render_mode)
        self.world = bhr.BHRWorld(_config(bhr.BHRConfig, self.task.world_config))
        self.model, self.data = self.world.model, self.world.data
        ep = self.task.episode
        self.steps = int(ep.get("steps", 200))
        self.period_s = float(ep.get("control_period_s", 0.125))
        self.control_period_s = self.period_s          # read by the learner for its plan's spacing
        self.n_substeps = max(1, round(self.period_s / self.model.opt.timestep))
        self.max_step = math.radians(float(ep.get("max_step_deg", 2.0)))
        self.target_rad = math.radians(float(self.task.target["wheel_deg"]))
        self.success_hold = int(ep.get("success_hold_steps", 0) if success_hold_steps is None else success_hold_steps)
        self.success_wheel_tol = math.radians(float(ep.get("success_wheel_tol_deg", 0.5)))
        self.success_palm_m = float(ep.get("success_palm_m", 0.004))
        self.held = 0     # steps in a row within the success tolerances
        rw = self.task.reward
        self.alpha, self.beta = float(rw.get("alpha", 0.5)), float(rw.get("beta", 0.5))
        self.dist_floor = float(rw.get("dist_floor_m", 1e-3))
        self.joint_names = list(BHR_JOINTS)
        self.action_space = spaces.Box(-self.max_step, self.max_step, (6,), np.float64)
        w = self.world
        lo = np.concatenate([w.lo, [w.wheel_lim[0], 0.0, 0.0, 0.0]])
        hi = np.concatenate([w.hi, [w.wheel_lim[1], 10.0, 10.0, 1.0]])
        self.observation_space = spaces.Box(lo, hi, dtype=np.float64)
        self.theta_cmd = np.zeros(6)
        self.start_joints_rad = np.zeros(6)
        self.t = 0

    def _obs(self) -> np.ndarray:
        d = self.world.palm_distances()
        q = np.clip(self.world.joints, self.world.lo, self.world.hi)
        return np.concatenate([q, [self.world.wheel, d[0], d[1], self.t / self.steps]])

    def _info(self, terms: dict) -> dict:
        d = self.world.palm_distances()
        return make_info(StepInfo(step=self.t, sim_time_s=self.t * self.period_s, joints_rad=self.world.joints,
                                  theta_cmd_rad=self.theta_cmd, demo_index=max(0, self.t - 1), reward_terms=terms,
                                  wheel_deg=math.degrees(self.world.wheel),
                                  target_wheel_deg=math.degrees(self.target_rad),
                                  palm_dist_left_m=float(d[0]), palm_dist_right_m=float(d[1])))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.theta_cmd = np.zeros(6)
        noise = float((options or {}).get("init_noise_deg", self.task.episode.get("init_noise_deg", 0.0)))
        if noise > 0:
            self.theta_cmd = np.clip(np.radians(self.np_random.normal(0, noise, 6)), self.world.lo, self.world.hi)
        self.start_joints_rad = self.theta_cmd.copy()   # a plan starts here (learner reads it)
        self.world.reset(self.theta_cmd)
        self.world.follow_palms()
        mujoco.mj_kinematics(self.model, self.data)
        self.t = 0
        self.held = 0
        return self._obs(), self._info({"r1": 0.0, "r2": 0.0, "r3": 0.0, "r_p": 0.0})

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(6)
        if not math.isfinite(float(a.sum())):   # any NaN or inf makes the sum non-finite
            raise ValueError(f"action contains NaN or inf: {action}")
        self.theta_cmd = rewards.accumulate_action(self.theta_cmd, a, self.max_step, self.world.lo, self.world.hi)
        self.world.step_servo(self.theta_cmd, self.n_substeps)
        self.t += 1
        d = self.world.palm_distances()
        r1 = rewards.wheel_reward(self.world.wheel, self.target_rad, self.alpha)          # eq. 14
        r2 = rewards.palm_reward(float(d[0]), float(d[1]), self.beta, self.dist_floor)    # eq. 15
        terms = {"r1": r1, "r2": r2, "r3": 0.0, "r_p": 0.0}      # r3 / r_p: the TSC wrapper fills them
        ok = abs(self.world.wheel - self.target_rad) <= self.success_wheel_tol and float(d.sum()) <= self.success_palm_m
        self.held = self.held + 1 if ok else 0
        terminated = self.success_hold > 0 and self.held >= self.success_hold
        return self._obs(), rewards.exp2_reward(r1, r2), terminated, self.t >= self.steps, self._info(terms)


class PlanarTrackEnv(_Renderable, gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str | Task = "exp1_arc", render_mode: str | None = None):
        self.task = load_task(task)
        if self.task.world != "planar":
            raise ValueError(f"task {self.task.name!r} is a {self.task.world!r} task, not a planar one")
        self._init_render(render_mode)
        tg, ep, rw = self.task.target, self.task.episode, self.task.reward
        overrides = dict(self.task.world_config)
        overrides.setdefault("n_points", int(tg.get("n_points", 50)))
        self.cfg = _config(planar.PlanarConfig, overrides)
        self.track = planar.make_track(self.cfg)
        self.radius = float(tg.get("on_target_radius_m", 0.02))
        self.dwell_steps = int(tg.get("dwell_steps", 20))
        self.max_steps_per_point = int(ep.get("max_steps_per_point", 400))
        self.max_step = math.radians(float(ep.get("max_step_deg", 2.0)))
        self.distance_coef = float(rw.get("distance_coef", 1.0))
        self.dwell_reward = float(rw.get("dwell_reward", 1.0))
        self.lengths = np.asarray(self.cfg.link_lengths_m, dtype=float)
        self.reach = float(self.lengths.sum())
        self.model = mujoco.MjModel.from_xml_string(planar.mjcf(self.cfg, self.radius))
        self.data = mujoco.MjData(self.model)
        self.tip_site = self.model.site("fingertip").id
        self.body_ids = [self.model.body(n).id for n in ("upper_arm", "forearm", "hand")]
        self._ab_ids = np.array(self.body_ids[1:])   # bodies whose origins are A and B
        self.joint_names = list(PLANAR_JOINTS)
        lo, hi = np.radians(self.cfg.joint_range_deg)
        self.lo, self.hi = np.full(3, lo), np.full(3, hi)
        self.action_space = spaces.Box(-self.max_step, self.max_step, (3,), np.float64)
        big = 3.0 * self.reach + 1.0
        self.observation_space = spaces.Box(np.r_[np.full(12, -big), 0.0], np.r_[np.full(12, big), 1.0],
                                            dtype=np.float64)
        self.K = len(self.track.points)
        self.theta = np.zeros(3)
        self.k = self.t_point = self.dwell = self.t = self.reached = 0

    @property
    def n_points(self) -> int:
        return self.K

    def _pose(self) -> tuple[np.ndarray, np.ndarray]:
        """A, B, C from MuJoCo (x, y) and the current target."""
        self.data.qpos[:3] = self.theta
        mujoco.mj_kinematics(self.model, self.data)
        abc = np.empty((3, 2))
        abc[:2] = self.data.xpos[self._ab_ids, :2]
        abc[2] = self.data.site_xpos[self.tip_site, :2]
        return abc, self.track.points[min(self.k, self.K - 1)]

    def _obs(self, abc: np.ndarray, target: np.ndarray, on: bool) -> np.ndarray:
        obs = np.empty(13)
        obs[:6] = abc.ravel()
        obs[6:12] = (target - abc).ravel()
        obs[12] = 1.0 if on else 0.0
        return obs

    def _info(self, abc, target, terms, point) -> dict:
        # kinematic arm: the measured joints are the commanded ones
        return make_info(StepInfo(step=self.t, sim_time_s=0.0, joints_rad=self.theta, theta_cmd_rad=self.theta,
                                  demo_index=point, reward_terms=terms, fingertip=abc[2], target=target,
                                  track_point=point, points_reached=self.reached))

    def _place_target(self) -> None:
        tgt = self.track.points[min(self.k, self.K - 1)]
        self.data.mocap_pos[0] = [tgt[0], tgt[1], 0.0]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.theta = self.track.demo_rad[0].copy()
        noise = float((options or {}).get("init_noise_deg", self.task.episode.get("init_noise_deg", 0.0)))
        if noise > 0:
            self.theta = np.clip(self.theta + np.radians(self.np_random.normal(0, noise, 3)), self.lo, self.hi)
        self.k = self.t_point = self.dwell = self.t = self.reached = 0
        self._place_target()
        abc, target = self._pose()
        on = math.hypot(abc[2, 0] - target[0], abc[2, 1] - target[1]) < self.radius
        return self._obs(abc, target, on), self._info(abc, target, {"r_o": 0.0, "r_d": 0.0, "r_p": 0.0}, 0)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(3)
        if not math.isfinite(float(a.sum())):   # any NaN or inf makes the sum non-finite
            raise ValueError(f"action contains NaN or inf: {action}")
        self.theta = rewards.accumulate_action(self.theta, a, self.max_step, self.lo, self.hi)   # eq. 7
        abc, target = self._pose()
        dist = math.hypot(abc[2, 0] - target[0], abc[2, 1] - target[1])
        on = dist < self.radius
        self.dwell = self.dwell + 1 if on else 0
        r_o = rewards.distance_reward(dist, self.reach, self.distance_coef)     # eq. 8
        r_d = rewards.dwell_reward(on, self.dwell_reward)                      # eq. 8
        point = self.k
        self.t += 1
        self.t_point += 1
        if self.dwell >= self.dwell_steps or self.t_point >= self.max_steps_per_point:
            self.reached += int(self.dwell >= self.dwell_steps)
            self.k += 1
            self.t_point = self.dwell = 0
            self._place_target()
            on = False
        terminated = self.k >= self.K
        target_next = self.track.points[min(self.k, self.K - 1)]
        obs = self._obs(abc, target_next, on)
        return (obs, rewards.exp1_reward(r_o, r_d), terminated, False,
                self._info(abc, target, {"r_o": r_o, "r_d": r_d, "r_p": 0.0}, point))


# ---- factories behind the registered ids --------------------------------------------------

@dataclass(frozen=True)
class TSCConfig:
    """The TSC term of one env as its make kwargs ask for it, built once per env: `_tsc_wrap` reads it.

    lam, eta and eps given here override the task file's tsc section (None keeps the task's)."""
    task: Task
    n_samples: int                  # the demo resampled to the env's steps (exp2) or track points (exp1)
    joint_names: tuple[str, ...]    # the env's joints, in its order: the demo is restricted to them
    demo: object = None             # a twin.demo.Demo, a .demo.pb or a .csv path; None: default_demo(task)
    lam: float | None = None
    eta: object = None              # one weight per joint
    eps: float | None = None
    alias: str | None = None        # a second name for r_p in the reward terms ("r3": the BHR env's)
    anneal_episodes: int = 0        # lambda falls to 0 over this many episodes (0: never; TSCReward)


def _tsc_wrap(env, cfg: TSCConfig) -> TSCReward:
    """TSCReward around an env, from the task's tsc section and cfg's overrides."""
    d = resolve_demo(cfg.demo if cfg.demo is not None else default_demo(cfg.task), cfg.joint_names)
    section = cfg.task.tsc
    eps = float(cfg.eps if cfg.eps is not None else section.get("eps", 0.1))
    if eps <= 0:
        raise ValueError(f"tsc_eps must be > 0 (it guards ln against a zero error), got {eps}")
    return TSCReward(env, d, cfg.n_samples, cfg.lam if cfg.lam is not None else section["lambda"],
                     cfg.eta if cfg.eta is not None else section.get("eta", [1.0] * len(cfg.joint_names)),
                     section["error"], eps, cfg.alias, cfg.anneal_episodes)


def follow_demo(env: gym.Env, demo, seed: int = 0):
    """Play a demonstration through a BHR twin env as the env's own actions, one step at a time:
    yields (obs, action, reward, next_obs, terminated, truncated, info) until the demo or the episode
    ends. At step t the action is the increment from the angle commanded so far to the demo's sample
    for that step (the sample TSC compares it with), clipped to the action bound (eq. 7), so the env
    follows the demo as closely as its actions allow. The increments are rounded to float32, the
    precision the learners' replay stores and their actors compute in, so a played demo is what a
    learner could have played. Both the demo memory (learning/from_demo.py) and the task a take
    teaches (twin/teach.py) come from this one playback."""
    base = env.unwrapped
    if not hasattr(base, "theta_cmd") or not hasattr(base, "joint_names"):
        raise TypeError(f"{type(base).__name__}: following a demo needs a BHR twin env ({BHR_ID}), "
                        f"whose actions are joint increments and which starts in the zero pose")
    reference = resolve_demo(demo, base.joint_names).resample(base.steps)     # (steps, joints) rad
    bound = float(env.action_space.high[0])
    obs, _ = env.reset(seed=seed)
    for t in range(len(reference)):
        a = np.clip(reference[t] - base.theta_cmd, -bound, bound).astype(np.float32).astype(np.float64)
        nxt, r, term, trunc, info = env.step(a)
        yield obs, a, r, nxt, term, trunc, info
        obs = nxt
        if term or trunc:
            return


def default_demo(task: Task):
    """The task's own demonstration: a CSV/pb file, or (exp1) the seeded noisy B-spline."""
    spec = task.demo
    if "csv" in spec:
        return task.demo_path("csv")
    if "path" in spec:
        return task.demo_path("path")
    if spec.get("bspline"):
        env_cfg = dict(task.world_config)
        env_cfg.setdefault("n_points", int(task.target.get("n_points", 50)))
        track = planar.make_track(_config(planar.PlanarConfig, env_cfg))
        return planar.track_demo(track, float(spec.get("noise_var_deg2", 2.0)), int(spec.get("seed", 0)), task.name)
    raise ValueError(f"task {task.name!r}: demo section needs csv, path or bspline")


def make_bhr(task="steer_left_30", tsc=False, demo=None, tsc_lambda=None, tsc_eta=None, tsc_eps=None,
             render_mode=None, shaping=None, shaping_gamma=0.99, success_hold_steps=None, tsc_anneal_episodes=0):
    env = BHRSteerEnv(task, render_mode, success_hold_steps)
    cfg = TSCConfig(env.task, env.steps, tuple(env.joint_names), demo, tsc_lambda, tsc_eta, tsc_eps, alias="r3",
                    anneal_episodes=int(tsc_anneal_episodes or 0))
    if shaping == "pbrs":
        if tsc:
            raise ValueError("shaping='pbrs' is instead of the TSC term, not beside it: give tsc=False")
        t = _tsc_wrap(env, cfg)   # never stepped (so its alias does nothing): its demo, λ, η and ε are Φ's
        return PotentialShaping(env, t.demo, env.steps, t.lam, t.eta, t.error, t.eps, shaping_gamma)
    if shaping is not None:
        raise ValueError(f"shaping {shaping!r}: None or 'pbrs'")
    if not tsc:
        return env
    return _tsc_wrap(env, cfg)


def make_planar(task="exp1_arc", tsc=False, demo=None, tsc_lambda=None, tsc_eta=None, tsc_eps=None,
                render_mode=None):
    env = PlanarTrackEnv(task, render_mode)
    if not tsc:
        return env
    return _tsc_wrap(env, TSCConfig(env.task, env.K, tuple(env.joint_names), demo, tsc_lambda, tsc_eta, tsc_eps))


def register() -> None:
    if PLANAR_ID not in gym.registry:
        gym.register(PLANAR_ID, entry_point="twin.envs:make_planar", disable_env_checker=False)
    if BHR_ID not in gym.registry:
        gym.register(BHR_ID, entry_point="twin.envs:make_bhr", disable_env_checker=False)


register()
