"""twin.vec_bhr.VecBHR: many exp2 agents in one twin call, bit for bit each agent's solo env.

Real MuJoCo throughout: every agent runs twice, once alone in its own gym.make env and once as a
row of the vectorised twin, on the same fixed action sequence, and everything an agent sees is
compared with np.array_equal / == (never allclose): obs, reward, terminated, truncated, the reward
terms and the whole StepInfo. Then a Trainer run with the vectorised twin against one with solo
envs. test_a_one_ulp_nudge_is_seen shows the comparison can fail.
"""
from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

import twin.envs  # noqa: F401  (registers tsc/BHRSteer-v0)
from learning.config import load_config
from learning.train import AgentSpec, Trainer, env_kwargs
from twin.contract import step_info
from twin.task import load_task
from twin.vec_bhr import TERMS, NotVectorisable, VecBHR, VecInfos, vectorisable
from twin.vec_process import VecProcess

BHR = "tsc/BHRSteer-v0"


def short_task(name: str = "steer_left_30", steps: int = 40, loose: bool = False, **tsc):
    """A shipped task with shorter episodes; loose: success tolerances every state meets, so that
    success_hold_steps K ends the episode at step K exactly (random actions never succeed)."""
    t = load_task(name)
    episode = dict(t.episode, steps=steps)
    if loose:
        episode.update(success_wheel_tol_deg=360.0, success_palm_m=10.0)
    return dataclasses.replace(t, episode=episode, tsc=dict(t.tsc, **tsc))


# One agent per row: gym.make kwargs, TimeLimit (0: none), reset options. Plain, TSC and PBRS;
# both tasks and demos (the right-turn demo on a left-turn task too), error abs and square, λ/η/ε
# overridden; episodes that end by the env's steps, by a TimeLimit and by success, at different times.
AGENTS = [
    (dict(task=short_task()), 0, None),
    (dict(task=short_task(), tsc=True), 0, {"init_noise_deg": 3.0}),
    (dict(task=short_task(steps=33), shaping="pbrs", shaping_gamma=0.9), 0, None),
    (dict(task=short_task("steer_right_30", steps=50), tsc=True), 23, None),
    (dict(task=short_task(error="square"), tsc=True, demo=str(twin.envs.default_demo(load_task("steer_right_30"))),
          tsc_lambda=7.0, tsc_eps=0.5, tsc_eta=[1, 2, 0.5, 1, 1, 3]), 0, None),
    (dict(task=short_task(loose=True), tsc=True, success_hold_steps=17), 0, None),
    (dict(task=short_task(loose=True), shaping="pbrs", success_hold_steps=11), 30, {"init_noise_deg": 1.0}),
    (dict(task=short_task(steps=45)), 29, None),
    (dict(task=short_task(), tsc=True), 0, None),
    (dict(task=short_task("steer_right_30"), shaping="pbrs"), 0, None),
]


def make(kw: dict, limit: int) -> gym.Env:
    env = gym.make(BHR, **kw)
    return gym.wrappers.TimeLimit(env, limit) if limit else env


