"""DDPG machinery of the learner: OU noise, replay, eq. 3 target, actor gradient, soft update,
batched agents against single agents and against a textbook torch DDPG."""
from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from services.learner.config import add_config_args, config_from_args, load_config
from services.learner.ddpg import AgentParams, BatchedDDPG, OUNoise, Replay, agent_streams
from services.learner.reference import PlainDDPG
from services.learner.train import Trainer, agent_specs, make_env

# Small MLPs: one thread is fastest, and two threads on a loaded 2-core box spin each other out.
torch.set_num_threads(1)


def make_agent(n=1, obs_dim=3, act_dim=2, hidden=16, **hp) -> BatchedDDPG:
    return BatchedDDPG(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), hidden,
                       AgentParams.uniform(list(range(n)), **hp))


def random_batch(agent: BatchedDDPG, n: int, b: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, b, agent.obs_dim, generator=g)
    act = torch.rand(n, b, agent.act_dim, generator=g) * 2 - 1
    rew = torch.randn(n, b, 1, generator=g)
    nxt = torch.randn(n, b, agent.obs_dim, generator=g)
    done = (torch.rand(n, b, 1, generator=g) < 0.1).float()
    from services.learner.ddpg import Batch
    return Batch(obs, act, rew, nxt, done, torch.full((n, b, 1), 1.0 / b))


# ---- OU noise (eq. 5) ------------------------------------------------------------------------

def test_ou_noise_statistics():
    theta, sigma, steps = 0.15, 0.3, 40000
    ou = OUNoise([np.random.default_rng(1), np.random.default_rng(2)], 2, theta=theta, sigma=sigma)
    xs = np.stack([ou.sample() for _ in range(steps)])[1000:]       # (T, agents, dims), burn-in dropped
    expected_std = sigma / np.sqrt(1 - (1 - theta) ** 2)
    assert np.allclose(xs.mean(axis=0), 0.0, atol=0.1 * expected_std * 3)
    assert np.allclose(xs.std(axis=0), expected_std, rtol=0.08)
    assert np.allclose(ou.stationary_std(), expected_std)
    # mean reversion: lag-1 autocorrelation of the AR(1) is 1 - theta dt
    a = xs[:, 0, 0]
    lag1 = np.corrcoef(a[:-1], a[1:])[0, 1]
    assert lag1 == pytest.approx(1 - theta, abs=0.02)
    # independent agents and dimensions
    assert abs(np.corrcoef(xs[:, 0, 0], xs[:, 1, 0])[0, 1]) < 0.1
    assert abs(np.corrcoef(xs[:, 0, 0], xs[:, 0, 1])[0, 1]) < 0.1


def test_ou_noise_reverts_to_mean_and_masks_agents():
    ou = OUNoise([np.random.default_rng(0), np.random.default_rng(1)], 1, theta=0.5, sigma=0.0)
    ou.x[:] = 1.0
    for _ in range(10):
        ou.sample(np.array([True, False]))
    assert ou.x[0, 0] == pytest.approx(0.5 ** 10)
    assert ou.x[1, 0] == 1.0                      # masked agent did not move
    ou.reset(0)
    assert ou.x[0, 0] == 0.0 and ou.x[1, 0] == 1.0


# ---- replay ----------------------------------------------------------------------------------

