"""The paper's experiments on the twin: vanilla DDPG against DDPG with TSC, and Table 5's sweep.

    python -m experiments exp1 [--quick] [--seeds 0 1 2 3 4 5] [--episodes N] [--out DIR]
    python -m experiments exp2 ...
    python -m experiments sweep ...

(`make exp1|exp2|sweep ARGS=...`). All agents of an experiment (variants x seeds, or variants x
17 groups for the sweep) train at once in one batched Trainer; with `--ray auto|ADDRESS` they train
in groups on a Ray cluster instead (cluster.py), one batched Trainer per group, and the run
directory comes out the same. Each run writes
recordings/runs/<name>/: config.json, episodes.csv (one row per agent and episode), rollouts.json
(the trained policies' noise-free episodes), the paper's figures as PNG, report.md and
summary.json.

This module runs an experiment and keeps its files; the rooms beside it do the rest:
stats.py (curves, summary, rliable statistics), plots.py (the figures), report.py (report.md).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
import tomllib
from dataclasses import asdict
from functools import partial
from pathlib import Path

from experiments.cluster import CHECKPOINT_EVERY_S, add_ray_args
from learning.config import CONFIG_DIR, LearnerConfig, add_config_args, config_from_args
from experiments.plots import plot
from experiments.report import report, rewrite_report
from experiments.stats import VARIANTS, summarize
from learning.train import AgentSpec, EpisodeRecord, Trainer, agent_specs, make_env
from twin.paths import RECORDINGS_DIR

RUNS_DIR = RECORDINGS_DIR / "runs"
# Budgets of --quick: about a minute each on 2 cores.
QUICK = {"exp1": dict(episodes=2, seeds=[0, 1], max_episode_steps=1500, learning_starts=200),
         "exp2": dict(episodes=15, seeds=[0, 1], learning_starts=200),
         "sweep": dict(episodes=4, seeds=[0], max_episode_steps=100, learning_starts=50)}


def table5_groups() -> list[dict]:
    return tomllib.loads((CONFIG_DIR / "table5.toml").read_text())["groups"]


# ---- running ---------------------------------------------------------------------------------

def run_experiment(name: str, cfg: LearnerConfig, out: Path, remote_sim: bool = False,
                   progress: bool = True, bus=None, resume: bool = False, publish: bool = False,
                   ray: str | None = None, ray_groups: int = 0,
                   ray_checkpoint_s: float = CHECKPOINT_EVERY_S) -> dict:
    """Train every agent of the experiment, then write the run directory. publish: each finished
    episode also goes out on the bus as tsc/learner/episode (the viewer draws the run live).
    ray: a cluster's address ("auto" or host:port); the agents then train in ray_groups groups
    (0: one per CPU of the cluster) and the files written are those of a local run."""
    if ray and remote_sim:
        raise SystemExit("--ray and --remote-sim do not go together: the sim service is stepped over the bus "
                         "from one process")
    groups = table5_groups() if name == "sweep" else None
    specs = agent_specs(cfg, VARIANTS, groups)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"experiment": name, "config": cfg.to_dict(),
                                                 "agents": [asdict(s) for s in specs], "remote_sim": remote_sim,
                                                 **command_history(out / "config.json", resume)}, indent=1))
    on_episode = episode_publisher(bus, out.name, specs) if publish else None
    if ray:
        trainer, rollouts, wall = train_on_cluster(cfg, specs, out, ray, ray_groups, ray_checkpoint_s, resume,
                                                   progress, on_episode)
    else:
        trainer, rollouts, wall = train_here(name, cfg, specs, out, remote_sim, bus, resume, progress, on_episode)
    write_episodes_csv(trainer.records, out / "episodes.csv")
    (out / "rollouts.json").write_text(json.dumps(
        [{"agent": i, "label": s.label, "seed": s.seed, "group": s.group, **r} for i, (s, r) in
         enumerate(zip(specs, rollouts))]))
    summary = summarize(name, cfg, trainer, rollouts, wall)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    figures = plot(name, cfg, trainer, rollouts, out)
    (out / "report.md").write_text(report(name, cfg, summary, figures, out))
    return summary

def command_history(config_json: Path, resume: bool) -> dict:
    """config.json's argv: the command that started the run, and, once resumed, the commands that
    continued it (resumed_argv), so a resumed run still says how it began."""
    if resume and config_json.exists():
        before = json.loads(config_json.read_text())
        if "argv" in before:
            return {"argv": before["argv"], "resumed_argv": [*before.get("resumed_argv", []), sys.argv]}
    return {"argv": sys.argv}

def train_here(name: str, cfg: LearnerConfig, specs: list[AgentSpec], out: Path, remote_sim: bool, bus,
               resume: bool, progress: bool, on_episode) -> tuple[Trainer, list[dict], float]:
    """All agents in one batched Trainer in this process; checkpoint.pt every 2 minutes."""
    envs = [make_env(cfg, s.tsc, bus if remote_sim else None) for s in specs]
    trainer = Trainer(cfg, specs, envs,
                      on_episode=None if on_episode is None else
                      lambda rec: on_episode(rec, int(trainer.updates[rec.agent])))
    if resume and (out / "checkpoint.pt").exists():
        trainer.load(out / "checkpoint.pt")
        print(f"{name}: resumed {out / 'checkpoint.pt'} at episodes {trainer.episode.tolist()}", flush=True)
    t0 = time.perf_counter() - trainer.wall_s
    trainer.run(progress=progress, checkpoint=out / "checkpoint.pt", checkpoint_every_s=120)
    wall = time.perf_counter() - t0
    return trainer, trainer.evaluate(), wall

def train_on_cluster(cfg: LearnerConfig, specs: list[AgentSpec], out: Path, address: str, n_groups: int,
                     checkpoint_s: float, resume: bool, progress: bool, on_episode):
    """The agents in groups on a Ray cluster (cluster.py); their records and rollouts merged back
    into the experiment's agent order, as one Trainer would have them."""
    from experiments import cluster

    def make_groups(cpus: int) -> list[cluster.Group]:
        return [cluster.Group(k, idx, cfg, [specs[i] for i in idx],
                              partial(experiment_envs, cfg, [specs[i].tsc for i in idx]))
                for k, idx in enumerate(cluster.split(len(specs), n_groups or cpus))]

    t0 = time.perf_counter()
    results = cluster.run_groups(address, make_groups, out, resume=resume, progress=progress,
                                 on_episode=on_episode, checkpoint_every_s=checkpoint_s)
    merged, rollouts = cluster.merge(cfg, specs, results)
    # a resumed run's groups carry the time they trained before; the driver's clock only this call's
    return merged, rollouts, max(time.perf_counter() - t0, merged.wall_s)