def actions(n: int, turns: int, seed: int = 0) -> np.ndarray:
    """Fixed random increments, some past the ±2° bound (the env clips them) and drifting so that
    joints reach their limits."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1.5, 1.5, (turns, n, 6)) * np.radians(2.0)
    return a + np.radians(0.6) * np.sign(rng.normal(size=(1, n, 6)))


def side_by_side(agents, nthread: int, episodes: int = 2, masked=(3, range(10, 30)), nudge=None) -> list[str]:
    """Every agent's solo env against its row of a VecBHR until each has ended `episodes`
    episodes; returns the differences seen (none expected). masked: (agent, turns) it sits out.
    nudge: (turn, agent): the twin's first joint angle moved by one ulp before that step."""
    n = len(agents)
    solo = [make(kw, lim) for kw, lim, _ in agents]
    vec = VecBHR([make(kw, lim) for kw, lim, _ in agents], nthread=nthread)
    opts = [o for _, _, o in agents]
    ended = np.zeros(n, dtype=int)
    seeds = np.arange(n) * 1000
    diffs: list[str] = []
    for i in range(n):
        o_s, info_s = solo[i].reset(seed=int(seeds[i]), options=opts[i])
        o_v, info_v = vec.reset(i, seed=int(seeds[i]), options=opts[i])
        if not (np.array_equal(o_s, o_v) and step_info(info_s) == step_info(info_v)):
            diffs.append(f"agent {i}: reset differs")
    acts = actions(n, 2000)
    last_obs = vec.step(np.zeros((n, 6)), np.zeros(n, dtype=bool))[0]
    for turn in range(2000):
        mask = ended < episodes
        if masked is not None and turn in masked[1]:
            mask[masked[0]] = False
        if not mask.any():
            break
        if nudge is not None and turn == nudge[0]:
            q = vec.batch.bind("qpos")
            q[nudge[1], 0] = np.nextafter(q[nudge[1], 0], np.inf)
        obs, rew, term, trunc, infos = vec.step(acts[turn], mask)
        if not np.array_equal(obs[~mask], last_obs[~mask]) or rew[~mask].any() or (term | trunc)[~mask].any():
            diffs.append(f"turn {turn}: an agent outside the mask moved")
        last_obs = obs
        for i in np.flatnonzero(mask):
            o, r, te, tr, info = solo[i].step(acts[turn, i])
            si, sv = step_info(info), step_info(infos[i])
            same = (np.array_equal(o, obs[i]) and r == rew[i] and te == term[i] and tr == trunc[i]
                    and si.reward_terms == sv.reward_terms and si == sv
                    and np.array_equal([si.reward_terms.get(k, 0.0) for k in TERMS], infos.terms[i]))
            if not same:
                diffs.append(f"turn {turn} agent {i} step {si.step}: solo r={r!r} te={te} tr={tr} "
                             f"terms={si.reward_terms}, vec r={rew[i]!r} te={term[i]} tr={trunc[i]} "
                             f"terms={sv.reward_terms}, obs equal {np.array_equal(o, obs[i])}")
                if len(diffs) > 5:
                    return diffs
            if te or tr:
                ended[i] += 1
                if ended[i] < episodes:
                    seeds[i] += 1
                    o_s, _ = solo[i].reset(seed=int(seeds[i]), options=opts[i])
                    o_v, _ = vec.reset(i, seed=int(seeds[i]), options=opts[i])
                    diffs += [] if np.array_equal(o_s, o_v) else [f"agent {i}: reset differs"]
                    last_obs[i] = o_v
    if (ended < episodes).any():
        diffs.append(f"episodes ended {ended.tolist()}, wanted {episodes} each")
    return diffs


@pytest.mark.parametrize("nthread", [1, 2])
def test_ten_agents_bit_identical_to_their_solo_envs(nthread):
    assert side_by_side(AGENTS, nthread, episodes=2) == []


def test_four_agents_three_episodes():
    assert side_by_side(AGENTS[3:7], 2, episodes=3, masked=(1, range(5, 60))) == []


def test_a_one_ulp_nudge_is_seen():
    """The comparison can fail: one ulp of one joint angle in one agent's twin shows up."""
    diffs = side_by_side(AGENTS[:4], 2, episodes=1, masked=None, nudge=(12, 2))
    assert diffs and all("agent 2" in d for d in diffs), diffs


def test_episode_ends_where_the_solo_env_says():
    """The loose-success agents terminate at step K, the TimeLimit ones truncate at their limit."""
    vec = VecBHR([make(kw, lim) for kw, lim, _ in AGENTS[5:8]])
    for i in range(3):
        vec.reset(i, seed=i)
    ends = {}
    for turn in range(50):
        _, _, te, tr, _ = vec.step(np.zeros((3, 6)), np.array([i not in ends for i in range(3)]))
        for i in np.flatnonzero(te | tr):
            ends.setdefault(int(i), (turn + 1, bool(te[i])))
    assert ends == {0: (17, True), 1: (11, True), 2: (29, False)}


