"""RLPD (learning/rlpd.py; Ball et al. 2023): the promises every algorithm here keeps (tests/test_algorithms.py's:
batched agents equal agents alone, masks, the checkpoint, a resumed Trainer equals a straight run) and RLPD's
own: the UTD ratio, the symmetric batch, the random target subset and that it learns. Real parts throughout:
the exp2 twin (MuJoCo) with the demo memory DDPGfD uses, gymnasium's Pendulum."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from conftest import straight_and_loaded
from learning.batched import GaussianNoise, agent_streams
from learning.config import load_config
from learning.from_demo import DemoReplay, DemoTransitions, agent_demo_rng, demo_transitions, joined
from learning.rlpd import BatchedRLPD, demo_half
from learning.train import AgentSpec, Trainer, config_demo, make_env
from test_algorithms import ACT, HID, HIGH, LOW, OBS, SEEDS, agent_slice, feed, flat, hp, memory, same, trainer_state
from twin.vec_process import VecProcess

torch.set_num_threads(1)

E, ACTOR_EVERY = 4, 3                     # a small ensemble; the actor every 3rd critic update (UTD 3)


def make(idx=(0, 1, 2)) -> BatchedRLPD:
    noise = GaussianNoise([agent_streams(SEEDS[i])[0] for i in idx], ACT, 1.0)
    return BatchedRLPD(OBS, ACT, LOW, HIGH, HID, hp(idx), noise, ensemble=E, actor_every=ACTOR_EVERY)


def demo_memory(idx, without=(1,)) -> DemoReplay:
    """Each agent's demo memory on its own demo stream: 40 random transitions (seed 200 + i); the agents
    in `without` have none."""
    def demo(g):
        return DemoTransitions(g.normal(size=(40, OBS)), g.uniform(LOW, HIGH, size=(40, ACT)), g.normal(size=40),
                               g.normal(size=(40, OBS)), (g.random(40) < 0.05).astype(float), {})
    demos = [None if i in without else demo(np.random.default_rng(200 + i)) for i in idx]
    return DemoReplay([agent_demo_rng(SEEDS[i]) for i in idx], demos, 1.0, OBS, ACT)


def close(a: dict, b: dict, what: str) -> None:
    """Agent slices equal: floats to 1e-5 (summation order), everything else (counters, generators) exactly."""
    assert a.keys() == b.keys()
    for k, v in a.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            assert torch.allclose(v, b[k], atol=1e-5, equal_nan=True), f"{what}: {k} drifted"
        elif isinstance(v, np.floating) or (isinstance(v, np.ndarray) and v.dtype.kind == "f"):
            assert np.isclose(v, b[k], rtol=1e-4, atol=1e-5), f"{what}: {k} drifted"
        else:
            assert same(v, b[k]), f"{what}: {k} differs"


def identical(a: dict, b: dict) -> bool:
    """Two state dicts bit for bit, every tensor, array and generator state (by flat()'s paths)."""
    a, b = flat(a), flat(b)
    return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)


# ---- the learner alone: batched == solo, masks, the subset ---------------------------------------

def test_batched_agents_match_single_agents_with_their_demo_halves_and_masks():
    """Three agents that differ in seed, rates, discount, tau and batch size (agent 1 without a demo),
    updated together on their own memories and demo halves, with agent 2 masked out every 5th update,
    end where each ends alone: every network (all E critics and their targets), Adam moment, alpha,
    counter and generator, the demo memories' draws too. The actor moved every 3rd of an agent's updates."""
    together, (rp, data), dm = make(), memory(range(3)), demo_memory(range(3))
    solo = [(make([i]), *memory([i]), demo_memory([i])) for i in range(3)]
    sizes = hp(range(3)).batch_size
    for step in range(160):
        feed(rp, data)
        for _, r, d, _ in solo:
            feed(r, d)
        if step < 30:
            continue
        mask = np.array([True, True, step % 5 != 0])
        together.update(rp.sample(sizes, mask), mask, demo=demo_half(dm, sizes, mask))
        for i, (a, r, _, m) in enumerate(solo):
            if mask[i]:
                one = np.ones(1, dtype=bool)
                a.update(r.sample(sizes[i:i + 1], one), one, demo=demo_half(m, sizes[i:i + 1], one))
    assert together.critic_updates.tolist() == [130, 130, 104]
    assert together.actor_opt.step_count.view(-1).tolist() == [43, 43, 34]
    assert together.critic[0].shape[0] == E * 3
    for i, (a, _, _, m) in enumerate(solo):
        close(agent_slice(together, i), agent_slice(a, 0), f"agent {i}")
        assert dm.rngs[i].bit_generator.state == m.rngs[0].bit_generator.state
    assert not torch.allclose(together.actor[0][0], together.actor[0][2])


