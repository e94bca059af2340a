"""The batched machinery every algorithm here shares: N independent agents at once.

Every tensor carries a leading agent axis: weights are (N, in, out) and the layers run as one
batched matmul (torch.baddbmm), so ten small agents cost about one kernel launch each instead
of ten. Agents share nothing: each has its own seed (network init, OU noise, replay sampling),
learning rate, discount, soft-update rate and batch size, and its losses are summed only so one
backward pass serves all (the gradient of a sum of per-agent losses w.r.t. agent i's weights
is agent i's own gradient). Agent i therefore computes what it would alone with the same seed,
up to floating-point summation order (tests/test_algorithms.py checks it for each algorithm).

Device: every tensor (weights, targets, Adam moments, replay memory, batches, the per-agent
rates) lives on the learner's `device` (cpu, or cuda with --device cuda). The random streams are
the host's: numpy generators draw the replay indices and all noise, torch generators the init on
the CPU (then moved), so a CPU and a CUDA run start alike. Host and device meet in two functions
only, to_device (observations, transitions, indices, masks and noise in) and to_host (actions
and losses out).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


def to_device(x, device: torch.device | str, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Host data (numpy arrays) -> a tensor on the learner's device: the one way in.
    On the CPU the tensor shares the array's memory where the dtype already matches (no copy)."""
    return torch.as_tensor(np.asarray(x), dtype=dtype).to(device)


def to_host(t: torch.Tensor) -> np.ndarray:
    """A device tensor -> numpy on the host: the one way out (actions to the envs, losses, alpha)."""
    return t.detach().cpu().numpy()


def agent_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator, int]:
    """Independent random streams of one agent: (exploration noise, replay sampling, torch init seed)."""
    noise_ss, replay_ss, torch_ss = np.random.SeedSequence(seed).spawn(3)
    return (np.random.default_rng(noise_ss), np.random.default_rng(replay_ss),
            int(torch_ss.generate_state(1, dtype=np.uint64)[0] & 0x7FFF_FFFF_FFFF_FFFF))


def agent_update_rng(seed: int) -> np.random.Generator:
    """A fourth stream of the agent: noise drawn inside updates (TD3's target smoothing, SAC's
    reparameterised samples). SeedSequence children are numbered, so spawn(4)'s first three are
    agent_streams' three: adding this stream changed none of DDPG's draws."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])


def normal_rows(rngs: list[np.random.Generator], weight: torch.Tensor, mask: np.ndarray, dim: int) -> torch.Tensor:
    """(N, B, dim) standard normal draws for the batch rows that count (weight > 0) of the agents
    in `mask`, each from the agent's own generator; zeros elsewhere. Agent i thus draws exactly
    what it would alone with its own batch size, and a masked agent's generator does not move."""
    n, b = weight.shape[:2]
    out = np.zeros((n, b, dim), dtype=np.float32)
    rows = to_host((weight[:, :, 0] > 0).sum(dim=1))
    for i in np.flatnonzero(mask):
        out[i, :rows[i]] = rngs[i].standard_normal((int(rows[i]), dim))
    return to_device(out, weight.device)


# ---- exploration: eq. 5 ----------------------------------------------------------------

