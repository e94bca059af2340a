"""The evaluation protocol of the comparison: success is the measure, judged noise-free.

    protocol = Protocol()                                   # 5 starts, every 10 episodes, two criteria
    judged = rollouts(policy, envs, protocol)               # one dict per agent
    ev = Evaluator(trainer, protocol, envs)                 # trainer.run(**ev.run_kwargs()) evaluates as it trains

Why noise-free, and why from several starts: a training episode carries the exploration noise, and
with joint-increment actions (eq. 7) OU noise integrates into a walk of tens of degrees per joint
per episode, so counting success in training episodes says more about the noise than the policy.
Every `every_episodes` episodes' worth of env steps, each agent's deterministic actor (`act`) is
rolled from `starts` start poses: the first is the zero pose the paper's episodes start in, the rest
add `start_noise_deg` of seeded Gaussian noise to each joint (the env's `init_noise_deg`), the same
poses for every agent and every evaluation, so seeds and methods are paired.

Success (`CRITERIA`), the wheel within a tolerance of its target and l_l + l_r within a distance,
held `HOLD_STEPS` steps in a row (1 s at the 0.125 s period) at any point of the 200-step rollout:
  paper   2 deg, 30 mm: what the paper's figures show as "turned the wheel"
  strict  0.5 deg, 4 mm: the twin's own success rule (exp2's success_hold_steps)
An agent has succeeded at an evaluation when every start succeeds; its time to success is the first
such evaluation, in episodes, env steps and training wall time (the evaluations' own time left out).

The task return is reported beside success, as two numbers: r1 + r2 (the paper's eqs. 14-15), and
the balanced return r1 + PALM_WEIGHT r2, since r1 spans 0 to -45 a step while r2 spans only -1.96
to +1.15: in r1 + r2 a policy with its palms off the grips can outrank one holding them.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np

from twin.contract import step_info

# criterion -> (wheel tolerance in deg, l_l + l_r tolerance in m)
CRITERIA = {"paper": (2.0, 0.030), "strict": (0.5, 0.004)}
HOLD_STEPS = 8                      # 1 s at exp2's 0.125 s control period
# r1's span over r2's (per step: r1 = -0.5 |wheel - 30| reaches -45 at the -60 deg limit; r2 =
# -0.5 ln(100 d) runs from +1.15 at the 1 mm floor to -1.96 at 0.5 m): 45 / 3.11, so each spans the same.
PALM_WEIGHT = 45.0 / 3.11
START_SEED = 30_000_000             # start m is reset(seed=START_SEED + m)

# A policy: (observations (N, obs_dim), step t, the envs) -> actions (N, act_dim). Trained actors ignore
# t and envs; the baselines (experiments.baselines) read the step and the env's commanded angles.
Policy = Callable[[np.ndarray, int, list], np.ndarray]


@dataclass(frozen=True)
class Protocol:
    starts: int = 5                  # start poses per evaluation (the first is the zero pose)
    start_noise_deg: float = 2.0     # per-joint Gaussian noise of the other starts
    every_episodes: int = 10         # an evaluation every this many episodes' worth of env steps
    episode_steps: int = 200         # exp2's episode length (the env's own)
    stop_on: str = "strict"          # an agent stops training once it succeeds at this criterion ("" : never)
    # (name, wheel tolerance deg, l_l + l_r tolerance m) per criterion: CRITERIA's, unless a test needs others
    criteria: tuple = tuple((k, w, p) for k, (w, p) in CRITERIA.items())

    def tolerances(self) -> dict[str, tuple[float, float]]:
        return {k: (w, p) for k, w, p in self.criteria}

    def reset_args(self, m: int) -> dict:
        noise = 0.0 if m == 0 else self.start_noise_deg
        return {"seed": START_SEED + m, "options": {"init_noise_deg": noise}}

    def to_dict(self) -> dict:
        return {"starts": self.starts, "start_noise_deg": self.start_noise_deg, "every_episodes": self.every_episodes,
                "episode_steps": self.episode_steps, "stop_on": self.stop_on, "hold_steps": HOLD_STEPS,
                "criteria": {k: {"wheel_deg": w, "palms_m": p} for k, (w, p) in self.tolerances().items()},
                "palm_weight": PALM_WEIGHT}


def within(wheel_err_deg: float, palms_m: float, criterion: str, tolerances: dict | None = None) -> bool:
    tol_wheel, tol_palms = (tolerances or CRITERIA)[criterion]
    return wheel_err_deg <= tol_wheel and palms_m <= tol_palms


def rollouts(policy: Policy, envs: list[gym.Env], protocol: Protocol, agents: np.ndarray | None = None) -> list[dict]:
    """Each agent's policy from every start of the protocol, noise-free, the whole episode (the envs must
    not end on success: make them with success_hold_steps 0). One dict per agent (empty outside `agents`):
    per criterion the fraction of starts that succeeded and whether all did, the mean returns, and the
    zero-pose start's final wheel error and palms."""
    n = len(envs)
    mask = np.ones(n, dtype=bool) if agents is None else np.asarray(agents, dtype=bool)
    idx = np.flatnonzero(mask)
    out: list[dict] = [{} for _ in range(n)]
    tol = protocol.tolerances()
    per = {i: {"ok": {c: [] for c in tol}, "task": [], "balanced": [], "wheel_err": [], "palms": []} for i in idx}
    for m in range(protocol.starts):
        obs = np.zeros((n, int(np.prod(envs[0].observation_space.shape))))
        for i in idx:
            obs[i] = np.ravel(envs[i].reset(**protocol.reset_args(m))[0])
        held = {c: np.zeros(n, dtype=np.int64) for c in tol}
        ok = {c: np.zeros(n, dtype=bool) for c in tol}
        r1 = np.zeros(n)
        r2 = np.zeros(n)
        running = mask.copy()
        last = [None] * n
        t = 0
        while running.any():
            action = policy(obs, t, envs)
            for i in np.flatnonzero(running):
                o, _, te, tr, info = envs[i].step(action[i])
                obs[i] = np.ravel(o)
                si = step_info(info)
                last[i] = si
                r1[i] += si.reward_terms.get("r1", 0.0)
                r2[i] += si.reward_terms.get("r2", 0.0)
                err = abs(si.wheel_deg - si.target_wheel_deg)
                for c in tol:
                    held[c][i] = held[c][i] + 1 if within(err, si.palm_dist_m, c, tol) else 0
                    ok[c][i] |= held[c][i] >= HOLD_STEPS
                if te or tr:
                    running[i] = False
            t += 1
        for i in idx:
            p = per[i]
            for c in tol:
                p["ok"][c].append(bool(ok[c][i]))
            p["task"].append(r1[i] + r2[i])
            p["balanced"].append(r1[i] + PALM_WEIGHT * r2[i])
            p["wheel_err"].append(abs(last[i].wheel_deg - last[i].target_wheel_deg))
            p["palms"].append(last[i].palm_dist_m)
    for i in idx:
        p = per[i]
        out[i] = {**{f"success_rate_{c}": float(np.mean(p["ok"][c])) for c in tol},
                  **{f"success_{c}": bool(all(p["ok"][c])) for c in tol},
                  "task_return": float(np.mean(p["task"])), "balanced_return": float(np.mean(p["balanced"])),
                  "final_wheel_error_deg": float(p["wheel_err"][0]), "final_palm_dist_m": float(p["palms"][0]),
                  "final_wheel_error_deg_worst": float(np.max(p["wheel_err"]))}
    return out


