"""Learner speed: per-update cost against bare torch DDPG, batched-agent throughput, exp2 run time.

    python -m bench learner [--quick]

Baselines are measured in the same process: the update cost is a ratio to a textbook
nn.Linear + torch.optim.Adam DDPG update of the same size (bench/reference_ddpg.py); the
batched throughput is a ratio to one agent in the same loop, both with each agent's env stepped
in turn and with all agents' twins in one call (cfg.vec_env, twin.vec_bhr; on 1 and 2 threads,
beside the update on a second thread and, for comparison, stepped before it),
and the env part is also timed alone, per agent-step, each way. The headline 10-vs-1 figure is
taken in interleaved chunks (interleaved(): each way's trainer runs a few hundred steps in turn
with the 1-agent one, and each chunk's ratio is against the 1-agent chunk beside it), since this
VM's pace drifts within minutes. Whole `make exp1` / `make exp2` times are read from the newest
full runs' summary.json under recordings/runs/ (not rerun here).

    python -m bench.bench_learner --chunks 12      # only the interleaved 10-vs-1 figure

    LEARNER_DEVICE=cuda python -m bench learner    # the same figures with the learner on a GPU

LEARNER_DEVICE (cpu by default; cuda, cuda:N, auto as --device) puts both the batched learner
and the bare torch baseline on that device.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np
import torch

from learning.config import load_config, resolve_device
from learning.batched import AgentParams, Replay
from learning.ddpg import BatchedDDPG
from bench.reference_ddpg import PlainDDPG
from learning.train import Trainer, agent_specs, make_env
from twin.paths import RECORDINGS_DIR
from twin.vec_bhr import VecBHR

DEVICE = os.environ.get("LEARNER_DEVICE", "cpu")


def time_updates(fn, n: int) -> float:
    for _ in range(20):
        fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def update_cost(cfg, n_updates: int) -> dict:
    """Seconds per update: ours (sampling from the replay included) vs bare torch on a fixed batch."""
    obs_dim, act_dim = 10, 6                      # exp2 sizes
    hp = AgentParams.uniform([0], cfg.actor_lr, cfg.critic_lr, cfg.gamma, cfg.tau, cfg.batch_size)
    dev = resolve_device(cfg.device)
    agent = BatchedDDPG(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), cfg.hidden, hp, device=dev)
    replay = Replay([np.random.default_rng(0)], cfg.memory_capacity, obs_dim, act_dim, device=dev)
    rng = np.random.default_rng(1)
    for _ in range(2000):
        replay.add(np.array([True]), rng.normal(size=(1, obs_dim)), rng.uniform(-1, 1, (1, act_dim)),
                   rng.normal(size=1), rng.normal(size=(1, obs_dim)), np.zeros(1))
    mask, bs = np.array([True]), np.array([cfg.batch_size])
    ours = time_updates(lambda: agent.update(replay.sample(bs, mask), mask), n_updates)
    plain = PlainDDPG(obs_dim, act_dim, cfg.hidden, 1.0, 0.0, cfg.actor_lr, cfg.critic_lr, cfg.gamma, cfg.tau)
    for net in (plain.actor, plain.critic, plain.actor_target, plain.critic_target):
        net.to(dev)                                # in place: the Adams keep their parameters
    b = cfg.batch_size
    s, a, r = torch.randn(b, obs_dim), torch.rand(b, act_dim), torch.randn(b, 1)
    s2, d = torch.randn(b, obs_dim), torch.zeros(b, 1)
    s, a, r, s2, d = (x.to(dev) for x in (s, a, r, s2, d))
    bare = time_updates(lambda: plain.update(s, a, r, s2, d), n_updates)
    return {"ours_s": ours, "bare_torch_s": bare, "ratio": ours / bare}


def throughput(cfg, n_agents: int, steps: int, vec: bool = False, threads: int = 2, overlap: bool = True,
               learning_starts: int | None = None) -> float:
    """Agent-steps per second of the full loop (env step + act + store + update) on exp2, from its first
    update on: a warm-up of learning_starts steps (exp2's own, 1,000, unless given) fills the memories,
    as a run's first steps do. vec: the agents' twins stepped in one call (cfg.vec_env) on `threads`
    threads, beside the update on a second thread (overlap, cfg.vec_overlap) or before it."""
    starts = cfg.learning_starts if learning_starts is None else learning_starts
    tr = exp2_trainer(cfg.replace(learning_starts=starts), n_agents, vec, vec_threads=threads, vec_overlap=overlap)
    t = time.perf_counter()
    tr.run(max_steps=starts + 10 + steps)
    return n_agents * steps / (time.perf_counter() - t)


def env_cost(cfg, n_agents: int, steps: int, vec: bool = False, threads: int = 2) -> float:
    """Seconds per agent-step of the env part alone: n exp2 TSC envs (the throughput's) stepped in
    turn, or in one VecBHR call, on fixed random actions; resets as episodes end included."""
    envs = [make_env(cfg, True) for _ in range(n_agents)]
    v = VecBHR(envs, threads) if vec else None
    for i, e in enumerate(envs):
        v.reset(i, seed=i) if v else e.reset(seed=i)
    acts = np.random.default_rng(0).uniform(-0.03, 0.03, (steps, n_agents, 6))
    t = time.perf_counter()
    for k in range(steps):
        if v is not None:
            _, _, te, tr, _ = v.step(acts[k])
            for i in np.flatnonzero(te | tr):
                v.reset(i, seed=k)
            continue
        for i, e in enumerate(envs):
            _, _, te, tr, _ = e.step(acts[k, i])
            if te or tr:
                e.reset(seed=k)
    return (time.perf_counter() - t) / (steps * n_agents)


FULL_SCHEDULE = {"exp1": (300, 10), "exp2": (500, 8)}   # episodes, agents of the default `make` run


def newest_full_run(name: str) -> dict | None:
    """Newest run of `make <name>` on its full schedule (reduced-budget runs do not count)."""
    episodes, agents = FULL_SCHEDULE[name]
    for path in sorted((RECORDINGS_DIR / "runs").glob(f"{name}-2*/summary.json"), reverse=True):
        s = json.loads(path.read_text())
        if s.get("episodes", 0) >= episodes and s.get("agents", 0) >= agents:
            return s
    return None


def main(quick: bool = False) -> dict:
    torch.set_num_threads(1)
    cfg = load_config("exp2", device=DEVICE)
    res: dict = {}
    upd = update_cost(cfg, 20 if quick == "smoke" else 200 if quick else 2000)
    res["update"] = upd
    steps = 40 if quick == "smoke" else 300 if quick else 2000
    starts = 50 if quick == "smoke" else None      # smoke: a short warm-up, not exp2's 1,000 steps
    sps = {n: throughput(cfg, n, steps, learning_starts=starts) for n in (1, 4, 10)}
    res["agent_steps_per_s"] = sps
    res["batched_speedup"] = {n: sps[n] / sps[1] for n in sps}
    # The same loop with the vectorised twin, in this process right after the per-env figures: its
    # step beside the update (the default), on 1 thread, and before the update as without overlap.
    # "10" is exp2.toml's own setting (1 thread: the update has the other core).
    th = cfg.vec_threads
    vsps = {"1": throughput(cfg, 1, steps, vec=True, threads=th, learning_starts=starts),
            "10": throughput(cfg, 10, steps, vec=True, threads=th, learning_starts=starts),
            "10_2_threads": throughput(cfg, 10, steps, vec=True, threads=2, learning_starts=starts),
            "10_no_overlap": throughput(cfg, 10, steps, vec=True, threads=th, overlap=False,
                                        learning_starts=starts)}
    res["vec_agent_steps_per_s"] = vsps
    res["vec_speedup"] = {"10_vs_vec_1": vsps["10"] / vsps["1"], "10_vs_per_env_1": vsps["10"] / sps[1],
                          "10_no_overlap_vs_per_env_1": vsps["10_no_overlap"] / sps[1]}
    # The headline 10-vs-1 figure, in interleaved chunks (this VM's pace drifts: see interleaved()).
    inter = interleaved(2, 20, learning_starts=50) if quick == "smoke" else interleaved(8 if quick else 16)
    res["interleaved"] = {k: v for k, v in inter.items() if k not in ("rates", "ratios")}   # per chunk: printed
    env_steps = 20 if quick == "smoke" else 200 if quick else 1000
    res["env_us_per_agent_step"] = {
        f"{way}_{n}": env_cost(cfg, n, env_steps, vec=way != "per_env", threads=th) * 1e6
        for way, th in (("per_env", 1), ("vec_1_thread", 1), ("vec_2_threads", 2)) for n in (1, 10)}
    # One exp2 run: 500 episodes x 200 steps, an update each step, one agent.
    total = cfg.episodes * 200
    if quick:
        res["exp2_run_s"] = total / sps[1]
        res["exp2_run_measured"] = False
    else:
        c = cfg.replace(seeds=[0])
        tr = Trainer(c, agent_specs(c, ("tsc",)), [make_env(c, True)])
        t = time.perf_counter()
        tr.run()
        res["exp2_run_s"] = time.perf_counter() - t
        res["exp2_run_measured"] = True
    for name in ("exp1", "exp2"):
        s = newest_full_run(name)
        res[f"make_{name}_s"] = None if s is None else s["wall_s"]

    print(f"learner on {resolve_device(cfg.device)} (LEARNER_DEVICE={DEVICE})")
    print(f"{'figure':58s} {'value':>12s} {'baseline':>12s} {'ratio':>7s}  target")
    print(f"{'DDPG update, exp2 size (hidden %d, batch %d), ms' % (cfg.hidden, cfg.batch_size):58s} "
          f"{upd['ours_s'] * 1e3:12.3f} {upd['bare_torch_s'] * 1e3:12.3f} {upd['ratio']:7.2f}  <= 1.3 x bare torch")
    for n in (1, 4, 10):
        print(f"{'agent-steps/s, %2d batched agent(s) on BHRSteer (full loop)' % n:58s} {sps[n]:12.0f} "
              f"{sps[1]:12.0f} {sps[n] / sps[1]:7.2f}  " + ("10 agents >= 5 x one" if n == 10 else ""))
    for key, label in (("1", f" 1 agent,  {th} thread(s)"), ("10", f"10 agents, {th} thread(s)"),
                       ("10_2_threads", "10 agents, 2 threads"), ("10_no_overlap", "10, stepped first ")):
        print(f"{'  vectorised twin, ' + label + ' (vs per-env 1)':58s} {vsps[key]:12.0f} "
              f"{sps[1]:12.0f} {vsps[key] / sps[1]:7.2f}  " + ("10 agents >= 5 x one" if key == "10" else ""))
    print(f"{'  vectorised twin, 10 agents vs its 1 agent':58s} {vsps['10']:12.0f} {vsps['1']:12.0f} "
          f"{vsps['10'] / vsps['1']:7.2f}")
    env = res["env_us_per_agent_step"]
    for way, label in (("vec_1_thread", "1 thread "), ("vec_2_threads", "2 threads")):
        for n in (1, 10):
            v, solo = env[f"{way}_{n}"], env[f"per_env_{n}"]
            print(f"{'env alone, us/agent-step, %2d env(s), vec %s vs solo' % (n, label):58s} "
                  f"{v:12.1f} {solo:12.1f} {v / solo:7.2f}")
    print_interleaved(inter)
    paper = 6.7 * 3600
    tag = "measured" if res["exp2_run_measured"] else "extrapolated from 1-agent rate"
    print(f"{'one exp2 run, 100k steps + updates, s (' + tag + ')':58s} {res['exp2_run_s']:12.0f} "
          f"{paper:12.0f} {res['exp2_run_s'] / paper:7.4f}  < 300 s (paper 6.7 h)")
    for name, target in (("exp1", 3600), ("exp2", 900)):
        v = res[f"make_{name}_s"]
        print(f"{'make ' + name + ' wall time, s (newest full run)':58s} "
              f"{(f'{v:12.0f}' if v is not None else '    not run')} {target:12d} "
              f"{(f'{v / target:7.2f}' if v is not None else '      -')}  < {target // 60} min")
    return res


def exp2_trainer(cfg, n_agents: int, vec: bool, **kw) -> Trainer:
    """A TSC trainer of n exp2 agents, warmed past its learning_starts (exp2's 1,000 unless kw gives
    one: its memories filled, the updates running); kw: vec_overlap, vec_process, vec_threads."""
    c = cfg.replace(seeds=list(range(n_agents)), episodes=10_000, vec_env=vec, **kw)
    specs = agent_specs(c, ("tsc",))
    tr = Trainer(c, specs, [make_env(c, True) for _ in specs])
    tr.run(max_steps=c.learning_starts + 10)
    return tr


# The ways of stepping 10 agents that interleaved() compares with one agent on its solo env.
WAYS = {"10 in a child process": dict(vec_overlap=True, vec_process=True),
        "10 on a thread": dict(vec_overlap=True, vec_process=False),
        "10 stepped first": dict(vec_overlap=False)}


def interleaved(chunks: int = 12, chunk: int = 300, ways: dict | None = None,
                learning_starts: int | None = None) -> dict:
    """10 vectorised agents against 1 per-env agent, in chunks taken in turn: each trainer is built
    and warmed once, then runs `chunk` steps at a time, one trainer after the other, `chunks` times.
    This VM's pace drifts by 10-25 % within minutes, so a single run of each reads the drift as
    much as the code; here each chunk's ratio is against the 1-agent chunk just before it, and the
    figure is the median. Returns agent-steps/s per chunk and the ratios."""
    torch.set_num_threads(1)
    cfg = load_config("exp2", device=DEVICE)
    ways = WAYS if ways is None else ways
    if learning_starts is not None:
        cfg = cfg.replace(learning_starts=learning_starts)
    trainers = {"1 per-env": exp2_trainer(cfg, 1, False)}
    trainers.update({name: exp2_trainer(cfg, 10, True, **kw) for name, kw in ways.items()})
    rates: dict[str, list[float]] = {k: [] for k in trainers}
    for _ in range(chunks):
        for name, tr in trainers.items():
            start = int(tr.total_steps.max())
            t = time.perf_counter()
            tr.run(max_steps=start + chunk)
            rates[name].append(len(tr.specs) * chunk / (time.perf_counter() - t))
    for tr in trainers.values():
        if tr.vec is not None:
            tr.vec.close()
    one = np.array(rates["1 per-env"])
    ratios = {k: (np.array(v) / one).tolist() for k, v in rates.items() if k != "1 per-env"}
    return {"chunk": chunk, "chunks": chunks, "rates": rates, "ratios": ratios,
            "median_ratio": {k: float(np.median(v)) for k, v in ratios.items()},
            "min_ratio": {k: float(np.min(v)) for k, v in ratios.items()},
            "median_rate": {k: float(np.median(v)) for k, v in rates.items()}}


def print_interleaved(res: dict) -> None:
    print(f"10 vectorised agents vs 1 per-env agent, {res['chunks']} interleaved chunks of {res['chunk']} "
          f"steps (median, [lowest chunk]); target >= 5x:")
    print(f"  1 per-env agent: {res['median_rate']['1 per-env']:.0f} agent-steps/s")
    for k, r in res["median_ratio"].items():
        print(f"  {k:24s} {res['median_rate'][k]:6.0f} agent-steps/s  {r:.2f}x  [{res['min_ratio'][k]:.2f}x]  "
              f"chunks: {' '.join(f'{x:.2f}' for x in res['ratios'][k])}")


def overlap_rounds(rounds: int = 3, steps: int = 600) -> list[dict]:
    """The vectorised twin beside the update against it stepped first, in interleaved rounds (this
    VM's pace drifts by minutes, so only same-round ratios mean anything): agent-steps/s of one
    per-env agent, and of 10 vectorised agents stepped first and beside (1 thread, exp2.toml's),
    and beside on 2 threads."""
    torch.set_num_threads(1)
    cfg = load_config("exp2", device=DEVICE)
    out = []
    for r in range(rounds):
        row = {"1_per_env": throughput(cfg, 1, steps),
               "10_first": throughput(cfg, 10, steps, vec=True, threads=1, overlap=False),
               "10_beside": throughput(cfg, 10, steps, vec=True, threads=1),
               "10_beside_2_threads": throughput(cfg, 10, steps, vec=True, threads=2)}
        out.append(row)
        one = row["1_per_env"]
        print(f"round {r + 1}: 1 per-env {one:.0f} | " + " | ".join(
            f"{k} {v:.0f} ({v / one:.2f}x)" for k, v in row.items() if k != "1_per_env"), flush=True)
    return out


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser(description="learner bench; --overlap-rounds: only the interleaved "
                                             "beside-vs-first comparison")
    ap.add_argument("--overlap-rounds", type=int, default=0, metavar="N")
    ap.add_argument("--chunks", type=int, default=0, metavar="N",
                    help="only the 10-vs-1 figure: N interleaved chunks of each way (see interleaved())")
    a = ap.parse_args()
    if a.chunks:
        print_interleaved(interleaved(a.chunks))
    else:
        overlap_rounds(a.overlap_rounds) if a.overlap_rounds else main(quick=True)