class OUNoise:
    """Ornstein-Uhlenbeck noise dx = theta (mu - x) dt + sigma dW, one process per agent.

    Euler-Maruyama per control step; x is in units of the action bound (the caller scales).
    """

    def __init__(self, rngs: list[np.random.Generator], act_dim: int, theta: float = 0.15,
                 sigma: float | np.ndarray = 0.2, dt: float = 1.0, mu: float = 0.0):
        self.rngs, self.act_dim = rngs, act_dim
        self.theta, self.dt, self.mu = theta, dt, mu
        self.sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (len(rngs),)).copy()
        self.x = np.full((len(rngs), act_dim), mu, dtype=float)

    def reset(self, agent: int | None = None) -> None:
        if agent is None:
            self.x[:] = self.mu
        else:
            self.x[agent] = self.mu

    def sample(self, agents: np.ndarray | None = None) -> np.ndarray:
        """Advance the processes of `agents` (default all) one step; returns all N states."""
        idx = np.arange(len(self.rngs)) if agents is None else np.flatnonzero(agents)
        if len(idx):
            # each agent's draw from its own generator; then the update for all of them at once, the
            # same elementwise float64 operations in the same order as agent by agent (the same bits)
            dw = np.stack([self.rngs[i].standard_normal(self.act_dim) for i in idx]) * math.sqrt(self.dt)
            x = self.x[idx]
            x += self.theta * (self.mu - x) * self.dt + self.sigma[idx, None] * dw
            self.x[idx] = x
        return self.x.copy()

    def stationary_std(self) -> np.ndarray:
        """Std of x once the discretised process has forgotten its start (AR(1) formula)."""
        a = 1.0 - self.theta * self.dt
        return self.sigma * math.sqrt(self.dt / (1.0 - a * a))


class GaussianNoise:
    """Uncorrelated N(0, sigma^2) noise per step and agent (TD3's exploration, Fujimoto et al. 2018
    section 6.1: N(0, 0.1) of the bound); the same interface as OUNoise, x is the last draw.
    With sigma 1 it is the standard normal eps that SAC's reparameterised policy samples with."""

    def __init__(self, rngs: list[np.random.Generator], act_dim: int, sigma: float | np.ndarray = 0.1):
        self.rngs, self.act_dim = rngs, act_dim
        self.sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (len(rngs),)).copy()
        self.x = np.zeros((len(rngs), act_dim))

    def reset(self, agent: int | None = None) -> None:
        """Nothing to forget between episodes: each draw is independent of the last."""

    def sample(self, agents: np.ndarray | None = None) -> np.ndarray:
        idx = np.arange(len(self.rngs)) if agents is None else np.flatnonzero(agents)
        if len(idx):      # each agent's draw from its own generator, scaled for all at once (the same bits)
            self.x[idx] = self.sigma[idx, None] * np.stack([self.rngs[i].standard_normal(self.act_dim) for i in idx])
        return self.x.copy()


# ---- replay memory, one per agent --------------------------------------------------------

