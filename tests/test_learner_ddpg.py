"""DDPG machinery of the learner: OU noise, replay, eq. 3 target, actor gradient, soft update,
batched agents against single agents and against a textbook torch DDPG."""
from __future__ import annotations

import argparse

import numpy as np
import pytest
import scipy.stats
import torch

from conftest import straight_and_loaded
from learning.config import CONFIG_DIR, add_config_args, config_from_args, load_config
from learning.batched import AgentParams, OUNoise, Replay, agent_streams
from learning.ddpg import BatchedDDPG
from bench.reference_ddpg import PlainDDPG
from learning.train import Trainer, agent_specs, env_kwargs, make_env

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
    from learning.batched import Batch
    return Batch(obs, act, rew, nxt, done, torch.full((n, b, 1), 1.0 / b))


# ---- OU noise (eq. 5) ------------------------------------------------------------------------

def test_ou_noise_statistics():
    """Mean, std, lag-1 autocorrelation and independence of the discretised OU process (an AR(1)
    with a = 1 - theta dt), each within 4 standard errors of ITS estimator for this many
    autocorrelated samples (fixed seeds, so the check is deterministic; 4 SE is what a correct
    process passes with any seed, and what a wrong theta, sigma or a shared rng fails)."""
    theta, sigma, steps, burn = 0.15, 0.3, 40000, 1000
    ou = OUNoise([np.random.default_rng(1), np.random.default_rng(2)], 2, theta=theta, sigma=sigma)
    xs = np.stack([ou.sample() for _ in range(steps)])[burn:]       # (T, agents, dims), burn-in dropped
    n, a = len(xs), 1 - theta
    expected_std = sigma / np.sqrt(1 - a ** 2)
    assert np.allclose(ou.stationary_std(), expected_std)
    # Standard errors of the estimators over an AR(1) series of n samples (Bartlett's formulas):
    se_mean = expected_std * np.sqrt((1 + a) / ((1 - a) * n))              # sample mean
    se_std_rel = np.sqrt((1 + a ** 2) / ((1 - a ** 2) * 2 * n))             # sample std, relative
    se_lag1 = np.sqrt((1 - a ** 2) / n)                                     # lag-1 autocorrelation
    se_cross = np.sqrt((1 + a ** 2) / ((1 - a ** 2) * n))                   # corr of two independent AR(1)
    assert se_mean < 0.02 * expected_std and se_std_rel < 0.01              # the bounds below are tight
    assert np.abs(xs.mean(axis=0)).max() < 4 * se_mean
    assert np.abs(xs.std(axis=0) / expected_std - 1).max() < 4 * se_std_rel
    for i in range(2):
        for j in range(2):
            x = xs[:, i, j]
            assert np.corrcoef(x[:-1], x[1:])[0, 1] == pytest.approx(a, abs=4 * se_lag1)
    # independent agents and dimensions
    assert abs(np.corrcoef(xs[:, 0, 0], xs[:, 1, 0])[0, 1]) < 4 * se_cross
    assert abs(np.corrcoef(xs[:, 0, 0], xs[:, 0, 1])[0, 1]) < 4 * se_cross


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
    draws = 2000
    for _ in range(draws):
        b = rp.sample(np.array([32, 8]), both)
        np.add.at(counts, b.obs[0, :, 0].int().numpy(), 1)      # repeats within a batch count too
        # transitions stay whole: reward and next state belong to the sampled state
        assert torch.equal(b.rew[0, :, 0], b.obs[0, :, 0])
        assert torch.equal(b.next_obs[0], b.obs[0] + 1)
        assert b.weight[1, :8].sum().item() == pytest.approx(1.0) and b.weight[1, 8:].sum().item() == 0.0
    assert counts[:30].sum() == 0                          # overwritten ones are gone
    # Uniform over the 50 stored: N = 64000 draws, each slot binomial(N, 1/50) with a relative
    # standard error of sqrt((1 - p) / (N p)) = 2.8 %. Every slot within 4.5 SE (13 %; 50 slots
    # exceed it by chance with p < 4e-4), and the whole histogram passes a chi-square test.
    n_draws, p = draws * 32, 1 / 50
    assert counts[30:].sum() == n_draws
    rel_se = np.sqrt((1 - p) / (n_draws * p))
    assert np.abs(counts[30:] / (n_draws * p) - 1).max() < 4.5 * rel_se
    assert scipy.stats.chisquare(counts[30:]).pvalue > 1e-3


def test_replay_masked_agent_draws_nothing():
    rngs = [np.random.default_rng(0), np.random.default_rng(0)]
    rp = Replay(rngs, 10, 1, 1)
    for t in range(10):
        rp.add(np.array([True, True]), np.full((2, 1), t), np.zeros((2, 1)), np.zeros(2), np.zeros((2, 1)), np.zeros(2))
    before = rngs[1].bit_generator.state
    rp.sample(np.array([4, 4]), np.array([True, False]))
    assert rngs[1].bit_generator.state == before


