"""Learning from the demonstration other than through TSC's reward: the two baselines of issue #14.

Both use the very demonstration TSC shapes its reward with, so "TSC against X" compares ways of
using one demo, not "a demo against none" (experiments/compare.py runs them side by side).

  fd  DDPGfD-style (Vecerik et al. 2017; Nair et al. 2018, "Overcoming exploration in RL with
      demonstrations"). The demo is played through the agent's own env as transitions
      (`demo_transitions`: each step's action is eq. 7's increment towards the demo's next angles,
      within the action bound), and those are kept for good in a demo memory beside the agent's ring
      buffer (`DemoReplay`). Every update draws `demo_batch_size` of them on top of its `batch_size`:
      the critic and the actor's Q term learn from both, and the actor also gets a behaviour-cloning
      loss on the demo rows, Q-filtered: only where the critic rates the demo's action above the
      actor's own (Nair et al. 2018, eq. 5), ||π(s) - a||² in units of the action bound, weighted
      `bc_weight` (`BatchedDDPGfD`).
  bc  Behaviour-cloning pretraining, then DDPG fine-tuning: the actor regresses the demo's actions
      for `bc_pretrain_steps` Adam steps before any env step (`pretrain_bc`), and its target starts
      there; then the learner trains on the env's reward as usual. The critic starts from scratch,
      which is the recipe's known weakness (the fine-tuning can unlearn the demo) and part of what the
      comparison measures.

The task's own reward is the reward of both (compare.py gives them a demo-free env); the demo never
enters the reward, only the memory and the actor's loss.
"""
from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from learning.batched import Batch, Replay, StackedAdam, to_device, to_host
from learning.ddpg import BatchedDDPG
from twin.demo import Demo
from twin.envs import follow_demo