def test_the_target_subset_is_two_distinct_critics_of_the_agents_own_draw():
    """Each update's target rows: 2 distinct critics of the agent's E, in a stack's order (critic m of
    agent i at m*N + i), drawn from the agent's own update stream (a masked agent's does not move);
    over many updates every critic is picked."""
    agent = make()
    n, mask = agent.n, np.array([True, False, True])
    before = agent.rngs[1].bit_generator.state
    seen = set()
    for _ in range(200):
        rows = agent.target_rows(mask).cpu().numpy().reshape(2, n)
        assert ((rows % n) == np.arange(n)).all()                    # each agent's own rows
        critics = rows // n
        assert (critics[0] != critics[1]).all() and (critics < E).all()
        seen.update(critics[:, 0].tolist())
    assert seen == set(range(E))
    assert agent.rngs[1].bit_generator.state == before


def test_the_critic_loss_is_the_ensembles_mean_td_error_to_the_subsets_soft_target():
    """One update of one agent against the formula written out critic by critic: y = r + gamma (1 - d)
    (min of the 2 drawn target critics at (s', a') - alpha log pi(a'|s')), a' from the agent's next
    draws, each critic relu(LayerNorm(x w1 + b1)) w2 + b2; the loss the mean over the E critics of
    their mean squared TD error over the symmetric batch."""
    agent, (rp, data), dm = make([0]), memory([0]), demo_memory([0])
    one = np.ones(1, dtype=bool)
    for _ in range(60):
        feed(rp, data)
    size = hp([0]).batch_size
    batch, demo = rp.sample(size, one), demo_half(dm, size, one)
    rng = copy.deepcopy(agent.rngs[0])                       # the draws the update is about to make
    subset = rng.choice(E, size=2, replace=False)
    rows = 2 * int(size[0])
    eps = torch.as_tensor(rng.standard_normal((rows, ACT)), dtype=torch.float32)[None]
    both = joined(batch, demo)
    with torch.no_grad():
        def critic(params, j, obs, act):
            w1, b1, w2, b2 = (p[j] for p in params)
            h = torch.cat([obs, act], dim=-1) @ w1 + b1
            h = (h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + 1e-6)
            return torch.relu(h) @ w2 + b2
        a2, logp2 = agent.policy(agent.actor, both.next_obs, eps)
        target = torch.minimum(*(critic(agent.critic_target, j, both.next_obs[0], a2[0]) for j in subset))
        y = both.rew[0] + agent.gamma[0] * (1 - both.done[0]) * (target - agent.alpha[0] * logp2[0])
        want = np.mean([float(((critic(agent.critic, j, both.obs[0], both.act[0]) - y) ** 2).mean())
                        for j in range(E)])
    loss, _ = agent.update(batch, one, demo=demo)
    assert loss[0] == pytest.approx(want, rel=1e-5)
    assert agent.rngs[0].bit_generator.state == rng.bit_generator.state      # exactly these draws


def test_layernorm_bounds_every_critic_whatever_the_input():
    """Section 4.2: with the hidden layer normalised, |Q(s, a)| <= sqrt(hidden) ||w2|| + |b2| for any
    input, so Q cannot extrapolate without bound off the data (the demo's actions or beyond): at inputs
    10^6 times the data's scale every critic stays inside its bound."""
    agent = make()
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(3, 64, OBS, generator=g) * 1e6, torch.randn(3, 64, ACT, generator=g) * 1e6
    q = agent.q(agent.critic, obs, act)                                    # (E, N, B, 1)
    w2, b2 = agent.critic[2].detach(), agent.critic[3].detach()          # (E*N, hidden, 1), (E*N, 1, 1)
    bound = (HID ** 0.5 * w2.norm(dim=(1, 2)) + b2.abs().view(-1)).view(E, 3, 1, 1)
    assert (q.abs() <= bound + 1e-4).all()
    assert q.abs().max() > 0.2 * bound.min()                             # and the bound is not vacuous