def test_a_draw_made_before_the_add_is_the_draw_sample_makes_after_it():
    """The Trainer draws a turn's mini-batch indices before the step it stores (to update while the
    twin steps): those must be sample()'s own draws after that add, before and after the ring wraps,
    and next_slot_readers must name exactly the agents that drew the slot the add writes."""
    def filled(k):
        rp = Replay([np.random.default_rng(7), np.random.default_rng(8)], 12, 1, 1)
        for t in range(k):
            rp.add(np.array([True, t % 3 > 0]), np.full((2, 1), t), np.zeros((2, 1)), np.zeros(2),
                   np.zeros((2, 1)), np.zeros(2))
        return rp
    bs, both = np.array([6, 3]), np.array([True, True])
    seen = np.zeros(2, dtype=int)
    for k in (1, 2, 5, 11, 12, 13, 30):                       # from nearly empty to wrapped twice
        early, late = filled(k), filled(k)
        index = early.draw(bs, both, early.next_sizes(both))
        readers = early.next_slot_readers(index, bs, both)
        slots = early.ptr.copy()
        late.add(both, np.full((2, 1), 99.0), np.zeros((2, 1)), np.zeros(2), np.zeros((2, 1)), np.zeros(2))
        batch = late.sample(bs, both)
        early.add(both, np.full((2, 1), 99.0), np.zeros((2, 1)), np.zeros(2), np.zeros((2, 1)), np.zeros(2))
        assert torch.equal(early.gather(index, bs, both).obs, batch.obs), k
        for i in range(2):
            reads_new = bool((batch.obs[i, :bs[i], 0] == 99.0).any())   # the row that add wrote
            assert readers[i] == reads_new == (slots[i] in index[i, :bs[i]].tolist()), (k, i)
            seen[i] += readers[i]
        assert not early.next_slot_readers(index, bs, np.array([False, False])).any()
    assert seen.all()                                          # both answers were met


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


# A masked agent is untouched by an update: tests/test_algorithms.py, for every algorithm.


def test_stacked_adams_sqrt_floor_changes_no_bit():
    """StackedAdam roots max(v, floor) for speed (sqrt of a 0 is slow on the CPU): over moments of every
    size, 0 and denormals included, and gradients that vanish, the weights are bit for bit Adam's
    formula with a plain sqrt, from step 1 on (where the bias correction makes the floor weigh most)."""
    from learning.batched import StackedAdam
    gen = torch.Generator().manual_seed(3)
    mags = torch.logspace(-30, 1, 4000)                # gradients whose squares span 0, denormals, normals
    g_all = torch.cat([torch.zeros(500), mags * torch.randn(4000, generator=gen)]).view(1, -1).repeat(2, 1)
    w = torch.randn(2, g_all.shape[1], generator=gen)
    lr = torch.tensor([1e-3, 1e-4])
    opt = StackedAdam([w], lr.clone())
    ref, m, v = w.clone(), torch.zeros_like(w), torch.zeros_like(w)
    b1, b2, eps = 0.9, 0.999, 1e-8
    for step in range(1, 301):
        g = g_all * (0.0 if step > 150 else 1.0)       # then no gradient: v decays through the denormals
        opt.step([g], torch.ones(2))
        m.lerp_(g, 1 - b1)
        v.mul_(b2).addcmul_(g, g, value=1 - b2)
        t = torch.full((2, 1), float(step))
        delta = (lr.view(-1, 1) / (1 - b1 ** t)) * m / (v.sqrt() / (1 - b2 ** t).sqrt() + eps)
        ref -= delta
        # the steps themselves: a tiny moment's step is far below its weight's ulp
        assert torch.equal(opt._delta, delta), f"step {step}: {(opt._delta != delta).sum()} steps differ"
        assert torch.equal(w, ref), f"step {step}: {(w != ref).sum()} weights differ"
    assert bool((v == 0).any()) and bool(((v > 0) & (v < opt.sqrt_floor)).any())


def test_agent_streams_are_independent_and_repeatable():
    a, b = agent_streams(7), agent_streams(7)
    assert a[0].random() == b[0].random() and a[2] == b[2]
    assert agent_streams(7)[0].random() != agent_streams(8)[0].random()


# ---- many agents at once ---------------------------------------------------------------------

# Batched agents == solo agents in open loop: tests/test_algorithms.py, for every algorithm.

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


def _learning_state(t: Trainer) -> dict:
    """Everything a resumed run must carry on with: weights, targets, Adam moments and step counts,
    replay memory (contents, pointers, sampling rng), OU noise (state, sigma, rng), counters."""
    ag, rp = t.agent.state_dict(), t.replay.state_dict()
    out = {f"{k}{j}": p for k in ("actor", "critic", "actor_target", "critic_target") for j, p in enumerate(ag[k])}
    for k in ("actor_opt", "critic_opt"):
        out.update({f"{k}.m{j}": p for j, p in enumerate(ag[k]["m"])})
        out.update({f"{k}.v{j}": p for j, p in enumerate(ag[k]["v"])})
        out[f"{k}.step"] = ag[k]["step"]
    out.update({f"replay.{k}": rp[k] for k in ("obs", "act", "rew", "next_obs", "done")})
    out.update({f"replay.{k}": torch.from_numpy(rp[k]) for k in ("ptr", "size")})
    out.update({"noise.x": torch.from_numpy(t.noise.x), "noise.sigma": torch.from_numpy(t.noise.sigma),
                "episode": torch.from_numpy(t.episode), "total_steps": torch.from_numpy(t.total_steps),
                "updates": torch.from_numpy(t.updates)})
    return out


