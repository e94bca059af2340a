"""The training loop: N batched agents (DDPG, TD3, SAC or RLPD), each on its own env (in-process or remote sim).

    specs = agent_specs(cfg, variants=("tsc", "vanilla"))     # one agent per (variant, seed)
    envs = [make_env(cfg, s.tsc) for s in specs]              # or make_env(..., bus=bus): lock-step sim
    trainer = Trainer(cfg, specs, envs, on_episode=print)
    records = trainer.run()
    plans = trainer.evaluate()                                # deterministic rollouts of the actors

The loop never asks which kind of env it has: anything with gymnasium's reset/step works, nor
which learner it drives (cfg.algo): each is a learning.algorithm.BatchedAlgorithm (act / explore /
end_episode / update / state_dict). The TSC reward lives in the env, so every learner trains with or without it.
With cfg.vec_env (or a twin.vec_bhr.VecBHR given) exp2's envs are stepped in one call per loop
turn instead of one after another, bit-identically; any other env is stepped one by one.
All agents step once per loop turn and each updates cfg.updates_per_step times per own step after
`learning_starts` (once, RLPD's 10: the UTD ratio), so an agent's history does not depend on which
others share the batch.
"""
from __future__ import annotations

import logging
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np
import torch

from learning.algorithm import BatchedAlgorithm
from learning.config import EXPLORATION, LearnerConfig, resolve_device
from learning.batched import AgentParams, GaussianNoise, OUNoise, Replay, agent_streams
from learning.ddpg import BatchedDDPG
from learning.from_demo import (BatchedDDPGfD, DemoReplay, DemoTransitions, agent_demo_rng,
                                demo_transitions, pretrain_bc)
from learning.rlpd import BatchedRLPD, demo_half
from learning.sac import BatchedSAC
from learning.td3 import BatchedTD3
from twin.contract import INFO_KEY, StepInfo
from twin.envs import is_twin_env  # importing twin.envs registers the twin's gymnasium ids
from twin.remote import RemoteEnv
from twin.vec_bhr import TERMS, NotVectorisable, VecBHR, VecInfos
from twin.vec_process import VecProcess

log = logging.getLogger("tsc.learner")


@dataclass
class AgentSpec:
    """One independent agent of a batch: its seed, reward variant and hyperparameters."""
    seed: int
    tsc: bool
    label: str                 # "tsc" / "vanilla" (or a sweep group name)
    actor_lr: float
    critic_lr: float
    gamma: float
    tau: float
    batch_size: int
    group: int = 0             # Table 5 group (sweep), 0 otherwise


def agent_specs(cfg: LearnerConfig, variants: tuple[str, ...] = ("tsc",), groups: list[dict] | None = None
                ) -> list[AgentSpec]:
    """Cartesian product variants x groups x seeds; a group overrides lr/gamma/batch_size."""
    out = []
    for variant in variants:
        for gi, g in enumerate(groups or [{}]):
            for seed in cfg.seeds:
                out.append(AgentSpec(seed=seed, tsc=(variant == "tsc"), label=variant,
                                     actor_lr=g.get("lr", cfg.actor_lr), critic_lr=g.get("lr", cfg.critic_lr),
                                     gamma=g.get("gamma", cfg.gamma), tau=g.get("tau", cfg.tau),
                                     batch_size=int(g.get("batch_size", cfg.batch_size)),
                                     group=gi + 1 if groups else 0))
    return out


def env_kwargs(cfg: LearnerConfig, tsc: bool, demo=None) -> dict:
    """Keyword arguments of the twin envs (gymnasium's own envs take none of these).

    `demo` (a twin.demo.Demo in hand) wins over cfg.demo (a file); the TSC settings left at None
    in the config keep the task file's values.
    """
    if not is_twin_env(cfg.env_id):
        return {}
    kw: dict = {"tsc": tsc}
    if cfg.task:
        kw["task"] = cfg.task
    if demo is not None:
        kw["demo"] = demo
    elif cfg.demo:
        kw["demo"] = cfg.demo
    if tsc:
        kw.update({k: v for k, v in (("tsc_lambda", cfg.tsc_lambda), ("tsc_eta", cfg.tsc_eta),
                                     ("tsc_eps", cfg.tsc_eps)) if v is not None})
        if cfg.tsc_anneal_episodes:
            kw["tsc_anneal_episodes"] = cfg.tsc_anneal_episodes
    return kw