def test_the_checkpoint_holds_the_ensemble_counters_and_generators():
    """state_dict() has SAC's parts with the E*N critic stack, the subset and sample generators, alpha
    and RLPD's per-agent counters; loaded into a fresh learner it acts and updates alike."""
    a, (rp, data), dm = make(), memory(range(3)), demo_memory(range(3))
    ones = np.ones(3, dtype=bool)
    sizes = hp(range(3)).batch_size
    for _ in range(50):
        feed(rp, data)
        a.update(rp.sample(sizes, ones), ones, demo=demo_half(dm, sizes, ones))
    s = a.state_dict()
    assert {"actor", "critic", "critic_target", "actor_opt", "critic_opt", "alpha_opt", "rngs", "log_alpha",
            "critic_updates", "actor_loss"} <= s.keys()
    assert s["critic"][0].shape[0] == s["critic_target"][0].shape[0] == E * 3
    b = make()
    b.load_state_dict(copy.deepcopy(s))
    assert identical(a.state_dict(), b.state_dict())
    obs = np.random.default_rng(0).normal(size=(3, OBS))
    assert np.array_equal(a.act(obs), b.act(obs))
    batch, demo = rp.sample(sizes, ones), demo_half(dm, sizes, ones)
    for _ in range(ACTOR_EVERY):                              # through an actor turn
        la, lb = a.update(batch, ones, demo=demo), b.update(batch, ones, demo=demo)
        assert np.array_equal(la[0], lb[0]) and np.array_equal(la[1], lb[1])
    assert not torch.equal(make().critic[0], b.critic[0])        # the loading did it, not the seeds


# ---- in the Trainer, on the exp2 twin --------------------------------------------------------------

def exp2(**kw):
    """RLPD on the exp2 twin (its task's reward), short episodes, the demo memory of config_demo(cfg)
    played through each agent's env (what the Trainer builds for DDPGfD)."""
    base = dict(algo="rlpd", episodes=2, seeds=[0], max_episode_steps=30, learning_starts=20, hidden=16,
                tsc=False, vec_env=False, memory_capacity=500)
    return load_config("exp2", **{**base, **kw})


def specs(cfg, agents) -> list[AgentSpec]:
    return [AgentSpec(seed=s, tsc=False, label="rlpd", actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
                      gamma=cfg.gamma, tau=cfg.tau, batch_size=b) for s, b in agents]


def trainer(cfg, agents=((0, 16), (1, 24)), **kw) -> Trainer:
    sp = specs(cfg, agents)
    return Trainer(cfg, sp, [make_env(cfg, False) for _ in sp], **kw)


def test_in_the_trainer_each_agent_of_a_batch_learns_what_it_would_alone():
    """Two agents (other seeds, other batch sizes) trained in one Trainer on the twin, and each in a
    Trainer of its own: the same episodes and, to float tolerance, the same networks, alpha and Adams."""
    cfg = exp2()
    together = trainer(cfg)
    together.run()
    for i, agent in enumerate(((0, 16), (1, 24))):
        alone = trainer(cfg, (agent,))
        alone.run()
        mine = [r.episode_return for r in together.records if r.agent == i]
        assert np.allclose(mine, [r.episode_return for r in alone.records], rtol=1e-4)
        close(agent_slice(together.agent, i), agent_slice(alone.agent, 0), f"trainer agent {i}")