def actor_policy(agent) -> Policy:
    """A trained learner's deterministic actions (BatchedAlgorithm.act), for rollouts."""
    return lambda obs, t, envs: agent.act(obs)


class Evaluator:
    """The protocol during training: Trainer.run's `accept` (learning/train.py), called every
    `every_episodes` episodes' worth of loop turns. It keeps one row per agent and evaluation, and
    answers which agents succeeded at `stop_on` (those stop training: early stopping on success)."""

    def __init__(self, trainer, protocol: Protocol, envs: list[gym.Env], state: Path | None = None):
        """state: a JSON file the rows are written to after each evaluation, so a resumed run (the
        trainer's checkpoint) goes on with its evaluations (load())."""
        self.trainer, self.protocol, self.envs, self.state = trainer, protocol, envs, state
        self.rows: list[dict] = []
        self.eval_s = 0.0                       # the evaluations' own time, left out of time to success
        self.first: list[dict] = [{} for _ in envs]     # criterion -> the row of the agent's first success

    def load(self) -> None:
        """The rows and evaluation time a run before this one wrote (nothing if it wrote none)."""
        if self.state is None or not self.state.exists():
            return
        s = json.loads(self.state.read_text())
        self.rows, self.eval_s = s["rows"], float(s["eval_s"])
        for row in self.rows:
            self._book(row["agent"], row, row)

    def _book(self, i: int, judged: dict, when: dict) -> None:
        """Agent i's first success at each criterion `judged` passes: `when` (episode, env steps, wall)."""
        for c in self.protocol.tolerances():
            if judged[f"success_{c}"] and c not in self.first[i]:
                self.first[i][c] = when

    def run_kwargs(self) -> dict:
        return {"accept": self, "accept_every_steps": self.protocol.every_episodes * self.protocol.episode_steps,
                "accept_stops": "each"}

    def __call__(self, agents: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        tr = self.trainer
        judged = rollouts(actor_policy(tr.agent), self.envs, self.protocol, agents)
        self.eval_s += time.perf_counter() - t0
        passed = np.zeros(len(self.envs), dtype=bool)
        for i in np.flatnonzero(agents):
            row = {"agent": int(i), "evaluation": len([r for r in self.rows if r["agent"] == i]),
                   "episode": int(tr.episode[i]), "env_steps": int(tr.total_steps[i]),
                   "train_wall_s": max(0.0, tr.wall_s - self.eval_s), **judged[i]}
            self.rows.append(row)
            self._book(i, row, row)
            passed[i] = bool(self.protocol.stop_on) and row[f"success_{self.protocol.stop_on}"]
        if self.state is not None:
            self.state.parent.mkdir(parents=True, exist_ok=True)
            self.state.write_text(json.dumps({"rows": self.rows, "eval_s": self.eval_s}))
        return passed

    def finish(self) -> list[dict]:
        """After training: a last evaluation of every agent (its final policy), and per agent the
        figures of the table: success at the end, time to first success per criterion (NaN: never)."""
        last = rollouts(actor_policy(self.trainer.agent), self.envs, self.protocol)
        out = []
        for i, fin in enumerate(last):
            # an agent that first succeeds at this last look counts it too
            self._book(i, fin, {"episode": int(self.trainer.episode[i]), "env_steps": int(self.trainer.total_steps[i]),
                                "train_wall_s": max(0.0, self.trainer.wall_s - self.eval_s)})
            row = dict(fin)
            for c in self.protocol.tolerances():
                f = self.first[i].get(c)
                row[f"episodes_to_{c}"] = f["episode"] if f else math.nan
                row[f"steps_to_{c}"] = f["env_steps"] if f else math.nan
                row[f"wall_s_to_{c}"] = f["train_wall_s"] if f else math.nan
                # success of the policy training ended with, or of any evaluation (an early-stopped agent
                # ends on the policy that succeeded)
                row[f"ever_{c}"] = f is not None
            row["evaluations"] = [r for r in self.rows if r["agent"] == i]
            out.append(row)
        return out