def make_env(cfg: LearnerConfig, tsc: bool, bus=None, demo=None) -> gym.Env:
    """The env of one agent: gymnasium.make in-process, or RemoteEnv over the bus (lock-step sim)."""
    kw = env_kwargs(cfg, tsc, demo)
    if bus is not None:
        env: gym.Env = RemoteEnv(bus, cfg.env_id, **kw)
    else:
        env = gym.make(cfg.env_id, **kw)
    if cfg.max_episode_steps:
        env = gym.wrappers.TimeLimit(env, cfg.max_episode_steps)
    return env


def make_learner(cfg: LearnerConfig, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray,
                 hp: AgentParams, noise_rngs: list[np.random.Generator]) -> BatchedAlgorithm:
    """The batched learner of cfg.algo with its exploration noise on each agent's noise stream, its
    tensors on cfg.device (the noise processes are numpy, on the host)."""
    device = resolve_device(cfg.device)
    kind = cfg.exploration_kind
    if kind == "ou":
        noise: OUNoise | GaussianNoise = OUNoise(noise_rngs, act_dim, cfg.ou_theta, cfg.ou_sigma, cfg.ou_dt)
    elif kind == "gaussian":
        noise = GaussianNoise(noise_rngs, act_dim, cfg.exploration_std)
    else:                                   # "policy": the standard normal eps SAC samples its policy with
        noise = GaussianNoise(noise_rngs, act_dim, 1.0)
    if cfg.algo == "td3":
        return BatchedTD3(obs_dim, act_dim, low, high, cfg.hidden, hp, noise, policy_delay=cfg.policy_delay,
                          target_noise=cfg.target_noise, target_noise_clip=cfg.target_noise_clip,
                          device=device)
    if cfg.algo == "sac":
        return BatchedSAC(obs_dim, act_dim, low, high, cfg.hidden, hp, noise, alpha=cfg.sac_alpha,
                          autotune=cfg.sac_autotune, device=device)
    if cfg.algo == "rlpd":
        # the actor once per env step: the last of the step's updates_per_step critic updates (rlpd.py)
        return BatchedRLPD(obs_dim, act_dim, low, high, cfg.hidden, hp, noise, alpha=cfg.sac_alpha,
                           autotune=cfg.sac_autotune, ensemble=cfg.critic_ensemble,
                           actor_every=cfg.updates_per_step, device=device)
    if cfg.demo_learning == "fd":
        return BatchedDDPGfD(obs_dim, act_dim, low, high, cfg.hidden, hp, noise, device=device, bc_weight=cfg.bc_weight)
    return BatchedDDPG(obs_dim, act_dim, low, high, cfg.hidden, hp, noise, device=device)


def config_demo(cfg: LearnerConfig):
    """The demonstration a config names: cfg.demo, else its task's own (what the TSC reward would use)."""
    from twin.envs import default_demo
    from twin.task import load_task
    return cfg.demo or default_demo(load_task(cfg.task))


@dataclass
class EpisodeRecord:
    agent: int
    label: str
    seed: int
    group: int
    episode: int               # 0-based
    episode_return: float
    steps: int
    wall_s: float              # wall time of this episode (the whole batch shares the clock)
    total_steps: int           # agent's env steps so far
    reward_terms: dict = field(default_factory=dict)   # per-episode sums of StepInfo.reward_terms
    final_info: dict = field(default_factory=dict)     # scalar task figures at the last step
    diagnostics: dict = field(default_factory=dict)    # the algorithm's figures at the episode end (SAC's alpha)

    @property
    def mean_reward(self) -> float:
        return self.episode_return / max(self.steps, 1)


def twin_info(info: dict) -> StepInfo | None:
    """The twin's typed step info, None for a non-twin env (gymnasium's Pendulum)."""
    return info.get(INFO_KEY)


def scalar_info(info: dict) -> dict:
    """The task figures worth keeping from an env's info (exp2: wheel angle, palm distances)."""
    si = twin_info(info)
    return {} if si is None else si.figures()


