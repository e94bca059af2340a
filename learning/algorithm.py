"""What the Trainer asks of an algorithm, and the pieces every algorithm here shares.

An algorithm is N agents stacked along a leading axis (batched.py). The Trainer (train.py) only
ever calls the methods `BatchedAlgorithm` declares:

    act(obs)                      deterministic actions of all agents (evaluation, plans)
    explore(obs, agents)          the training actions, advancing the noise of `agents` only
    end_episode(i, decay, floor)  between agent i's episodes (DDPG's noise schedule, say)
    update(batch, mask)           one update of the agents in `mask` -> per-agent (critic, actor) loss
    agent_actor(i)                agent i's actor weights, out of the stack (plans, checks)
    diagnostics(i)                agent i's own figures for the episode records (SAC's alpha), {} here
    state_dict() / load_state_dict(s)   everything a resumed run needs, bit for bit

and reads `n`, `noise` (the exploration process, whose state goes into the Trainer's checkpoint),
`device`, `actor` and `act_scale`. What is written once here, so the three algorithms cannot
drift apart: the action bounds as tanh scale and offset, the per-agent discount and soft-update
rate, the seeded init of the networks and their targets and Adams, the soft target update, the
agent_actor slice and the checkpoint. A new algorithm subclasses `BatchedAlgorithm` (or
`DeterministicActor`, for an actor mu(s) explored with added noise, as DDPG and TD3 are), builds
its networks with `_networks`, writes act/explore/end_episode/update, and names any state of its
own in `extra_state` / `load_extra_state`; train.py's make_learner then picks it by cfg.algo.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch

from learning.batched import (AgentParams, Batch, GaussianNoise, OUNoise, StackedAdam, agent_streams, linear_init,
                              mlp, to_device, to_host)


def mlp_init(gens: list[torch.Generator], fan_in: int, hidden: int, fan_out: int) -> list[torch.Tensor]:
    """One hidden layer's stacked weights [w1, b1, w2, b2], each agent's from its own generator."""
    return [*linear_init(gens, fan_in, hidden), *linear_init(gens, hidden, fan_out)]


class BatchedAlgorithm(ABC):
    """N agents of one algorithm, updated together; agent i computes what it would alone."""

    # The checkpoint's parts, by attribute: the network stacks (lists of tensors) and the optimisers.
    NETWORKS: tuple[str, ...] = ("actor", "critic", "actor_target", "critic_target")
    OPTIMISERS: tuple[str, ...] = ("actor_opt", "critic_opt")
    # (target, online) pairs the soft update moves: theta' <- tau theta + (1 - tau) theta'.
    TARGETS: tuple[tuple[str, str], ...] = (("actor_target", "actor"), ("critic_target", "critic"))

    def __init__(self, obs_dim: int, act_dim: int, act_low: np.ndarray, act_high: np.ndarray, hp: AgentParams,
                 noise: OUNoise | GaussianNoise | None, device: torch.device | str):
        self.n, self.obs_dim, self.act_dim, self.hp = len(hp.seeds), obs_dim, act_dim, hp
        # Every tensor lives here (batched.py's docstring); the random streams stay on the host.
        self.device = dev = torch.device(device)
        self.noise = noise
        # The noise is in units of the bound; this is that unit in env terms (float64, as the env's).
        self.bound = (np.asarray(act_high, dtype=np.float64) - np.asarray(act_low, dtype=np.float64)) / 2
        low, high = np.asarray(act_low, dtype=np.float32), np.asarray(act_high, dtype=np.float32)
        # tanh output scaled to the bound; asymmetric bounds get a centre offset too.
        self.act_scale = to_device((high - low) / 2, dev).view(1, 1, -1)
        self.act_offset = to_device((high + low) / 2, dev).view(1, 1, -1)
        self.gamma = to_device(hp.gamma, dev).view(-1, 1, 1)
        self.tau = to_device(hp.tau, dev).view(-1, 1, 1)
        # Per-agent generators of the noise drawn inside updates (TD3's smoothing, SAC's samples):
        # the algorithms that draw set them, and the checkpoint keeps them.
        self.rngs: list[np.random.Generator] = []

    # ---- built once for every algorithm --------------------------------------------------------

    def init_generators(self) -> list[torch.Generator]:
        """Each agent's torch generator, from its own seed: the same weights on any device, alone or stacked."""
        return [torch.Generator().manual_seed(agent_streams(s)[2]) for s in self.hp.seeds]

    def _networks(self, actor: list[torch.Tensor], critic: list[torch.Tensor]) -> None:
        """Online networks on the device (initialised on the CPU), their targets as copies, and an
        Adam each with the agents' rates. `critic` may stack k critics per agent (k*N rows, critic
        j of agent i at row j*N + i), as TD3's and SAC's two do; one Adam then serves all k."""
        dev = self.device
        self.actor = [p.to(dev) for p in actor]
        self.critic = [p.to(dev) for p in critic]
        for p in self.actor + self.critic:
            p.requires_grad_(True)
        for target, online in self.TARGETS:
            setattr(self, target, [p.detach().clone() for p in getattr(self, online)])
        self.actor_opt = StackedAdam(self.actor, to_device(self.hp.actor_lr, dev))
        self.critic_opt = StackedAdam(self.critic, self.per_row(to_device(self.hp.critic_lr, dev), self.critic[0]))

    def per_row(self, per_agent: torch.Tensor, stack: torch.Tensor) -> torch.Tensor:
        """A per-agent value (N, ...) repeated for each of the k networks a (k*N, ...) stack holds."""
        k = stack.shape[0] // self.n
        return per_agent if k == 1 else torch.cat([per_agent] * k)

    @torch.no_grad()
    def soft_update(self, mask: torch.Tensor) -> None:
        """theta' <- tau theta + (1 - tau) theta' for the agents in the mask, every TARGETS pair."""
        w = self.tau * mask.view(-1, 1, 1)
        stacked = {}                                  # w for each stack height, made once per update
        targets, online, weights = [], [], []
        for target, name in self.TARGETS:
            for t, p in zip(getattr(self, target), getattr(self, name)):
                targets.append(t)
                online.append(p.detach())
                if p.shape[0] not in stacked:
                    stacked[p.shape[0]] = self.per_row(w, p)
                weights.append(stacked[p.shape[0]])
        torch._foreach_lerp_(targets, online, weights)

    def agent_actor(self, i: int) -> list[torch.Tensor]:
        """Agent i's actor out of the stack, as a stack of one (plans, checks)."""
        return [p[i:i + 1].detach().clone() for p in self.actor]

    def agent_networks(self, i: int) -> dict[str, list[torch.Tensor]]:
        """Agent i's networks (every NETWORKS stack, online and target), on the CPU: a stack of k
        networks per agent keeps its k rows (j*N + i), so TD3's and SAC's twin critics come along."""
        return {name: [p[i::self.n].detach().cpu().clone() for p in getattr(self, name)] for name in self.NETWORKS}

    @torch.no_grad()
    def start_all_from(self, nets: dict[str, list[torch.Tensor]]) -> None:
        """Every agent starts from the same networks (agent_networks of a trained one): a warm start.
        The optimisers, exploration and replay stay as they are: only where learning starts moves."""
        for name in self.NETWORKS:
            mine, theirs = getattr(self, name), nets.get(name)
            if theirs is None or len(theirs) != len(mine):
                raise ValueError(f"warm start: {name} has {len(mine)} tensors here, {0 if theirs is None else len(theirs)} given")
            for dst, src in zip(mine, theirs):
                k = dst.shape[0] // self.n
                if src.shape[0] != k or src.shape[1:] != dst.shape[1:]:
                    raise ValueError(f"warm start: {name} tensor {tuple(src.shape)} does not fit {tuple(dst.shape)} "
                                     f"({self.n} agents)")
                dst.copy_(src.to(dst.device).unsqueeze(1).expand(k, self.n, *src.shape[1:]).reshape(dst.shape))

    def state_dict(self) -> dict:
        s = {name: [p.detach() for p in getattr(self, name)] for name in self.NETWORKS}
        s.update({name: getattr(self, name).state_dict() for name in self.OPTIMISERS})
        if self.rngs:
            s["rngs"] = [r.bit_generator.state for r in self.rngs]
        s.update(self.extra_state())
        return s

    @torch.no_grad()
    def load_state_dict(self, s: dict) -> None:
        for name in self.NETWORKS:
            for dst, src in zip(getattr(self, name), s[name]):
                dst.copy_(src)
        for name in self.OPTIMISERS:
            getattr(self, name).load_state_dict(s[name])
        if self.rngs:
            for r, st in zip(self.rngs, s["rngs"]):
                r.bit_generator.state = st
        self.load_extra_state(s)

    def extra_state(self) -> dict:
        """The algorithm's own state beyond networks, optimisers and update generators."""
        return {}

    def load_extra_state(self, s: dict) -> None:
        pass

    def diagnostics(self, i: int) -> dict[str, float]:
        """Agent i's figures of the algorithm's own state, recorded at each of its episode ends
        (EpisodeRecord.diagnostics): SAC's temperature and entropy, say. No figures ({}) by default."""
        return {}

    # ---- what each algorithm writes ----------------------------------------------------------

    @abstractmethod
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions of all agents: obs (N, obs_dim) -> (N, act_dim), float64."""

    @abstractmethod
    def explore(self, obs: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """Training actions of all agents, before the caller clips them to the bounds; advances the
        noise of `agents` only."""

    @abstractmethod
    def end_episode(self, i: int, decay: float, floor: float) -> None:
        """Between agent i's episodes."""

    @abstractmethod
    def update(self, batch: Batch, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One update of the agents in `mask` -> per-agent (critic loss, actor loss); the others untouched."""


class DeterministicActor(BatchedAlgorithm):
    """An actor mu(s) = scale tanh(net(s)) + offset, explored with added noise (DDPG, TD3)."""

    def pi(self, params: list[torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(mlp(params, obs)) * self.act_scale + self.act_offset

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions mu(s) for all agents: obs (N, obs_dim) -> (N, act_dim)."""
        x = to_device(obs, self.device).view(self.n, 1, -1)
        return to_host(self.pi(self.actor, x)[:, 0]).astype(np.float64)

    def explore(self, obs: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """Training actions mu(s) + N_t (the paper's Algorithm 1, eq. 5; TD3's a ~ pi(s) + eps),
        before the caller clips them to the bounds; advances the noise of `agents` only."""
        return self.act(obs) + self.noise.sample(agents) * self.bound

    def end_episode(self, i: int, decay: float, floor: float) -> None:
        """Between agent i's episodes: its noise scale decays (never below `floor`), OU restarts at mu."""
        self.noise.sigma[i] = max(floor, self.noise.sigma[i] * decay)
        self.noise.reset(i)
