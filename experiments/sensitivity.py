"""Is TSC less sensitive to its settings than DDPG alone? Judged on success, not only on spread.

    python -m experiments.sensitivity --quick                     # the machinery, a minute
    python -m experiments.sensitivity --ray auto                  # the reference (both cores)

The paper's claim (section 5.3, Table 5, Figures 33-34) is that TSC's results vary less across
hyperparameters than vanilla DDPG's; `make sweep` measures it as the spread of the reward curves.
Here each agent is judged by the comparison's protocol (experiments/evaluation.py: noise-free, 5
starts, paper-like and strict success, time to success), on two grids:

  table5   Table 5's 17 (learning rate, gamma, batch size) groups, with TSC and without (vanilla DDPG)
  tsc      TSC's own settings (eq. 16): lambda x eta x epsilon (`TSC_GRID`), at Table 4's hyperparameters

Every agent of both grids trains in one batched Trainer (or, with --ray, in groups of one), on the
oracle demo, and stops once it succeeds at `--stop-on` (paper-like by default: the question is
whether and how soon a setting succeeds, and running every agent to the end costs the budget twice).
Per cell: the success rate over seeds (Wilson interval) and the median episodes to it. Per grid and
variant: the mean success over cells, its spread across cells (the std of the cells' rates), and
the share of cells where most seeds succeed. Writes <out>/: config.json, agents.csv,
evaluations.csv, summary.json and report.md (`--report-only` rewrites the report).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from experiments import compare
from experiments.cluster import add_ray_args
from experiments.evaluation import CRITERIA, Protocol
from experiments.paper import command_history, table5_groups
from experiments.stats import median_ci, rate_ci
from learning.config import add_config_args, config_from_args
from learning.train import AgentSpec, Trainer
from twin.paths import RECORDINGS_DIR

# eq. 16's settings: the task file's are lambda 20, eta all 1, eps 0.1
TSC_GRID = {"tsc_lambda": (5.0, 20.0, 80.0), "tsc_eps": (0.01, 0.1, 1.0),
            "tsc_eta": ((1, 1, 1, 1, 1, 1), (2, 2, 1, 1, 0.5, 0.5))}
FULL = dict(episodes=60, seeds=[0, 1, 2], success_is_terminal=False)
QUICK = dict(episodes=2, seeds=[0], learning_starts=100, max_episode_steps=50, success_is_terminal=False)


def cells(quick: bool) -> list[dict]:
    """Every agent's cell: grid, variant, its overrides (AgentSpec's lr/gamma/batch or the env's TSC settings)."""
    groups = table5_groups()[:2] if quick else table5_groups()
    out = [{"grid": "table5", "variant": v, "cell": k + 1, **g} for k, g in enumerate(groups) for v in ("tsc", "vanilla")]
    lams = TSC_GRID["tsc_lambda"][:1] if quick else TSC_GRID["tsc_lambda"]
    k = 0
    for lam in lams:
        for eps in (TSC_GRID["tsc_eps"][:1] if quick else TSC_GRID["tsc_eps"]):
            for eta in (TSC_GRID["tsc_eta"][:1] if quick else TSC_GRID["tsc_eta"]):
                k += 1
                out.append({"grid": "tsc", "variant": "tsc", "cell": k, "tsc_lambda": lam, "tsc_eps": eps,
                            "tsc_eta": list(eta)})
    return out


def plan(cfg, quick: bool) -> list[dict]:
    """Every agent, ordered by batch size: a batched update pads each agent's batch to the largest in its
    Trainer, so with --ray (contiguous groups) agents of one size train together and a batch of 32 does
    not pay for Table 5's 256."""
    agents = [{**c, "seed": s, "method": "ddpg+tsc" if c["variant"] == "tsc" else "ddpg",
               "reward": "tsc" if c["variant"] == "tsc" else "task", "demo": "oracle"}
              for c in cells(quick) for s in cfg.seeds]
    return sorted(agents, key=lambda a: a.get("batch_size", cfg.batch_size))


def specs_of(cfg, agents: list[dict]) -> list[AgentSpec]:
    return [AgentSpec(seed=a["seed"], tsc=a["variant"] == "tsc", label=f"{a['grid']}/{a['variant']}/{a['cell']}",
                      actor_lr=a.get("lr", cfg.actor_lr), critic_lr=a.get("lr", cfg.critic_lr),
                      gamma=a.get("gamma", cfg.gamma), tau=cfg.tau, batch_size=int(a.get("batch_size", cfg.batch_size)))
            for a in agents]