def test_replay_ring_buffer_and_uniform_sampling():
    rngs = [np.random.default_rng(0), np.random.default_rng(1)]
    rp = Replay(rngs, capacity=50, obs_dim=1, act_dim=1)
    both = np.array([True, True])
    for t in range(80):                       # overwrite the oldest 30 of agent 0, 40 of agent 1
        rp.add(both if t < 70 else np.array([True, False]),
               obs=np.array([[t], [t + 1000]]), act=np.zeros((2, 1)), rew=np.array([t, -t]),
               next_obs=np.array([[t + 1], [t + 1001]]), done=np.zeros(2))
    assert rp.size.tolist() == [50, 50] and rp.ptr.tolist() == [30, 20]
    stored0 = set(rp.obs[0, :, 0].int().tolist())
    assert stored0 == set(range(30, 80))
    assert set(rp.obs[1, :, 0].int().tolist()) == set(range(1020, 1070))
    counts = np.zeros(80)
    for _ in range(400):
        b = rp.sample(np.array([32, 8]), both)
        counts[b.obs[0, :, 0].int().numpy()] += 1
        # transitions stay whole: reward and next state belong to the sampled state
        assert torch.equal(b.rew[0, :, 0], b.obs[0, :, 0])
        assert torch.equal(b.next_obs[0], b.obs[0] + 1)
        assert b.weight[1, :8].sum().item() == pytest.approx(1.0) and b.weight[1, 8:].sum().item() == 0.0
    assert counts[:30].sum() == 0                          # overwritten ones are gone
    freq = counts[30:] / counts[30:].sum()
    assert np.abs(freq - 1 / 50).max() < 0.3 / 50 * 3      # uniform within sampling noise


def test_replay_masked_agent_draws_nothing():
    rngs = [np.random.default_rng(0), np.random.default_rng(0)]
    rp = Replay(rngs, 10, 1, 1)
    for t in range(10):
        rp.add(np.array([True, True]), np.full((2, 1), t), np.zeros((2, 1)), np.zeros(2), np.zeros((2, 1)), np.zeros(2))
    before = rngs[1].bit_generator.state
    rp.sample(np.array([4, 4]), np.array([True, False]))
    assert rngs[1].bit_generator.state == before


# ---- updates -----------------------------------------------------------------------------------

def test_critic_target_is_eq3():
    agent = make_agent(n=2, gamma=0.9)
    agent.gamma[1] = 0.6
    batch = random_batch(agent, 2, 8)
    y = agent.critic_target_value(batch)
    for i in range(2):
        plain = PlainDDPG(3, 2, 16)
        plain.load_from_stack(agent.actor_target, agent.critic_target, i)
        with torch.no_grad():
            q_next = plain.q(plain.critic_target, batch.next_obs[i], plain.pi(plain.actor_target, batch.next_obs[i]))
        gamma = (0.9, 0.6)[i]
        expected = batch.rew[i] + gamma * (1 - batch.done[i]) * q_next
        assert torch.allclose(y[i], expected, atol=1e-6)
    # terminal transitions do not bootstrap
    done = batch.done.bool()
    assert torch.allclose(y[done], batch.rew[done])


def test_actor_gradient_raises_q_along_dq_da():
    agent = make_agent(n=1, actor_lr=1e-3, critic_lr=0.0)     # critic frozen: only the actor learns
    batch = random_batch(agent, 1, 64)
    with torch.no_grad():
        q_before = agent.q(agent.critic, batch.obs, agent.pi(agent.actor, batch.obs)).mean()
        a_before = agent.pi(agent.actor, batch.obs)
    a = a_before.clone().requires_grad_(True)
    dq_da = torch.autograd.grad(agent.q(agent.critic, batch.obs, a).sum(), a)[0]
    for _ in range(5):
        agent.update(batch, np.array([True]))
    with torch.no_grad():
        q_after = agent.q(agent.critic, batch.obs, agent.pi(agent.actor, batch.obs)).mean()
        moved = agent.pi(agent.actor, batch.obs) - a_before
    assert q_after > q_before
    # the actions moved, on the whole, up the critic's action gradient (eq. 1)
    assert (moved * dq_da).sum() > 0


def test_soft_update_moves_targets_by_tau_and_respects_mask():
    agent = make_agent(n=2, tau=0.25)
    with torch.no_grad():
        for p in agent.actor + agent.critic:
            p.add_(1.0)
    before = [t.clone() for t in agent.actor_target + agent.critic_target]
    agent.soft_update(torch.tensor([1.0, 0.0]))
    for t, b, p in zip(agent.actor_target + agent.critic_target, before, agent.actor + agent.critic):
        assert torch.allclose(t[0], 0.25 * p[0].detach() + 0.75 * b[0], atol=1e-6)
        assert torch.equal(t[1], b[1])


