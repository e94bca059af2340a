"""Experiment 2's twin for a batch of agents: N BHRSteer envs stepped in one call.

The batched learner (learning.train.Trainer) steps each agent's env in turn. On exp2 one
step is 25 MuJoCo substeps (0.125 s control period / 0.005 s timestep), about 0.16 ms here, plus
about 0.25 ms of Python: the wheel-follows-palms rule, observation, rewards, the TSC or PBRS
wrapper, the StepInfo and gymnasium's wrappers, once per agent. VecBHR takes N solo envs and
steps any mask of them at once: their worlds are the rows of one `mujoco.batch.Batch` (N
simulations of ONE MjModel on a thread pool, which MuJoCo makes bit-identical to one MjData per
simulation at any thread count), and the rest is numpy over the stepped agents.

    envs = [gym.make("tsc/BHRSteer-v0", tsc=..., shaping=..., demo=...) for ...]   # the solo envs
    vec = VecBHR(envs, nthread=2)
    obs_i, info_i = vec.reset(i, seed=s)                 # through env i itself
    obs, reward, terminated, truncated, infos = vec.step(actions, mask)   # (N, 10), (N,), (N,), (N,)
    infos[i]                                              # agent i's info dict, as envs[i].step gave it
    infos.terms                                           # (N, 5) reward terms, columns TERMS

What each agent gets is, bit for bit, what its solo env returns: the same operations in the same
order, element for element. The wheel rule (twin.bhr.BHRWorld.follow_angles) and the TSC term
(twin.tsc.tsc_reward_batch, eq. 16) are one code for both, which the solo env calls with one row;
r1 and r2 (eqs. 14, 15) have array forms beside the scalar ones (twin.rewards.*_batch). Where
numpy's array loops need not round as the solo env's libm call does (log, atan2), the array code
calls math.log / math.atan2 per agent. tests/test_vec_bhr.py checks it all against gym.make envs.

Which solo envs: tsc/BHRSteer-v0 as twin.envs.make_bhr builds it (plain, TSCReward or
PotentialShaping around BHRSteerEnv), inside any of gymnasium's TimeLimit, OrderEnforcing and
PassiveEnvChecker (which change no value), all of one world geometry (one MjModel). Anything
else raises NotVectorisable, and the Trainer steps such envs one by one.

Resets go through the solo env (its seeding and init noise, the PBRS potential, the TimeLimit
counter), whose MjData state is then copied into the batch. Between resets the batch holds the
agent's world: the solo env's own MjData and counters stay at the reset, so its step must not be
called while VecBHR drives it (anything that resets it first finds it whole).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit
from mujoco import batch as mj_batch

from twin import rewards
from twin.contract import StepInfo, make_info
from twin.envs import BHRSteerEnv
from twin.tsc import PotentialShaping, TSCReward, tsc_reward_batch

# The reward terms a BHRSteer agent reports (StepInfo.reward_terms), in the solo envs' key order:
# r1, r2 (eqs. 14, 15), r3 = r_p (eq. 16) with TSC, F (the PBRS term) with shaping="pbrs" only.
TERMS = ("r1", "r2", "r3", "r_p", "F")
_R1, _R2, _R3, _RP, _F = range(len(TERMS))
# Wrappers that change no value of a step (TimeLimit only sets truncated, which is counted here).
_PASSIVE = (TimeLimit, OrderEnforcing, PassiveEnvChecker)
_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION.value
_PLAIN, _TSC, _PBRS = 0, 1, 2


class NotVectorisable(TypeError):
    """An env VecBHR cannot step as its solo self: not BHRSteer, another geometry, an unknown wrapper."""


def default_threads() -> int:
    """min(2, the CPUs this process may run on): the default thread count of a VecBHR."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:                       # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(2, cpus))


@dataclass
class _Stack:
    """One solo env taken apart: its BHRSteerEnv, the reward wrapper around it, its time limits."""
    base: BHRSteerEnv
    reward: TSCReward | PotentialShaping | None
    time_limits: list[int]


