"""Does TSC beat the real alternatives? exp2, methods x demonstrations x seeds, paired by seed.

    python -m experiments.compare --quick                       # a minute: the machinery
    python -m experiments.compare --seeds 0 1 2 3 4 5 6 7 8 9 --episodes 60
    make compare ARGS="--quick"
    make compare ARGS="--quick --ray auto"                             # on a Ray cluster (cluster.py)
    make compare ARGS="--ray 10.0.0.5:6379 --ray-groups 64"            # 64 groups over the learners

Methods (`METHODS`: learner, reward, demo learning), all on the exp2 twin with one config (exp2.toml):

  ddpg, td3, sac              the task's own reward (eqs. 13-15): no demonstration
  ddpg+tsc, td3+tsc, sac+tsc  TSC: the demonstration's term r3 added (eq. 16), the paper's method
  ddpg+pbrs                   potential-based shaping with the TSC term as potential, F = γΦ(s') - Φ(s)
                              (Ng et al. 1999; twin.tsc.PotentialShaping): the same demo, policy-invariant
  ddpg+fd                     DDPGfD-style (Nair et al. 2018): the demo played through the env as
                              transitions in a memory of their own, joining every batch, plus a
                              Q-filtered behaviour-cloning loss; the task's own reward (from_demo.py)
  ddpg+bc                     behaviour-cloning pretraining on those transitions, then DDPG on the
                              task's own reward (from_demo.py)
  rlpd                        RLPD (Ball et al. 2023, learning/rlpd.py): SAC with a LayerNorm critic
                              ensemble, a high update-to-data ratio and every batch half from that
                              same demo memory; the task's own reward

Baselines (`BASELINES`, experiments/baselines.py), judged alike: zero action, the demo replayed
open-loop, the demo tracked by a controller in the twin, and behaviour cloning alone (no RL).

Demonstrations (`--demos`): `oracle` (the shipped IK solution, twin/demos/steer_left_30.csv) and
`shelf:<variant>`, takes of a twin.demo_variants motion through the real shelf path
(experiments/shelf_takes.py: emulator, pty, shelf service, Kalman filter, a take over a bus), made once
into <out>/takes/seed-K/ by emulator seeds 0..N-1 (`--takes-per-variant`, 5) or read from --takes DIR;
seed s trains on take s % N. `shelf:oracle` is the control: the oracle's own motion through the shelf,
so the shelf path's effect is seen apart from the demonstrator's. A method without a demo runs once.
A variant may carry its parameter, for sweeps: `shelf:offset=4` (a 4 deg calibration offset on every
joint), `shelf:pace=0.5` (the turn at 0.5x the oracle's pace), taken through the same shelf path and
named so in every result (twin.demo_variants.parse says what is accepted).

The protocol (experiments/evaluation.py): success is the measure. Every `--eval-every` episodes' worth
of env steps, each agent's actor is rolled noise-free from 5 start poses; it succeeds when every start
holds the goal 1 s, paper-like (2 deg, 30 mm) or strict (0.5 deg, 4 mm), and it stops training once it
succeeds at `--stop-on`. Time to success in episodes, env steps and training wall time; intervals over
the seeds (Wilson for rates, bootstrap for medians, a run that never succeeds counting as infinitely
late). Training episodes end on success too (`success_hold_steps` 8, strict), but the value bootstraps
through it (cfg.success_is_terminal false: r2 and TSC's r3 are positive near the goal, so a terminal
success would make hovering outside the tolerance pay). Each method's agents of one learner train
together in one batched Trainer, each seed with every method (the seed fixes the network init, noise
and replay draws of that agent, and its take, so a seed is a pair). With --ray, each learner's agents
split into groups, one Ray task each (as many as the cluster has CPUs, or --ray-groups), and
agents.csv comes out the same (to float rounding). Paired per seed: each demo method against its
learner without a demo, TSC against each other way of using the demo, every learner against the
replay, on success and on the balanced return (r1 + 14.5 r2: the palms weighted to count), as the
mean paired difference with a paired bootstrap 95% interval and rliable's probability of improvement.

The tuning budget (`--tune`): before the comparison, every method gets the same small grid, its
reward scale x its exploration noise (`TUNE_GRID`: OU sigma for DDPG, the Gaussian std for TD3,
the initial temperature for SAC and RLPD), on seeds the comparison does not use (`--tune-seeds`) and
the oracle demo, judged as the comparison judges (success, then balanced return); each method then
runs with its best cell, and report.md shows the whole grid. Without --tune every method gets exp2's
settings.

Writes <out>/: config.json, agents.csv (one row per agent), episodes.csv (one row per training
episode), evaluations.csv (one row per agent and evaluation), summary.json, report.md (the success
table, the paired comparisons, the tuning grid) and tsc_benefit_vs_demo_error.png.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import re
import signal
import sys
import time
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np

from experiments.cluster import add_ray_args
from learning.config import add_config_args, config_from_args
from experiments.paper import command_history
from learning.from_demo import demo_transitions
from experiments.evaluation import CRITERIA, Evaluator, Protocol, actor_policy, rollouts
from experiments.stats import prob_improvement
from learning.train import AgentSpec, Trainer, env_kwargs
from twin.paths import RECORDINGS_DIR

RUNS_DIR = RECORDINGS_DIR / "runs"
# method -> (learner, reward, demo learning). reward: "task" (eqs. 13-15 only), "tsc" (eq. 16 added),
# "pbrs" (Ng 1999 shaping); demo learning (cfg.demo_learning, from_demo.py): "" none, "fd" DDPGfD, "bc".
METHODS = {"ddpg": ("ddpg", "task", ""), "ddpg+tsc": ("ddpg", "tsc", ""), "ddpg+pbrs": ("ddpg", "pbrs", ""),
           "ddpg+fd": ("ddpg", "task", "fd"), "ddpg+bc": ("ddpg", "task", "bc"),
           "td3": ("td3", "task", ""), "td3+tsc": ("td3", "tsc", ""), "sac": ("sac", "task", ""),
           "sac+tsc": ("sac", "tsc", ""), "rlpd": ("rlpd", "task", ""),
           "ddpg+tsc+anneal": ("ddpg", "tsc", ""), "sac+tsc+anneal": ("sac", "tsc", "")}
# A method's own config beside its learner's: +anneal is TSC whose lambda falls to 0 over the first
# ANNEAL_EPISODES episodes (twin.tsc.TSCReward), so that the task's reward alone shapes the end of
# training: does it remove the bias a demo's calibration offset pulls in?
ANNEAL_EPISODES = 40
METHOD_SETTINGS = {"ddpg+tsc+anneal": {"tsc_anneal_episodes": ANNEAL_EPISODES},
                   "sac+tsc+anneal": {"tsc_anneal_episodes": ANNEAL_EPISODES}}
# The baselines that bound the problem (experiments/baselines.py): name -> whether it uses the demo.
# zero, replay and track do not train; bc is the BC actor with no RL after it.
BASELINES = {"zero": False, "replay": True, "track": True, "bc": True}
# The other ways of using the same demo, each set against TSC on the same learner (DDPG)
DEMO_BASELINES = ("ddpg+pbrs", "ddpg+fd", "ddpg+bc", "rlpd")
# What the paired comparisons compare: success (paper-like, at any evaluation) and the balanced return
COMPARED = ("ever_paper", "balanced_return")
DEMOS = ("oracle", "shelf:oracle", "shelf:offset", "shelf:fast", "shelf:kinematics", "shelf:angle25")
SUCCESS_HOLD_STEPS = 8          # 1 s at the 0.125 s control period
# The full default: 10 seeds (paired statistics need them), 60 episodes each (success usually comes
# within 30 with TSC); --episodes / --seeds override. QUICK: the machinery in about a minute.
# success_is_terminal false: an episode still ends on success, but its value bootstraps through it
# (learning/config.py says why: r2 and TSC's r3 are positive near the goal).
FULL = dict(episodes=100, seeds=list(range(10)), success_is_terminal=False)
QUICK = dict(episodes=3, seeds=[0, 1], learning_starts=100, bc_pretrain_steps=200, success_is_terminal=False,
             critic_ensemble=2)
# Takes per shelf variant, each by the emulator with another seed (its noise, vibration, zero offsets);
# seed s of every method trains on take s % n, so a seed is paired across methods on one take.
TAKES = {"full": 5, "quick": 1}
QUICK_METHODS = ("ddpg", "ddpg+tsc", "ddpg+pbrs", "ddpg+fd", "ddpg+bc", "td3+tsc", "sac+tsc", "rlpd")
QUICK_DEMOS = ("oracle", "shelf:offset")
# The tuning budget: the same grid for every method, reward scale x the learner's own exploration knob
NOISE_FIELD = {"ddpg": "ou_sigma", "td3": "exploration_std", "sac": "sac_alpha", "rlpd": "sac_alpha"}
TUNE_GRID = {"reward_scale": (0.01, 0.1), "noise": {"ou_sigma": (0.1, 0.3), "exploration_std": (0.1, 0.3),
                                                    "sac_alpha": (0.2, 1.0)}}
TUNE_SEEDS = [100, 101, 102]


def uses_demo(method: str) -> bool:
    if method in BASELINES:
        return BASELINES[method]
    algo, reward, learning = METHODS[method]
    return reward != "task" or bool(learning) or algo == "rlpd"


def tune_cells(method: str) -> list[dict]:
    """The method's tuning grid: config overrides, one dict per cell."""
    knob = NOISE_FIELD[METHODS[method][0]]
    return [{"reward_scale": rs, knob: nz} for rs in TUNE_GRID["reward_scale"] for nz in TUNE_GRID["noise"][knob]]


