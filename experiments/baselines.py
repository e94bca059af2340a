"""The baselines that bound the problem, judged by the same protocol as the learners (evaluation.py).

    zero      no action at all: the arms stay in the start pose (what "doing nothing" scores)
    replay    the demonstration played open-loop as the plan: at step t the commanded angles move
              towards the demo's sample t (as far as the 2 deg step allows; twin.envs.follow_demo),
              blind to what the twin measures
    track     the demonstration tracked by a controller in the twin: each step adds the gap between
              the demo's sample t and the *measured* joint angles to the command (an integrating
              controller, so a joint the contact or the servo holds back is pushed until it arrives)
    bc        behaviour cloning alone: the DDPG actor fitted to the demo's actions (from_demo.py's
              pretrain_bc, cfg.bc_pretrain_steps steps), with no RL after it (one per seed: the
              network's init and the draws are the seed's)

A learner is worth its training where it beats these. zero, replay and track are deterministic; bc
varies by seed.
"""
from __future__ import annotations

import numpy as np

from experiments.evaluation import Policy
from twin.demo import resolve_demo

BASELINES = ("zero", "replay", "track")          # bc is a learner with no RL: compare.py builds it
TRACK_GAIN = 1.0                                   # fraction of the measured gap added per step


def reference(env, demo) -> np.ndarray:
    """The demo resampled to the env's steps (steps, joints), radians: the sample TSC compares step t with."""
    base = env.unwrapped
    return resolve_demo(demo, base.joint_names).resample(base.steps)


def zero_policy() -> Policy:
    return lambda obs, t, envs: np.zeros((len(envs), envs[0].action_space.shape[0]))


def following(demos: list, rule) -> Policy:
    """A policy that follows each env's demo: rule(sample t of the demo, the env, its observation) gives
    the step's action before it is clipped to the bound. Each demo is resampled once, on first use."""
    refs: dict[int, np.ndarray] = {}

    def act(obs, t, envs):
        out = np.zeros((len(envs), envs[0].action_space.shape[0]))
        for i, env in enumerate(envs):
            if i not in refs:
                refs[i] = reference(env, demos[i])
            bound = float(env.action_space.high[0])
            out[i] = np.clip(rule(refs[i][min(t, len(refs[i]) - 1)], env, obs[i]), -bound, bound)
        return out
    return act


def replay_policy(demos: list) -> Policy:
    """Open-loop: towards the demo's sample t from the angles commanded so far (the env's theta_cmd)."""
    return following(demos, lambda ref, env, obs: ref - env.unwrapped.theta_cmd)


def track_policy(demos: list, gain: float = TRACK_GAIN) -> Policy:
    """Closed-loop on the measured joints (the observation's first six entries, clipped to the limits)."""
    return following(demos, lambda ref, env, obs: gain * (ref - obs[:len(ref)]))


def policy(name: str, demos: list) -> Policy:
    if name == "zero":
        return zero_policy()
    if name == "replay":
        return replay_policy(demos)
    if name == "track":
        return track_policy(demos)
    raise ValueError(f"no baseline {name!r} (there are {', '.join(BASELINES)}, and bc)")
