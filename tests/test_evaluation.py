"""The comparison's evaluation protocol (experiments/evaluation.py), its baselines (baselines.py) and the
end-of-episode design (LearnerConfig.success_is_terminal), on the real exp2 twin."""
from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest

import twin.envs  # noqa: F401  registers tsc/*
from experiments import baselines
from experiments.evaluation import CRITERIA, HOLD_STEPS, PALM_WEIGHT, Evaluator, Protocol, rollouts, within
from experiments.stats import median_ci, rate_ci
from learning.config import load_config
from learning.train import AgentSpec, Trainer
from twin.task import load_task

ORACLE = load_task("steer_left_30").demo_path("csv")
QUICK = Protocol(starts=3)


def judge_envs(n: int, **kw) -> list[gym.Env]:
    return [gym.make("tsc/BHRSteer-v0", tsc=False, success_hold_steps=0, **kw) for _ in range(n)]


def offset_demo(deg: float):
    from twin import demo_variants
    return demo_variants.offset(demo_variants.oracle(), deg)


def test_the_trivial_answers_bound_the_problem():
    """Zero action never succeeds; the oracle demo replayed open-loop succeeds strictly from every start
    (it is the twin's own IK solution); a demo read 3 deg off on every joint, replayed, misses the
    strict goal and is still paper-like or not, as the wheel says. Break-it: a criterion that ignored
    the palms or the hold would pass the zero action's start pose."""
    zero = rollouts(baselines.zero_policy(), judge_envs(1), QUICK)[0]
    assert not zero["success_paper"] and not zero["success_strict"]
    assert zero["final_wheel_error_deg"] == pytest.approx(30.0, abs=0.01)
    replay = rollouts(baselines.replay_policy([ORACLE]), judge_envs(1), QUICK)[0]
    assert replay["success_strict"] and replay["success_rate_strict"] == 1.0
    assert replay["final_wheel_error_deg"] < 0.5 and replay["balanced_return"] > zero["balanced_return"]
    off = rollouts(baselines.replay_policy([offset_demo(3.0)]), judge_envs(1), QUICK)[0]
    assert not off["success_strict"] and off["final_wheel_error_deg"] > 0.5
    # the balanced return weighs the palms: r1 + w r2 over the rollout, w = r1's span / r2's
    assert PALM_WEIGHT == pytest.approx(45 / 3.11)


def test_tracking_pushes_the_joints_to_the_demo_that_open_loop_only_commands():
    """track closes the loop on the measured joints: from noisy starts both reach the oracle's goal;
    against a demo 3 deg off, both follow the demo's bias (neither knows the task): the tracker is no
    better at the wheel than its demo."""
    tr = rollouts(baselines.track_policy([ORACLE]), judge_envs(1), QUICK)[0]
    assert tr["success_strict"]
    off = rollouts(baselines.track_policy([offset_demo(3.0)]), judge_envs(1), QUICK)[0]
    assert not off["success_strict"]


def test_criteria_and_hold():
    assert within(0.4, 0.003, "strict") and not within(0.6, 0.003, "strict") and not within(0.4, 0.005, "strict")
    assert within(1.9, 0.029, "paper") and not within(2.1, 0.0, "paper")
    assert set(CRITERIA) == {"paper", "strict"} and HOLD_STEPS == 8


def test_intervals_count_a_run_that_never_succeeded_as_late():
    rate, lo, hi = rate_ci(np.array([True] * 3 + [False] * 7))
    assert rate == 0.3 and 0.0 < lo < 0.3 < hi < 1.0
    assert rate_ci(np.zeros(10, dtype=bool))[2] > 0.2          # Wilson: no [0, 0] for 0 of 10
    med, lo, hi = median_ci(np.array([10, 20, 30, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan, 40]))
    assert med == math.inf and hi == math.inf                   # 6 of 10 never: the median is not reached
    med, lo, hi = median_ci(np.array([10.0, 20, 30, 40, 50, math.nan]))
    assert med == 35.0 and lo <= med <= hi


def _trainer(cfg, n=2, task=None):
    specs = [AgentSpec(seed=s, tsc=False, label="t", actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, gamma=cfg.gamma,
                       tau=cfg.tau, batch_size=cfg.batch_size) for s in range(n)]
    kw = {"task": task} if task else {}
    if cfg.max_episode_steps:
        kw["max_episode_steps"] = cfg.max_episode_steps
    envs = [gym.make("tsc/BHRSteer-v0", tsc=False, **kw) for _ in range(n)]
    return Trainer(cfg, specs, envs)