# ---- demonstrations --------------------------------------------------------------------------

def take_dirs(takes_dir: Path, n_takes: int) -> list[Path]:
    """Where take k of every variant lies: <takes>/ itself for one take (the layout of older runs),
    <takes>/seed-k/ (the emulator's seed k) for several."""
    return [takes_dir] if n_takes == 1 else [takes_dir / f"seed-{k}" for k in range(n_takes)]


def demo_names(demos: list[str]) -> list[str]:
    """The demos as results name them: `oracle`, `shelf:<variant>` for a named twin.demo_variants motion,
    or `shelf:<kind>=<value>` for a parameterised one (shelf:offset=4, a 4 deg calibration offset;
    shelf:pace=0.5, the turn at half the oracle's pace), its value written canonically (shelf:offset=4.0
    is shelf:offset=4). Anything else ends the command in one line saying what is wanted."""
    from twin import demo_variants
    out = []
    for d in demos:
        if d == "oracle":
            out.append(d)
            continue
        source, colon, variant = d.partition(":")
        if source != "shelf" or not colon:
            raise SystemExit(f"compare: unknown demo {d!r}: want oracle, shelf:<{'|'.join(demo_variants.NAMED)}>, "
                             f"or shelf:offset=DEG, shelf:pace=X")
        try:
            out.append(f"shelf:{demo_variants.canonical(variant)}")
        except ValueError as e:
            raise SystemExit(f"compare: demo {d!r}: {e}") from None
    return list(dict.fromkeys(out))


def demo_files(demos: list[str], takes_dir: Path, n_takes: int = 1) -> dict[str, list[Path]]:
    """demo name (demo_names') -> its takes (the oracle: the task's own CSV, once); shelf takes, of a
    named or a parameterised variant alike, are made once through the shelf path, then reused."""
    from twin.task import load_task
    demos = demo_names(demos)
    out: dict[str, list[Path]] = {}
    wanted = [d.split(":", 1)[1] for d in demos if d.startswith("shelf:")]
    for k, folder in enumerate(take_dirs(takes_dir, n_takes)):
        missing = [v for v in wanted if not (folder / f"{v}.demo.pb").exists()]
        if missing:
            from experiments import shelf_takes
            print(f"compare: taking {', '.join(missing)} through the shelf path into {folder}", flush=True)
            rc = shelf_takes.main(shelf_takes.build_parser().parse_args(
                ["--out", str(folder), "--only", *missing, "--seed", str(k)]))
            if rc:
                raise SystemExit(f"compare: the shelf takes failed ({rc})")
    for d in demos:
        if d == "oracle":
            out[d] = [load_task("steer_left_30").demo_path("csv")]
        else:
            out[d] = [f / f"{d.split(':', 1)[1]}.demo.pb" for f in take_dirs(takes_dir, n_takes)]
    return out


def demo_file(files: dict[str, list[Path]], demo: str | None, seed: int) -> Path | None:
    """The take seed `seed` trains on: take seed % n of the demo (None: no demo)."""
    if not demo:
        return None
    takes = files[demo]
    return takes[seed % len(takes)]