def test_what_it_refuses():
    with pytest.raises(NotVectorisable):
        VecBHR([gym.make("Pendulum-v1")])
    with pytest.raises(NotVectorisable):
        VecBHR([gym.wrappers.RecordEpisodeStatistics(gym.make(BHR))])
    with pytest.raises(NotVectorisable):
        VecBHR([gym.make(BHR), gym.make(BHR, task=dataclasses.replace(
            load_task("steer_left_30"), world_config={"wheel_gap_m": 0.2}))])
    assert not vectorisable([gym.make("Pendulum-v1")]) and vectorisable([gym.make(BHR, tsc=True)])
    vec = VecBHR([gym.make(BHR), gym.make(BHR)])
    vec.reset(0, seed=0)
    with pytest.raises(gym.error.ResetNeeded):
        vec.step(np.zeros((2, 6)))
    vec.step(np.zeros((2, 6)), np.array([True, False]))
    with pytest.raises(ValueError, match="NaN"):
        vec.step(np.full((2, 6), np.nan), np.array([True, False]))
    _, _, _, _, infos = vec.step(np.zeros((2, 6)), np.array([True, False]))
    with pytest.raises(KeyError):
        infos[1]


# ---- the Trainer ---------------------------------------------------------------------------------

def trainer_pair(cfg, kinds: list[str]):
    """Two Trainers of the same agents: one steps solo envs, one the vectorised twin (cfg.vec_env)."""
    specs = [AgentSpec(seed=s, tsc=k == "tsc", label=k, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
                       gamma=cfg.gamma, tau=cfg.tau, batch_size=cfg.batch_size) for s, k in enumerate(kinds)]

    def envs():
        out = []
        for k in kinds:
            kw = env_kwargs(cfg, k == "tsc")
            if k == "pbrs":
                kw.update(tsc=False, shaping="pbrs", shaping_gamma=cfg.gamma)
            if k == "success":
                kw.update(task=short_task(steps=200, loose=True), success_hold_steps=37)
            out.append(gym.wrappers.TimeLimit(gym.make(cfg.env_id, **kw), cfg.max_episode_steps))
        return out
    steps: list[list] = [[], []]
    trainers = []
    for j, vec in enumerate((False, True)):
        c = cfg.replace(vec_env=vec)
        trainers.append(Trainer(c, specs, envs(), step_every=7,
                                on_step=lambda *a, j=j: steps[j].append(a)))
    return trainers, steps


def records(trainer):
    return [dataclasses.replace(r, wall_s=0.0) for r in trainer.records]


def test_trainer_with_the_vectorised_twin_equals_solo_envs():
    cfg = load_config("exp2", seeds=[0], episodes=4, max_episode_steps=60, learning_starts=50, hidden=32,
                      batch_size=16, memory_capacity=2000)
    (solo, vec), (steps_solo, steps_vec) = trainer_pair(cfg, ["tsc", "vanilla", "pbrs", "success"])
    assert solo.vec is None and vec.vec is not None
    solo.run()
    vec.run()
    assert len(solo.records) == 4 * 4 and records(solo) == records(vec)
    assert {r.steps for r in solo.records} == {60, 37}
    assert steps_solo == steps_vec and steps_solo
    a, b = solo.agent.state_dict(), vec.agent.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], torch.Tensor):
            assert torch.equal(a[k], b[k]), k
    assert solo.evaluate() == vec.evaluate()


