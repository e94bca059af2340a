"""The demo-using baselines beside TSC (learning/from_demo.py): the demo played as transitions,
DDPGfD's update against a textbook one, the Q-filter, BC pretraining, and a Trainer that resumes
bit for bit with a demo memory."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.reference_ddpg import PlainDDPG
from conftest import straight_and_loaded
from learning.config import load_config
from learning.batched import AgentParams, Batch
from learning.ddpg import BatchedDDPG
from learning.from_demo import BatchedDDPGfD, DemoReplay, demo_transitions, joined, pretrain_bc
from learning.train import Trainer, agent_specs, config_demo, make_env
from twin.demo import resolve_demo

torch.set_num_threads(1)


def test_the_demo_played_through_the_env_follows_it_and_turns_the_wheel():
    """Each action is the increment towards the demo's sample for that step (eq. 7), within the bound;
    the oracle demo, played so, turns the wheel to its 30 deg with the palms on the grips."""
    cfg = load_config("exp2")
    env = make_env(cfg, False)
    d = demo_transitions(env, config_demo(cfg))
    base = env.unwrapped
    ref = resolve_demo(config_demo(cfg), base.joint_names).resample(base.steps)
    assert len(d) == base.steps and d.obs.shape == (200, 10) and d.act.shape == (200, 6)
    assert np.abs(d.act).max() <= base.max_step + 1e-12
    # the commanded angles are the running sum of the actions; where no step was clipped they are the demo's
    theta = np.cumsum(d.act, axis=0)
    unclipped = np.abs(np.diff(np.vstack([np.zeros(6), ref]), axis=0)).max(axis=1) < base.max_step
    assert unclipped.mean() > 0.5
    assert np.allclose(theta[unclipped], ref[unclipped], atol=1e-6)
    # the transitions chain (s' of one step is s of the next) and carry the env's own rewards
    assert np.array_equal(d.next_obs[:-1], d.obs[1:])
    env2 = make_env(cfg, False)
    env2.reset(seed=0)
    rewards = [env2.step(a)[1] for a in d.act]
    assert np.array_equal(np.array(rewards), d.rew)
    assert abs(d.final_info["wheel_deg"] - 30.0) < 1.0 and d.final_info["palm_dist_m"] < 0.01


def test_demo_transitions_refuse_an_env_that_is_not_the_bhr_twin():
    import gymnasium as gym
    with pytest.raises(TypeError, match="BHR twin env"):
        demo_transitions(gym.make("Pendulum-v1"), config_demo(load_config("exp2")))


def random_tuple(g, b, obs_dim=3, act_dim=2):
    return (torch.randn(b, obs_dim, generator=g), torch.rand(b, act_dim, generator=g) * 2 - 1,
            torch.randn(b, 1, generator=g), torch.randn(b, obs_dim, generator=g),
            (torch.rand(b, 1, generator=g) < 0.1).float())


def as_batch(t, b_rows=None):
    b = len(t[0]) if b_rows is None else b_rows
    return Batch(*(x[None] for x in t), torch.full((1, len(t[0]), 1), 1.0 / b))


def test_ddpgfd_update_matches_a_textbook_one_over_200_updates():
    """BatchedDDPGfD (N=1) == nn.Linear + torch.optim.Adam with the mixed batch and the Q-filtered BC
    loss written out (bench/reference_ddpg.PlainDDPG.update_fd), update by update."""
    hp = AgentParams.uniform([0], actor_lr=1e-3, critic_lr=2e-3, gamma=0.9, tau=0.01)
    agent = BatchedDDPGfD(3, 2, -np.ones(2), np.ones(2), 16, hp, bc_weight=2.0)
    plain = PlainDDPG(3, 2, 16, actor_lr=1e-3, critic_lr=2e-3, gamma=0.9, tau=0.01)
    plain.load_from_stack(agent.actor, agent.critic, 0)
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        batch, demo = random_tuple(g, 32), random_tuple(g, 8)
        closs, aloss = agent.update(as_batch(batch), np.array([True]), demo=as_batch(demo))
        pc, pa = plain.update_fd(batch, demo, bc_weight=2.0)
        assert closs[0] == pytest.approx(pc, rel=1e-3, abs=1e-5)
        assert aloss[0] == pytest.approx(pa, rel=1e-3, abs=1e-5)
    assert torch.allclose(agent.actor[0][0], plain.actor[0].weight.T, atol=1e-4)
    assert torch.allclose(agent.critic[2][0], plain.critic[2].weight.T, atol=1e-4)
    assert torch.allclose(agent.actor_target[2][0], plain.actor_target[2].weight.T, atol=1e-4)


def test_the_q_filter_keeps_only_demo_actions_the_critic_rates_higher():
    """The filter is open exactly on the rows where the critic rates the demo's action above π(s) (its
    effect on the update is in the textbook test above); the error is in units of the bound."""
    hp = AgentParams.uniform([0, 1])
    agent = BatchedDDPGfD(3, 2, -np.ones(2), np.ones(2), 16, hp)
    g = torch.Generator().manual_seed(1)
    d = as_batch(random_tuple(g, 64))
    d = Batch(*(torch.cat([x, x]) for x in (d.obs, d.act, d.rew, d.next_obs, d.done, d.weight)))
    err, keep = agent.bc_error(d)
    pi = agent.pi(agent.actor, d.obs)
    q_demo, q_pi = agent.q(agent.critic, d.obs, d.act), agent.q(agent.critic, d.obs, pi)
    assert torch.equal(keep, (q_demo > q_pi).float())
    assert 0 < keep.mean() < 1                     # an untrained critic prefers either, row by row
    assert torch.allclose(err, (pi - d.act).square().sum(-1, keepdim=True))   # bound 1: plain squared error


def test_joined_batch_weights_every_row_alike_and_masks_agents_without_a_demo():
    g = torch.Generator().manual_seed(2)
    b = Batch(*(torch.stack([x, x]) for x in random_tuple(g, 32)), torch.full((2, 32, 1), 1 / 32))
    d = Batch(*(torch.stack([x, x]) for x in random_tuple(g, 8)),
              torch.tensor([1 / 8, 0.0]).view(2, 1, 1).expand(2, 8, 1).clone())    # agent 1: no demo
    j = joined(b, d)
    assert j.obs.shape == (2, 40, 3)
    assert torch.allclose(j.weight[0], torch.full((40, 1), 1 / 40))
    assert torch.allclose(j.weight[1, :32], torch.full((32, 1), 1 / 32)) and float(j.weight[1, 32:].abs().sum()) == 0


def test_bc_pretraining_makes_the_actor_play_the_demo_and_leaves_other_agents_alone():
    """After pretraining the actor's action at each demo state is the demo's, to a few % of the bound;
    an agent without a demo keeps its weights."""
    cfg = load_config("exp2", hidden=64)
    env = make_env(cfg, False)
    d = demo_transitions(env, config_demo(cfg))
    hp = AgentParams.uniform([0, 1])
    agent = BatchedDDPG(10, 6, env.action_space.low, env.action_space.high, 64, hp)
    before = [p[1].detach().clone() for p in agent.actor]
    mem = DemoReplay([np.random.default_rng(0), np.random.default_rng(1)], [d, None], 0.01, 10, 6)
    first = pretrain_bc(agent, mem, 1, 32)
    last = pretrain_bc(agent, mem, 1500, 32)
    assert last[1] == 0.0 and last[0] < first[0] / 20
    pi = agent.act(np.stack([d.obs, d.obs]).reshape(2, -1, 10)[:, 0])   # the first state, both agents
    assert np.abs(pi[0] - d.act[0]).max() < 0.1 * env.action_space.high[0]
    x = torch.as_tensor(d.obs, dtype=torch.float32)[None].expand(2, -1, -1)
    err = ((agent.pi(agent.actor, x)[0] - torch.as_tensor(d.act, dtype=torch.float32)) /
           float(env.action_space.high[0])).abs().mean()
    assert float(err.detach()) < 0.1
    for p, f in zip(agent.actor, before):
        assert torch.equal(p[1].detach(), f)
    assert torch.equal(agent.actor_target[0][0], agent.actor[0][0].detach())


@pytest.mark.parametrize("kind", ["fd", "bc"])
def test_trainer_with_a_demo_memory_resumes_bit_for_bit(tmp_path, kind):
    """2 episodes + checkpoint + resume 1 == 3 straight, with fd's demo draws and bc's pretraining in
    the state; and the demo changes the learning (a run without it differs)."""
    cfg = load_config("exp2", episodes=3, seeds=[0, 1], max_episode_steps=30, learning_starts=20, hidden=16,
                      demo_learning=kind, bc_pretrain_steps=50, tsc=False)

    def trainer(c):
        return Trainer(c, agent_specs(c, ("vanilla",)), [make_env(c, False) for _ in c.seeds])

    straight, resumed = straight_and_loaded(cfg, trainer, tmp_path / "run.pt")
    resumed.run()
    for a, b in zip(straight.agent.actor + straight.agent.critic, resumed.agent.actor + resumed.agent.critic):
        assert torch.equal(a, b)
    assert [r.episode_return for r in straight.records] == [r.episode_return for r in resumed.records]
    plain = trainer(cfg.replace(demo_learning=""))
    plain.run()
    assert not torch.equal(plain.agent.actor[0], straight.agent.actor[0])


def test_demo_learning_is_ddpgs_only():
    with pytest.raises(ValueError, match="built for ddpg"):
        load_config("exp2", algo="td3", demo_learning="fd")