def test_resume_on_the_twin_after_two_episodes_equals_three_straight(tmp_path):
    """On the twin (exp2, the TSC reward's terms in every record; tests/test_algorithms.py resumes
    each algorithm on Pendulum): 2 episodes, checkpoint, a fresh process-like Trainer resumes for 1 more == 3 episodes straight,
    bit for bit: every tensor of the learning state, both rng streams and every episode's return."""
    cfg = load_config("exp2", episodes=3, seeds=[0, 1], max_episode_steps=30, learning_starts=20, hidden=16)

    def trainer(c):
        return Trainer(c, agent_specs(c), [make_env(c, True) for _ in c.seeds])

    straight, resumed = straight_and_loaded(cfg, trainer, tmp_path / "run.pt")
    assert len(resumed.records) == 4
    resumed.run()
    assert straight.updates.tolist() == [71, 71]          # 90 steps, an update at each of steps 20..90
    a, b = _learning_state(straight), _learning_state(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs after resume"
    for x, y in zip(straight.noise.rngs + straight.replay.rngs, resumed.noise.rngs + resumed.replay.rngs):
        assert x.bit_generator.state == y.bit_generator.state
    assert [(r.agent, r.episode, r.episode_return, r.reward_terms) for r in straight.records] == \
        [(r.agent, r.episode, r.episode_return, r.reward_terms) for r in resumed.records]
    # and the checkpoint is not a no-op: a run that did NOT resume differs
    fresh = trainer(cfg.replace(episodes=1))
    fresh.run()
    assert not torch.equal(_learning_state(fresh)["actor0"], a["actor0"])


def test_resume_refuses_a_checkpoint_of_other_agents(tmp_path):
    cfg = load_config("pendulum", episodes=1, seeds=[0], max_episode_steps=10, learning_starts=5, hidden=8)
    t = Trainer(cfg, agent_specs(cfg), [make_env(cfg, True)])
    t.run(checkpoint=tmp_path / "run.pt")
    other = cfg.replace(seeds=[1])
    with pytest.raises(ValueError, match="other agents"):
        Trainer(other, agent_specs(other), [make_env(other, True)]).load(tmp_path / "run.pt")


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


def test_tsc_lambda_eta_eps_come_from_the_learner_config(tmp_path):
    """λ, η and ε of the TSC reward (eq. 16) are learner settings: TOML and flags reach the env's reward;
    unset, the task file's values stand."""
    from twin.contract import step_info
    from twin.tsc import TSCReward, tsc_reward

    def wrapper(env):
        while not isinstance(env, TSCReward):
            env = env.env
        return env

    default = wrapper(make_env(load_config("exp2"), True))
    assert (default.lam, default.eps, default.eta.tolist()) == (20.0, 0.1, [1.0] * 6)   # steer_left_30.json
    toml = tmp_path / "mine.toml"
    toml.write_text((CONFIG_DIR / "exp2.toml").read_text() + "tsc_lambda = 3.5\n")
    assert wrapper(make_env(load_config(str(toml)), True)).lam == 3.5
    ap = argparse.ArgumentParser()
    add_config_args(ap)
    cfg = config_from_args(ap.parse_args(["--config", str(toml), "--tsc-lambda", "2", "--tsc-eta", "1", "2", "1",
                                          "1", "1", "3", "--tsc-eps", "0.5"]))
    assert (cfg.tsc_lambda, cfg.tsc_eta, cfg.tsc_eps) == (2.0, [1.0, 2.0, 1.0, 1.0, 1.0, 3.0], 0.5)
    env = make_env(cfg, True)
    w = wrapper(env)
    assert (w.lam, w.eps, w.eta.tolist()) == (2.0, 0.5, [1.0, 2.0, 1.0, 1.0, 1.0, 3.0])
    env.reset(seed=0)
    a = np.radians([1.0, -0.5, 0.2, 0.0, 0.3, -1.0])
    _, r, _, _, info = env.step(a)
    si = step_info(info)
    assert si.reward_terms["r3"] == tsc_reward(a, w.reference[0], [1, 2, 1, 1, 1, 3], 2.0, "abs", 0.5)
    assert r == si.reward_terms["r1"] + si.reward_terms["r2"] + si.reward_terms["r3"]
    # vanilla agents get no TSC settings at all
    assert "tsc_lambda" not in env_kwargs(cfg, False)
    with pytest.raises(ValueError, match="tsc_eps must be > 0"):
        make_env(cfg.replace(tsc_eps=0.0), True)
