"""TD3 for N independent agents at once (Fujimoto, van Hoof, Meger 2018, "Addressing Function
Approximation Error in Actor-Critic Methods", Algorithm 1).

TD3 is DDPG with three changes, each against the critic's overestimation and variance:
  1. clipped double Q-learning (section 4.2, eq. 10): two critics, the target takes the smaller;
  2. delayed policy updates (section 5.2): actor and targets move every `policy_delay` critic updates;
  3. target policy smoothing (section 5.3): the target action gets clipped Gaussian noise, so the
     target averages Q over a small neighbourhood of the action instead of exploiting a sharp peak.

The batching is batched.py's, the shared pieces algorithm.py's: a leading agent axis on every tensor, one torch.baddbmm per layer, the
per-agent StackedAdam with an update mask, padded per-agent batches. The two critics of all agents
are one stack of 2N critics (critic k of agent i at index k*N + i), so both run in one matmul.
Agent i draws its target smoothing noise from its own generator (batched.agent_update_rng) and keeps
its own update count, so it computes what it would alone (tests/test_algorithms.py).
"""
from __future__ import annotations

import numpy as np
import torch

from learning.algorithm import DeterministicActor, mlp_init
from learning.batched import (AgentParams, Batch, GaussianNoise, OUNoise, agent_update_rng, mlp, normal_rows, to_device,
                              to_host)


class BatchedTD3(DeterministicActor):
    """N TD3 agents: one actor and two critics each, all with targets, one hidden layer each."""

    def __init__(self, obs_dim: int, act_dim: int, act_low: np.ndarray, act_high: np.ndarray,
                 hidden: int, hp: AgentParams, noise: OUNoise | GaussianNoise | None = None,
                 policy_delay: int = 2, target_noise: float = 0.2, target_noise_clip: float = 0.5,
                 device: torch.device | str = "cpu"):
        # exploration: N(0, 0.1) of the bound (section 6.1)
        super().__init__(obs_dim, act_dim, act_low, act_high, hp, noise, device)
        dev = self.device
        self.policy_delay = int(policy_delay)
        # The smoothing noise std and clip are in units of the action bound (the paper's 0.2 and 0.5
        # are for MuJoCo's [-1, 1] actions), so they mean the same on Pendulum's [-2, 2].
        self.target_noise, self.target_noise_clip = float(target_noise), float(target_noise_clip)
        low, high = np.asarray(act_low, dtype=np.float32), np.asarray(act_high, dtype=np.float32)
        self.act_low, self.act_high = to_device(low, dev).view(1, 1, -1), to_device(high, dev).view(1, 1, -1)

        # Init per agent from its own torch seed: actor, then critic 1, then critic 2, the two
        # critics of all agents one stack of 2N.
        gens = self.init_generators()
        actor = mlp_init(gens, obs_dim, hidden, act_dim)
        q1, q2 = mlp_init(gens, obs_dim + act_dim, hidden, 1), mlp_init(gens, obs_dim + act_dim, hidden, 1)
        self._networks(actor, [torch.cat([a, b]) for a, b in zip(q1, q2)])
        self.rngs = [agent_update_rng(s) for s in hp.seeds]                  # target smoothing noise
        self.critic_updates = np.zeros(self.n, dtype=np.int64)             # per agent: when its actor moves
        self.actor_loss = np.zeros(self.n, dtype=np.float32)               # last one, for the metrics

    # the twin values
    def q(self, params: list[torch.Tensor], obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Both critics of every agent in one batched matmul: (2, N, B, 1), [0] is Q1, [1] is Q2."""
        x = torch.cat([obs, act], dim=-1)
        return mlp(params, x.repeat(2, 1, 1)).view(2, *x.shape[:2], 1)

    # learning
    def critic_target_value(self, batch: Batch, mask: np.ndarray) -> torch.Tensor:
        """y = r + gamma min_k Q'_k(s', clip(pi'(s') + eps, low, high)), eps ~ clip(N(0, s), -c, c).

        Eq. 10 (the smaller of the two target critics) with section 5.3's smoothed target action;
        no bootstrap past a terminal state. Draws the noise of the agents in `mask`.
        """
        eps = normal_rows(self.rngs, batch.weight, mask, self.act_dim)
        with torch.no_grad():
            smoothing = (eps * self.target_noise).clamp(-self.target_noise_clip, self.target_noise_clip)
            next_act = self.pi(self.actor_target, batch.next_obs) + smoothing * self.act_scale
            next_act = next_act.clamp(self.act_low, self.act_high)
            next_q = self.q(self.critic_target, batch.next_obs, next_act).min(dim=0).values
            return batch.rew + self.gamma * (1.0 - batch.done) * next_q

    def update(self, batch: Batch, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One TD3 iteration of the agents in `mask` (Algorithm 1): both critics; every
        policy_delay-th of an agent's updates also its actor and all its targets.

        Returns per-agent (critic loss, actor loss); the actor loss is the last one computed (an
        agent whose actor waits this time reports its previous one). Masked agents are untouched.
        """
        mask = np.asarray(mask, dtype=bool)
        m = to_device(mask.astype(np.float32), self.device)
        # Critics: each regresses to the one shared target y (Algorithm 1); losses summed per agent.
        y = self.critic_target_value(batch, mask)
        td = self.q(self.critic, batch.obs, batch.act) - y                       # (2, N, B, 1)
        critic_loss = (batch.weight * td.square()).sum(dim=(0, 2, 3))            # (N,) Q1 + Q2 mean sq
        grads = torch.autograd.grad(critic_loss.sum(), self.critic)
        self.critic_opt.step(grads, torch.cat([m, m]))

        # Delayed policy update (section 5.2): the actor follows Q1 only (Algorithm 1), after the
        # critics have had policy_delay updates to settle on the current policy.
        self.critic_updates[mask] += 1
        turn = mask & (self.critic_updates % self.policy_delay == 0)
        if turn.any():
            mt = to_device(turn.astype(np.float32), self.device)
            q1 = [p[:self.n] for p in self.critic]                               # critic 1 of each agent
            q1_pi = mlp(q1, torch.cat([batch.obs, self.pi(self.actor, batch.obs)], dim=-1))
            actor_loss = -(batch.weight * q1_pi).sum(dim=(1, 2))
            grads = torch.autograd.grad(actor_loss.sum(), self.actor)
            self.actor_opt.step(grads, mt)
            self.soft_update(mt)
            self.actor_loss[turn] = to_host(actor_loss)[turn]
        return to_host(critic_loss), self.actor_loss.copy()

    def extra_state(self) -> dict:
        return {"critic_updates": self.critic_updates, "actor_loss": self.actor_loss}

    def load_extra_state(self, s: dict) -> None:
        self.critic_updates[:], self.actor_loss[:] = s["critic_updates"], s["actor_loss"]