def demo_errors(files: dict[str, list[Path]]) -> dict[str, float]:
    """Each demo's mean joint error (deg) against the oracle motion, as TSC compares them, over its takes."""
    return {name: float(np.mean(v)) for name, v in take_errors(files).items()}


def take_errors(files: dict[str, list[Path]]) -> dict[str, list[float]]:
    from twin import demo as demo_format
    from twin import demo_variants
    oracle = demo_variants.oracle()
    return {name: [demo_variants.demo_error_deg(demo_format.load_any(p), oracle) for p in paths]
            for name, paths in files.items()}


# ---- agents and envs ---------------------------------------------------------------------------

def plan_agents(methods: list[str], demos: list[str], seeds: list[int],
                settings: dict[str, dict] | None = None) -> dict[str, dict]:
    """Trainer groups: name -> {"overrides": config overrides, "agents": [{method, reward, demo (None
    without), seed, settings}]}, every seed with every cell. Agents share a batched Trainer where their
    config is the same: one learner, one demo learning, one tuned setting (`settings`: method -> overrides)."""
    out: dict[str, dict] = {}
    for m in methods:
        algo, reward, learning = METHODS[m]
        tuned = {**METHOD_SETTINGS.get(m, {}), **(settings or {}).get(m, {})}
        over = {"algo": algo, "demo_learning": learning, **tuned}
        name = " ".join([algo + (f"+{learning}" if learning else ""), *(f"{k}={v}" for k, v in sorted(tuned.items()))])
        for demo in (demos if uses_demo(m) else [None]):
            for seed in seeds:
                g = out.setdefault(name, {"overrides": over, "agents": []})
                g["agents"].append({"method": m, "reward": reward, "demo": demo, "seed": seed})
    return out


def make_env(cfg, reward: str, demo_file: Path | None, task_only: bool = False,
             success_hold: int = SUCCESS_HOLD_STEPS) -> gym.Env:
    """One agent's exp2 env: the task's reward, + TSC, or + PBRS; ends on success (held `success_hold`
    steps; 0: never). task_only: the yardstick every method is judged on (the task's own reward)."""
    kw = env_kwargs(cfg, reward == "tsc" and not task_only, None)
    kw["success_hold_steps"] = success_hold
    kw.pop("demo", None)
    if not task_only and reward in ("tsc", "pbrs"):
        kw["demo"] = str(demo_file)
    if not task_only and reward == "pbrs":
        kw.update(tsc=False, shaping="pbrs", shaping_gamma=cfg.gamma)
    env = gym.make(cfg.env_id, **kw)
    if cfg.max_episode_steps:
        env = gym.wrappers.TimeLimit(env, cfg.max_episode_steps)
    return env


def eval_envs(cfg, agents: list[dict]) -> list[gym.Env]:
    """The yardstick's envs, one per agent: the task's own reward, never ending on success (the protocol
    counts success itself, at both criteria: experiments/evaluation.py)."""
    return [make_env(cfg, a["reward"], None, task_only=True, success_hold=0) for a in agents]


def make_evaluator(cfg, agents: list[dict], protocol: Protocol, trainer: Trainer,
                   state: Path | None = None) -> Evaluator:
    """The protocol's evaluator of one learner's agents (Trainer.run's accept; cluster.Group's)."""
    return Evaluator(trainer, protocol, eval_envs(cfg, agents), state=state)


def learner_group(cfg, group: dict, files: dict):
    """One group's agents as one batched Trainer's: its config, specs and picklable env and demo builders."""
    cfg = cfg.replace(**group["overrides"])
    agents = group["agents"]
    specs = [AgentSpec(seed=a["seed"], tsc=a["reward"] == "tsc", label=f"{a['method']}@{a['demo'] or '-'}",
                       actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr, gamma=cfg.gamma, tau=cfg.tau,
                       batch_size=cfg.batch_size) for a in agents]
    demos = partial(learner_demos, cfg, agents, files) if cfg.demo_memory else None
    return cfg, specs, partial(learner_envs, cfg, agents, files), demos


def learner_envs(cfg, agents: list[dict], files: dict) -> list[gym.Env]:
    return [make_env(cfg, a["reward"], demo_file(files, a["demo"], a["seed"])) for a in agents]


def learner_demos(cfg, agents: list[dict], files: dict) -> list:
    """fd / bc / rlpd: each agent's demo played through an env like its own (the task's reward, ending on
    success)."""
    return [demo_transitions(make_env(cfg, a["reward"], None), str(demo_file(files, a["demo"], a["seed"])),
                             seed=20_000_000 + a["seed"]) for a in agents]


def checkpoint_path(out: Path, name: str) -> Path:
    """<out>/learners/<name>.pt: a learner's checkpoint (its name has spaces and '=' in it)."""
    return out / "learners" / (re.sub(r"[^A-Za-z0-9_.=+-]+", "_", name) + ".pt")


def train_learner(name: str, cfg, group: dict, files: dict, progress: bool, checkpoint: Path,
                  protocol: Protocol, resume: bool = False) -> tuple[list[dict], list[dict]]:
    """One batched Trainer for every agent of one group, evaluated by the protocol as it trains (an agent
    that succeeds stops): a row per agent, a row per episode, a row per evaluation. It checkpoints every
    2 minutes and at the end (the evaluations beside it); resume: it goes on from its checkpoint (one
    that finished trains no further, and is judged again as it was)."""
    cfg, specs, envs, demos = learner_group(cfg, group, files)
    trainer = Trainer(cfg, specs, envs(), demos=demos() if demos else None)
    ev = make_evaluator(cfg, group["agents"], protocol, trainer, state=checkpoint.with_suffix(".eval.json"))
    if resume and checkpoint.exists():
        trainer.load(checkpoint)
        ev.load()
        print(f"compare: {name}: resumed {checkpoint} at episodes {trainer.episode.tolist()}", flush=True)
    else:
        ev.state.unlink(missing_ok=True)
    trainer.run(progress=progress, checkpoint=checkpoint, checkpoint_every_s=120, **ev.run_kwargs())
    # the trainer's own clock: a resumed learner's time includes its earlier sessions
    return (agent_rows(name, cfg, group["agents"], trainer.records, ev.finish(), trainer.wall_s),
            episode_rows(cfg, group["agents"], trainer.records))


