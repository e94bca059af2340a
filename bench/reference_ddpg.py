"""Textbook single-agent DDPG (and DDPGfD's update) in plain torch (nn.Linear, torch.optim.Adam): the yardstick.

Tests check the batched learner against it update by update; the bench times one of its updates
as the "bare torch DDPG update of the same size". It is never used for training.
"""
from __future__ import annotations

import torch
from torch import nn


class PlainDDPG:
    def __init__(self, obs_dim: int, act_dim: int, hidden: int, act_scale: float = 1.0, act_offset: float = 0.0,
                 actor_lr: float = 1e-3, critic_lr: float = 1e-3, gamma: float = 0.9, tau: float = 0.01):
        self.actor = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, act_dim))
        self.critic = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.actor_target = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, act_dim))
        self.critic_target = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=critic_lr)
        self.scale, self.offset, self.gamma, self.tau = act_scale, act_offset, gamma, tau

    def pi(self, net: nn.Module, s: torch.Tensor) -> torch.Tensor:
        return torch.tanh(net(s)) * self.scale + self.offset

    def q(self, net: nn.Module, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return net(torch.cat([s, a], dim=-1))

    def update(self, s, a, r, s2, done, bc: tuple | None = None) -> tuple[float, float]:
        """One DDPG update; bc = (demo states, demo actions, weight) adds DDPGfD's Q-filtered
        behaviour-cloning loss on those rows, ||pi(s) - a||^2 in units of the bound (Nair et al. 2018)."""
        with torch.no_grad():
            y = r + self.gamma * (1 - done) * self.q(self.critic_target, s2, self.pi(self.actor_target, s2))
        critic_loss = (self.q(self.critic, s, a) - y).pow(2).mean()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        actor_loss = -self.q(self.critic, s, self.pi(self.actor, s)).mean()
        if bc is not None:
            ds, da, weight = bc
            pi_d = self.pi(self.actor, ds)
            with torch.no_grad():
                keep = (self.q(self.critic, ds, da) > self.q(self.critic, ds, pi_d)).float()
            actor_loss = actor_loss + weight * (keep * ((pi_d - da) / self.scale).pow(2).sum(dim=-1, keepdim=True)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for net, tgt in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                for p, t in zip(net.parameters(), tgt.parameters()):
                    t.lerp_(p, self.tau)
        return critic_loss.item(), actor_loss.item()

    def update_fd(self, batch: tuple, demo: tuple, bc_weight: float) -> tuple[float, float]:
        """DDPGfD's update, written out: one minibatch of the ring buffer's and the demo's transitions
        (each a tuple s, a, r, s2, done) for the critic and the Q term, plus the BC loss on the demo rows."""
        s, a, r, s2, done = (torch.cat([x, y]) for x, y in zip(batch, demo))
        return self.update(s, a, r, s2, done, bc=(demo[0], demo[1], bc_weight))

    def load_from_stack(self, stacked_actor: list[torch.Tensor], stacked_critic: list[torch.Tensor], i: int) -> None:
        """Copy agent i's (in, out)-layout weights from a BatchedDDPG into the nn.Linear layout."""
        with torch.no_grad():
            for net, tgt, params in ((self.actor, self.actor_target, stacked_actor),
                                     (self.critic, self.critic_target, stacked_critic)):
                w1, b1, w2, b2 = (p[i] for p in params)
                for m in (net, tgt):
                    m[0].weight.copy_(w1.T)
                    m[0].bias.copy_(b1[0])
                    m[2].weight.copy_(w2.T)
                    m[2].bias.copy_(b2[0])