def test_batched_update_matches_textbook_torch_ddpg():
    """BatchedDDPG with N=1 and its own Adam == nn.Linear + torch.optim.Adam, over 200 updates."""
    agent = make_agent(n=1, actor_lr=1e-3, critic_lr=2e-3, gamma=0.9, tau=0.01)
    plain = PlainDDPG(3, 2, 16, actor_lr=1e-3, critic_lr=2e-3, gamma=0.9, tau=0.01)
    plain.load_from_stack(agent.actor, agent.critic, 0)
    for k in range(200):
        batch = random_batch(agent, 1, 32, seed=k)
        closs, aloss = agent.update(batch, np.array([True]))
        pc, pa = plain.update(batch.obs[0], batch.act[0], batch.rew[0], batch.next_obs[0], batch.done[0])
        assert closs[0] == pytest.approx(pc, rel=1e-3, abs=1e-5)
        assert aloss[0] == pytest.approx(pa, rel=1e-3, abs=1e-5)
    assert torch.allclose(agent.actor[0][0], plain.actor[0].weight.T, atol=1e-4)
    assert torch.allclose(agent.critic[2][0], plain.critic[2].weight.T, atol=1e-4)
    assert torch.allclose(agent.critic_target[0][0], plain.critic_target[0].weight.T, atol=1e-4)


def test_masked_agent_is_untouched_by_update():
    agent = make_agent(n=2)
    batch = random_batch(agent, 2, 16)
    frozen = [p[1].detach().clone() for p in agent.actor + agent.critic + agent.actor_target]
    for _ in range(3):
        agent.update(batch, np.array([True, False]))
    for p, f in zip(agent.actor + agent.critic + agent.actor_target, frozen):
        assert torch.equal(p[1].detach(), f)
    assert agent.actor_opt.step_count.view(-1).tolist() == [3.0, 0.0]


def test_agent_streams_are_independent_and_repeatable():
    a, b = agent_streams(7), agent_streams(7)
    assert a[0].random() == b[0].random() and a[2] == b[2]
    assert agent_streams(7)[0].random() != agent_streams(8)[0].random()


# ---- many agents at once ---------------------------------------------------------------------

def test_batched_agents_match_single_agents_over_300_updates():
    """Agents with different seeds, lr, gamma, tau and batch sizes, updated together on their own
    replay memories, end where each ends alone: same weights within float tolerance after 300."""
    seeds, lrs, gammas, taus, batches = [3, 11, 4], [1e-3, 5e-3, 1e-3], [0.9, 0.6, 0.8], [0.01, 0.001, 0.05], [32, 16, 64]
    obs_dim, act_dim, hidden = 5, 2, 32

    def setup(idx):
        hp = AgentParams([seeds[i] for i in idx], np.array([lrs[i] for i in idx]), np.array([lrs[i] for i in idx]),
                         np.array([gammas[i] for i in idx]), np.array([taus[i] for i in idx]),
                         np.array([batches[i] for i in idx]))
        agent = BatchedDDPG(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), hidden, hp)
        replay = Replay([agent_streams(seeds[i])[1] for i in idx], 500, obs_dim, act_dim)
        data = [np.random.default_rng(100 + i) for i in idx]          # each agent's own transitions
        return agent, replay, data, hp.batch_size

    def feed(replay, data, n):
        mask = np.ones(n, dtype=bool)
        rows = [(g.normal(size=obs_dim), g.uniform(-1, 1, act_dim), g.normal(), g.normal(size=obs_dim),
                 float(g.random() < 0.05)) for g in data]
        replay.add(mask, *(np.array([r[k] for r in rows]) for k in range(5)))

    together, rp, data, bs = setup([0, 1, 2])
    solo = [setup([i]) for i in range(3)]
    for step in range(340):
        feed(rp, data, 3)
        for a, r, d, b in solo:
            feed(r, d, 1)
        if step >= 40:
            together.update(rp.sample(bs, np.ones(3, dtype=bool)), np.ones(3, dtype=bool))
            for a, r, d, b in solo:
                a.update(r.sample(b, np.ones(1, dtype=bool)), np.ones(1, dtype=bool))
    for i, (a, _, _, _) in enumerate(solo):
        for p_b, p_a in zip(together.actor + together.critic + together.actor_target,
                            a.actor + a.critic + a.actor_target):
            assert torch.allclose(p_b[i], p_a[0], atol=1e-5), f"agent {i} drifted from its solo run"
    assert not torch.allclose(together.actor[0][0], together.actor[0][2])


