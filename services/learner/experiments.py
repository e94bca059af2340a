"""The paper's experiments on the twin: vanilla DDPG against DDPG with TSC, and Table 5's sweep.

    python -m services.learner.experiments exp1 [--quick] [--seeds 0 1 2 3 4 5] [--episodes N] [--out DIR]
    python -m services.learner.experiments exp2 ...
    python -m services.learner.experiments sweep ...

(`make exp1|exp2|sweep ARGS=...`). All agents of an experiment (variants x seeds, or variants x
17 groups for the sweep) train at once in one batched Trainer. Each run writes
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
import sys
import time
import tomllib
from dataclasses import asdict
from pathlib import Path

from services.learner.config import CONFIG_DIR, LearnerConfig, add_config_args, config_from_args
from services.learner.plots import plot
from services.learner.report import report, rewrite_report
from services.learner.stats import VARIANTS, summarize
from services.learner.train import EpisodeRecord, Trainer, agent_specs, make_env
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
                   progress: bool = True, bus=None, resume: bool = False) -> dict:
    groups = table5_groups() if name == "sweep" else None
    specs = agent_specs(cfg, VARIANTS, groups)
    envs = [make_env(cfg, s.tsc, bus if remote_sim else None) for s in specs]
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"experiment": name, "config": cfg.to_dict(),
                                                 "agents": [asdict(s) for s in specs], "argv": sys.argv,
                                                 "remote_sim": remote_sim}, indent=1))
    trainer = Trainer(cfg, specs, envs)
    if resume and (out / "checkpoint.pt").exists():
        trainer.load(out / "checkpoint.pt")
        print(f"{name}: resumed {out / 'checkpoint.pt'} at episodes {trainer.episode.tolist()}", flush=True)
    t0 = time.perf_counter() - trainer.wall_s
    trainer.run(progress=progress, checkpoint=out / "checkpoint.pt", checkpoint_every_s=120)
    wall = time.perf_counter() - t0
    rollouts = trainer.evaluate()
    write_episodes_csv(trainer.records, out / "episodes.csv")
    (out / "rollouts.json").write_text(json.dumps(
        [{"agent": i, "label": s.label, "seed": s.seed, "group": s.group, **r} for i, (s, r) in
         enumerate(zip(specs, rollouts))]))
    summary = summarize(name, cfg, trainer, rollouts, wall)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    figures = plot(name, cfg, trainer, rollouts, out)
    (out / "report.md").write_text(report(name, cfg, summary, figures, out))
    return summary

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
    if args.remote_sim:
        from services.bus import Bus, config_from_args as bus_config
        bus = Bus.open("learner-experiments", bus_config(args))
    try:
        s = run_experiment(args.experiment, cfg, out, remote_sim=args.remote_sim, progress=args.progress, bus=bus,
                           resume=args.resume)
    finally:
        if bus is not None:
            bus.close()
    print(f"{args.experiment}: {s['agents']} agents x {cfg.episodes} episodes, {s['env_steps']} env steps in "
          f"{s['wall_s']:.0f} s -> {out}/report.md", flush=True)
    return 0

def build_parser() -> argparse.ArgumentParser:
    from services.bus import add_bus_args
    ap = argparse.ArgumentParser(prog="python -m services.learner.experiments", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", choices=("exp1", "exp2", "sweep"),
                    help="exp1: planar arm (Table 2); exp2: steering wheel (Table 4); sweep: Table 5 on exp2")
    ap.add_argument("--quick", action="store_true", help="tiny budget (about a minute) for smoke tests")
    ap.add_argument("--out", help="run folder (default recordings/runs/<experiment>-<UTC stamp>)")
    ap.add_argument("--remote-sim", action="store_true", help="step the sim service over the bus, not in-process envs")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite <out>/report.md from its summary.json and figures, without training")
    ap.add_argument("--resume", action="store_true",
                    help="continue from <out>/checkpoint.pt (written every 2 min; give the same --out)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="progress bar")
    add_config_args(ap, default_config="auto")
    add_bus_args(ap)
    return ap

if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