def reward_terms(info: dict) -> dict:
    si = twin_info(info)
    return {} if si is None else si.reward_terms


class Progress:
    """Training progress for a person watching: a tqdm bar on a terminal, else plain lines.

    Into a pipe (make up's launcher, CI logs) a tqdm bar is '\\r'-redrawn with no newline, so
    a line-reading consumer sees nothing until training ends. There it prints a whole, flushed
    line every `every_s` seconds of training instead, from the step loop (not only at episode
    ends, which may be minutes apart with many agents or a remote sim).
    """

    def __init__(self, trainer: "Trainer", every_s: float = 10.0):
        self.trainer, self.every_s = trainer, every_s
        # the bar on the terminal's stderr; lines on stdout, in order with the service's other lines
        self.stream = sys.stderr if sys.stderr.isatty() else sys.stdout
        self.total = trainer.cfg.episodes * len(trainer.specs)
        self.last: EpisodeRecord | None = None
        self.t0 = self.t_line = time.monotonic()
        self.window = (self.t0, int(trainer.total_steps.sum()))
        self.sps = 0.0
        self.bar = None
        if self.stream.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=self.total, initial=int(trainer.episode.sum()), unit="ep", dynamic_ncols=True,
                            mininterval=0.1, file=self.stream,
                            desc=f"{trainer.cfg.env_id} x{len(trainer.specs)}")

    def _rate(self, steps: int) -> None:
        t = time.monotonic()
        if t - self.window[0] > 1.0:
            self.sps = (steps - self.window[1]) / (t - self.window[0])
            self.window = (t, steps)

    def episode(self, rec: EpisodeRecord) -> None:
        self.last = rec
        if self.bar is not None:
            self._rate(int(self.trainer.total_steps.sum()))
            # postfix first without a redraw, so update() redraws at most every mininterval
            self.bar.set_postfix(agent=rec.agent, ep=rec.episode + 1, ret=f"{rec.episode_return:.1f}",
                                 steps_s=f"{self.sps:.0f}", refresh=False)
            self.bar.update(1)

    def tick(self) -> None:
        """Called every loop turn: a line when every_s has passed (pipe mode)."""
        if self.bar is not None:
            return
        now = time.monotonic()
        if now - self.t_line < self.every_s:
            return
        steps, updates = int(self.trainer.total_steps.sum()), int(self.trainer.updates.sum())
        self._rate(steps)
        self.t_line = now
        last = "" if self.last is None else \
            f", last return {self.last.episode_return:.1f} (agent {self.last.agent} episode {self.last.episode})"
        print(f"learner: progress {int(self.trainer.episode.sum())}/{self.total} episodes, {steps} steps, "
              f"{updates} updates, {self.sps:.0f} steps/s, {now - self.t0:.0f} s{last}",
              file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Stepped:
    """A VecProcess step under way, with what to do with its result: result() waits for the child,
    then applies the step to the loop's arrays and stores its transitions (a Future's interface)."""

    def __init__(self, pending, finish, *args):
        self._pending, self._finish, self._args = pending, finish, args

    def result(self) -> VecInfos:
        return self._finish(self._pending.result(), *self._args)


class Trainer:
    def __init__(self, cfg: LearnerConfig, specs: list[AgentSpec], envs: list[gym.Env],
                 on_step: Callable[[int, int, float, dict, float, float], None] | None = None,
                 on_episode: Callable[[EpisodeRecord], None] | None = None,
                 step_every: int = 20, demos: list[DemoTransitions | None] | None = None,
                 vec_env: VecBHR | None = None):
        """demos: with a demo memory (cfg.demo_memory: demo_learning fd or bc, or algo rlpd), each agent's
        played demonstration (None: that agent has none);
        left out, every agent's demo is config_demo(cfg) played through its own env. vec_env: a
        twin.vec_bhr.VecBHR over `envs` (or cfg.vec_env makes one where the envs allow)."""
        if len(specs) != len(envs):
            raise ValueError(f"{len(specs)} agents but {len(envs)} envs")
        torch.set_num_threads(cfg.torch_threads)
        self.cfg, self.specs, self.envs = cfg, specs, envs
        # The vectorised twin that steps these envs in one call, or None: each env steps in turn.
        self.vec = vec_env
        self._step_thread: ThreadPoolExecutor | None = None
        if vec_env is None and cfg.vec_env:
            try:
                # With the overlap, in a child process of its own (cfg.vec_process): see twin/vec_process.py.
                twin = VecProcess if cfg.vec_overlap and cfg.vec_process else VecBHR
                self.vec = twin(envs, cfg.vec_threads)
            except NotVectorisable as e:
                log.info("vec_env: %s; stepping each env in turn", e)
        if self.vec is not None and (len(self.vec.envs) != len(envs)
                                     or any(a is not b for a, b in zip(self.vec.envs, envs))):
            raise ValueError("vec_env must step the trainer's own envs, in their order")
        self.on_step, self.on_episode, self.step_every = on_step, on_episode, step_every
        space = envs[0].action_space
        if not isinstance(space, gym.spaces.Box):
            raise TypeError(f"{cfg.env_id}: {cfg.algo.upper()} needs a continuous (Box) action space, not {space}")
        self.low, self.high = space.low.astype(np.float64), space.high.astype(np.float64)
        obs_dim = int(np.prod(envs[0].observation_space.shape))
        act_dim = int(np.prod(space.shape))
        n = len(specs)
        streams = [agent_streams(s.seed) for s in specs]
        hp = AgentParams([s.seed for s in specs],
                         np.array([s.actor_lr for s in specs]), np.array([s.critic_lr for s in specs]),
                         np.array([s.gamma for s in specs]), np.array([s.tau for s in specs]),
                         np.array([s.batch_size for s in specs], dtype=np.int64))
        self.agent = make_learner(cfg, obs_dim, act_dim, self.low, self.high, hp, [s[0] for s in streams])
        self.noise = self.agent.noise         # the exploration process: its state goes into checkpoints
        # cfg.device: the learner's tensors and the replay memory live there; the loop itself (envs,
        # observations, actions, counters) is numpy on the host, and crosses only in the learner's
        # act/explore/update and the replay's add/sample (batched.to_device / batched.to_host).
        self.device = self.agent.device
        self.replay = Replay([s[1] for s in streams], cfg.memory_capacity, obs_dim, act_dim, self.device)
        self.batch_sizes = hp.batch_size
        # from_demo.py: the demo memory (fd: joins every update; bc: the pretraining's data; rlpd: half of
        # every batch)
        self.demos: DemoReplay | None = None
        self.bc_done = False
        if cfg.demo_memory:
            if demos is None:
                demos = [demo_transitions(e, config_demo(cfg), seed=20_000_000 + s.seed) for e, s in zip(envs, specs)]
            if len(demos) != n:
                raise ValueError(f"{n} agents but {len(demos)} demos")
            self.demos = DemoReplay([agent_demo_rng(s.seed) for s in specs], demos, cfg.reward_scale,
                                    obs_dim, act_dim, self.device)
        self.episode = np.zeros(n, dtype=np.int64)
        self.total_steps = np.zeros(n, dtype=np.int64)
        self.updates = np.zeros(n, dtype=np.int64)
        self.records: list[EpisodeRecord] = []
        self.global_step = 0
        self.wall_s = 0.0
        self.finished_wall_s = np.zeros(n)

    # ---- checkpoints ---------------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {"cfg": self.cfg.to_dict(), "specs": [asdict(s) for s in self.specs],
                 "agent": self.agent.state_dict(), "replay": self.replay.state_dict(),
                 "noise": {"x": self.noise.x, "sigma": self.noise.sigma,
                           "rngs": [r.bit_generator.state for r in self.noise.rngs]},
                 "episode": self.episode, "total_steps": self.total_steps, "updates": self.updates,
                 "records": [asdict(r) for r in self.records], "global_step": self.global_step,
                 "wall_s": self.wall_s, "finished_wall_s": self.finished_wall_s, "bc_done": self.bc_done,
                 "demos": None if self.demos is None else self.demos.state_dict()}
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(state, tmp)
        tmp.replace(path)

    def load(self, path: Path | str) -> None:
        """Resume: weights, optimisers, memories, noise and counters; unfinished episodes restart.
        The tensors load onto this trainer's device, whichever device wrote them."""
        s = torch.load(Path(path), weights_only=False, map_location=self.device)
        algo = s["cfg"].get("algo", "ddpg")       # checkpoints from before cfg.algo are DDPG's
        kind = s["cfg"].get("exploration") or EXPLORATION[algo]
        if (algo, kind) != (self.cfg.algo, self.cfg.exploration_kind):
            raise ValueError(f"{path}: checkpoint was made by {algo} with {kind} exploration, "
                             f"not {self.cfg.algo} with {self.cfg.exploration_kind}")
        if [AgentSpec(**d) for d in s["specs"]] != self.specs:
            raise ValueError(f"{path}: checkpoint was made for other agents ({len(s['specs'])} specs)")
        self.agent.load_state_dict(s["agent"])
        self.replay.load_state_dict(s["replay"])
        self.noise.x[:], self.noise.sigma[:] = s["noise"]["x"], s["noise"]["sigma"]
        for r, st in zip(self.noise.rngs, s["noise"]["rngs"]):
            r.bit_generator.state = st
        self.episode[:], self.total_steps[:], self.updates[:] = s["episode"], s["total_steps"], s["updates"]
        self.records = [EpisodeRecord(**d) for d in s["records"]]
        self.global_step, self.wall_s = s["global_step"], s["wall_s"]
        self.finished_wall_s[:] = s["finished_wall_s"]
        self.bc_done = s.get("bc_done", False)
        if self.demos is not None and s.get("demos"):
            self.demos.load_state_dict(s["demos"])

    # ---- a trained policy, kept and started from (the skill library) ------------------------
    def save_policy(self, path: Path | str, agent: int) -> None:
        """Agent `agent`'s networks alone, the file a skill keeps (policy.pt) and a warm start reads."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {"algo": self.cfg.algo, "obs_dim": self.replay.obs.shape[2], "act_dim": self.replay.act.shape[2],
                 "seed": self.specs[agent].seed, "networks": self.agent.agent_networks(agent)}
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(state, tmp)
        tmp.replace(path)

    def warm_start(self, path: Path | str) -> None:
        """Every agent starts from a kept policy (save_policy's file) instead of its seeded init;
        ValueError when it was made by another algorithm or for other observations or actions."""
        s = torch.load(Path(path), weights_only=False, map_location="cpu")
        dims = (self.replay.obs.shape[2], self.replay.act.shape[2])
        if s.get("algo") != self.cfg.algo or (s.get("obs_dim"), s.get("act_dim")) != dims:
            raise ValueError(f"{path}: a {s.get('algo')} policy for {s.get('obs_dim')} observations and "
                             f"{s.get('act_dim')} actions, not {self.cfg.algo} for {dims[0]} and {dims[1]}")
        self.agent.start_all_from(s["networks"])

    # ---- training ------------------------------------------------------------------------
    def run(self, progress: bool = False, checkpoint: Path | str | None = None,
            checkpoint_every_s: float = 60.0, should_stop: Callable[[], bool] | None = None,
            max_steps: int = 0, progress_every_s: float = 10.0,
            accept: Callable[[np.ndarray], np.ndarray] | None = None, accept_every_steps: int = 0,
            accept_stops: str = "any") -> list[EpisodeRecord]:
        """Train until every agent has done cfg.episodes episodes (or max_steps env steps each).

        accept(agents) -> passed: every `accept_every_steps` env steps, which of the agents in the
        mask pass the task's acceptance (learning.plan.GateCheck: a noise-free rollout through the
        twin's own gate). The step count of each agent's first pass is kept in `passed_at_step`
        (-1: never). accept_stops "any": training ends at the first pass (the service: one plan,
        soonest); "each": an agent that passed stops, the rest go on (time to skill per seed)."""
        cfg, n = self.cfg, len(self.specs)
        active = self.episode < cfg.episodes
        if accept_stops not in ("any", "each"):
            raise ValueError(f"accept_stops must be 'any' or 'each', not {accept_stops!r}")
        self.passed_at_step = np.full(n, -1, dtype=np.int64)
        self.passed_at_s = np.full(n, np.nan)
        obs = np.zeros((n, self.replay.obs.shape[2]))
        ep_start = np.zeros(n)
        ep_ret, ep_len = np.zeros(n), np.zeros(n, dtype=np.int64)
        ep_terms: list[dict] = [{} for _ in range(n)]
        last_info: list[dict] = [{} for _ in range(n)]     # with the vectorised twin: its VecInfos
        vec = self.vec
        term_sums = np.zeros((n, len(TERMS)))               # the vectorised twin's ep_terms, over TERMS
        t_run = time.perf_counter() - self.wall_s
        for i in np.flatnonzero(active):
            # Episode e of an agent is seeded seed*100003+e, so a resumed run resets alike.
            obs[i] = np.ravel(self._reset(i, self._episode_seed(i)))
            ep_start[i] = time.perf_counter()
        if cfg.demo_learning == "bc" and not self.bc_done:
            pretrain_bc(self.agent, self.demos, cfg.bc_pretrain_steps, cfg.batch_size)
            self.bc_done = True
        bar = Progress(self, progress_every_s) if progress else None
        last_ckpt = time.perf_counter()
        utd = cfg.updates_per_step
        closs = aloss = np.zeros(n)
        while active.any():
            if should_stop is not None and should_stop():
                break
            if max_steps and (self.total_steps[active] >= max_steps).all():
                break
            # The learner's training actions (DDPG, TD3: mu(s) + noise; SAC: a policy sample), within the
            # bounds and executed at the float32 precision the replay stores them in (and the actor computes in).
            action = np.clip(self.agent.explore(obs, active), self.low, self.high)
            action = action.astype(np.float32).astype(np.float64)
            next_obs, rew, term = obs.copy(), np.zeros(n), np.zeros(n, dtype=bool)
            ended = np.zeros(n, dtype=bool)
            # Who updates after this step, and the rows their mini-batches will hold, are known before
            # the step: an agent updates once past learning_starts, and its replay generator draws from
            # the memory's size after this step's add (Replay.draw with next_sizes).
            ready = active & (self.total_steps + 1 >= cfg.learning_starts)
            index = (self.replay.draw(self.batch_sizes, ready, self.replay.next_sizes(active))
                     if ready.any() else None)
            # With the vectorised twin, the step of the agents whose mini-batches do not read the row it is
            # about to write runs on a second thread (MuJoCo's C, without the GIL) while this one updates;
            # the others (a draw of that row: ~32 / memory size per agent) step first. The same arithmetic
            # in the same order per agent, so the same bits (tests/test_vec_bhr.py).
            first = active
            if vec is not None and cfg.vec_overlap and index is not None:
                first = self.replay.next_slot_readers(index, self.batch_sizes, ready)
            later = active & ~first
            parts, stepping = [], None
            if vec is None:
                for i in np.flatnonzero(active):
                    o, r, te, tr, info = self.envs[i].step(action[i])
                    next_obs[i], rew[i], term[i], ended[i] = np.ravel(o), r, te, te or tr
                    for k, v in reward_terms(info).items():
                        ep_terms[i][k] = ep_terms[i].get(k, 0.0) + float(v)
                    last_info[i] = info
            elif first.any():
                parts.append(self._vec_step(vec, action, first, next_obs, rew, term, ended, term_sums))
            if first.any():
                self.replay.add(first, obs, action, rew * cfg.reward_scale, next_obs, self._done(term))
            if later.any():
                # the step and its add() beside the update; this thread touches none of their arrays until
                # result(). A VecProcess steps in its child, and its add() comes here after the update.
                if isinstance(vec, VecProcess):
                    stepping = _Stepped(vec.step_async(action, later), self._vec_apply_and_add, obs, action,
                                        later, next_obs, rew, term, ended, term_sums)
                else:
                    stepping = self._stepper().submit(self._vec_step_and_add, vec, obs, action, later, next_obs,
                                                      rew, term, ended, term_sums)
            if index is not None:
                closs, aloss = self._update(self.replay.gather(index, self.batch_sizes, ready), ready)
            if stepping is not None:
                parts.append(stepping.result())
            if index is not None:
                # A UTD ratio above 1 (RLPD, Ball et al. 2023 section 4.3): the step's other updates, each on
                # fresh draws. They come after the step's add on any path (vec_overlap's included), so the
                # memory and the draws are the same bits whichever way the twin was stepped.
                for _ in range(utd - 1):
                    closs, aloss = self._update(self.replay.sample(self.batch_sizes, ready), ready)
            if vec is not None:
                last_info = VecInfos.join(parts)
            ep_ret[active] += rew[active]
            ep_len[active] += 1
            self.total_steps[active] += 1
            self.global_step += 1
            obs = next_obs
            if self.on_step is not None and self.global_step % self.step_every == 0:
                for i in np.flatnonzero(active):
                    self.on_step(i, int(self.total_steps[i]), float(rew[i]),
                                 dict(reward_terms(last_info[i])), float(closs[i]), float(aloss[i]))
            for i in np.flatnonzero(ended):
                now = time.perf_counter()
                if vec is not None:
                    ep_terms[i] = last_info.term_dict(i, term_sums[i])
                    term_sums[i] = 0.0
                rec = EpisodeRecord(agent=int(i), label=self.specs[i].label, seed=self.specs[i].seed,
                                    group=self.specs[i].group, episode=int(self.episode[i]),
                                    episode_return=float(ep_ret[i]), steps=int(ep_len[i]),
                                    wall_s=now - ep_start[i], total_steps=int(self.total_steps[i]),
                                    reward_terms=ep_terms[i], final_info=scalar_info(last_info[i]),
                                    diagnostics=self.agent.diagnostics(i))
                self.records.append(rec)
                if self.on_episode is not None:
                    self.on_episode(rec)
                self.episode[i] += 1
                self.agent.end_episode(i, cfg.noise_decay, cfg.noise_min)
                ep_ret[i], ep_len[i], ep_terms[i] = 0.0, 0, {}
                if self.episode[i] >= cfg.episodes:
                    active[i] = False
                    self.finished_wall_s[i] = now - t_run
                else:
                    obs[i] = np.ravel(self._reset(i, self._episode_seed(i)))
                    ep_start[i] = now
                if bar is not None:
                    bar.episode(rec)
            self.wall_s = time.perf_counter() - t_run
            if accept is not None and accept_every_steps and self.global_step % accept_every_steps == 0:
                passed = np.asarray(accept(active.copy()), dtype=bool) & active
                first = passed & (self.passed_at_step < 0)
                self.passed_at_step[first] = self.total_steps[first]
                self.passed_at_s[first] = time.perf_counter() - t_run
                if passed.any():
                    if accept_stops == "any":
                        break
                    active &= ~passed
                    self.finished_wall_s[passed] = time.perf_counter() - t_run
            if bar is not None:
                bar.tick()
            if checkpoint and time.perf_counter() - last_ckpt > checkpoint_every_s:
                self.save(checkpoint)
                last_ckpt = time.perf_counter()
        self.wall_s = time.perf_counter() - t_run
        if self._step_thread is not None:
            self._step_thread.shutdown()
            self._step_thread = None
        if bar is not None:
            bar.close()
        if checkpoint:
            self.save(checkpoint)
        return self.records

    def _update(self, batch, ready: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One update of the agents in `ready` on their online `batch`, with the demo rows the learner
        takes: rlpd's demo half (as many demo rows as online ones, rlpd.demo_half), fd's demo_batch_size.
        Counts it in self.updates; returns the per-agent (critic, actor) losses."""
        cfg = self.cfg
        if cfg.algo == "rlpd":
            out = self.agent.update(batch, ready, demo=demo_half(self.demos, self.batch_sizes, ready))
        elif cfg.demo_learning == "fd":
            out = self.agent.update(batch, ready, demo=self.demos.sample(cfg.demo_batch_size, ready))
        else:
            out = self.agent.update(batch, ready)
        self.updates[ready] += 1
        return out

    def _done(self, term: np.ndarray) -> np.ndarray:
        """The replay's done flags of a step's terminations: none where success does not end the value
        (cfg.success_is_terminal false), so Q(s, a) at the goal is what staying there is worth."""
        return term if self.cfg.success_is_terminal else np.zeros_like(term)

    def _episode_seed(self, i: int) -> int:
        return int(self.specs[i].seed * 100003 + self.episode[i])

    def _reset(self, i: int, seed: int) -> np.ndarray:
        """Agent i's first observation of a new episode (through the vectorised twin if there is one)."""
        return (self.envs[i].reset(seed=seed) if self.vec is None else self.vec.reset(i, seed=seed))[0]

    @staticmethod
    def _vec_step(vec: VecBHR, action, agents, next_obs, rew, term, ended, term_sums) -> VecInfos:
        """The vectorised twin's step of the agents in the mask, into their rows of the loop's arrays
        (the per-term sums as an array); returns its VecInfos."""
        return Trainer._vec_apply(vec.step(action, agents), agents, next_obs, rew, term, ended, term_sums)

    @staticmethod
    def _vec_apply(out, agents, next_obs, rew, term, ended, term_sums) -> VecInfos:
        """A vectorised step's result (VecBHR.step's tuple) into the agents' rows of the loop's arrays."""
        o, r, te, tr, infos = out
        next_obs[agents], rew[agents], term[agents] = o[agents], r[agents], te[agents]
        ended[agents] = (te | tr)[agents]
        term_sums[agents] += infos.terms[agents]
        return infos

    def _vec_step_and_add(self, vec: VecBHR, obs, action, agents, next_obs, rew, term, ended,
                          term_sums) -> VecInfos:
        """_vec_step, then those agents' transitions into the replay: the second thread's part of a
        turn (cfg.vec_overlap). The update meanwhile reads a gathered copy, none of these rows."""
        return self._vec_apply_and_add(vec.step(action, agents), obs, action, agents, next_obs, rew, term,
                                       ended, term_sums)

    def _vec_apply_and_add(self, out, obs, action, agents, next_obs, rew, term, ended, term_sums) -> VecInfos:
        infos = self._vec_apply(out, agents, next_obs, rew, term, ended, term_sums)
        self.replay.add(agents, obs, action, rew * self.cfg.reward_scale, next_obs, self._done(term))
        return infos

    def _stepper(self):
        """The thread the vectorised twin steps on while the update runs (cfg.vec_overlap)."""
        if self._step_thread is None:
            self._step_thread = ThreadPoolExecutor(1, thread_name_prefix="vec-twin")
        return self._step_thread

    # ---- the plan: deterministic rollouts ----------------------------------------------------
    def evaluate(self, seed_offset: int = 10_000_000, envs: list[gym.Env] | None = None,
                 agents: np.ndarray | None = None) -> list[dict]:
        """One noise-free episode of every agent's actor; per step joints, task figures, rewards.

        envs: other envs than the training ones, one per agent (an evaluation in the middle of
        training must not reset the episodes under way); agents: only these (the others' entries
        are empty rollouts)."""
        n = len(self.specs)
        running = np.ones(n, dtype=bool) if agents is None else np.asarray(agents, dtype=bool).copy()
        own = envs is None
        envs = self.envs if own else envs
        vec = self.vec if own else None

        def reset(i: int) -> np.ndarray:
            seed = self.specs[i].seed + seed_offset
            return np.ravel((self._reset(i, seed) if own else envs[i].reset(seed=seed))[0])

        obs = np.zeros((n, self.replay.obs.shape[2]))
        for i in np.flatnonzero(running):
            obs[i] = reset(i)
        out = [{"rewards": [], "actions": [], "joints_rad": [], "info": []} for _ in range(n)]
        while running.any():
            action = self.agent.act(obs)
            if vec is None:
                steps = ((i, *envs[i].step(action[i])) for i in np.flatnonzero(running))
            else:
                o_, r_, te_, tr_, infos = vec.step(action, running)
                steps = ((i, o_[i], r_[i], te_[i], tr_[i], infos[i]) for i in np.flatnonzero(running))
            for i, o, r, te, tr, info in steps:
                obs[i] = np.ravel(o)
                out[i]["rewards"].append(float(r))
                out[i]["actions"].append(action[i].tolist())
                si = twin_info(info)
                if si is not None:
                    out[i]["joints_rad"].append(list(si.joints_rad))
                out[i]["info"].append(scalar_info(info))
                if te or tr:
                    running[i] = False
        for o in out:
            o["return"] = float(np.sum(o["rewards"]))
            o["steps"] = len(o["rewards"])
            o["final"] = o["info"][-1] if o["info"] else {}
        return out