def envs_of(cfg, agents: list[dict], demo: Path) -> list:
    out = []
    for a in agents:
        c = cfg.replace(**{k: a[k] for k in ("tsc_lambda", "tsc_eps", "tsc_eta") if k in a})
        out.append(compare.make_env(c, a["reward"], demo))
    return out


def run_local(cfg, agents, demo, protocol, out: Path) -> list[dict]:
    trainer = Trainer(cfg, specs_of(cfg, agents), envs_of(cfg, agents, demo))
    ev = compare.make_evaluator(cfg, agents, protocol, trainer, state=out / "evaluations.json")
    trainer.run(**ev.run_kwargs())
    return rows_of(cfg, agents, trainer.records, ev.finish(), trainer.wall_s)


def by_batch_size(cfg, agents: list[dict], most: int = 40) -> list[list[int]]:
    """Agent indices in contiguous groups of one batch size each (plan() orders the agents by it), a size
    of more than `most` agents split further: a Trainer pads every agent's batch to its largest, so the
    sizes are kept apart (Ray runs as many groups at once as it has CPUs)."""
    from experiments import cluster
    sizes = [int(a.get("batch_size", cfg.batch_size)) for a in agents]
    runs, start = [], 0
    for i in range(1, len(agents) + 1):
        if i == len(agents) or sizes[i] != sizes[start]:
            runs.append(list(range(start, i)))
            start = i
    return [[run[j] for j in part] for run in runs for part in cluster.split(len(run), -(-len(run) // most))]


def run_cluster(address, cfg, agents, demo, protocol, out: Path) -> list[dict]:
    from experiments import cluster
    parts: list[list[int]] = []

    def make_tasks(cpus: int) -> list:
        parts[:] = by_batch_size(cfg, agents)
        return [cluster.Group(k, idx, cfg, specs_of(cfg, [agents[i] for i in idx]),
                              partial(envs_of, cfg, [agents[i] for i in idx], demo),
                              make_evaluator=partial(compare.make_evaluator, cfg, [agents[i] for i in idx], protocol))
                for k, idx in enumerate(parts)]

    results = cluster.run_groups(address, make_tasks, out, progress=False, checkpoint_every_s=30.0)
    rows = []
    for idx, r in zip(parts, results):
        mine = [agents[i] for i in idx]
        rows += rows_of(cfg, mine, r.records, r.results, r.wall_s)
    return rows


def rows_of(cfg, agents, records, judged, wall) -> list[dict]:
    rows = compare.agent_rows("sensitivity", cfg, agents, records, judged, wall)
    for r in rows:
        if "tsc_eta" in r:
            r["tsc_eta"] = " ".join(f"{x:g}" for x in r["tsc_eta"])
    return rows


def summarize(rows: list[dict], criterion: str) -> dict:
    """Per cell: success rate [CI] and median episodes to it; per grid and variant: the mean over
    cells, the spread (std of the cells' rates) and the share of cells where most seeds succeed."""
    cells_out, grids = [], {}
    keys = sorted({(r["grid"], r["variant"], int(r["cell"])) for r in rows})
    for grid, variant, cell in keys:
        mine = [r for r in rows if (r["grid"], r["variant"], int(r["cell"])) == (grid, variant, cell)]
        ok = np.array([bool(r[f"ever_{criterion}"]) for r in mine])
        settings = {k: mine[0][k] for k in ("lr", "gamma", "batch_size", "tsc_lambda", "tsc_eps", "tsc_eta") if k in mine[0]}
        cells_out.append({"grid": grid, "variant": variant, "cell": cell, "settings": settings, "seeds": len(mine),
                          "success": list(rate_ci(ok)),
                          "episodes_to_success": list(median_ci(np.array([float(r[f"episodes_to_{criterion}"])
                                                                          for r in mine]))),
                          "balanced_return_mean": float(np.mean([float(r["balanced_return"]) for r in mine]))})
    for grid, variant in sorted({(c["grid"], c["variant"]) for c in cells_out}):
        rates = np.array([c["success"][0] for c in cells_out if (c["grid"], c["variant"]) == (grid, variant)])
        grids[f"{grid}/{variant}"] = {"cells": len(rates), "mean_success": float(rates.mean()),
                                      "std_success_across_cells": float(rates.std()),
                                      "cells_mostly_succeeding": float(np.mean(rates > 0.5))}
    return {"cells": cells_out, "grids": grids}


def report(summary: dict) -> str:
    c = summary["criterion"]
    lines = [f"# Sensitivity on success: {summary['agents']} agents, up to {summary['episodes']} episodes, seeds "
             f"{summary['seeds']}", "",
             f"Judged by the comparison's protocol ({c} success: every one of {summary['protocol']['starts']} noise-free "
             f"starts holds the goal 1 s; an agent stops once it succeeds). {summary['wall_s']:.0f} s on this machine.",
             "", "| grid / variant | cells | mean success | spread (std across cells) | cells where most seeds succeed |",
             "|---|---|---|---|---|"]
    for k, g in summary["summary"]["grids"].items():
        lines.append(f"| {k} | {g['cells']} | {100 * g['mean_success']:.0f} % | {100 * g['std_success_across_cells']:.0f} "
                     f"points | {100 * g['cells_mostly_succeeding']:.0f} % |")
    lines += ["", "| grid | variant | cell | settings | success | episodes to it | balanced return |",
              "|---|---|---|---|---|---|---|"]
    for cell in summary["summary"]["cells"]:
        s = ", ".join(f"{k} {v}" for k, v in cell["settings"].items())
        e = cell["episodes_to_success"]
        f = lambda x: "n/r" if not math.isfinite(x) else f"{x:.0f}"  # noqa: E731
        lines.append(f"| {cell['grid']} | {cell['variant']} | {cell['cell']} | {s} | {100 * cell['success'][0]:.0f} % "
                     f"[{100 * cell['success'][1]:.0f}, {100 * cell['success'][2]:.0f}] | {f(e[0])} [{f(e[1])}, {f(e[2])}] "
                     f"| {cell['balanced_return_mean']:.0f} |")
    return "\n".join(lines) + "\n"


def main(args: argparse.Namespace) -> int:
    if args.report_only:
        out = Path(args.out)
        (out / "report.md").write_text(report(json.loads((out / "summary.json").read_text())))
        print(f"sensitivity: rewrote {out}/report.md")
        return 0
    given = {k: v for k, v in (QUICK if args.quick else FULL).items() if getattr(args, k, None) is None}
    cfg = config_from_args(args, **given)
    out = Path(args.out) if args.out else RECORDINGS_DIR / "runs" / f"sensitivity-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}"
    out.mkdir(parents=True, exist_ok=True)
    protocol = Protocol(starts=args.eval_starts, every_episodes=args.eval_every,
                        episode_steps=cfg.max_episode_steps or 200, stop_on=args.stop_on)
    demo = compare.demo_files(["oracle"], out / "takes")["oracle"][0]
    agents = plan(cfg, args.quick)
    (out / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "protocol": protocol.to_dict(),
                                                 "agents": agents, **command_history(out / "config.json", False)},
                                                indent=1, default=str))
    t0 = time.perf_counter()
    if args.ray:
        from experiments import cluster
        cluster.require_ray(args.ray)
        rows = run_cluster(args.ray, cfg, agents, demo, protocol, out)
    else:
        rows = run_local(cfg, agents, demo, protocol, out)
    wall = time.perf_counter() - t0
    compare.write_csv(out / "evaluations.csv", compare.evaluation_rows(rows))
    rows = [{k: v for k, v in r.items() if k != "evaluations"} for r in rows]
    compare.write_csv(out / "agents.csv", rows)
    summary = {"agents": len(rows), "episodes": cfg.episodes, "seeds": list(cfg.seeds), "wall_s": wall,
               "criterion": args.stop_on, "protocol": protocol.to_dict(), "tsc_grid": TSC_GRID,
               "summary": summarize(rows, args.stop_on)}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    (out / "report.md").write_text(report(summary))
    print(f"sensitivity: {len(rows)} agents in {wall:.0f} s -> {out}/report.md", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.sensitivity", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="2 Table 5 groups and 1 TSC cell, 1 seed, 2 short episodes")
    ap.add_argument("--out", help="run folder (default recordings/runs/sensitivity-<UTC stamp>)")
    ap.add_argument("--report-only", action="store_true", help="rewrite <out>/report.md from its summary.json")
    ap.add_argument("--eval-every", type=int, default=Protocol.every_episodes, metavar="K")
    ap.add_argument("--eval-starts", type=int, default=Protocol.starts, metavar="M")
    ap.add_argument("--stop-on", choices=tuple(CRITERIA), default="paper",
                    help="the success an agent stops at, and the one the summary counts (default %(default)s)")
    add_ray_args(ap, groups=False)          # the groups are the batch sizes (by_batch_size)
    add_config_args(ap, default_config="exp2")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