def test_the_utd_ratio_is_honoured():
    """Updates per env step past learning_starts: rlpd's own 10 (its critic's Adam steps as many, its
    actor's one per step), a utd_ratio given (3), and another algo's (DDPGfD's, with its demo draws)."""
    steps_past = 2 * 30 - (20 - 1)                             # from the step that completes learning_starts
    for over, utd in (({}, 10), ({"utd_ratio": 3}, 3), ({"algo": "ddpg", "demo_learning": "fd", "utd_ratio": 2}, 2)):
        cfg = exp2(**over)
        assert cfg.updates_per_step == utd
        tr = trainer(cfg)
        tr.run()
        assert tr.updates.tolist() == [utd * steps_past] * 2, over
        assert (tr.agent.critic_opt.step_count.view(-1) == utd * steps_past).all(), over
        actor_steps = steps_past if cfg.algo == "rlpd" else utd * steps_past
        assert (tr.agent.actor_opt.step_count.view(-1) == actor_steps).all(), over
    assert load_config("exp2").updates_per_step == 1 and load_config("exp2", algo="sac").updates_per_step == 1


def test_every_batch_is_half_demo_half_online():
    """Every update of the run gets the agent's batch_size online rows from its replay and as many demo
    rows from its demo memory, joined so every row weighs 1/(2 batch_size); an agent without a demo gets
    its online rows alone, each 1/batch_size."""
    cfg = exp2(utd_ratio=2)
    env = make_env(cfg, False)
    demo = demo_transitions(env, config_demo(cfg), seed=20_000_000)
    tr = trainer(cfg, demos=[demo, None])
    real, calls = tr.agent.update, []

    def recording(batch, mask, demo=None):       # the learner's own update, its arguments kept
        both = joined(batch, demo)
        calls.append((mask.copy(), batch.obs.clone(), (batch.weight[..., 0] > 0).sum(1), demo.obs.clone(),
                      (demo.weight[..., 0] > 0).sum(1), both.weight[..., 0].clone()))
        return real(batch, mask, demo=demo)
    tr.agent.update = recording
    tr.run()
    assert len(calls) == tr.updates[0] == 2 * (60 - 19)
    demo_rows = torch.as_tensor(demo.obs, dtype=torch.float32)
    for mask, obs, online, dobs, drawn, weight in calls:
        assert mask.tolist() == [True, True]
        assert online.tolist() == [16, 24] and drawn.tolist() == [16, 0]
        replay = tr.replay.obs[0, :int(tr.replay.size[0])]
        assert all((replay == o).all(dim=1).any() for o in obs[0, :16])        # online rows: the replay's
        assert all((demo_rows == o).all(dim=1).any() for o in dobs[0, :16])    # demo rows: the demo's
        assert torch.allclose(weight[0][weight[0] > 0], torch.tensor(1 / 32))
        assert torch.allclose(weight[1][weight[1] > 0], torch.tensor(1 / 24)) and (weight[1] > 0).sum() == 24


def test_a_resumed_trainer_equals_a_straight_run(tmp_path):
    """3 episodes straight == 2, a checkpoint, and 1 more in a fresh Trainer, bit for bit: the learner
    (its ensemble, counters, generators), the memories, the demo memory's draws, the records; a
    checkpoint of rlpd is refused by a sac Trainer."""
    cfg = exp2(episodes=3)
    straight, resumed = straight_and_loaded(cfg, trainer, tmp_path / "run.pt")
    resumed.run()
    a, b = trainer_state(straight), trainer_state(resumed)
    assert a.keys() == b.keys() and "agent.critic_updates" in a
    for k in a:
        assert same(a[k], b[k]), f"{k} differs after resume"
    assert identical(straight.demos.state_dict(), resumed.demos.state_dict())
    assert [r.episode_return for r in straight.records] == [r.episode_return for r in resumed.records]
    with pytest.raises(ValueError, match="made by rlpd"):
        trainer(cfg.replace(algo="sac")).load(tmp_path / "run.pt")


def test_the_vectorised_twin_stepped_beside_the_update_changes_no_bit():
    """The step's extra updates come after its add on every path: RLPD on the twin stepped in a child
    process beside the first update (vec_env, vec_overlap, vec_process: exp2's defaults) == on solo envs,
    bit for bit (a small memory, so some turns step first)."""
    cfg = exp2(memory_capacity=40)
    solo, vec = trainer(cfg), trainer(cfg.replace(vec_env=True))
    assert solo.vec is None and isinstance(vec.vec, VecProcess)
    solo.run()
    vec.run()
    assert [r.episode_return for r in solo.records] == [r.episode_return for r in vec.records]
    assert identical(solo.agent.state_dict(), vec.agent.state_dict())
    assert identical(solo.replay.state_dict(), vec.replay.state_dict())


