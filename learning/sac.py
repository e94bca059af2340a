"""SAC for N independent agents at once (Haarnoja et al. 2018, "Soft Actor-Critic Algorithms and
Applications", arXiv:1812.05905, Algorithm 1: twin soft Q critics, no V network, automatic
entropy temperature).

SAC maximises reward plus alpha times the policy's entropy (the maximum entropy objective,
section 3). The actor is a Gaussian over pre-squash actions u, squashed by tanh into the bounds
(the "Enforcing Action Bounds" appendix); the critics minimise the soft Bellman residual J_Q of
that policy, the actor the reparameterised policy objective J_pi (section 4.2), and alpha is
tuned so that the policy's entropy stays near a target, -act_dim (section 5, eq. 18). Two
critics and the smaller of their values, as TD3 does, come from section 6.

log pi, and so the entropy and the temperature's loss, is that of the normalised action tanh(u)
in [-1, 1], not of the env action scale tanh(u) + offset (Stable-Baselines3's convention). In env
units the entropy of every policy is shifted by sum_j log scale_j, and the target -act_dim is then
unreachable for small bounds: BHRSteer's 0.0349 rad on 6 joints caps the entropy at
6 ln(0.0698) = -16, alpha rose at every update without end and its bonus swamped the reward. In
[-1, 1] the cap is act_dim ln 2 for every bound, above the target. The shift is a constant per
agent: at a given alpha the actor's gradient is the same either way (the soft values move by a
constant); what differs is the entropy alpha is tuned towards, now one any bound can reach.

The batching is batched.py's (agent axis, baddbmm, StackedAdam with a mask, padded batches), the two
critics of all agents one stack of 2N as in td3.py. Every sample u = mu + sigma * eps takes its
eps from the agent's own generator: training actions from its exploration stream (agent_streams'
first), update samples from its update stream (agent_update_rng), so agent i computes what it
would alone (tests/test_algorithms.py).
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from learning.algorithm import BatchedAlgorithm, mlp_init
from learning.batched import (AgentParams, Batch, GaussianNoise, StackedAdam, agent_update_rng, mlp, normal_rows,
                              to_device, to_host)

# log sigma is clamped to this range: the original SAC code's bounds (keeps sigma away from 0 and
# from blowing up while the critics are still wrong).
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class BatchedSAC(BatchedAlgorithm):
    """N SAC agents: a squashed Gaussian actor, two critics with targets, a temperature each."""

    NETWORKS = ("actor", "critic", "critic_target")                       # no actor target in SAC
    OPTIMISERS = ("actor_opt", "critic_opt", "alpha_opt")
    TARGETS = (("critic_target", "critic"),)

    def __init__(self, obs_dim: int, act_dim: int, act_low: np.ndarray, act_high: np.ndarray,
                 hidden: int, hp: AgentParams, noise: GaussianNoise | None = None,
                 alpha: float = 1.0, autotune: bool = True, device: torch.device | str = "cpu"):
        # Standard normal eps of the training actions (GaussianNoise with sigma 1): SAC explores by
        # sampling its own policy; how widely is alpha's business, not a noise schedule.
        super().__init__(obs_dim, act_dim, act_low, act_high, hp, noise, device)
        dev = self.device

        # Init per agent from its own torch seed: actor (mean and log sigma heads side by side in
        # one output layer), then critic 1, then critic 2 (one stack of 2N, as in td3.py).
        gens = self.init_generators()
        actor = mlp_init(gens, obs_dim, hidden, 2 * act_dim)
        q1, q2 = mlp_init(gens, obs_dim + act_dim, hidden, 1), mlp_init(gens, obs_dim + act_dim, hidden, 1)
        self._networks(actor, [torch.cat([a, b]) for a, b in zip(q1, q2)])
        # The temperature is learned as log alpha (alpha stays positive), with the critic's rate
        # (as CleanRL and softlearning do); fixed at `alpha` when autotune is off.
        self.autotune = autotune
        self.target_entropy = -float(act_dim)                              # section 5: H_bar = -dim(A)
        self.log_alpha = torch.full((self.n, 1, 1), math.log(alpha), device=dev, requires_grad=True)
        self.alpha_opt = StackedAdam([self.log_alpha], to_device(hp.critic_lr, dev))
        self.rngs = [agent_update_rng(s) for s in hp.seeds]                  # eps of the update samples
        # Each agent's entropy -E[log pi] (normalised space) as its last update measured it; NaN before
        # its first. A diagnostic only (diagnostics()); kept in the checkpoint so a resumed run reports alike.
        self.entropy = torch.full((self.n,), float("nan"), device=dev)

    @property
    def alpha(self) -> np.ndarray:
        return to_host(self.log_alpha.detach().exp().view(-1))

    def diagnostics(self, i: int) -> dict[str, float]:
        """Agent i's temperature alpha and its policy's entropy (normalised action space, last update's)."""
        return {"alpha": float(self.alpha[i]), "entropy": float(self.entropy[i])}

    # policy and the twin soft values
    def policy(self, params: list[torch.Tensor], obs: torch.Tensor, eps: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised sample a = f(eps; s) (section 4.2) and its log-likelihood, (N, B, 1).

        u = mu(s) + sigma(s) eps, a = scale tanh(u) + offset. The log-likelihood is that of the
        normalised action tanh(u) in [-1, 1] (the module docstring says why), the change of
        variables of the "Enforcing Action Bounds" appendix without the scale:
        log pi(tanh(u)|s) = log N(u; mu, sigma) - sum_j log(1 - tanh(u_j)^2).
        The env action's own density would be this minus sum_j log scale_j.
        """
        mean, log_std = mlp(params, obs).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        u = mean + log_std.exp() * eps
        # log N(u; mu, sigma) per dimension, written with (u - mu) / sigma = eps
        log_n = -0.5 * eps.square() - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)): exact, and finite where tanh(u) rounds to 1
        log_jac = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return torch.tanh(u) * self.act_scale + self.act_offset, (log_n - log_jac).sum(dim=-1, keepdim=True)

    def q(self, params: list[torch.Tensor], obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Both soft critics of every agent in one batched matmul: (2, N, B, 1)."""
        x = torch.cat([obs, act], dim=-1)
        return mlp(params, x.repeat(2, 1, 1)).view(2, *x.shape[:2], 1)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions scale tanh(mu(s)) + offset (the policy's mode before squashing),
        for evaluation and plans: obs (N, obs_dim) -> (N, act_dim)."""
        x = to_device(obs, self.device).view(self.n, 1, -1)
        mean = mlp(self.actor, x)[..., :self.act_dim]
        return to_host((torch.tanh(mean) * self.act_scale + self.act_offset)[:, 0]).astype(np.float64)

    @torch.no_grad()
    def explore(self, obs: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """Training actions a ~ pi(.|s) (Algorithm 1's environment step); draws eps for `agents` only."""
        x = to_device(obs, self.device).view(self.n, 1, -1)
        eps = to_device(self.noise.sample(agents), self.device).view(self.n, 1, -1)
        return to_host(self.policy(self.actor, x, eps)[0][:, 0]).astype(np.float64)

    def end_episode(self, i: int, decay: float, floor: float) -> None:
        """No exploration schedule: the entropy term sets how widely SAC samples (decay is DDPG's)."""

    # learning
    def update(self, batch: Batch, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One SAC gradient step of the agents in `mask`: soft critics, actor, temperature, targets
        (Algorithm 1). Returns per-agent (critic loss, actor loss); masked agents are untouched."""
        mask = np.asarray(mask, dtype=bool)
        m = to_device(mask.astype(np.float32), self.device)
        alpha = self.log_alpha.detach().exp()                                  # (N, 1, 1)

        # Soft Bellman target of J_Q (section 4.2, V(s') = E[Q(s', a') - alpha log pi(a'|s')]):
        # y = r + gamma (min_k Q'_k(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s') freshly sampled;
        # the smaller of the two target critics against overestimation (section 6, after TD3).
        eps_next = normal_rows(self.rngs, batch.weight, mask, self.act_dim)
        with torch.no_grad():
            next_act, next_logp = self.policy(self.actor, batch.next_obs, eps_next)
            next_v = self.q(self.critic_target, batch.next_obs, next_act).min(dim=0).values - alpha * next_logp
            y = batch.rew + self.gamma * (1.0 - batch.done) * next_v
        td = self.q(self.critic, batch.obs, batch.act) - y                     # (2, N, B, 1)
        critic_loss = (batch.weight * td.square()).sum(dim=(0, 2, 3))          # (N,) Q1 + Q2 mean sq
        grads = torch.autograd.grad(critic_loss.sum(), self.critic)
        self.critic_opt.step(grads, torch.cat([m, m]))

        # Actor, J_pi reparameterised (section 4.2): minimise alpha log pi(a|s) - min_k Q_k(s, a), a = f(eps; s).
        eps = normal_rows(self.rngs, batch.weight, mask, self.act_dim)
        new_act, logp = self.policy(self.actor, batch.obs, eps)
        q_pi = self.q(self.critic, batch.obs, new_act).min(dim=0).values
        actor_loss = (batch.weight * (alpha * logp - q_pi)).sum(dim=(1, 2))
        grads = torch.autograd.grad(actor_loss.sum(), self.actor)
        self.actor_opt.step(grads, m)

        self.tune_temperature(batch, logp, m)
        self.soft_update(m)
        return to_host(critic_loss), to_host(actor_loss)

    def tune_temperature(self, batch: Batch, logp: torch.Tensor, m: torch.Tensor) -> None:
        """The temperature's step (eq. 18) on the actor's samples, for the agents whose mask m is 1:
        J(alpha) = E[-alpha (log pi(a|s) + H_bar)]; alpha grows while the policy's entropy -E[log pi] is
        below the target H_bar, shrinks while above. Records that entropy (diagnostics) first."""
        with torch.no_grad():
            h = -(batch.weight * logp).sum(dim=(1, 2))                          # (N,) this batch's entropy
            self.entropy.copy_(torch.where(m > 0, h, self.entropy))
        if self.autotune:
            alpha_loss = (batch.weight * (-self.log_alpha.exp() * (logp.detach() + self.target_entropy))).sum()
            grads = torch.autograd.grad(alpha_loss, [self.log_alpha])
            self.alpha_opt.step(grads, m)

    def extra_state(self) -> dict:
        return {"log_alpha": self.log_alpha.detach(), "entropy": self.entropy.clone()}

    @torch.no_grad()
    def load_extra_state(self, s: dict) -> None:
        self.log_alpha.copy_(s["log_alpha"])
        if "entropy" in s:                                # checkpoints from before it was kept have none
            self.entropy.copy_(s["entropy"])