def _take_apart(env: gym.Env) -> _Stack:
    layers, e = [], env
    while isinstance(e, gym.Wrapper):
        layers.append(e)
        e = e.env
    if type(e) is not BHRSteerEnv:
        raise NotVectorisable(f"{env}: not a tsc/BHRSteer-v0 env")
    reward, limits = None, []
    for k, layer in enumerate(layers):
        if type(layer) in (TSCReward, PotentialShaping) and k == len(layers) - 1:
            reward = layer                        # as make_bhr puts it: right around the env
        elif type(layer) is TimeLimit:
            limits.append(int(layer._max_episode_steps))
        elif type(layer) not in _PASSIVE:
            raise NotVectorisable(f"{env}: wrapper {type(layer).__name__} is not one VecBHR reproduces")
    if type(reward) is TSCReward and reward.alias not in (None, "r3", "r_p"):
        raise NotVectorisable(f"{env}: TSC alias {reward.alias!r} (BHRSteer's is r3)")
    if type(reward) is TSCReward and reward.anneal_episodes:
        raise NotVectorisable(f"{env}: TSC lambda annealed over episodes (VecBHR keeps each agent's lambda fixed)")
    return _Stack(e, reward, limits)


def _slice(idx) -> slice | np.ndarray:
    """idx as a slice where it is consecutive ascending (indexing by it then makes a view)."""
    idx = np.asarray(idx)
    if len(idx) and (np.diff(idx) == 1).all():
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def vectorisable(envs: list[gym.Env]) -> bool:
    """True when VecBHR can step these envs (see the module doc)."""
    try:
        stacks = [_take_apart(e) for e in envs]
    except NotVectorisable:
        return False
    return bool(stacks) and all(s.base.world.cfg == stacks[0].base.world.cfg for s in stacks)


class VecInfos:
    """The infos of one VecBHR.step: `terms` (N, len(TERMS)) at once, and agent i's info dict,
    `infos[i]`, made on first use (the StepInfo a solo step makes costs about as much as the rest
    of the vectorised step for one agent). Only agents of the step's mask have one."""

    def __init__(self, vec: "VecBHR", ids: np.ndarray, t: np.ndarray, joints: np.ndarray, theta: np.ndarray,
                 wheel: np.ndarray, dist: np.ndarray, terms: np.ndarray):
        self._vec, self.ids = vec, ids
        self._t, self._joints, self._theta, self._wheel, self._dist = t, joints, theta, wheel, dist
        self._terms = terms
        if len(ids) == vec.n:
            self.terms = terms
        else:
            self.terms = np.zeros((vec.n, len(TERMS)))
            self.terms[ids] = terms
        self._made: dict[int, dict] = {}

    @classmethod
    def join(cls, parts: list["VecInfos"]) -> "VecInfos":
        """The infos of steps of one VecBHR on disjoint masks (one turn stepped in parts) as one."""
        if len(parts) == 1:
            return parts[0]
        ids = np.concatenate([p.ids for p in parts])
        order = np.argsort(ids, kind="stable")
        if len(np.unique(ids)) != len(ids):
            raise ValueError("VecInfos.join: an agent stepped in two of the parts")
        rows = [np.concatenate([getattr(p, f) for p in parts])[order]
                for f in ("_t", "_joints", "_theta", "_wheel", "_dist", "_terms")]
        return cls(parts[0]._vec, ids[order], *rows)

    def term_dict(self, i: int, values: np.ndarray) -> dict[str, float]:
        """Agent i's terms as its StepInfo names them, from a row over TERMS (e.g. an episode's sums)."""
        return {k: float(v) for k, v, has in zip(TERMS, values.tolist(), self._vec.has_term[i]) if has}

    def __len__(self) -> int:
        return self._vec.n

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        if i in self._made:
            return self._made[i]
        r = i if len(self.ids) == self._vec.n else int(np.searchsorted(self.ids, i))
        if not (0 <= i < self._vec.n and r < len(self.ids) and self.ids[r] == i):
            raise KeyError(f"agent {i} did not step in this call")
        v, t = self._vec, int(self._t[r])
        # as BHRSteerEnv._info, with the reward wrapper's terms already in
        info = make_info(StepInfo(step=t, sim_time_s=t * v.period_s[i], joints_rad=self._joints[r],
                                  theta_cmd_rad=self._theta[r], demo_index=max(0, t - 1),
                                  reward_terms=self.term_dict(i, self._terms[r]),
                                  wheel_deg=math.degrees(float(self._wheel[r])), target_wheel_deg=v.target_deg[i],
                                  palm_dist_left_m=float(self._dist[r, 0]), palm_dist_right_m=float(self._dist[r, 1])))
        self._made[i] = info
        return info


