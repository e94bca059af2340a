"""TD3 and SAC in the batched framework, checked the way DDPG is (tests/test_learner_ddpg.py):
one batched update against a textbook single-agent torch implementation written here (nn.Linear,
torch.optim.Adam, torch.distributions), masked agents untouched, each algorithm's own mechanism
(TD3's delayed actor, SAC's temperature), and the Trainer with --algo td3 / sac with and without
TSC. Batched agents equal to solo agents, and resuming bit for bit, are every algorithm's promise:
tests/test_algorithms.py checks them for all three."""
from __future__ import annotations

import argparse
import copy
import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.distributions import AffineTransform, Normal, TanhTransform

from learning.config import add_config_args, config_from_args, load_config
from learning.batched import AgentParams, GaussianNoise, Replay, agent_streams, agent_update_rng
from learning.sac import BatchedSAC
from learning.td3 import BatchedTD3
from learning.train import Trainer, agent_specs, make_env

torch.set_num_threads(1)

# Three agents that differ in everything per-agent: seed, learning rates, discount, tau, batch size.
SEEDS, LRS, GAMMAS, TAUS, BATCHES = [3, 11, 4], [1e-3, 5e-3, 2e-3], [0.9, 0.6, 0.99], [0.01, 0.05, 0.005], [32, 16, 24]
OBS, ACT, HID = 3, 2, 16
LOW, HIGH = np.array([-2.0, -1.0]), np.array([2.0, 3.0])        # asymmetric: scale and offset both matter
ALGOS = {"td3": BatchedTD3, "sac": BatchedSAC}
# Adam's eps for the update-by-update comparison with the textbook. With the default 1e-8, a gradient
# component of ~1e-9 (there is one among the 80 weights of a critic layer here) turns float rounding
# of 1e-12 in the gradient into a 1e-6 difference of the step (lr g / (|g| + eps) is steep there);
# with 1e-3 in both, the step is smooth in g and the comparison can be tight (1e-6).
EPS = 1e-3


def hp(idx) -> AgentParams:
    pick = lambda v, dt=float: np.array([v[i] for i in idx], dtype=dt)  # noqa: E731
    return AgentParams([SEEDS[i] for i in idx], pick(LRS), pick(LRS) * 2, pick(GAMMAS), pick(TAUS),
                       pick(BATCHES, np.int64))


def make(algo: str, idx=(0, 1, 2), **kw):
    return ALGOS[algo](OBS, ACT, LOW, HIGH, HID, hp(idx), **kw)


def replay_for(idx, steps: int = 120) -> tuple[Replay, list[np.random.Generator]]:
    """Per-agent memories of random transitions from the agent's own data stream (seed 100 + i)."""
    rp = Replay([agent_streams(SEEDS[i])[1] for i in idx], 500, OBS, ACT)
    data = [np.random.default_rng(100 + i) for i in idx]
    for _ in range(steps):
        feed(rp, data)
    return rp, data


def feed(rp: Replay, data: list[np.random.Generator]) -> None:
    rows = [(g.normal(size=OBS), g.uniform(LOW, HIGH), g.normal(), g.normal(size=OBS), float(g.random() < 0.05))
            for g in data]
    rp.add(np.ones(len(data), dtype=bool), *(np.array([r[k] for r in rows]) for k in range(5)))


def linear_stack(layer: nn.Linear) -> list[torch.Tensor]:
    """An nn.Linear in the stack's (in, out) / (1, out) layout."""
    return [layer.weight.detach().T, layer.bias.detach()[None]]


def set_linear(layer: nn.Linear, w: torch.Tensor, b: torch.Tensor) -> None:
    with torch.no_grad():
        layer.weight.copy_(w.T)
        layer.bias.copy_(b[0])


def mlp_net(fan_in: int, fan_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(fan_in, HID), nn.ReLU(), nn.Linear(HID, fan_out))


def set_mlp(net: nn.Sequential, params: list[torch.Tensor]) -> None:
    set_linear(net[0], params[0], params[1])
    set_linear(net[2], params[2], params[3])


def mlp_stack(net: nn.Sequential) -> list[torch.Tensor]:
    return linear_stack(net[0]) + linear_stack(net[2])


def agent_params(stack: list[torch.Tensor], i: int) -> list[torch.Tensor]:
    return [p[i].detach() for p in stack]


# ---- the textbook single agents --------------------------------------------------------------

