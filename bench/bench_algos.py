"""DDPG, TD3 and SAC on Pendulum-v1: the mean final evaluation return against the known figures.

    python -m bench algos [--quick]

Each algorithm trains its seeds batched (all seeds of one algo in one Trainer, the pendulum.toml
config plus the sizes below) for the same budget of env steps per agent, then every agent plays
EVAL_EPISODES noise-free episodes from fresh start states. Baselines measured in the same process:
the untrained actors' return (same evaluation) and DDPG, the project's original learner (wall time
ratio; return difference). The reference is Pendulum-v1 "solved", a mean return of about -200 or
better: the SB3 RL Zoo's agents reach -196 +- 119 (TD3), -176 +- 102 (SAC) and -190 +- 113 (DDPG)
in 20k steps, with two hidden layers of 400 and 300 units and gamma 0.98 (Hugging Face sb3/*-Pendulum-v1
model cards); our learners have the paper's one hidden layer.

Beside it, `update_cost`: one update of each learner at exp2's sizes (10 agents, obs 10, act 6,
hidden 300, batch 32; RLPD with as many demo rows), in ms and as a ratio to SAC's, RLPD with 2 and 10
critics (an env step of RLPD costs its UTD ratio, 10, of these): what the comparison's budget buys.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from learning.config import load_config
from learning.train import Trainer, agent_specs, make_env

ALGOS = ("ddpg", "td3", "sac")
REFERENCE = -200.0              # Pendulum-v1 solved (RL Zoo figures in the docstring)
EVAL_EPISODES = 10
# Budget per level: env steps per agent, seeds, network width, batch, warm-up (random-policy-free:
# each learner explores with its own noise from step 0).
LEVELS = {
    False: dict(steps=20_000, seeds=[0, 1, 2], hidden=256, batch_size=256, learning_starts=1000),
    True: dict(steps=6_000, seeds=[0, 1], hidden=128, batch_size=128, learning_starts=1000),
    "smoke": dict(steps=300, seeds=[0, 1], hidden=16, batch_size=16, learning_starts=100),
}


def evaluate(trainer: Trainer, episodes: int) -> np.ndarray:
    """(agents,) mean return of `episodes` noise-free episodes from distinct start states."""
    returns = [[r["return"] for r in trainer.evaluate(seed_offset=10_000_000 + 1000 * k)] for k in range(episodes)]
    return np.mean(returns, axis=0)


def run_algo(algo: str, level: dict, episodes: int) -> dict:
    steps = level["steps"]
    cfg = load_config("pendulum", algo=algo, seeds=level["seeds"], hidden=level["hidden"],
                      batch_size=level["batch_size"], learning_starts=level["learning_starts"],
                      episodes=max(1, steps // 200), memory_capacity=max(50_000, steps))
    specs = agent_specs(cfg)
    trainer = Trainer(cfg, specs, [make_env(cfg, True) for _ in specs])
    untrained = evaluate(trainer, episodes)
    t = time.perf_counter()
    trainer.run()
    wall = time.perf_counter() - t
    final = evaluate(trainer, episodes)
    last_train = [np.mean([r.episode_return for r in trainer.records if r.agent == i][-10:])
                  for i in range(len(specs))]
    return {"final_return": float(final.mean()), "final_return_min_seed": float(final.min()),
            "final_return_max_seed": float(final.max()),
            "per_seed": {f"seed{s.seed}": float(v) for s, v in zip(specs, final)},
            "untrained_return": float(untrained.mean()),
            "last_10_training_episodes_return": float(np.mean(last_train)),
            "updates_per_agent": int(trainer.updates[0]), "wall_s": wall,
            "reached_reference": bool(final.mean() >= REFERENCE)}


def update_cost(rounds: int = 20) -> dict:
    """ms per update at exp2's sizes, each learner timed in turn on the same random batch, best of 3."""
    from learning.batched import AgentParams, Batch, OUNoise
    from learning.ddpg import BatchedDDPG
    from learning.rlpd import BatchedRLPD
    from learning.sac import BatchedSAC
    n, b, obs, act = 10, 32, 10, 6
    hp = AgentParams(list(range(n)), np.full(n, 1e-3), np.full(n, 1e-3), np.full(n, 0.9), np.full(n, 1e-3),
                     np.full(n, b, dtype=np.int64))
    lo, hi = -np.full(act, 0.0349), np.full(act, 0.0349)
    g = torch.Generator().manual_seed(0)

    def batch() -> Batch:
        r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
        return Batch(r(n, b, obs), 0.03 * r(n, b, act), r(n, b, 1), r(n, b, obs), torch.zeros(n, b, 1),
                     torch.full((n, b, 1), 1.0 / b))
    mask = np.ones(n, dtype=bool)
    learners = {
        "ddpg": (BatchedDDPG(obs, act, lo, hi, 300, hp, OUNoise([np.random.default_rng(i) for i in range(n)], act,
                                                              0.15, 0.3, 1.0)), {}),
        "sac": (BatchedSAC(obs, act, lo, hi, 300, hp), {}),
        "rlpd_e2": (BatchedRLPD(obs, act, lo, hi, 300, hp, ensemble=2), {"demo": batch()}),
        "rlpd_e10": (BatchedRLPD(obs, act, lo, hi, 300, hp, ensemble=10), {"demo": batch()}),
    }
    data = batch()
    out = {}
    for name, (agent, kw) in learners.items():
        agent.update(data, mask, **kw)                       # warm-up
        best = math.inf
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(rounds):
                agent.update(data, mask, **kw)
            best = min(best, (time.perf_counter() - t) / rounds)
        out[f"{name}_ms"] = 1000 * best
    for name in learners:
        out[f"{name}_x_sac"] = out[f"{name}_ms"] / out["sac_ms"]
    return out