class Replay:
    """Per-agent ring buffers in one (N, capacity, ...) tensor set on `device`; each agent samples
    with its rng (on the host: the indices go to the device, the transitions never leave it).

    A transition is one float32 row (obs | act | rew | next_obs | done) of one (N, capacity, D)
    tensor, and obs, act, ... are views of its columns: a step stores its transitions with one
    indexed write and a mini-batch is one gather (five of each cost ~0.15 ms more of a ~5 ms
    10-agent step).
    """

    def __init__(self, rngs: list[np.random.Generator], capacity: int, obs_dim: int, act_dim: int,
                 device: torch.device | str = "cpu"):
        n = len(rngs)
        self.rngs, self.capacity, self.device = rngs, capacity, torch.device(device)
        self.widths = [obs_dim, act_dim, 1, obs_dim, 1]
        self.rows = torch.zeros(n, capacity, sum(self.widths), device=self.device)
        self.obs, self.act, self.rew, self.next_obs, self.done = self.rows.split(self.widths, dim=2)
        self.ptr = np.zeros(n, dtype=np.int64)
        self.size = np.zeros(n, dtype=np.int64)
        self._weights: dict[bytes, torch.Tensor] = {}   # sample()'s weights, per mask of agents
        self._agent_rows = torch.arange(n, device=self.device)[:, None]   # gather()'s first index

    def add(self, agents: np.ndarray, obs, act, rew, next_obs, done) -> None:
        """Store one transition for each agent in the boolean mask `agents` (arrays are (N, ...))."""
        idx = np.flatnonzero(agents)
        if len(idx) == 0:
            return
        # The rows and their index pairs cross to the device in one copy each (float64 -> float32
        # rounds as torch does).
        k = len(idx)
        parts = [np.asarray(x)[idx].reshape(k, -1) for x in (obs, act, rew, next_obs, done)]
        ti, tp = to_device(np.stack([idx, self.ptr[idx]]), self.device, torch.int64)
        self.rows[ti, tp] = to_device(np.concatenate(parts, axis=1, dtype=np.float32), self.device)
        self.ptr[idx] = (self.ptr[idx] + 1) % self.capacity
        self.size[idx] = np.minimum(self.size[idx] + 1, self.capacity)

    def sample(self, batch_sizes: np.ndarray, agents: np.ndarray) -> "Batch":
        """Uniform mini-batches: agent i draws batch_sizes[i] indices from its own memory.

        Smaller batches are padded to the largest with weight 0, so agents with different
        batch sizes still share one matmul; agents outside the mask draw nothing (their rng
        does not advance) and get all-zero weights.
        """
        return self.gather(self.draw(batch_sizes, agents), batch_sizes, agents)

    def next_sizes(self, agents: np.ndarray) -> np.ndarray:
        """Each agent's memory size once add() has stored a transition for the agents in the mask."""
        return np.where(agents, np.minimum(self.size + 1, self.capacity), self.size)

    def draw(self, batch_sizes: np.ndarray, agents: np.ndarray, sizes: np.ndarray | None = None) -> np.ndarray:
        """sample()'s indices, (N, max batch) with zero padding, drawn from [0, sizes[i]) (default: the
        memory's size now). Drawn with next_sizes() before a step's add(), they are the very indices
        that sample() would draw after it (the agents' replay generators serve nothing else)."""
        sizes = self.size if sizes is None else sizes
        index = np.zeros((len(self.rngs), int(np.max(batch_sizes))), dtype=np.int64)
        for i in np.flatnonzero(agents):
            index[i, :batch_sizes[i]] = self.rngs[i].integers(0, sizes[i], size=int(batch_sizes[i]))
        return index

    def next_slot_readers(self, index: np.ndarray, batch_sizes: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """(N,) bool: the agents of the mask whose draw()n rows include the one their next add() writes
        (slot ptr[i]: the newest transition, or the oldest, which it overwrites). Their mini-batches
        must wait for that add; the others' can be gathered before it."""
        drawn = np.arange(index.shape[1]) < np.asarray(batch_sizes)[:, None]
        return ((index == self.ptr[:, None]) & drawn).any(axis=1) & np.asarray(agents, dtype=bool)

    def gather(self, index: np.ndarray, batch_sizes: np.ndarray, agents: np.ndarray) -> "Batch":
        """The mini-batch at draw()'s index: one gather on the device, and the rows' weights."""
        n, bmax = index.shape
        key = np.asarray(agents, dtype=bool).tobytes() + np.asarray(batch_sizes).tobytes()
        weight = self._weights.get(key)
        if weight is None:   # a handful of masks over a run (agents start, finish)
            if len(self._weights) >= 16:
                self._weights.clear()   # bounded: a run whose agents end one by one sees up to 2N masks
            w = np.zeros((n, bmax, 1), dtype=np.float32)
            for i in np.flatnonzero(agents):
                w[i, :batch_sizes[i]] = 1.0 / int(batch_sizes[i])
            weight = self._weights[key] = to_device(w, self.device)
        rows = self.rows[self._agent_rows, to_device(index, self.device, torch.int64)]
        return Batch(*rows.split(self.widths, dim=2), weight)

    def state_dict(self) -> dict:
        return {"obs": self.obs, "act": self.act, "rew": self.rew, "next_obs": self.next_obs,
                "done": self.done, "ptr": self.ptr, "size": self.size,
                "rngs": [r.bit_generator.state for r in self.rngs]}

    def load_state_dict(self, s: dict) -> None:
        for k in ("obs", "act", "rew", "next_obs", "done"):
            getattr(self, k).copy_(s[k])
        self.ptr[:], self.size[:] = s["ptr"], s["size"]
        for r, st in zip(self.rngs, s["rngs"]):
            r.bit_generator.state = st


@dataclass
class Batch:
    obs: torch.Tensor       # (N, B, obs_dim)
    act: torch.Tensor       # (N, B, act_dim)
    rew: torch.Tensor       # (N, B, 1)
    next_obs: torch.Tensor  # (N, B, obs_dim)
    done: torch.Tensor      # (N, B, 1) 1 where the episode terminated (no bootstrap)
    weight: torch.Tensor    # (N, B, 1) 1/batch_size, 0 for padding


# ---- the batched networks ----------------------------------------------------------------

def linear_init(gens: list[torch.Generator], fan_in: int, fan_out: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stacked (N, in, out) weights and (N, 1, out) biases, nn.Linear's default init per agent."""
    bound = 1.0 / math.sqrt(fan_in)
    w = torch.stack([torch.empty(fan_in, fan_out).uniform_(-bound, bound, generator=g) for g in gens])
    b = torch.stack([torch.empty(1, fan_out).uniform_(-bound, bound, generator=g) for g in gens])
    return w, b


def mlp(params: list[torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """One hidden ReLU layer, batched over agents: x (N, B, in) -> (N, B, out).

    Computed transposed, hᵀ = relu(w1ᵀ xᵀ + b1ᵀ), outᵀ = w2ᵀ hᵀ + b2ᵀ: the same products, and
    with more than one agent MKL's batched matmul runs them about twice as fast this way round
    (an actor's 6 outputs and a critic's 1 made x @ w the slow side); `python -m bench learner`
    times the whole update.
    """
    w1, b1, w2, b2 = params
    h_t = torch.relu(torch.baddbmm(b1.transpose(1, 2), w1.transpose(1, 2), x.transpose(1, 2)))
    out_t = torch.baddbmm(b2.transpose(1, 2), w2.transpose(1, 2), h_t)
    if out_t.shape[1] == 1:
        # A critic's (N, 1, B) as (N, B, 1): the same memory, and its gradient comes back in the
        # layout MKL's batched matmul is quick with (through a transpose's, the backward's outer
        # product w2 g took ~3x as long: 10 agents' update 1.22 -> 1.14 ms).
        return out_t.view(out_t.shape[0], out_t.shape[2], 1)
    return out_t.transpose(1, 2)


class StackedAdam:
    """Adam over agent-stacked tensors with a per-agent learning rate and an update mask.

    torch.optim.Adam takes one scalar rate per parameter group and would advance the moments of
    a masked agent; this is the same arithmetic (torch's non-fused formula) with a rate per agent,
    and agents outside the mask keep their weights, moments and step count.

    The moments of all the parameters (each (N, ...)) are one (N, P) buffer, and a step runs the
    formula once over it, then adds each parameter's slice of the result (one foreach call): the same
    elementwise arithmetic as tensor by tensor, bit for bit, in a dozen kernel calls where it took a
    dozen per tensor. At exp2's sizes a step was mostly call overhead.
    """

    def __init__(self, params: list[torch.Tensor], lr: torch.Tensor, betas=(0.9, 0.999), eps: float = 1e-8):
        n = len(lr)
        self.params, self.lr = params, lr.view(-1, 1)
        self.b1, self.b2, self.eps = betas[0], betas[1], eps
        # torch's CPU sqrt takes ~30x as long on a 0 or a denormal as on a normal float (258 vs 9 us over
        # a 10-agent critic's 54k moments here), and a moment is 0 wherever a weight never had a gradient
        # (a dead ReLU's, a constant input's): a 10-agent step spent ~0.24 ms of its ~5 ms there. step()
        # takes the root of max(v, floor): below the floor sqrt(v) / bc2_sqrt is under a quarter ulp of
        # eps (ulp(eps) >= eps 2^-24, bc2_sqrt >= sqrt(1 - b2) from step 1 on), so denom rounds to eps
        # either way. The same bits, at a normal float's speed.
        self.sqrt_floor = (eps * 2.0 ** -26 * math.sqrt(1.0 - self.b2)) ** 2
        assert self.sqrt_floor >= torch.finfo(torch.float32).tiny, "eps too small for a normal float floor"
        self.sizes = [p[0].numel() for p in params]
        self.m_flat = torch.zeros(n, sum(self.sizes), device=lr.device)
        self.v_flat = torch.zeros_like(self.m_flat)
        # per-parameter views of the moments, for the checkpoint (and its format)
        self.m, self.v = self._per_param(self.m_flat), self._per_param(self.v_flat)
        self.g_flat = torch.zeros_like(self.m_flat)
        self.g = self._per_param(self.g_flat)
        self._denom, self._delta = torch.zeros_like(self.m_flat), torch.zeros_like(self.m_flat)  # step()'s scratch
        self._deltas = self._per_param(self._delta)
        self.step_count = torch.zeros(n, 1, device=lr.device)

    def _per_param(self, flat: torch.Tensor) -> list[torch.Tensor]:
        return [x.view_as(p) for p, x in zip(self.params, flat.split(self.sizes, dim=1))]

    @torch.no_grad()
    def step(self, grads: list[torch.Tensor], mask: torch.Tensor) -> None:
        g = self.g_flat
        for dst, gi in zip(self.g, grads):
            dst.copy_(gi)          # into the flat buffer (one copy, whatever the gradient's layout)
        mask = mask.view(-1, 1).to(torch.float32)
        self.step_count += mask
        t = self.step_count.clamp(min=1.0)
        bc1 = 1.0 - self.b1 ** t
        bc2_sqrt = (1.0 - self.b2 ** t).sqrt()
        step_size = self.lr * mask / bc1
        m, v, denom, delta = self.m_flat, self.v_flat, self._denom, self._delta
        # The formula as m.lerp_(g, ..), v.mul_(..).addcmul_(g * mask, g, ..),
        # step_size * m / (v.sqrt() / bc2_sqrt + eps), op for op, into two scratch buffers: a
        # 10-agent critic's temporaries were ~0.7 MB each, six per step.
        m.lerp_(g, (1.0 - self.b1) * mask)
        v.mul_(1.0 - (1.0 - self.b2) * mask).addcmul_(torch.mul(g, mask, out=delta), g, value=1.0 - self.b2)
        torch.clamp_min(v, self.sqrt_floor, out=denom).sqrt_().div_(bc2_sqrt).add_(self.eps)
        torch.mul(step_size, m, out=delta).div_(denom)
        torch._foreach_sub_(self.params, self._deltas)

    def state_dict(self) -> dict:
        return {"m": self.m, "v": self.v, "step": self.step_count, "lr": self.lr}

    def load_state_dict(self, s: dict) -> None:
        for dst, src in zip(self.m + self.v, s["m"] + s["v"]):
            dst.copy_(src)
        self.step_count.copy_(s["step"].view_as(self.step_count))
        self.lr.copy_(s["lr"].view_as(self.lr))


@dataclass
class AgentParams:
    """Per-agent hyperparameters (arrays of length N)."""
    seeds: list[int]
    actor_lr: np.ndarray
    critic_lr: np.ndarray
    gamma: np.ndarray
    tau: np.ndarray
    batch_size: np.ndarray

    @classmethod
    def uniform(cls, seeds: list[int], actor_lr=1e-3, critic_lr=1e-3, gamma=0.9, tau=0.01, batch_size=32):
        n = len(seeds)
        full = lambda v, dt=float: np.broadcast_to(np.asarray(v, dtype=dt), (n,)).copy()  # noqa: E731
        return cls(list(seeds), full(actor_lr), full(critic_lr), full(gamma), full(tau), full(batch_size, np.int64))