def same(a, b) -> bool:
    """Bit for bit, through the dicts and lists of a state_dict (tensors, arrays, generator states)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def test_the_twin_stepped_beside_the_update_changes_no_bit():
    """cfg.vec_overlap (the default) steps the vectorised twin on a second thread while the update
    runs, and first, before the update, the agents whose mini-batch reads the row being written.
    Against the same agents on solo envs and on the twin stepped before every update: the same
    episodes, callbacks, weights, Adam moments, replay memory and generators, bit for bit. Both
    kinds of turn happen (a small memory makes reads of the newest row common)."""
    cfg = load_config("exp2", seeds=[0], episodes=3, max_episode_steps=60, learning_starts=30, hidden=32,
                      batch_size=16, memory_capacity=90)
    kinds = ["tsc", "vanilla", "pbrs", "success", "tsc"]
    (solo, vec), (steps_solo, steps_vec) = trainer_pair(cfg, kinds)
    (_, first), (_, steps_first) = trainer_pair(cfg.replace(vec_overlap=False), kinds)
    (_, thread), (_, steps_thread) = trainer_pair(cfg.replace(vec_process=False), kinds)
    assert isinstance(vec.vec, VecProcess) and type(thread.vec) is VecBHR and type(first.vec) is VecBHR
    turns = {"beside": 0, "some first": 0}
    readers = vec.replay.next_slot_readers

    def count(index, batch_sizes, agents):
        out = readers(index, batch_sizes, agents)
        turns["some first" if out.any() else "beside"] += 1
        return out
    vec.replay.next_slot_readers = count
    for t in (solo, vec, first, thread):
        t.run()
    assert turns["beside"] > 20 and turns["some first"] > 20, turns
    assert records(solo) == records(vec) == records(first) == records(thread)
    assert len(solo.records) == 3 * len(kinds)
    assert steps_solo == steps_vec == steps_first == steps_thread and steps_solo
    for other in (vec, first, thread):
        assert (other.updates == solo.updates).all() and solo.updates.min() > 50
        assert same(solo.agent.state_dict(), other.agent.state_dict())
        assert same(solo.replay.state_dict(), other.replay.state_dict())
        assert np.array_equal(solo.noise.x, other.noise.x)
    assert thread._step_thread is None and vec._step_thread is None   # the thread ends with the run
    assert solo.evaluate() == vec.evaluate() == thread.evaluate()


def test_infos_of_a_turn_stepped_in_two_parts_join_into_one():
    agents = AGENTS[:4]
    whole = VecBHR([make(kw, lim) for kw, lim, _ in agents], nthread=1)
    parts = VecBHR([make(kw, lim) for kw, lim, _ in agents], nthread=1)
    for i in range(4):
        whole.reset(i, seed=i)
        parts.reset(i, seed=i)
    a = actions(4, 1)[0]
    *_, infos = whole.step(a)
    first = np.array([False, True, False, True])
    o1, *_, i1 = parts.step(a, first)
    o2, *_, i2 = parts.step(a, ~first)
    joined = VecInfos.join([i2, i1])
    assert np.array_equal(joined.terms, infos.terms) and np.array_equal(o2, whole._obs)
    assert [step_info(joined[i]) for i in range(4)] == [step_info(infos[i]) for i in range(4)]
    with pytest.raises(ValueError, match="two of the parts"):
        VecInfos.join([i1, i1])


def test_vec_env_falls_back_for_other_envs():
    cfg = load_config("pendulum", seeds=[0, 1], vec_env=True)
    t = Trainer(cfg, [AgentSpec(0, False, "v", 1e-3, 1e-3, 0.9, 0.01, 8)] * 2,
                [gym.make("Pendulum-v1") for _ in range(2)])
    assert t.vec is None


def test_a_given_vectorised_twin_must_hold_the_trainers_envs():
    cfg = load_config("exp2", seeds=[0], hidden=8)
    spec = AgentSpec(0, True, "tsc", 1e-3, 1e-3, 0.9, 0.01, 8)
    envs = [gym.make(BHR, tsc=True)]
    assert Trainer(cfg, [spec], envs, vec_env=VecBHR(envs)).vec is not None
    with pytest.raises(ValueError, match="own envs"):
        Trainer(cfg, [spec], envs, vec_env=VecBHR([gym.make(BHR, tsc=True)]))