def train_on_cluster(address: str, cfg, groups: dict[str, dict], files: dict, out: Path,
                     progress: bool, checkpoint_s: float, protocol: Protocol, n_groups: int = 0,
                     resume: bool = False) -> tuple[list[dict], list[dict]]:
    """Each learner's agents in whole groups, one Ray task each (cluster.py): as many groups as the
    cluster has CPUs (or n_groups), shared out by agent count, at least one per learner. The rows
    train_learner would give, up to float rounding (an agent computes what it would alone)."""
    from experiments import cluster
    total = sum(len(g["agents"]) for g in groups.values())
    parts: list[tuple[str, list[int]]] = []      # (learner, its agents' indices in it), in task order

    def make_tasks(cpus: int) -> list:
        want, tasks, first = n_groups or cpus, [], 0
        parts.clear()
        for name, g in groups.items():
            for idx in cluster.split(len(g["agents"]), max(1, round(want * len(g["agents"]) / total))):
                part = {"overrides": g["overrides"], "agents": [g["agents"][i] for i in idx]}
                c, specs, envs, demos = learner_group(cfg, part, files)
                tasks.append(cluster.Group(len(tasks), list(range(first, first + len(idx))), c, specs, envs,
                                           make_demos=demos,
                                           make_evaluator=partial(make_evaluator, c, part["agents"], protocol)))
                parts.append((name, idx))
                first += len(idx)
        return tasks

    results = cluster.run_groups(address, make_tasks, out, resume=resume, progress=progress,
                                 checkpoint_every_s=checkpoint_s)
    rows, episodes = [], []
    for name, g in groups.items():
        # the learner's parts back together, its records numbered as its agents
        mine = [(idx, r) for (learner, idx), r in zip(parts, results) if learner == name]
        records = [cluster.renumbered(rec, idx) for idx, r in mine for rec in r.records]
        judged = [res for _, r in mine for res in r.results]
        c = cfg.replace(**g["overrides"])
        rows += agent_rows(name, c, g["agents"], records, judged, max(r.wall_s for _, r in mine))
        episodes += episode_rows(c, g["agents"], records)
    return rows, episodes


def train_all(args, cfg, groups: dict[str, dict], files: dict, out: Path,
              protocol: Protocol) -> tuple[list[dict], list[dict]]:
    """Every group, one after another (or on the Ray cluster): (a row per agent, a row per episode)."""
    if args.ray:
        return train_on_cluster(args.ray, cfg, groups, files, out, args.progress, args.ray_checkpoint_s,
                                protocol, args.ray_groups, resume=args.resume)
    rows, episodes = [], []
    for name, g in groups.items():
        print(f"compare: {name}: {len(g['agents'])} agents", flush=True)
        mine, eps = train_learner(name, cfg, g, files, args.progress, checkpoint_path(out, name), protocol,
                                  args.resume)
        rows += mine
        episodes += eps
    return rows, episodes


def tune(args, cfg, methods: list[str], files: dict, out: Path, protocol: Protocol) -> dict[str, dict]:
    """The tuning budget: every method on every cell of its grid (tune_cells), on the tuning seeds and
    the oracle demo (else the first), judged by mean task return; method -> {cells, chosen}."""
    demo = "oracle" if "oracle" in files else next(iter(files))
    seeds = list(args.tune_seeds)
    c = cfg.replace(episodes=args.tune_episodes or cfg.episodes)
    groups: dict[str, dict] = {}
    for m in methods:
        for k, cell in enumerate(tune_cells(m)):
            for name, g in plan_agents([m], [demo], seeds, {m: cell}).items():
                for a in g["agents"]:
                    a["cell"] = k
                # methods of one learner with the same cell train in one batch (ddpg, +tsc, +pbrs)
                groups.setdefault(name, {"overrides": g["overrides"], "agents": []})["agents"] += g["agents"]
    print(f"compare: tuning {len(methods)} methods x {len(tune_cells(methods[0]))} cells x {len(seeds)} seeds "
          f"x {c.episodes} episodes on {demo}", flush=True)
    rows, _ = train_all(args, c, groups, files, out / "tuning", protocol)
    result = {}
    for m in methods:
        cells = []
        for k, cell in enumerate(tune_cells(m)):
            mine = [r for r in rows if r["method"] == m and r["cell"] == k]
            cells.append({"settings": cell, "task_return_mean": float(np.mean([r["task_return"] for r in mine])),
                          "balanced_return_mean": float(np.mean([r["balanced_return"] for r in mine])),
                          "success_rate": float(np.mean([r["ever_paper"] for r in mine])),
                          "success_rate_strict": float(np.mean([r["ever_strict"] for r in mine]))})
        # success first (strict, then paper-like), the balanced return between cells that tie on it
        best = max(cells, key=lambda x: (x["success_rate_strict"], x["success_rate"], x["balanced_return_mean"]))
        result[m] = {"cells": cells, "chosen": best["settings"]}
    return {"demo": demo, "seeds": seeds, "episodes": c.episodes, "methods": result}


def episode_rows(cfg, agents: list[dict], records: list) -> list[dict]:
    """A row per training episode of every agent (records numbered as `agents`): episodes.csv."""
    rows, limit = [], cfg.max_episode_steps or 200
    for r in sorted(records, key=lambda r: (r.agent, r.episode)):
        a = agents[r.agent]
        rows.append({"method": a["method"], "demo": a["demo"] or "", "seed": a["seed"], "episode": r.episode,
                     "return": r.episode_return, "steps": r.steps, "total_steps": r.total_steps,
                     "ended_on_success": r.steps < limit,
                     **{f"final_{k}": v for k, v in r.final_info.items()},
                     **{f"sum_{k}": v for k, v in sorted(r.reward_terms.items())},
                     # the learner's own figures at the episode's end: SAC's and RLPD's temperature and entropy
                     **{k: v for k, v in sorted(getattr(r, "diagnostics", {}).items())}})
    return rows


