"""RLPD for N independent agents at once (Ball, Smith, Kostrikov, Levine 2023, "Efficient Online
Reinforcement Learning with Offline Data", arXiv:2302.02948, Algorithm 1): SAC (sac.py) that learns
from prior data by three design choices and no pretraining, no behaviour cloning, no conservatism:

  1. symmetric sampling (section 4.1): every update's batch is half the agent's online replay, half the
     prior data (here: the demo memory DDPGfD uses, from_demo.DemoReplay, as many demo rows as online ones);
  2. LayerNorm in the critics (section 4.2): it bounds Q outside the data's support, so the critic does
     not extrapolate the demo's actions into catastrophic overestimation;
  3. sample efficiency (section 4.3): a high update-to-data ratio (UTD, the Trainer's cfg.utd_ratio)
     with a critic ensemble of E (10) whose target takes the minimum of a random subset of 2 (REDQ,
     Chen et al. 2021), and whose mean the actor climbs.

As in the authors' code (github.com/ikostrikov/rlpd, SACLearner.update), a UTD of G means G critic
updates per env step, each on a fresh batch and each followed by the soft target update, and one actor
and temperature update, on the last of them: the Trainer calls update() G times per env step and the
actor moves every `actor_every` (= G) critic updates of the agent, a per-agent counter as TD3's delayed
policy updates keep (so a masked agent, or a resumed run, stays in step).

What differs from the paper, and why: the critic is this project's one hidden layer (300 units on exp2),
LayerNorm between the layer and its ReLU as RLPD's MLP places it, without a learnable gain and bias
(RLPD's flax LayerNorm starts at gain 1, bias 0, i.e. where this one stays: the bound on Q of section 4.2
holds either way); the init is nn.Linear's, as every learner here, not xavier; the target entropy is
SAC's (sac.py's, inherited) rather than RLPD's -dim(A)/2; the online half of a batch is cfg.batch_size
and the demo half the same, not a 256 total split in two. UTD 10 (the paper's 20) halves what is already
the dear part: at exp2's sizes (10 agents, hidden 300, batch 32 + 32, one torch thread, a shared 2-core
CPU) a critic update took ~40 ms, one with the actor ~60 ms, an env step's ten ~0.4 s, against ~5 ms for
SAC's whole update (its 2 critics on 32 rows against 10 on 64, and the norm).

The temperature starts at cfg.sac_alpha as SAC's does; with exp2's reward_scale 0.01 the default 1.0
makes the entropy bonus outweigh the task's reward for thousands of steps (measured: 2 seeds x 20
episodes ended at the wheel's stop, 60 deg off, as DDPGfD's did; with sac_alpha 0.01 both reached the
30 deg, within 0.1 and 1.0 deg).

The batching is batched.py's: the E critics of all agents one stack of E*N (critic j of agent i at row
j*N + i, as td3.py and sac.py stack 2N), every draw from the agent's own generators: the subset of 2 and
the policy samples from its update stream (self.rngs, sac.py's), the demo rows from its demo stream
(from_demo.agent_demo_rng), so agent i computes what it would alone (tests/test_rlpd.py).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from learning.algorithm import mlp_init
from learning.batched import AgentParams, Batch, GaussianNoise, Replay, normal_rows, to_device, to_host
from learning.from_demo import DemoReplay, joined
from learning.sac import BatchedSAC

# flax.linen.LayerNorm's epsilon, which RLPD's critics use (torch's default is 1e-5).
LN_EPS = 1e-6


def mlp_layernorm(params: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """One hidden layer, LayerNorm (no gain, no bias) before its ReLU, batched over the stack:
    x (K, B, in) -> (K, B, out), K networks (RLPD's critic MLP, section 4.2, with one layer).

    Unlike batched.mlp, computed the plain way round, x @ w: the normalisation runs over the hidden
    units, and in mlp's transposed layout those are not the last axis, where torch's fused
    layer_norm wants them; a strided norm there cost more than the faster matmul saved (measured
    at exp2's sizes, K = 100 critics on 64 rows: 14-22 ms forward and backward this way, 24-33 ms
    transposed with the norm written out, against 6-8 ms for mlp without a norm)."""
    w1, b1, w2, b2 = params
    h = torch.relu(F.layer_norm(torch.baddbmm(b1, x, w1), (w1.shape[2],), eps=LN_EPS))
    return torch.baddbmm(b2, h, w2)


def demo_half(demos: DemoReplay, batch_sizes: np.ndarray, agents: np.ndarray) -> Batch:
    """The demo half of a symmetric batch (section 4.1): agent i draws batch_sizes[i] demo rows, as many
    as its online half, from its own demo stream; an agent outside the mask or without a demo draws none.
    Replay.sample with per-agent sizes (DemoReplay.sample takes one size for all, fd's demo_batch_size)."""
    return Replay.sample(demos, batch_sizes, np.asarray(agents, dtype=bool) & (demos.size > 0))


def symmetric_batch(batch: Batch, demo: Batch) -> Batch:
    """An agent's online rows and its demo rows as one batch, every row weighted 1/(b + b_demo) (DDPGfD's
    from_demo.joined), with each agent's rows packed to the front in that order and the padding behind.
    Packed because batched.normal_rows gives an agent's first rows its draws: in joined's layout an agent
    whose online half is shorter than the longest has padding between its halves, and would draw for
    other rows batched than alone."""
    both = joined(batch, demo)
    # a stable sort of "is padding" per agent: the rows that count first, each half's order kept
    order = torch.sort((both.weight[..., 0] == 0).to(torch.uint8), dim=1, stable=True).indices.unsqueeze(-1)
    pick = lambda x: torch.gather(x, 1, order.expand(-1, -1, x.shape[2]))  # noqa: E731
    return Batch(*(pick(x) for x in (both.obs, both.act, both.rew, both.next_obs, both.done, both.weight)))


class BatchedRLPD(BatchedSAC):
    """N RLPD agents: SAC's squashed Gaussian actor and temperature, E LayerNorm critics with targets each.

    NETWORKS, OPTIMISERS and TARGETS are SAC's (actor, critic, critic_target; three Adams): the critic
    stack is simply E*N rows high, which per_row, soft_update, agent_networks and the checkpoint handle."""

    def __init__(self, obs_dim: int, act_dim: int, act_low: np.ndarray, act_high: np.ndarray,
                 hidden: int, hp: AgentParams, noise: GaussianNoise | None = None,
                 alpha: float = 1.0, autotune: bool = True, ensemble: int = 10, target_subset: int = 2,
                 actor_every: int = 1, device: torch.device | str = "cpu"):
        # SAC's construction gives the temperature, its Adam, the target entropy and the update streams;
        # its twin critics are replaced below.
        super().__init__(obs_dim, act_dim, act_low, act_high, hidden, hp, noise, alpha=alpha, autotune=autotune,
                         device=device)
        if not 2 <= target_subset <= ensemble:
            raise ValueError(f"rlpd: the target's subset of {target_subset} critics must be 2..{ensemble} "
                             f"(the ensemble's size)")
        if actor_every < 1:
            raise ValueError(f"rlpd: actor_every {actor_every} must be >= 1")
        self.ensemble, self.target_subset, self.actor_every = int(ensemble), int(target_subset), int(actor_every)
        # RLPD's own init, from fresh generators of the agents' seeds (so it does not depend on what SAC's
        # drew): the actor, then critics 1..E, one stack of E*N.
        gens = self.init_generators()
        actor = mlp_init(gens, obs_dim, hidden, 2 * act_dim)
        critics = [mlp_init(gens, obs_dim + act_dim, hidden, 1) for _ in range(self.ensemble)]
        self._networks(actor, [torch.cat(stack) for stack in zip(*critics)])
        self._agent_rows = np.arange(self.n)
        self.critic_updates = np.zeros(self.n, dtype=np.int64)       # per agent: when its actor moves
        self.actor_loss = np.zeros(self.n, dtype=np.float32)         # the last one, for the metrics

    def q(self, params: list[torch.Tensor], obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Every critic of a stack of k per agent (k*N rows) in one batched matmul: (k, N, B, 1)."""
        x = torch.cat([obs, act], dim=-1)
        k = params[0].shape[0] // self.n
        return mlp_layernorm(params, x.repeat(k, 1, 1)).view(k, *x.shape[:2], 1)

    def target_rows(self, mask: np.ndarray) -> torch.Tensor:
        """The rows of the target stack the Bellman target uses this update, (M*N,) in a stack of M's
        order (critic m of agent i at m*N + i): agent i's M of its E critics drawn without replacement
        from its own update stream (section 4.3, REDQ's in-target minimisation). An agent outside the
        mask draws nothing and gets critics 0..M-1 (its rows weigh 0)."""
        pick = np.repeat(np.arange(self.target_subset)[:, None], self.n, axis=1)        # (M, N)
        for i in np.flatnonzero(mask):
            pick[:, i] = self.rngs[i].choice(self.ensemble, size=self.target_subset, replace=False)
        return to_device(pick * self.n + self._agent_rows, self.device, torch.int64).view(-1)

    def update(self, batch: Batch, mask: np.ndarray, demo: Batch | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One RLPD critic update of the agents in `mask` on the online `batch` and its `demo` half (the
        two joined, every row of an agent weighted alike: section 4.1; without a demo, the online rows
        alone), the soft target update, and every actor_every-th of an agent's updates its actor and
        temperature too (Algorithm 1; the module doc). Returns per-agent (critic loss, actor loss): the
        critic loss the ensemble's mean squared TD error, the actor loss the last one computed (an agent
        whose actor waits this time reports its previous one). Masked agents are untouched.

        An agent's draws, in order: its subset of target critics, eps of a' ~ pi(.|s'), and on its
        actor's turn eps of a ~ pi(.|s)."""
        mask = np.asarray(mask, dtype=bool)
        m = to_device(mask.astype(np.float32), self.device)
        if demo is not None:
            batch = symmetric_batch(batch, demo)
        alpha = self.log_alpha.detach().exp()                                  # (N, 1, 1)

        # Soft Bellman target with the entropy backup (RLPD's default, as SAC's):
        # y = r + gamma (min over a random M of the E target critics of Q'(s', a') - alpha log pi(a'|s')).
        rows = self.target_rows(mask)
        eps_next = normal_rows(self.rngs, batch.weight, mask, self.act_dim)
        with torch.no_grad():
            next_act, next_logp = self.policy(self.actor, batch.next_obs, eps_next)
            subset = [p[rows] for p in self.critic_target]                    # a stack of M*N
            next_v = self.q(subset, batch.next_obs, next_act).min(dim=0).values - alpha * next_logp
            y = batch.rew + self.gamma * (1.0 - batch.done) * next_v
        td = self.q(self.critic, batch.obs, batch.act) - y                     # (E, N, B, 1)
        # Mean over the ensemble, as RLPD's critic loss ((qs - target_q) ** 2).mean(): the loss reads the
        # same whatever E, and each critic's gradient is its own TD error's (scaled 1/E, which Adam undoes).
        critic_loss = (batch.weight * td.square()).sum(dim=(2, 3)).mean(dim=0)   # (N,)
        grads = torch.autograd.grad(critic_loss.sum(), self.critic)
        self.critic_opt.step(grads, self.per_row(m, self.critic[0]))
        self.soft_update(m)                     # after every critic update, as RLPD's update_critic does

        self.critic_updates[mask] += 1
        turn = mask & (self.critic_updates % self.actor_every == 0)
        if turn.any():
            mt = to_device(turn.astype(np.float32), self.device)
            # Actor, SAC's J_pi on the ensemble's mean Q (RLPD's update_actor: qs.mean(axis=0)); the min
            # over a subset is only the target's guard against overestimation.
            eps = normal_rows(self.rngs, batch.weight, turn, self.act_dim)
            new_act, logp = self.policy(self.actor, batch.obs, eps)
            q_pi = self.q(self.critic, batch.obs, new_act).mean(dim=0)
            actor_loss = (batch.weight * (alpha * logp - q_pi)).sum(dim=(1, 2))
            grads = torch.autograd.grad(actor_loss.sum(), self.actor)
            self.actor_opt.step(grads, mt)
            # Temperature (SAC's eq. 18), on the same samples' log-likelihoods, as RLPD's update_temperature.
            self.tune_temperature(batch, logp, mt)
            self.actor_loss[turn] = to_host(actor_loss)[turn]
        return to_host(critic_loss), self.actor_loss.copy()

    def extra_state(self) -> dict:
        return {**super().extra_state(), "critic_updates": self.critic_updates, "actor_loss": self.actor_loss}

    def load_extra_state(self, s: dict) -> None:
        super().load_extra_state(s)
        self.critic_updates[:], self.actor_loss[:] = s["critic_updates"], s["actor_loss"]