def test_the_evaluator_stops_an_agent_once_it_succeeds_and_keeps_its_time(tmp_path):
    """An evaluator whose goal is met from the start (criteria as wide as the whole wheel) stops
    every agent at its first evaluation: the agents train that many episodes' worth and no more, and
    their time to success is that evaluation's. Its rows survive a resume (state file)."""
    cfg = load_config("exp2", episodes=50, learning_starts=50, seeds=[0, 1], vec_env=False, max_episode_steps=20)
    tr = _trainer(cfg)
    everything = (("paper", 180.0, 10.0), ("strict", 180.0, 10.0))      # a goal met by standing still
    protocol = Protocol(starts=2, every_episodes=2, episode_steps=20, criteria=everything)
    ev = Evaluator(tr, protocol, judge_envs(2, max_episode_steps=20), state=tmp_path / "e.json")
    tr.run(**ev.run_kwargs())
    out = ev.finish()
    assert (tr.episode == 2).all() and (tr.total_steps == 40).all()     # stopped at the first evaluation
    assert all(o["episodes_to_strict"] == 2 and o["steps_to_strict"] == 40 for o in out)
    assert json.loads((tmp_path / "e.json").read_text())["rows"][0]["success_strict"]
    again = Evaluator(tr, ev.protocol, ev.envs, state=tmp_path / "e.json")
    again.load()
    assert [r["episode"] for r in again.rows] == [2, 2] and again.first[0]["strict"]["env_steps"] == 40


def _success_task() -> str:
    """steer_left_30 whose success tolerances are the whole wheel: every episode ends on "success"
    after success_hold_steps steps, whatever the actions."""
    raw = json.loads(load_task("steer_left_30").to_json())
    raw["episode"].update(success_wheel_tol_deg=90.0, success_palm_m=1.0, success_hold_steps=3)
    return json.dumps(raw)


@pytest.mark.parametrize("terminal", [True, False])
def test_success_ends_the_value_only_where_the_config_says(terminal):
    """success_is_terminal: an episode that ends on success is stored done=1 (the value stops) or done=0
    (it bootstraps through the goal), and the episode ends either way."""
    cfg = load_config("exp2", episodes=4, learning_starts=10_000, seeds=[0], vec_env=False,
                      success_is_terminal=terminal)
    tr = _trainer(cfg, n=1, task=_success_task())
    tr.run()
    assert [r.steps for r in tr.records] == [3, 3, 3, 3]
    done = tr.replay.done[0, :12, 0].cpu().numpy()
    ends = done[[2, 5, 8, 11]]
    assert (ends == (1.0 if terminal else 0.0)).all() and done.sum() == (4 if terminal else 0)


def test_why_success_must_not_end_the_value_when_rewards_near_the_goal_are_positive():
    """The design's reason, measured on the twin with TSC: the oracle replayed, ended at its strict
    success (terminal, value 0 after) earns less discounted return than the same motion held on to the
    end just outside the tolerance, because r2 and TSC's r3 pay positive rewards near the goal; so a
    terminal success teaches hovering. With the value bootstrapped through success, arriving costs
    nothing: its return is the held one's."""
    gamma = load_config("exp2").gamma
    env = gym.make("tsc/BHRSteer-v0", tsc=True, success_hold_steps=0)
    rewards, held, end = [], 0, None
    for t, (_, _, r, _, _, _, info) in enumerate(twin.envs.follow_demo(env, ORACLE)):
        rewards.append(r)
        from twin.contract import step_info
        si = step_info(info)
        held = held + 1 if within(abs(si.wheel_deg - si.target_wheel_deg), si.palm_dist_m, "strict") else 0
        if held >= HOLD_STEPS and end is None:
            end = t
    assert end is not None and end < len(rewards) - 20
    disc = lambda rs, t0: sum(r * gamma ** (k - t0) for k, r in enumerate(rs) if k >= t0)  # noqa: E731
    t0 = end - HOLD_STEPS        # the moment it arrives
    terminal = disc(rewards[:end + 1], t0)
    held_on = disc(rewards, t0)
    assert min(rewards[end:]) > 0                        # the goal pays: positive step rewards
    assert held_on > terminal                            # ending there forfeits them