def agent_rows(group: str, cfg, agents: list[dict], records: list, judged: list[dict], wall: float) -> list[dict]:
    """A row per agent from its training records (numbered as `agents`) and its evaluations (the
    protocol's: evaluation.Evaluator.finish; its per-evaluation rows go to evaluations.csv)."""
    rows = []
    for i, a in enumerate(agents):
        mine = sorted((r for r in records if r.agent == i), key=lambda r: r.episode)
        # an episode shorter than the env's limit ended on success (exp2 has no other termination)
        limit = cfg.max_episode_steps or 200
        first = next((r for r in mine if r.steps < limit), None)
        last = mine[-max(1, len(mine) // 10):]   # the paper's "final" figures: the last tenth of training
        rows.append({**a, "demo": a["demo"] or "", "algo": cfg.algo, "group": group, "episodes": len(mine),
                     # each method's own reward (what the paper's percentages compare) and its schedule's length
                     "final_return": float(np.mean([r.episode_return for r in last])),
                     "final_mean_reward": float(np.mean([r.mean_reward for r in last])),
                     "env_steps_total": int(mine[-1].total_steps) if mine else 0,
                     # a noisy training episode that ended on success: not the measure (the protocol is)
                     "train_success": first is not None,
                     "first_train_success_episode": first.episode if first else "",
                     "mean_steps_last_tenth": float(np.mean([r.steps for r in mine[-max(1, len(mine) // 10):]])),
                     **{f"last_{k}": v for k, v in (mine[-1].diagnostics.items() if mine else ())},
                     "train_wall_s_batch": wall, **judged[i]})
    return rows


def evaluation_rows(rows: list[dict]) -> list[dict]:
    """evaluations.csv: a row per agent and evaluation (the agents' rows carry them under "evaluations")."""
    out = []
    for r in rows:
        for e in r.get("evaluations", []):
            out.append({"method": r["method"], "demo": r["demo"], "seed": r["seed"],
                        **{k: v for k, v in e.items() if k != "agent"}})
    return out


# ---- the baselines -----------------------------------------------------------------------------

def baseline_rows(cfg, names: list[str], demos: list[str], seeds: list[int], files: dict,
                  protocol: Protocol) -> list[dict]:
    """zero, replay and track (baselines.py) and bc (the BC actor, no RL), judged by the protocol, a row
    per (baseline, demo, seed) as a learner's: a seed's take is the one its learners train on, so the
    rows pair by seed. Nothing trains in RL terms: times to success are 0 where the first look succeeds."""
    from experiments import baselines
    from learning.from_demo import pretrain_bc
    rows = []
    for name in names:
        for demo in (demos if BASELINES[name] else [None]):
            agents = [{"method": name, "reward": "task", "demo": demo, "seed": s} for s in seeds]
            envs = eval_envs(cfg, agents)
            t0 = time.perf_counter()
            if name == "bc":
                c = cfg.replace(algo="ddpg", demo_learning="bc", exploration="")
                _, specs, make_envs, make_demos = learner_group(c, {"overrides": {}, "agents": agents}, files)
                trainer = Trainer(c, specs, make_envs(), demos=make_demos())
                pretrain_bc(trainer.agent, trainer.demos, c.bc_pretrain_steps, c.batch_size)
                policy = actor_policy(trainer.agent)
            else:
                policy = baselines.policy(name, [demo_file(files, demo, s) for s in seeds])
            judged = rollouts(policy, envs, protocol)
            wall = time.perf_counter() - t0
            for a, j in zip(agents, judged):
                rows.append({**a, "demo": demo or "", "algo": name, "group": f"baseline {name}", "episodes": 0,
                             "env_steps_total": 0, "train_wall_s_batch": wall, **j,
                             **{f"{k}_to_{c}": (0 if j[f"success_{c}"] else math.nan)
                                for c in CRITERIA for k in ("episodes", "steps", "wall_s")},
                             **{f"ever_{c}": j[f"success_{c}"] for c in CRITERIA}})
    return rows


# ---- statistics ------------------------------------------------------------------------------

def paired(rows: list[dict], a: str, b: str, demo: str, key: str, seed: int = 0) -> dict | None:
    """Method a against b on one demo (b may be demo-free), paired by seed: mean of a - b per seed,
    a paired bootstrap 95% interval, and P(a > b) (rliable) of the per-seed values."""
    def by_seed(method):
        return {r["seed"]: float(r[key]) for r in rows
                if r["method"] == method and (r["demo"] == demo or not uses_demo(method))}
    xa, xb = by_seed(a), by_seed(b)
    seeds = sorted(set(xa) & set(xb))
    if len(seeds) < 2:
        return None
    d = np.array([xa[s] - xb[s] for s in seeds], dtype=float)
    rng = np.random.default_rng(seed)
    boots = d[rng.integers(0, len(d), (2000, len(d)))].mean(axis=1)
    p, lo, hi = prob_improvement(np.array([xa[s] for s in seeds]), np.array([xb[s] for s in seeds]), seed)
    return {"a": a, "b": b, "demo": demo, "metric": key, "seeds": len(seeds), "mean_diff": float(d.mean()),
            "ci95": [float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))],
            "p_improvement": p, "p_improvement_ci95": [lo, hi]}


def comparisons(rows: list[dict], methods: list[str], demos: list[str]) -> list[dict]:
    """Paired by seed, on success (paper-like, ever reached: a - b is a difference of rates) and on the
    balanced return: each demo method against its learner without a demo; TSC against each other way
    of using the demo (PBRS, DDPGfD, BC pretraining, RLPD); every learner against open-loop replay."""
    out = []
    have = {r["method"] for r in rows}
    for key in COMPARED:
        for demo in demos:
            for m in methods:
                if m in METHODS and uses_demo(m) and METHODS[m][0] in have and METHODS[m][0] != m:
                    out.append(paired(rows, m, METHODS[m][0], demo, key))
            for other in DEMO_BASELINES:
                if "ddpg+tsc" in have and other in have:
                    out.append(paired(rows, "ddpg+tsc", other, demo, key))
            for m in methods:        # lambda annealed against the same TSC kept on
                if m.endswith("+anneal") and m in have and m[:-len("+anneal")] in have:
                    out.append(paired(rows, m, m[:-len("+anneal")], demo, key))
            if "replay" in have:
                out += [paired(rows, m, "replay", demo, key) for m in methods if m in METHODS and m in have]
    return [c for c in out if c is not None]


def table(rows: list[dict], methods: list[str], demos: list[str]) -> list[dict]:
    """One cell per (method, demo), baselines first: per criterion the success of the final policy and of
    any evaluation (rate and 95% Wilson interval), the median time to it in episodes, env steps and
    training wall time (a run that never succeeded counts as infinitely late; bootstrap interval), and
    the task figures."""
    from experiments.stats import median_ci, rate_ci
    cells = []
    order = [m for m in BASELINES if m in methods] + [m for m in methods if m not in BASELINES]
    for m in order:
        for demo in (demos if uses_demo(m) else ["-"]):
            mine = [r for r in rows if r["method"] == m and (r["demo"] or "-") == demo]
            if not mine:
                continue
            col = lambda k: np.array([float(r[k]) for r in mine])  # noqa: E731
            cell = {"method": m, "demo": demo, "seeds": len(mine), "baseline": m in BASELINES}
            for c in CRITERIA:
                cell[f"success_{c}"] = list(rate_ci(col(f"success_{c}") > 0))
                cell[f"ever_{c}"] = list(rate_ci(col(f"ever_{c}") > 0))
                for k in ("episodes", "steps", "wall_s"):
                    cell[f"{k}_to_{c}"] = list(median_ci(col(f"{k}_to_{c}")))
            cell.update(task_return_mean=float(col("task_return").mean()),
                        balanced_return_mean=float(col("balanced_return").mean()),
                        final_wheel_error_deg_median=float(np.median(col("final_wheel_error_deg"))),
                        final_palm_dist_mm_median=1000 * float(np.median(col("final_palm_dist_m"))))
            if "last_alpha" in mine[0]:
                cell["last_alpha_median"] = float(np.median(col("last_alpha")))
            cells.append(cell)
    return cells


def beside_the_paper(rows: list[dict], demo: str = "oracle") -> dict:
    """The paper's four exp2 figures (TSC against vanilla DDPG, section 5.2), measured the same way on
    our runs: ddpg+tsc on `demo` against ddpg, mean over seeds at the end of training, in percent
    (rewards: each method's own, as the paper compares them; steps: per episode; training time: the
    env steps the schedule took, since every agent of a batch shares one clock)."""
    from experiments.stats import PAPER, pct_change
    tsc = [r for r in rows if r["method"] == "ddpg+tsc" and r["demo"] == demo]
    van = [r for r in rows if r["method"] == "ddpg"]
    if not tsc or not van:
        return {}
    mean = lambda rs, k: float(np.mean([float(r[k]) for r in rs]))  # noqa: E731
    ours = {"average reward": pct_change(mean(tsc, "final_mean_reward"), mean(van, "final_mean_reward")),
            "total reward": pct_change(mean(tsc, "final_return"), mean(van, "final_return")),
            "steps": pct_change(mean(tsc, "mean_steps_last_tenth"), mean(van, "mean_steps_last_tenth")),
            "training time": pct_change(mean(tsc, "env_steps_total"), mean(van, "env_steps_total"))}
    return {"demo": demo, "paper_pct": PAPER["exp2"], "ours_pct": ours}


def _sessions(summary: dict) -> str:
    """"2021 s", or "2324 s (sessions 2021 + 303: resumed)"."""
    s = summary.get("wall_s_sessions", [summary["wall_s"]])
    total = f"{summary['wall_s']:.0f} s"
    return total if len(s) < 2 else f"{total} (sessions {' + '.join(f'{x:.0f}' for x in s)}: resumed)"


def _interval(v: list[float], fmt: str = "{:.0f}") -> str:
    """"x [lo, hi]" with inf as "not reached" (">budget")."""
    f = lambda x: "n/r" if not math.isfinite(x) else fmt.format(x)  # noqa: E731
    return f"{f(v[0])} [{f(v[1])}, {f(v[2])}]"


def report(summary: dict) -> str:
    p = summary["protocol"]
    crit = p["criteria"]
    lines = [f"# TSC against the alternatives and the baselines (exp2): up to {summary['episodes']} episodes, "
             f"{len(summary['seeds'])} seeds", "",
             f"{summary['agents']} agents, {_sessions(summary)} on this machine. Success is the measure: every "
             f"{p['every_episodes']} episodes' worth of steps each agent's actor is rolled noise-free from {p['starts']} "
             f"start poses (the zero pose, and {p['start_noise_deg']:g} deg of noise per joint); it succeeds when "
             f"every start holds the goal {p['hold_steps']} steps. Paper-like: wheel within "
             f"{crit['paper']['wheel_deg']:g} deg, l_l + l_r within {1000 * crit['paper']['palms_m']:g} mm; strict: "
             f"{crit['strict']['wheel_deg']:g} deg, {1000 * crit['strict']['palms_m']:g} mm. An agent stops training "
             f"once it succeeds at '{p['stop_on']}'. Intervals: 95 %, Wilson for rates, bootstrap for medians "
             f"(n/r: not reached, a run that never succeeded counts as infinitely late). Seed s trains on take "
             f"s % {summary.get('takes_per_variant', 1)} of a shelf demo."
             + ("" if not summary.get("settings") else " Per-method settings: " + "; ".join(
                 f"{m} " + ", ".join(f"{k} {v}" for k, v in sorted(o.items())) for m, o in summary["settings"].items())
                + "."), "",
             "| method | demo | seeds | success, paper-like | success, strict | episodes to paper-like | "
             "env steps to paper-like | wall s to paper-like | episodes to strict | task return | balanced return |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in summary["table"]:
        name = f"*{c['method']}*" if c["baseline"] else c["method"]
        lines.append(f"| {name} | {c['demo']} | {c['seeds']} | "
                     f"{_interval([100 * x for x in c['ever_paper']])} % | {_interval([100 * x for x in c['ever_strict']])} % | "
                     f"{_interval(c['episodes_to_paper'])} | {_interval(c['steps_to_paper'])} | "
                     f"{_interval(c['wall_s_to_paper'])} | {_interval(c['episodes_to_strict'])} | "
                     f"{c['task_return_mean']:.0f} | {c['balanced_return_mean']:.0f} |")
    lines += ["", "*Italics*: the baselines (zero action, the demo replayed open-loop, the demo tracked by a "
                  "controller in the twin, behaviour cloning alone); they do not train, so their time is 0 where "
                  "they succeed. Success counts any evaluation; the final policy's success, the final errors and "
                  "the temperature are in summary.json. Task return: r1 + r2 per rollout (mean over starts); "
                  f"balanced: r1 + {p['palm_weight']:.1f} r2, so the palms count as much as the wheel.", ""]
    lines += ["Paired by seed (a - b; success: of the rate, in points; P(a > b) from rliable):", "",
              "| measure | a | b | demo | seeds | mean a - b | 95 % CI | P(a > b) |", "|---|---|---|---|---|---|---|---|"]
    for c in summary["comparisons"]:
        k = 100.0 if c["metric"].startswith("ever_") else 1.0
        lines.append(f"| {c['metric']} | {c['a']} | {c['b']} | {c['demo']} | {c['seeds']} | {k * c['mean_diff']:.1f} | "
                     f"[{k * c['ci95'][0]:.1f}, {k * c['ci95'][1]:.1f}] | {c['p_improvement']:.2f} "
                     f"[{c['p_improvement_ci95'][0]:.2f}, {c['p_improvement_ci95'][1]:.2f}] |")
    lines += _paper_and_tuning(summary)
    return "\n".join(lines) + "\n"


def _paper_and_tuning(summary: dict) -> list[str]:
    lines = []
    paper = summary.get("paper") or {}
    if paper:
        lines += ["", f"Beside the paper (section 5.2: DDPG+TSC against DDPG on exp2; ours: ddpg+tsc on the "
                      f"{paper['demo']} demo against ddpg, the last tenth of training, each method's own reward; "
                      f"steps per episode; training time as the env steps the schedule took):", "",
                  "| figure | paper | ours |", "|---|---|---|"]
        for k, v in paper["paper_pct"].items():
            lines.append(f"| {k} | {v:+.2f} % | {paper['ours_pct'][k]:+.2f} % |")
    tuning = summary.get("tuning")
    if tuning:
        n_cells = len(next(iter(tuning['methods'].values()))['cells'])
        lines += ["", f"The tuning budget: every method got the same grid (reward scale x its exploration noise), "
                      f"seeds {tuning['seeds']}, {tuning['episodes']} episodes, the {tuning['demo']} demo, "
                      f"best by success (strict, then paper-like), then balanced return; each method ran above "
                      f"with its cell in bold.", "",
                  "| method | " + " | ".join(f"cell {k + 1}" for k in range(n_cells)) + " |", "|---|" + "---|" * n_cells]
        for m, t in tuning["methods"].items():
            cells = []
            for c in t["cells"]:
                text = (", ".join(f"{k} {v}" for k, v in c["settings"].items())
                        + f": {100 * c['success_rate']:.0f} % / {c.get('balanced_return_mean', c['task_return_mean']):.0f}")
                cells.append(f"**{text}**" if c["settings"] == t["chosen"] else text)
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
    else:
        lines += ["", "Not tuned: every method ran with exp2's reward scale and noise."]
    if summary.get("figure"):
        lines += ["", f"![TSC's benefit against the demonstration's error]({summary['figure']})"]
    return lines


def plot_benefit(summary: dict, out: Path) -> str:
    """Each demo method's benefit (paired mean task-return gain over its learner without a demo)
    against the demo's error: TSC on each learner (solid), the other ways of using the demo (dashed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    own = [c for c in summary["comparisons"] if c.get("metric", "task_return") in ("task_return", "balanced_return")
           and c["a"] in METHODS and c["b"] == METHODS[c["a"]][0]]
    for method in sorted({c["a"] for c in own}, key=lambda m: (not m.endswith("+tsc"), m)):
        pts = sorted((summary["demo_error_deg"][c["demo"]], c["mean_diff"], *c["ci95"]) for c in own if c["a"] == method)
        if pts:
            x, y, lo, hi = map(np.array, zip(*pts))
            ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o" if method.endswith("+tsc") else "s", capsize=3,
                        ls="-" if method.endswith("+tsc") else "--", label=method)
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel("demonstration error against the oracle (deg)")
    ax.set_ylabel("balanced return gained over no demo (paired)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, ncol=2)
    else:   # e.g. --methods ddpg+tsc,td3: no demo method ran beside its learner without a demo
        ax.text(0.5, 0.5, "no demo method ran beside its learner without a demo", ha="center",
                transform=ax.transAxes, fontsize=9, color="grey")
    fig.tight_layout()
    name = "tsc_benefit_vs_demo_error.png"
    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    return name


# ---- entry point -----------------------------------------------------------------------------

def main(args: argparse.Namespace) -> int:
    if args.report_only:   # report.md again from summary.json (a reference run, without training)
        if not args.out:
            raise SystemExit("--report-only needs --out RUN_DIR")
        summary = json.loads((Path(args.out) / "summary.json").read_text())
        (Path(args.out) / "report.md").write_text(report(summary))
        print(f"compare: rewrote {args.out}/report.md", flush=True)
        return 0
    given = {k: v for k, v in (QUICK if args.quick else FULL).items() if getattr(args, k, None) is None}
    cfg = config_from_args(args, **given)
    methods = args.methods or [*BASELINES, *(QUICK_METHODS if args.quick else METHODS)]
    demos = demo_names(args.demos or list(QUICK_DEMOS if args.quick else DEMOS))
    unknown = sorted(set(methods) - set(METHODS) - set(BASELINES))
    if unknown:
        print(f"compare: no method {', '.join(unknown)} (there are {', '.join([*BASELINES, *METHODS])})",
              file=sys.stderr)
        return 2
    learners = [m for m in methods if m in METHODS]
    if args.ray:
        from experiments import cluster
        cluster.require_ray(args.ray)
    out = Path(args.out) if args.out else RUNS_DIR / f"compare{'-quick' if args.quick else ''}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}"
    out.mkdir(parents=True, exist_ok=True)
    n_takes = args.takes_per_variant or TAKES["quick" if args.quick else "full"]
    files = demo_files(demos, Path(args.takes) if args.takes else out / "takes", n_takes)
    errors = demo_errors(files)
    protocol = protocol_of(args)
    tuning = tune(args, cfg, learners, files, out, protocol) if args.tune else None
    settings = {m: t["chosen"] for m, t in tuning["methods"].items()} if tuning else {}
    for m, over in method_settings(args.set, learners).items():
        settings[m] = {**settings.get(m, {}), **over}
    groups = plan_agents(learners, demos, list(cfg.seeds), settings)
    (out / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "methods": methods, "demos": demos,
                                                 "success_hold_steps": SUCCESS_HOLD_STEPS, "groups": groups,
                                                 "protocol": protocol.to_dict(),
                                                 "demo_files": {k: [str(p) for p in v] for k, v in files.items()},
                                                 **command_history(out / "config.json", args.resume)},
                                                indent=1, default=str))
    t0 = time.perf_counter()
    rows = baseline_rows(cfg, [m for m in methods if m in BASELINES], demos, list(cfg.seeds), files, protocol)
    learned, episodes = train_all(args, cfg, groups, files, out, protocol) if groups else ([], [])
    rows += learned
    wall = time.perf_counter() - t0
    # a resumed run's time is its sessions' together: the earlier ones from the summary they wrote
    sessions = [*(earlier_sessions(out) if args.resume else []), wall]
    write_csv(out / "evaluations.csv", evaluation_rows(rows))
    rows = [{k: v for k, v in r.items() if k != "evaluations"} for r in rows]
    write_csv(out / "agents.csv", rows)
    write_csv(out / "episodes.csv", episodes)
    summary = {"episodes": cfg.episodes, "seeds": list(cfg.seeds), "agents": len(rows), "wall_s": sum(sessions),
               "wall_s_sessions": sessions,
               "methods": methods, "demos": demos, "demo_error_deg": {**errors, "-": math.nan},
               "takes_per_variant": n_takes, "take_error_deg": take_errors(files), "protocol": protocol.to_dict(),
               "table": table(rows, methods, demos), "comparisons": comparisons(rows, methods, demos),
               "paper": beside_the_paper(rows), "tuning": tuning, "settings": settings}
    summary["figure"] = plot_benefit(summary, out)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "report.md").write_text(report(summary))
    print(f"compare: {len(rows)} agents x {cfg.episodes} episodes in {wall:.0f} s -> {out}/report.md", flush=True)
    return 0


def method_settings(items: list[str] | None, methods: list[str]) -> dict[str, dict]:
    """--set METHOD:FIELD=VALUE (repeatable): a config field of one method's learner, e.g. a budget of its
    own (rlpd:episodes=30) or its size (rlpd:critic_ensemble=2); the value parsed as the field's own flag
    parses it (learning.config.field_parser)."""
    import dataclasses
    from learning.config import LearnerConfig, field_parser
    fields = {f.name: f for f in dataclasses.fields(LearnerConfig)}
    out: dict[str, dict] = {}
    for item in items or []:
        m = re.fullmatch(r"([^:]+):([a-z_]+)=(.+)", item)
        if not m or m.group(1) not in methods or m.group(2) not in fields:
            raise SystemExit(f"compare: --set {item!r}: want METHOD:FIELD=VALUE, METHOD one of {', '.join(methods)} "
                             f"and FIELD a learner config field")
        parse = field_parser(fields[m.group(2)])
        if parse is None:
            raise SystemExit(f"compare: --set {item!r}: {m.group(2)} takes several values; --set takes one")
        try:
            value = parse(m.group(3))
        except (ValueError, argparse.ArgumentTypeError) as e:
            raise SystemExit(f"compare: --set {item!r}: {e}") from None
        out.setdefault(m.group(1), {})[m.group(2)] = value
    return out


def earlier_sessions(out: Path) -> list[float]:
    """The wall time of each session a resumed run had before this one (from its last summary.json)."""
    path = out / "summary.json"
    if not path.exists():
        return []
    s = json.loads(path.read_text())
    return list(s.get("wall_s_sessions", [s["wall_s"]]))


def protocol_of(args: argparse.Namespace) -> Protocol:
    return Protocol(starts=args.eval_starts, start_noise_deg=args.eval_start_noise, every_episodes=args.eval_every,
                    episode_steps=getattr(args, "max_episode_steps", None) or 200,
                    stop_on="" if args.stop_on == "never" else args.stop_on)


def write_csv(path: Path, rows: list[dict]) -> None:
    """Rows of dicts as CSV; the header is every key any row has, in first-seen order."""
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.compare", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny budget (about a minute): the machinery, not the science")
    ap.add_argument("--methods", nargs="+", metavar="METHOD", help=f"default: all ({', '.join(METHODS)})")
    ap.add_argument("--demos", nargs="+", metavar="DEMO",
                    help=f"oracle, shelf:VARIANT or shelf:offset=DEG / shelf:pace=X (default: {' '.join(DEMOS)})")
    ap.add_argument("--takes", help="folder of shelf takes (experiments/shelf_takes.py) to reuse; default <out>/takes")
    ap.add_argument("--set", action="append", metavar="METHOD:FIELD=VALUE",
                    help="one method's learner config field, e.g. rlpd:episodes=30 (repeatable; after --tune's cell)")
    ap.add_argument("--takes-per-variant", type=int, metavar="N",
                    help=f"takes of each shelf variant, by emulator seeds 0..N-1, in <takes>/seed-K/ (default "
                         f"{TAKES['full']}, --quick {TAKES['quick']}; 1: <takes>/ itself); seed s trains on take s % N")
    g = ap.add_argument_group("the evaluation protocol (experiments/evaluation.py)")
    g.add_argument("--eval-every", type=int, default=Protocol.every_episodes, metavar="K",
                   help="evaluate every K episodes' worth of env steps (default %(default)s)")
    g.add_argument("--eval-starts", type=int, default=Protocol.starts, metavar="M",
                   help="start poses per evaluation, the zero pose first (default %(default)s)")
    g.add_argument("--eval-start-noise", type=float, default=Protocol.start_noise_deg, metavar="DEG",
                   help="per-joint noise of the other starts (default %(default)s)")
    g.add_argument("--stop-on", choices=(*CRITERIA, "never"), default=Protocol.stop_on,
                   help="an agent stops training once it succeeds at this criterion (default %(default)s)")
    ap.add_argument("--out", help="run folder (default recordings/runs/compare-<UTC stamp>)")
    ap.add_argument("--report-only", action="store_true", help="rewrite <out>/report.md from its summary.json")
    ap.add_argument("--resume", action="store_true",
                    help="continue from the learners' checkpoints in <out>/learners/ (every 2 min and at the end; "
                         "with --ray, <out>/groups/), tuning included: give the same --out and arguments")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=False, help="progress bar")
    ap.add_argument("--tune", action="store_true", help="spend the tuning budget first (TUNE_GRID on --tune-seeds), "
                                                        "then run each method with its best cell")
    ap.add_argument("--tune-seeds", type=int, nargs="+", default=TUNE_SEEDS, help="seeds of the tuning runs "
                    "(default %(default)s: none the comparison uses)")
    ap.add_argument("--tune-episodes", type=int, help="episodes of each tuning run (default: --episodes)")
    add_ray_args(ap)                    # on a cluster, each learner's agents split into groups
    add_config_args(ap, default_config="exp2")
    return ap


if __name__ == "__main__":
    # SIGTERM (kill, a CI timeout) unwinds like Ctrl-C, so the shelf takes' emulator and shelf service
    # are stopped by their finally instead of outliving this process
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    sys.exit(main(build_parser().parse_args()))