class TextbookTD3:
    """Fujimoto et al. 2018, Algorithm 1, for one agent, as CleanRL's td3_continuous_action.py writes
    it: nn.Linear nets, one Adam over both critics, actor and targets every policy_delay-th update."""

    def __init__(self, i: int, lr: float, gamma: float, tau: float, policy_delay=2, target_noise=0.2, noise_clip=0.5):
        self.actor, self.q1, self.q2 = mlp_net(OBS, ACT), mlp_net(OBS + ACT, 1), mlp_net(OBS + ACT, 1)
        self.actor_t, self.q1_t, self.q2_t = (copy.deepcopy(m) for m in (self.actor, self.q1, self.q2))
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, eps=EPS)
        self.q_opt = torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()), lr=2 * lr, eps=EPS)
        self.gamma, self.tau, self.d, self.sigma, self.c = gamma, tau, policy_delay, target_noise, noise_clip
        self.scale = torch.tensor((HIGH - LOW) / 2, dtype=torch.float32)
        self.offset = torch.tensor((HIGH + LOW) / 2, dtype=torch.float32)
        self.low, self.high = torch.tensor(LOW, dtype=torch.float32), torch.tensor(HIGH, dtype=torch.float32)
        self.rng = agent_update_rng(SEEDS[i])          # the agent's own update stream, fresh
        self.it = 0

    def load(self, agent: BatchedTD3, i: int) -> None:
        n = agent.n
        for net, tgt, stack, j in ((self.actor, self.actor_t, agent.actor, i), (self.q1, self.q1_t, agent.critic, i),
                                   (self.q2, self.q2_t, agent.critic, n + i)):
            set_mlp(net, agent_params(stack, j))
            set_mlp(tgt, agent_params(stack, j))

    def pi(self, net, s):
        return torch.tanh(net(s)) * self.scale + self.offset

    def update(self, s, a, r, s2, d) -> tuple[float, float | None]:
        eps = torch.as_tensor(self.rng.standard_normal((len(s), ACT)), dtype=torch.float32)
        with torch.no_grad():
            noise = (eps * self.sigma).clamp(-self.c, self.c) * self.scale
            a2 = (self.pi(self.actor_t, s2) + noise).clamp(self.low, self.high)
            x2 = torch.cat([s2, a2], -1)
            y = r + self.gamma * (1 - d) * torch.min(self.q1_t(x2), self.q2_t(x2))
        x = torch.cat([s, a], -1)
        q_loss = nn.functional.mse_loss(self.q1(x), y) + nn.functional.mse_loss(self.q2(x), y)
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        self.it += 1
        actor_loss = None
        if self.it % self.d == 0:
            loss = -self.q1(torch.cat([s, self.pi(self.actor, s)], -1)).mean()
            self.actor_opt.zero_grad()
            loss.backward()
            self.actor_opt.step()
            actor_loss = loss.item()
            with torch.no_grad():
                for net, tgt in ((self.actor, self.actor_t), (self.q1, self.q1_t), (self.q2, self.q2_t)):
                    for p, t in zip(net.parameters(), tgt.parameters()):
                        t.mul_(1 - self.tau).add_(self.tau * p)
        return q_loss.item(), actor_loss

    def stacks(self) -> dict:
        return {k: mlp_stack(getattr(self, k)) for k in ("actor", "q1", "q2", "actor_t", "q1_t", "q2_t")}


def td3_stacks(agent: BatchedTD3, i: int) -> dict:
    n = agent.n
    return {"actor": agent_params(agent.actor, i), "q1": agent_params(agent.critic, i),
            "q2": agent_params(agent.critic, n + i), "actor_t": agent_params(agent.actor_target, i),
            "q1_t": agent_params(agent.critic_target, i), "q2_t": agent_params(agent.critic_target, n + i)}