def agent_demo_rng(seed: int) -> np.random.Generator:
    """A fifth stream of the agent, for its demo-memory draws: SeedSequence children are numbered,
    so spawn(5)'s first four are agent_streams' three and agent_update_rng's, none of which moves."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(5)[4])


# ---- the demonstration as transitions ------------------------------------------------------------

@dataclass
class DemoTransitions:
    """One played demonstration: (T, ...) float64 arrays, rewards as the env gave them (unscaled)."""
    obs: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    next_obs: np.ndarray
    done: np.ndarray          # 1 where the episode terminated (success), not where it was truncated
    final_info: dict

    def __len__(self) -> int:
        return len(self.act)


def demo_transitions(env: gym.Env, demo: Demo | str, seed: int = 0) -> DemoTransitions:
    """`demo` played through a BHR twin env as its own actions (twin.envs.follow_demo), as
    transitions: one episode, until the env ends it; the env's reward is whatever that env gives
    (the agent's own)."""
    from twin.contract import step_info
    rows: dict[str, list] = {k: [] for k in ("obs", "act", "rew", "next_obs", "done")}
    info: dict = {}
    for obs, a, r, nxt, term, _, info in follow_demo(env, demo, seed):
        for k, v in (("obs", obs), ("act", a), ("rew", r), ("next_obs", nxt), ("done", float(term))):
            rows[k].append(np.ravel(v))
    si = step_info(info)
    o, a, r, o2, d = (np.asarray(rows[k], dtype=np.float64) for k in rows)
    return DemoTransitions(o, a, r[:, 0], o2, d[:, 0], final_info={} if si is None else si.figures())


# ---- the demo memory, one per agent --------------------------------------------------------------

class DemoReplay(Replay):
    """Per-agent demonstration memories: a Replay (N, D rows, D: the longest demo) filled once and never
    overwritten; its sample is Replay's with one batch size for all. An agent without a demo has size 0
    and draws nothing."""

    def __init__(self, rngs: list[np.random.Generator], demos: list[DemoTransitions | None], reward_scale: float,
                 obs_dim: int, act_dim: int, device: torch.device | str = "cpu"):
        super().__init__(rngs, max([len(d) for d in demos if d is not None] or [1]), obs_dim, act_dim, device)
        for i, d in enumerate(demos):
            if d is None:
                continue
            k = len(d)
            # Replay's row (obs | act | rew | next_obs | done), rounded to float32 as Replay.add rounds
            rows = np.concatenate([d.obs, d.act, (d.rew * reward_scale)[:, None], d.next_obs,
                                   np.asarray(d.done, dtype=np.float64)[:, None]], axis=1, dtype=np.float32)
            self.rows[i, :k] = to_device(rows, self.device)
            self.size[i], self.ptr[i] = k, k % self.capacity

    def sample(self, batch_size: int, agents: np.ndarray) -> Batch:
        """batch_size uniform draws per agent of the mask that has a demo; weight 1/batch_size there,
        0 elsewhere (an agent outside the mask, or without a demo, draws nothing)."""
        return super().sample(np.full(len(self.rngs), batch_size), np.asarray(agents, dtype=bool) & (self.size > 0))

    def state_dict(self) -> dict:   # the rows come from the demo again: only the draws are state
        return {"rngs": [r.bit_generator.state for r in self.rngs]}

    def load_state_dict(self, s: dict) -> None:
        for r, st in zip(self.rngs, s["rngs"]):
            r.bit_generator.state = st


def joined(batch: Batch, demo: Batch) -> Batch:
    """The ring buffer's rows and the demo's in one batch, each row weighted 1/(b + b_demo) of its
    agent, so the critic's and the Q term's means run over both (DDPGfD's mixed minibatch)."""
    mine, theirs = (batch.weight > 0).float(), (demo.weight > 0).float()
    w = 1.0 / (mine.sum(dim=1, keepdim=True) + theirs.sum(dim=1, keepdim=True)).clamp(min=1.0)
    cat = lambda a, b: torch.cat([a, b], dim=1)  # noqa: E731
    return Batch(cat(batch.obs, demo.obs), cat(batch.act, demo.act), cat(batch.rew, demo.rew),
                 cat(batch.next_obs, demo.next_obs), cat(batch.done, demo.done),
                 cat(mine * w, theirs * w))


def clone_error(agent: BatchedDDPG, demo: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The actors' actions at the demo's states, and per row ||π(s) - a||² in units of the action
    bound (N, B, 1): the behaviour-cloning error of both recipes."""
    pi = agent.pi(agent.actor, demo.obs)
    return pi, ((pi - demo.act) / agent.act_scale).square().sum(dim=-1, keepdim=True)


# ---- DDPGfD: the mixed batch and the Q-filtered BC loss ------------------------------------------

class BatchedDDPGfD(BatchedDDPG):
    """BatchedDDPG whose update takes a demo batch too (module doc, `fd`); without one it is DDPG's."""

    def __init__(self, *args, bc_weight: float = 1.0, **kw):
        super().__init__(*args, **kw)
        self.bc_weight = float(bc_weight)

    def bc_error(self, demo: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Per demo row: ||π(s) - a||² in units of the action bound (N, B, 1), and the Q-filter
        1[Q(s, a) > Q(s, π(s))] (Nair et al. 2018, eq. 5), which takes no gradient."""
        pi, err = clone_error(self, demo)
        with torch.no_grad():
            keep = (self.q(self.critic, demo.obs, demo.act) > self.q(self.critic, demo.obs, pi)).float()
        return err, keep

    def update(self, batch: Batch, mask: np.ndarray, demo: Batch | None = None) -> tuple[np.ndarray, np.ndarray]:
        if demo is None:
            return super().update(batch, mask)
        m = to_device(np.asarray(mask, dtype=np.float32), self.device)
        both = joined(batch, demo)
        y = self.critic_target_value(both)
        td = self.q(self.critic, both.obs, both.act) - y
        critic_loss = (both.weight * td.square()).sum(dim=(1, 2))
        grads = torch.autograd.grad(critic_loss.sum(), self.critic)
        self.critic_opt.step(grads, m)

        q_pi = self.q(self.critic, both.obs, self.pi(self.actor, both.obs))
        err, keep = self.bc_error(demo)
        actor_loss = -(both.weight * q_pi).sum(dim=(1, 2)) + self.bc_weight * (demo.weight * keep * err).sum(dim=(1, 2))
        grads = torch.autograd.grad(actor_loss.sum(), self.actor)
        self.actor_opt.step(grads, m)
        self.soft_update(m)
        return to_host(critic_loss), to_host(actor_loss)


# ---- BC pretraining --------------------------------------------------------------------------------

def pretrain_bc(agent: BatchedDDPG, demos: DemoReplay, steps: int, batch_size: int) -> np.ndarray:
    """`steps` Adam steps of the actors of the agents with a demo on the mean ||π(s) - a||² (units of
    the bound) of `batch_size` demo draws each; then each such actor's target is set to it. Returns
    the last step's losses (0 for agents without a demo, whose actors stay as they were)."""
    mask_np = demos.size > 0
    mask = to_device(mask_np.astype(np.float32), agent.device)
    # its own Adam (the actor's rates), so fine-tuning starts with the fresh moments DDPG starts with
    opt = StackedAdam(agent.actor, agent.actor_opt.lr.view(-1).clone())
    loss = torch.zeros(agent.n)
    for _ in range(steps):
        d = demos.sample(batch_size, mask_np)
        loss = (d.weight * clone_error(agent, d)[1]).sum(dim=(1, 2))
        opt.step(torch.autograd.grad(loss.sum(), agent.actor), mask)
    with torch.no_grad():
        for t, p in zip(agent.actor_target, agent.actor):
            t.copy_(torch.where(mask.view(-1, 1, 1) > 0, p.detach(), t))
    return to_host(loss)