def main(quick: bool | str = False) -> dict:
    torch.set_num_threads(1)
    level = LEVELS[quick]
    episodes = 1 if quick == "smoke" else EVAL_EPISODES
    res: dict = {"budget_steps": level["steps"], "seeds": len(level["seeds"]), "hidden": level["hidden"],
                 "reference_return": REFERENCE}
    for algo in ALGOS:
        res[algo] = run_algo(algo, level, episodes)
    for algo in ALGOS:
        res[algo]["wall_ratio_vs_ddpg"] = res[algo]["wall_s"] / res["ddpg"]["wall_s"]
        res[algo]["return_minus_ddpg"] = res[algo]["final_return"] - res["ddpg"]["final_return"]
    res["update_cost"] = update_cost(3 if quick == "smoke" else 20)

    print(f"Pendulum-v1, {level['steps']} env steps per agent, {len(level['seeds'])} seeds batched per algo, "
          f"hidden {level['hidden']}, batch {level['batch_size']}, {episodes} eval episodes per agent")
    print(f"{'algo':6s} {'final return':>13s} {'seeds min..max':>17s} {'untrained':>10s} {'vs DDPG':>8s} "
          f"{'wall s':>7s} {'x DDPG':>7s}  reference >= {REFERENCE:.0f}")
    for algo in ALGOS:
        r = res[algo]
        seeds = f"{r['final_return_min_seed']:8.1f}..{r['final_return_max_seed']:<8.1f}"
        print(f"{algo:6s} {r['final_return']:13.1f} {seeds} "
              f"{r['untrained_return']:10.1f} {r['return_minus_ddpg']:+8.1f} {r['wall_s']:7.0f} "
              f"{r['wall_ratio_vs_ddpg']:7.2f}  {'reached' if r['reached_reference'] else 'NOT reached'}")
    u = res["update_cost"]
    print("one update at exp2's sizes (10 agents), ms and x SAC: " + ", ".join(
        f"{k} {u[k + '_ms']:.1f} ({u[k + '_x_sac']:.2f}x)" for k in ("ddpg", "sac", "rlpd_e2", "rlpd_e10")))
    return res


if __name__ == "__main__":
    main(quick=True)