def test_batched_trainer_matches_solo_trainer_on_pendulum():
    """The same in the closed loop (env -> act -> replay -> update) on Pendulum, ~150 updates each.
    Float differences of the batched matmul are amplified by the loop over time, hence the looser
    tolerance and the shorter horizon than the open-loop test above."""
    cfg = load_config("pendulum", learning_starts=100, hidden=32).replace(seeds=[3])
    groups = [{"lr": 1e-3, "gamma": 0.9, "batch_size": 32}, {"lr": 5e-3, "gamma": 0.6, "batch_size": 16},
              {"lr": 1e-3, "gamma": 0.8, "batch_size": 64}]
    specs = agent_specs(cfg, variants=("tsc",), groups=groups)
    specs[1].seed = 11
    together = Trainer(cfg, specs, [make_env(cfg, True) for _ in specs])
    together.run(max_steps=250)
    assert together.updates.tolist() == [151, 151, 151]
    for i, spec in enumerate(specs):
        alone = Trainer(cfg, [spec], [make_env(cfg, True)])
        alone.run(max_steps=250)
        for p_b, p_a in zip(together.agent.actor + together.agent.critic, alone.agent.actor + alone.agent.critic):
            assert torch.allclose(p_b[i], p_a[0], atol=1e-3), f"agent {i} drifted from its solo run"


def test_learns_pendulum_a_little():
    """Learning, not just running: 15 episodes of Pendulum beat the untrained actor clearly."""
    cfg = load_config("pendulum", episodes=15, seeds=[0], learning_starts=200)
    env = make_env(cfg, True)
    trainer = Trainer(cfg, agent_specs(cfg), [env])
    before = trainer.evaluate()[0]["return"]
    records = trainer.run()
    after = trainer.evaluate()[0]["return"]
    assert len(records) == 15
    assert after > before + 300, (before, after)


def test_checkpoint_resume_continues(tmp_path):
    cfg = load_config("pendulum", episodes=2, seeds=[0, 1], learning_starts=50)
    ckpt = tmp_path / "run.pt"
    t1 = Trainer(cfg, agent_specs(cfg), [make_env(cfg, True) for _ in range(2)])
    t1.run(checkpoint=ckpt)
    t2 = Trainer(cfg.replace(episodes=3), agent_specs(cfg), [make_env(cfg, True) for _ in range(2)])
    t2.load(ckpt)
    assert torch.equal(t2.agent.actor[0], t1.agent.actor[0].detach())
    assert len(t2.records) == 4
    t2.run()
    assert t2.episode.tolist() == [3, 3] and len(t2.records) == 6
    assert t2.total_steps.tolist() == [600, 600]


def test_config_every_field_overridable_from_cli():
    ap = argparse.ArgumentParser()
    add_config_args(ap, default_config="exp1")
    args = ap.parse_args(["--actor-lr", "0.005", "--seeds", "4", "5", "--tsc", "false", "--hidden", "64"])
    cfg = config_from_args(args)
    assert cfg.actor_lr == 0.005 and cfg.seeds == [4, 5] and cfg.tsc is False and cfg.hidden == 64
    assert cfg.memory_capacity == 80000 and cfg.tau == 0.01        # Table 2 from exp1.toml
    exp2 = load_config("exp2")
    assert (exp2.tau, exp2.memory_capacity, exp2.episodes, exp2.batch_size) == (0.001, 15000, 500, 32)
    with pytest.raises(FileNotFoundError):
        load_config("no_such_config")