class TextbookSAC:
    """Haarnoja et al. 2018b, Algorithm 1, for one agent: a Gaussian actor with mean and log-std
    heads, tanh-squashed with torch.distributions' Jacobians, twin critics with targets, log alpha
    with its own Adam (CleanRL's sac_continuous_action.py, with the update order of softlearning); log pi
    and the entropy in the normalised action space [-1, 1], as Stable-Baselines3 has them."""

    def __init__(self, i: int, lr: float, gamma: float, tau: float, alpha: float = 1.0, autotune: bool = True):
        self.trunk, self.mean, self.log_std = nn.Linear(OBS, HID), nn.Linear(HID, ACT), nn.Linear(HID, ACT)
        self.q1, self.q2 = mlp_net(OBS + ACT, 1), mlp_net(OBS + ACT, 1)
        self.q1_t, self.q2_t = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        actor = [*self.trunk.parameters(), *self.mean.parameters(), *self.log_std.parameters()]
        self.actor_opt = torch.optim.Adam(actor, lr=lr, eps=EPS)
        self.q_opt = torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()), lr=2 * lr, eps=EPS)
        self.log_alpha = torch.tensor(math.log(alpha), requires_grad=True)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=2 * lr, eps=EPS)
        self.gamma, self.tau, self.autotune, self.target_entropy = gamma, tau, autotune, -float(ACT)
        self.squash = TanhTransform()
        self.to_bounds = AffineTransform(torch.tensor((HIGH + LOW) / 2, dtype=torch.float32),
                                         torch.tensor((HIGH - LOW) / 2, dtype=torch.float32))
        self.rng = agent_update_rng(SEEDS[i])

    def load(self, agent: BatchedSAC, i: int) -> None:
        n, (w1, b1, w2, b2) = agent.n, agent_params(agent.actor, i)
        set_linear(self.trunk, w1, b1)
        set_linear(self.mean, w2[:, :ACT], b2[:, :ACT])
        set_linear(self.log_std, w2[:, ACT:], b2[:, ACT:])
        for net, tgt, j in ((self.q1, self.q1_t, i), (self.q2, self.q2_t, n + i)):
            set_mlp(net, agent_params(agent.critic, j))
            set_mlp(tgt, agent_params(agent.critic, j))

    def sample(self, s, eps):
        h = torch.relu(self.trunk(s))
        mean, log_std = self.mean(h), self.log_std(h).clamp(-20, 2)
        u = mean + log_std.exp() * eps                                 # Normal(mean, std).rsample() with this eps
        y = self.squash(u)
        a = self.to_bounds(y)
        # log pi of the normalised action y = tanh(u) (Stable-Baselines3's): no to_bounds Jacobian (sac.py says why)
        logp = (Normal(mean, log_std.exp()).log_prob(u) - self.squash.log_abs_det_jacobian(u, y)).sum(-1, keepdim=True)
        return a, logp

    def draw(self, b: int) -> torch.Tensor:
        return torch.as_tensor(self.rng.standard_normal((b, ACT)), dtype=torch.float32)

    def update(self, s, a, r, s2, d) -> tuple[float, float]:
        alpha = self.log_alpha.exp().item()
        with torch.no_grad():
            a2, logp2 = self.sample(s2, self.draw(len(s)))
            x2 = torch.cat([s2, a2], -1)
            y = r + self.gamma * (1 - d) * (torch.min(self.q1_t(x2), self.q2_t(x2)) - alpha * logp2)
        x = torch.cat([s, a], -1)
        q_loss = nn.functional.mse_loss(self.q1(x), y) + nn.functional.mse_loss(self.q2(x), y)
        self.q_opt.zero_grad()
        q_loss.backward()
        self.q_opt.step()
        a_new, logp = self.sample(s, self.draw(len(s)))
        xn = torch.cat([s, a_new], -1)
        actor_loss = (alpha * logp - torch.min(self.q1(xn), self.q2(xn))).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        if self.autotune:
            alpha_loss = (-self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad()
            alpha_loss.backward()
            self.alpha_opt.step()
        with torch.no_grad():
            for net, tgt in ((self.q1, self.q1_t), (self.q2, self.q2_t)):
                for p, t in zip(net.parameters(), tgt.parameters()):
                    t.mul_(1 - self.tau).add_(self.tau * p)
        return q_loss.item(), actor_loss.item()

    def stacks(self) -> dict:
        actor = linear_stack(self.trunk) + [torch.cat([self.mean.weight.T, self.log_std.weight.T], 1).detach(),
                                            torch.cat([self.mean.bias, self.log_std.bias])[None].detach()]
        return {"actor": actor, "log_alpha": [self.log_alpha.detach().view(1, 1)],
                **{k: mlp_stack(getattr(self, k)) for k in ("q1", "q2", "q1_t", "q2_t")}}


def sac_stacks(agent: BatchedSAC, i: int) -> dict:
    n = agent.n
    return {"actor": agent_params(agent.actor, i), "log_alpha": [agent.log_alpha[i].detach()],
            "q1": agent_params(agent.critic, i), "q2": agent_params(agent.critic, n + i),
            "q1_t": agent_params(agent.critic_target, i), "q2_t": agent_params(agent.critic_target, n + i)}


TEXTBOOK = {"td3": (TextbookTD3, td3_stacks), "sac": (TextbookSAC, sac_stacks)}


def assert_stacks_close(ours: dict, theirs: dict, atol: float, what: str) -> None:
    assert ours.keys() == theirs.keys()
    for k in ours:
        for j, (p, q) in enumerate(zip(ours[k], theirs[k])):
            assert p.shape == q.shape, f"{what}: {k}[{j}] shape"
            err = (p - q).abs().max().item()
            assert err <= atol, f"{what}: {k}[{j}] differs from the textbook by {err:.2e}"


# ---- (a) one batched update == the textbook agent's ---------------------------------------------

@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_batched_update_matches_textbook_single_agent(algo):
    """Three agents (own seeds, lr, gamma, tau, batch sizes; padded batch) updated together; each
    compared with a textbook agent given the same weights, the same rows and the same noise (its
    own update stream). TD3 twice: the second update is the delayed actor's and the targets'."""
    agent = make(algo)
    for opt in (agent.actor_opt, agent.critic_opt, getattr(agent, "alpha_opt", agent.actor_opt)):
        opt.eps = EPS
    cls, ours = TEXTBOOK[algo]
    plain = [cls(i, LRS[i], GAMMAS[i], TAUS[i]) for i in range(3)]
    for i, p in enumerate(plain):
        p.load(agent, i)
        assert_stacks_close(ours(agent, i), p.stacks(), 0.0, f"{algo} agent {i} before")
    rp, _ = replay_for(range(3))
    mask = np.ones(3, dtype=bool)
    for k in range(2 if algo == "td3" else 1):
        batch = rp.sample(hp(range(3)).batch_size, mask)
        closs, aloss = agent.update(batch, mask)
        for i, p in enumerate(plain):
            b = BATCHES[i]
            pc, pa = p.update(batch.obs[i, :b], batch.act[i, :b], batch.rew[i, :b], batch.next_obs[i, :b],
                              batch.done[i, :b])
            assert closs[i] == pytest.approx(pc, rel=1e-5, abs=1e-6)
            if pa is not None:
                assert aloss[i] == pytest.approx(pa, rel=1e-5, abs=1e-6)
            assert_stacks_close(ours(agent, i), p.stacks(), 1e-6, f"{algo} agent {i} after update {k + 1}")
            assert agent.rngs[i].bit_generator.state == p.rng.bit_generator.state     # same draws, same count
    assert (agent.critic_updates == 2).all() if algo == "td3" else agent.alpha[0] != 1.0


# (b) a masked agent is untouched, (c) batched agents == solo agents: tests/test_algorithms.py, for
# every algorithm.


# ---- (d) each algorithm's own mechanism -------------------------------------------------------

def test_td3_actor_and_targets_move_only_every_policy_delay_updates():
    agent = make("td3", policy_delay=3)
    rp, _ = replay_for(range(3))
    mask = np.ones(3, dtype=bool)
    for k in range(1, 10):
        actor = [p.detach().clone() for p in agent.actor + agent.actor_target + agent.critic_target]
        critic = [p.detach().clone() for p in agent.critic]
        agent.update(rp.sample(hp(range(3)).batch_size, mask), mask)
        moved = [not torch.equal(p, q) for p, q in zip(actor, agent.actor + agent.actor_target + agent.critic_target)]
        assert all(moved) if k % 3 == 0 else not any(moved), f"update {k}: actor/targets moved {moved}"
        assert all(not torch.equal(p, q) for p, q in zip(critic, agent.critic))       # critics: every update
    assert agent.actor_opt.step_count.view(-1).tolist() == [3.0] * 3
    # per agent: one that was masked for a turn keeps its own phase
    agent.update(rp.sample(hp(range(3)).batch_size, mask), np.array([True, False, True]))
    assert agent.critic_updates.tolist() == [10, 9, 10]


def test_sac_alpha_moves_towards_the_target_entropy():
    """Temperature (eq. 18): with the actor frozen, an agent whose policy is wider than the target
    entropy -act_dim lowers alpha, one that is narrower raises it; with autotune off alpha stays."""
    agent = make("sac", idx=(0, 1))
    with torch.no_grad():
        agent.actor[2][:] = 0.0                      # mean 0 and a constant log std per agent
        agent.actor[3][:] = 0.0                      # agent 0: sigma 1, entropy well above -2
        agent.actor[3][1, 0, ACT:] = -5.0            # agent 1: sigma 0.007, entropy far below -2
    agent.actor_opt.lr.zero_()                       # frozen actor: its entropy stays where it is
    rp, _ = replay_for(range(2))
    alphas = [agent.alpha.copy()]
    for _ in range(20):
        agent.update(rp.sample(hp(range(2)).batch_size, np.ones(2, dtype=bool)), np.ones(2, dtype=bool))
        alphas.append(agent.alpha.copy())
    alphas = np.array(alphas)
    assert (np.diff(alphas[:, 0]) < 0).all() and (np.diff(alphas[:, 1]) > 0).all(), alphas
    fixed = make("sac", idx=(0, 1), autotune=False, alpha=0.2)
    fixed.update(rp.sample(hp(range(2)).batch_size, np.ones(2, dtype=bool)), np.ones(2, dtype=bool))
    assert fixed.alpha == pytest.approx([0.2, 0.2])


def test_sac_act_is_the_squashed_mean_and_explore_samples_within_bounds():
    agent = make("sac", noise=GaussianNoise([np.random.default_rng(i) for i in range(3)], ACT, 1.0))
    obs = np.random.default_rng(0).normal(size=(3, OBS))
    with torch.no_grad():
        mean = (torch.relu(torch.as_tensor(obs, dtype=torch.float32)[:, None] @ agent.actor[0] + agent.actor[1])
                @ agent.actor[2] + agent.actor[3])[:, 0, :ACT]
    scale, offset = (HIGH - LOW) / 2, (HIGH + LOW) / 2
    np.testing.assert_allclose(agent.act(obs), np.tanh(mean.numpy()) * scale + offset, atol=1e-6)
    samples = np.stack([agent.explore(obs, np.ones(3, dtype=bool)) for _ in range(300)])
    assert (samples >= LOW).all() and (samples <= HIGH).all()
    assert samples.std(axis=0).min() > 0.05                       # stochastic, unlike act()
    assert np.array_equal(agent.act(obs), agent.act(obs))


# ---- (e) the Trainer with --algo: any algo with and without TSC, resume bit for bit --------------

def test_algo_flag_and_config_checks():
    ap = argparse.ArgumentParser()
    add_config_args(ap, default_config="pendulum")
    cfg = config_from_args(ap.parse_args(["--algo", "td3", "--policy-delay", "3", "--target-noise", "0.1"]))
    assert (cfg.algo, cfg.policy_delay, cfg.target_noise, cfg.exploration_kind) == ("td3", 3, 0.1, "gaussian")
    cfg = config_from_args(ap.parse_args(["--algo", "sac", "--sac-autotune", "false", "--sac-alpha", "0.2"]))
    assert (cfg.algo, cfg.sac_autotune, cfg.sac_alpha, cfg.exploration_kind) == ("sac", False, 0.2, "policy")
    assert load_config("exp2").exploration_kind == "ou"                # DDPG's, as before
    assert load_config("exp2", algo="td3", exploration="ou").exploration_kind == "ou"
    with pytest.raises(SystemExit):
        ap.parse_args(["--algo", "ppo"])
    with pytest.raises(ValueError, match="does not go with"):
        load_config("pendulum", algo="sac", exploration="ou")
    with pytest.raises(ValueError, match="does not go with"):
        load_config("pendulum", algo="ddpg", exploration="policy")
    # the service and the experiment runners take it from their command lines
    from services.learner.__main__ import build_parser as service_parser
    from learning.config import config_from_args as from_args
    from experiments.paper import build_parser as experiments_parser
    assert from_args(service_parser().parse_args(["--algo", "sac"])).algo == "sac"
    assert from_args(experiments_parser().parse_args(["exp2", "--algo", "td3", "--config", "exp2"])).algo == "td3"


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_any_algo_trains_with_and_without_tsc_on_the_twin(algo):
    """agent_specs' tsc / vanilla variants do not depend on the algo: one batch of both on exp2's
    twin env, the TSC agent's reward carries r3 (eq. 16), the vanilla one's is 0; both learn."""
    cfg = load_config("exp2", algo=algo, episodes=1, seeds=[0], max_episode_steps=20, learning_starts=10, hidden=16)
    specs = agent_specs(cfg, ("tsc", "vanilla"))
    trainer = Trainer(cfg, specs, [make_env(cfg, s.tsc) for s in specs])
    assert type(trainer.agent).__name__ == f"Batched{algo.upper()}"
    trainer.run()
    by_label = {r.label: r for r in trainer.records}
    tsc, vanilla = by_label["tsc"], by_label["vanilla"]
    assert tsc.reward_terms["r3"] != 0.0 and vanilla.reward_terms.get("r3", 0.0) == 0.0
    assert tsc.episode_return == pytest.approx(sum(tsc.reward_terms[k] for k in ("r1", "r2", "r3")))
    assert vanilla.episode_return == pytest.approx(vanilla.reward_terms["r1"] + vanilla.reward_terms["r2"])
    assert trainer.updates.tolist() == [11, 11]


# The Trainer resumed == a straight run: tests/test_algorithms.py, for every algorithm.