def experiment_envs(cfg: LearnerConfig, tscs: list[bool]) -> list:
    """One in-process env per agent (a cluster group builds its own with this, on its node)."""
    return [make_env(cfg, tsc) for tsc in tscs]

def episode_publisher(bus, run: str, specs: list[AgentSpec]):
    """on_episode(rec, updates): tsc.LearnerEpisode on the bus, as the learner service sends it."""
    from schemas import topics
    from schemas.gen import tsc_pb2 as tsc
    pub = bus.publisher(topics.LEARNER_EPISODE)

    def on_episode(rec: EpisodeRecord, updates: int) -> None:
        spec = specs[rec.agent]
        # NaN, not 0, where the env has no such figure: 0 m would read as palms exactly on the grips
        msg = tsc.LearnerEpisode(run=run, agent=rec.agent, episode=rec.episode, episode_return=rec.episode_return,
                                 steps=rec.steps, wall_s=rec.wall_s,
                                 final_wheel_deg=rec.final_info.get("wheel_deg", math.nan),
                                 final_palm_dist_m=rec.final_info.get("palm_dist_m", math.nan),
                                 updates=updates, variant=spec.label, seed=spec.seed)
        msg.reward_terms.update(rec.reward_terms)
        pub.put(msg)
    return on_episode

