"""DDPG for N independent agents at once (paper section 3.3, Algorithm 1).

The batching (a leading agent axis, one batched matmul per layer, per-agent Adam with a mask) is
batched.py's; what every algorithm shares (bounds, targets, soft update, checkpoint) is
algorithm.py's. This file is DDPG's own part: its networks, eq. 3's target and the update.
"""
from __future__ import annotations

import numpy as np
import torch

from learning.algorithm import DeterministicActor, mlp_init
from learning.batched import AgentParams, Batch, GaussianNoise, OUNoise, mlp, to_device, to_host


class BatchedDDPG(DeterministicActor):
    """N actor/critic pairs with targets, updated together, one hidden layer each (section 4.1).

    Its interface is algorithm.py's BatchedAlgorithm; OU exploration noise by default (train.py).
    """

    def __init__(self, obs_dim: int, act_dim: int, act_low: np.ndarray, act_high: np.ndarray,
                 hidden: int, hp: AgentParams, noise: OUNoise | GaussianNoise | None = None,
                 device: torch.device | str = "cpu"):
        # eq. 5's noise process (OU by default, see train.py); only explore() uses it
        super().__init__(obs_dim, act_dim, act_low, act_high, hp, noise, device)
        gens = self.init_generators()
        self._networks(actor=mlp_init(gens, obs_dim, hidden, act_dim),
                       critic=mlp_init(gens, obs_dim + act_dim, hidden, 1))

    # value
    def q(self, params: list[torch.Tensor], obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return mlp(params, torch.cat([obs, act], dim=-1))

    # learning
    def critic_target_value(self, batch: Batch) -> torch.Tensor:
        """Eq. 3: y = r + gamma Q'(s', mu'(s')), no bootstrap past a terminal state."""
        with torch.no_grad():
            next_q = self.q(self.critic_target, batch.next_obs, self.pi(self.actor_target, batch.next_obs))
            return batch.rew + self.gamma * (1.0 - batch.done) * next_q

    def update(self, batch: Batch, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One DDPG update of the agents in `mask`: critic (eq. 2), actor (eq. 1), soft targets.

        Returns per-agent (critic loss, actor loss); agents outside the mask are untouched.
        """
        m = to_device(np.asarray(mask, dtype=np.float32), self.device)
        y = self.critic_target_value(batch)
        td = self.q(self.critic, batch.obs, batch.act) - y
        critic_loss = (batch.weight * td.square()).sum(dim=(1, 2))            # (N,) weighted mean
        grads = torch.autograd.grad(critic_loss.sum(), self.critic)
        self.critic_opt.step(grads, m)

        q_pi = self.q(self.critic, batch.obs, self.pi(self.actor, batch.obs))
        actor_loss = -(batch.weight * q_pi).sum(dim=(1, 2))
        grads = torch.autograd.grad(actor_loss.sum(), self.actor)
        self.actor_opt.step(grads, m)
        self.soft_update(m)
        return to_host(critic_loss), to_host(actor_loss)