class VecBHR:
    """N solo tsc/BHRSteer-v0 envs stepped in one call (see the module doc). nthread: the batch's
    threads, the caller's included (None: default_threads())."""

    def __init__(self, envs: list[gym.Env], nthread: int | None = None):
        self.envs = list(envs)
        if not self.envs:
            raise ValueError("VecBHR needs at least one env")
        stacks = [_take_apart(e) for e in self.envs]
        bases = [s.base for s in stacks]
        self._stacks = stacks
        b0 = bases[0]
        if any(b.world.cfg != b0.world.cfg for b in bases):
            raise NotVectorisable("VecBHR steps worlds of one geometry (one MjModel); these envs' "
                                  "BHRConfig differ")
        self.n = n = len(bases)
        self.world = b0.world                     # the geometry: grips, the wheel rule, ids
        cpus = default_threads() if nthread is None else int(nthread)
        self.nthread = max(1, min(cpus, n, os.cpu_count() or 1))
        self.batch = mj_batch.Batch(b0.model, n, nthread=self.nthread)
        self._qpos, self._qvel, self._ctrl = (self.batch.bind(f) for f in ("qpos", "qvel", "ctrl"))
        self._site_xpos = self.batch.bind("site_xpos")

        # per agent: the task's episode and reward settings (BHRSteerEnv.__init__)
        self.steps = np.array([b.steps for b in bases])
        self.period_s = [b.period_s for b in bases]
        self.n_substeps = np.array([b.n_substeps for b in bases])
        self.max_step = np.array([[b.max_step] for b in bases])
        self.target_rad = np.array([b.target_rad for b in bases])
        self.target_deg = [math.degrees(b.target_rad) for b in bases]
        self.success_hold = np.array([b.success_hold for b in bases])
        self.success_wheel_tol = np.array([b.success_wheel_tol for b in bases])
        self.success_palm_m = np.array([b.success_palm_m for b in bases])
        self.alpha = np.array([b.alpha for b in bases])
        self.beta = np.array([b.beta for b in bases])
        self.dist_floor = np.array([b.dist_floor for b in bases])
        # truncated: the env's own limit (t >= steps) or a TimeLimit's; both count steps since reset
        self.trunc_at = np.array([min([b.steps] + s.time_limits) for b, s in zip(bases, stacks)])

        # per agent: the TSC term (eq. 16), as the TSC wrapper or the PBRS potential computes it
        self.kind = np.array([_PLAIN if s.reward is None else _TSC if type(s.reward) is TSCReward else _PBRS
                              for s in stacks])
        tscs = [None if s.reward is None else s.reward if type(s.reward) is TSCReward else s.reward.tsc
                for s in stacks]
        n_j = len(self.world.arm_qpos)
        self.ref_len = np.array([1 if t is None else len(t.reference) for t in tscs])
        self.reference = np.zeros((n, int(self.ref_len.max()), n_j))
        for i, t in enumerate(tscs):
            if t is not None:
                self.reference[i, :len(t.reference)] = t.reference
        self.eta = np.stack([np.ones(n_j) if t is None else t.eta for t in tscs])
        self.lam = np.array([0.0 if t is None else t.lam for t in tscs])
        self.eps = np.array([1.0 if t is None else t.eps for t in tscs])
        self.square = np.array([t is not None and t.error == "square" for t in tscs])
        self.alias_r3 = np.array([type(s.reward) is TSCReward and s.reward.alias == "r3" for s in stacks])
        self.gamma = np.array([s.reward.gamma if type(s.reward) is PotentialShaping else 0.0 for s in stacks])
        self.has_term = [tuple(k != "F" or kind == _PBRS for k in TERMS) for kind in self.kind.tolist()]

        # per agent: the state a solo env keeps besides its MjData
        self._theta = np.zeros((n, n_j))         # eq. 7's commanded angles
        self._t = np.zeros(n, dtype=np.int64)     # steps since reset
        self._held = np.zeros(n, dtype=np.int64)  # steps in a row within the success tolerances
        self._phi = np.zeros(n)                   # PBRS: the potential of the current state
        self._obs = np.zeros((n, int(np.prod(b0.observation_space.shape))))
        self._ready = np.zeros(n, dtype=bool)

        # index helpers of the hot path: slices where the ids run consecutively (views, not copies)
        self._all = np.arange(n)
        self._nsub = int(self.n_substeps[0]) if (self.n_substeps == self.n_substeps[0]).all() else None
        self._any_demo, self._any_pbrs = bool((self.kind != _PLAIN).any()), bool((self.kind == _PBRS).any())
        self._palm_ix, self._arm_ix = _slice(self.world.palm_site), _slice(self.world.arm_qpos)
        self.observation_space, self.action_space = b0.observation_space, b0.action_space

    # ---- reset -------------------------------------------------------------------------------
    def reset(self, i: int, *, seed: int | None = None, options: dict | None = None):
        """Reset agent i through its solo env (so its seeding is the env's), then load the world
        it reset to into the batch; returns that env's (obs, info)."""
        env, s = self.envs[i], self._stacks[i]
        obs, info = env.reset(seed=seed, options=options)
        b = s.base
        mujoco.mj_getState(b.model, b.data, self.batch.state[i], _INTEGRATION)
        self._theta[i] = b.theta_cmd
        self._t[i] = b.t
        self._held[i] = b.held
        self._phi[i] = s.reward._phi if type(s.reward) is PotentialShaping else 0.0
        self._obs[i] = obs
        self._ready[i] = True
        return obs, info

    # ---- step --------------------------------------------------------------------------------
    def step(self, actions: np.ndarray, mask: np.ndarray | None = None):
        """Step the agents of mask (None: all) with their rows of actions (N, 6).

        Returns obs (N, obs_dim), reward (N,), terminated (N,), truncated (N,) and a VecInfos;
        rows outside mask hold their last obs and zero / False.
        """
        n, w = self.n, self.world
        mask = None if mask is None else np.asarray(mask, dtype=bool)
        if mask is None or mask.all():
            ids, ix = self._all, slice(None)       # a slice: views, not copies, where it can
        else:
            ids = ix = np.flatnonzero(mask)
        if not self._ready[ix].all():
            raise gym.error.ResetNeeded(f"agent(s) {ids[~self._ready[ix]].tolist()}: call reset(i) before step")
        a = np.asarray(actions, dtype=np.float64).reshape(n, -1)[ix]
        bad = ~np.isfinite(a.sum(axis=1))         # any NaN or inf makes the sum non-finite (as the env)
        if bad.any():
            raise ValueError(f"agent {int(ids[bad][0])}: action contains NaN or inf: {a[bad][0]}")
        theta = rewards.accumulate_action(self._theta[ix], a, self.max_step[ix], w.lo, w.hi)   # eq. 7
        self._theta[ix] = theta

        # The physics: position servos for one control period, then the positions at the new state
        # (site_xpos, as the env's mj_kinematics after mj_step). The env's np.clip of theta to the
        # limits before it becomes ctrl is a no-op: eq. 7 keeps theta within them.
        self._ctrl[ix] = theta
        nsub = self.n_substeps[ix]
        if self._nsub is not None:
            self.batch.step(None if len(ids) == n else self._ids32(ids), self._nsub, mujoco.mjtStage.mjSTAGE_POS)
        else:
            for k in np.unique(nsub).tolist():
                self.batch.step(self._ids32(ids[nsub == k]), k, mujoco.mjtStage.mjSTAGE_POS)

        # The wheel follows the palms (BHRWorld.follow_palms). The palms sit on the arms, so the
        # env's second mj_kinematics (after the wheel moved) changes none of the palm positions.
        palms = self._site_xpos[ix][:, self._palm_ix]                # (m, 2, 3)
        wheel, moved = w.follow_angles(palms, self._qpos[ix, w.wheel_qpos])
        if moved.any():
            self._qpos[ids[moved], w.wheel_qpos] = wheel[moved]
            self._qvel[ids[moved], w.wheel_dof] = 0.0
        joints = np.array(self._qpos[ix, self._arm_ix])             # a copy: the state moves on
        dist = np.linalg.norm(palms - w.grips(wheel), axis=-1)      # l_l, l_r (palm_distances)
        t = self._t[ix] + 1
        self._t[ix] = t

        # The task's reward and ending (BHRSteerEnv.step).
        m = len(ids)
        terms = np.zeros((m, len(TERMS)))
        terms[:, _R1] = r1 = rewards.wheel_reward_batch(wheel, self.target_rad[ix], self.alpha[ix])   # eq. 14
        terms[:, _R2] = r2 = rewards.palm_reward_batch(dist[:, 0], dist[:, 1], self.beta[ix],
                                                       self.dist_floor[ix])                           # eq. 15
        reward = r1 + r2 + 0.0                    # eq. 13 with r3 = 0 (exp2_reward); the wrappers add theirs
        ok = ((np.abs(wheel - self.target_rad[ix]) <= self.success_wheel_tol[ix])
              & (dist[:, 0] + dist[:, 1] <= self.success_palm_m[ix]))
        held = np.where(ok, self._held[ix] + 1, 0)
        self._held[ix] = held
        hold = self.success_hold[ix]
        terminated = (hold > 0) & (held >= hold)
        truncated = t >= self.trunc_at[ix]

        # The TSC term of the new state (eq. 16): TSCReward's reward, PotentialShaping's potential.
        # Computed for every stepped agent (a plain agent's dummy demo gives 0) and kept where it
        # belongs: fewer gathers than picking the rows out, and the same bits where it is kept.
        if self._any_demo:
            k = np.minimum(t - 1, self.ref_len[ix] - 1)          # StepInfo.demo_index (t >= 1), clamped
            r_p = tsc_reward_batch(theta, self.reference[ids, k], self.eta[ix], self.lam[ix], self.square[ix],
                                   self.eps[ix])
            is_tsc = self.kind[ix] == _TSC
            terms[:, _RP] = np.where(is_tsc, r_p, 0.0)
            terms[:, _R3] = np.where(is_tsc & self.alias_r3[ix], r_p, 0.0)
            extra = terms[:, _RP]
            if self._any_pbrs:
                # PBRS: F = γ Φ(s') - Φ(s), with Φ = 0 past a terminal state
                is_pbrs = self.kind[ix] == _PBRS
                phi = np.where(terminated, 0.0, r_p)
                f = self.gamma[ix] * phi - self._phi[ix]
                self._phi[ix] = phi                  # read only where is_pbrs (reset sets it from the env)
                terms[:, _F] = np.where(is_pbrs, f, 0.0)
                extra = np.where(is_pbrs, f, extra)
            # as the wrappers: float(reward) + r_p (or + F); a plain agent's reward as it is
            reward = np.where(self.kind[ix] != _PLAIN, reward + extra, reward)

        obs = self._obs.copy()
        o = obs[ix] if m < n else obs
        o[:, :6] = np.clip(joints, w.lo, w.hi)
        o[:, 6] = wheel
        o[:, 7:9] = dist
        o[:, 9] = t / self.steps[ix]
        if m < n:
            obs[ix] = o
        self._obs = obs
        if m == n:
            out = reward, terminated, truncated
        else:
            out = np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
            out[0][ix], out[1][ix], out[2][ix] = reward, terminated, truncated
        return (obs.copy(), *out, VecInfos(self, ids, t, joints, theta, wheel, dist, terms))

    @staticmethod
    def _ids32(ids: np.ndarray) -> np.ndarray:
        return ids.astype(np.int32)

    def close(self) -> None:
        for e in self.envs:
            e.close()