def write_episodes_csv(records: list[EpisodeRecord], path: Path) -> None:
    terms = sorted({k for r in records for k in r.reward_terms})
    infos = sorted({k for r in records for k in r.final_info})
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "label", "seed", "group", "episode", "episode_return", "mean_reward", "steps",
                    "wall_s", "total_steps", *terms, *[f"final_{k}" for k in infos]])
        for r in records:
            w.writerow([r.agent, r.label, r.seed, r.group, r.episode, r.episode_return, r.mean_reward, r.steps,
                        r.wall_s, r.total_steps, *[r.reward_terms.get(k, "") for k in terms],
                        *[r.final_info.get(k, "") for k in infos]])

def read_episodes_csv(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


# ---- entry point -----------------------------------------------------------------------------

def main(args: argparse.Namespace) -> int:
    config_name = {"exp1": "exp1", "exp2": "exp2", "sweep": "exp2"}[args.experiment]
    if args.config == "auto":
        args.config = config_name
    quick = QUICK[args.experiment] if args.quick else {}
    given = {k: v for k, v in quick.items() if getattr(args, k, None) is None}
    if args.experiment == "sweep" and getattr(args, "seeds", None) is None and not args.quick:
        given["seeds"] = [0]                      # the paper ran each group once
    cfg = config_from_args(args, **given)
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    out = Path(args.out) if args.out else RUNS_DIR / f"{args.experiment}{'-quick' if args.quick else ''}-{stamp}"
    if args.report_only:
        if not args.out:
            raise SystemExit("--report-only needs --out RUN_DIR")
        rewrite_report(args.experiment, Path(args.out))
        print(f"{args.experiment}: rewrote {args.out}/report.md", flush=True)
        return 0
    bus = None
    if args.remote_sim or args.bus:
        from services.bus import Bus, config_from_args as bus_config
        bus = Bus.open("learner-experiments", bus_config(args))
    try:
        s = run_experiment(args.experiment, cfg, out, remote_sim=args.remote_sim, progress=args.progress, bus=bus,
                           resume=args.resume, publish=args.bus, ray=args.ray, ray_groups=args.ray_groups,
                           ray_checkpoint_s=args.ray_checkpoint_s)
    finally:
        if bus is not None:
            bus.close()
    print(f"{args.experiment}: {s['agents']} agents x {cfg.episodes} episodes, {s['env_steps']} env steps in "
          f"{s['wall_s']:.0f} s -> {out}/report.md", flush=True)
    return 0

def build_parser() -> argparse.ArgumentParser:
    from services.bus import add_bus_args
    ap = argparse.ArgumentParser(prog="python -m experiments", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", choices=("exp1", "exp2", "sweep"),
                    help="exp1: planar arm (Table 2); exp2: steering wheel (Table 4); sweep: Table 5 on exp2")
    ap.add_argument("--quick", action="store_true", help="tiny budget (about a minute) for smoke tests")
    ap.add_argument("--out", help="run folder (default recordings/runs/<experiment>-<UTC stamp>)")
    ap.add_argument("--remote-sim", action="store_true", help="step the sim service over the bus, not in-process envs")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite <out>/report.md from its summary.json and figures, without training")
    ap.add_argument("--resume", action="store_true",
                    help="continue from <out>/checkpoint.pt (written every 2 min; give the same --out); with --ray, "
                         "from the groups' checkpoints in <out>/groups/ (give the same --ray-groups too)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bar")
    ap.add_argument("--bus", action="store_true",
                    help="publish every finished episode on tsc/learner/episode (the viewer draws the run live)")
    add_ray_args(ap)
    add_config_args(ap, default_config="auto")
    add_bus_args(ap)
    return ap

if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