def test_rlpd_config():
    """rlpd explores with its policy, builds a demo memory without demo_learning, and refuses what it
    cannot do."""
    cfg = load_config("exp2", algo="rlpd")
    assert cfg.exploration_kind == "policy" and cfg.demo_memory and not cfg.demo_learning
    assert cfg.critic_ensemble == 10 and cfg.updates_per_step == 10
    assert not load_config("exp2", algo="sac").demo_memory and load_config("exp2", demo_learning="bc").demo_memory
    for bad, match in (({"exploration": "ou"}, "does not go with"), ({"demo_learning": "fd"}, "without it"),
                       ({"critic_ensemble": 1}, "at least 2"), ({"utd_ratio": -1}, "utd_ratio")):
        with pytest.raises(ValueError, match=match):
            load_config("exp2", algo="rlpd", **bad)


# ---- it learns -------------------------------------------------------------------------------------

def swing_up(obs: np.ndarray) -> float:
    """Pendulum-v1's torque from a textbook controller: pump energy towards the upright's (15 in the env's
    units: theta'' = 15 sin theta + 3 u), then hold with PD near the top. About -100 a 200-step episode."""
    c, s, w = obs
    if c > 0.85:
        return float(np.clip(-(10.0 * np.arctan2(s, c) + 2.0 * w), -2.0, 2.0))
    return float(2.0 * np.sign(w * (15.0 - 0.5 * w * w - 15.0 * c) + 1e-9))


def pendulum_demo(env, seeds, steps: int = 100) -> DemoTransitions:
    rows = {k: [] for k in ("obs", "act", "rew", "next_obs", "done")}
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        for _ in range(steps):
            act = np.array([swing_up(obs)])
            nxt, r, term, _, _ = env.step(act)
            for k, v in (("obs", obs), ("act", act), ("rew", r), ("next_obs", nxt), ("done", float(term))):
                rows[k].append(np.ravel(v))
            obs = nxt
    o, a, r, o2, d = (np.asarray(rows[k], dtype=np.float64) for k in rows)
    return DemoTransitions(o, a, r[:, 0], o2, d[:, 0], {})


def test_it_learns_pendulum_from_two_demo_episodes():
    """Pendulum-v1, two agents, each with a demo memory of two 100-step episodes of the swing-up controller
    (other start states than theirs) and 1,000 env steps of its own (10 episodes of 100, UTD 10; ~20 s):
    each agent's noise-free return over Pendulum's 200-step episodes from 6 fresh start states beats zero
    torque's, and its own untrained actor's, by 150 and more. (Measured: -326 and -937 against zero torque's
    -1339 and -1191, untrained -1440 and -1430.)"""
    cfg = load_config("pendulum", algo="rlpd", seeds=[0, 1], episodes=10, max_episode_steps=100, hidden=64,
                      batch_size=64, learning_starts=64)
    demos = [pendulum_demo(make_env(cfg, False), range(1000 + 10 * i, 1002 + 10 * i)) for i in range(2)]
    tr = Trainer(cfg, [s for s in specs(cfg, ((0, 64), (1, 64)))], [make_env(cfg, False) for _ in range(2)],
                 demos=demos)
    offsets = [10_000_000 + 1000 * k for k in range(6)]
    judged = cfg.replace(max_episode_steps=200)          # Pendulum's own episodes: a swing-up, then holding

    def returns():         # (agents,) mean noise-free return, on envs of their own (training's are untouched)
        envs = [make_env(judged, False) for _ in range(2)]
        return np.mean([[r["return"] for r in tr.evaluate(seed_offset=k, envs=envs)] for k in offsets], axis=0)

    def zero_torque(seed):
        env, ret = make_env(judged, False), 0.0
        env.reset(seed=seed)
        for _ in range(judged.max_episode_steps):
            ret += env.step(np.zeros(1))[1]
        return ret

    untrained = returns()
    tr.run()
    learned = returns()
    zero = np.array([np.mean([zero_torque(s.seed + k) for k in offsets]) for s in tr.specs])
    assert (learned > zero + 150).all() and (learned > untrained + 150).all(), (learned, zero, untrained)
