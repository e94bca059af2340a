"""The paper's experiments on the twin: vanilla DDPG against DDPG with TSC, and Table 5's sweep.

    python -m services.learner.experiments exp1 [--quick] [--seeds 0 1 2 3 4 5] [--episodes N] [--out DIR]
    python -m services.learner.experiments exp2 ...
    python -m services.learner.experiments sweep ...

(`make exp1|exp2|sweep ARGS=...`). All agents of an experiment (variants x seeds, or variants x
17 groups for the sweep) train at once in one batched Trainer. Each run writes
recordings/runs/<name>/: config.json, episodes.csv (one row per agent and episode), rollouts.json
(the trained policies' noise-free episodes), the paper's figures as PNG, report.md and
summary.json.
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
from pathlib import Path

import numpy as np
import scipy.stats

from services.learner.config import CONFIG_DIR, LearnerConfig, add_config_args, config_from_args
from services.learner.train import EpisodeRecord, Trainer, agent_specs, make_env

ROOT = Path(__file__).resolve().parents[2]
RUNS_DIR = ROOT / "recordings" / "runs"
VARIANTS = ("tsc", "vanilla")

# The paper's percentage changes of TSC against vanilla at the last episode (sections 5.1, 5.2).
PAPER = {
    "exp1": {"average reward": 20.00, "steps": -8.99, "training time": -17.33},
    "exp2": {"average reward": 10.75, "total reward": 18.74, "steps": -5.63, "training time": -2.48},
}
# Reward terms that are the task itself (the TSC term r_p / r3 is the guidance on top).
TASK_TERMS = {"exp1": ("r_o", "r_d"), "exp2": ("r1", "r2"), "sweep": ("r1", "r2")}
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


# ---- figures per episode ---------------------------------------------------------------------

def curves(trainer: Trainer, field: str, task_terms: tuple[str, ...] = ()) -> np.ndarray:
    """(agents, episodes) array of a per-episode figure ("return", "mean", "steps", "wall", "task")."""
    n, e = len(trainer.specs), trainer.cfg.episodes
    a = np.full((n, e), np.nan)
    for r in trainer.records:
        if r.episode >= e:
            continue
        if field == "return":
            v = r.episode_return
        elif field == "mean":
            v = r.mean_reward
        elif field == "steps":
            v = r.steps
        elif field == "wall":
            v = r.wall_s
        elif field == "task":
            v = sum(r.reward_terms.get(k, 0.0) for k in task_terms) if r.reward_terms else r.episode_return
        elif field == "task_mean":
            v = (sum(r.reward_terms.get(k, 0.0) for k in task_terms) if r.reward_terms else r.episode_return) \
                / max(r.steps, 1)
        else:
            raise KeyError(field)
        a[r.agent, r.episode] = v
    return a


def final_window(a: np.ndarray) -> np.ndarray:
    """Per-agent mean over the last tenth of training (at least one episode): the "final" figure."""
    k = max(1, a.shape[1] // 10)
    return np.nanmean(a[:, -k:], axis=1)


# ---- statistics (rliable's definitions) ------------------------------------------------------

def iqm_ci(scores: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Interquartile mean and its 95% percentile-bootstrap interval over runs (rliable.metrics)."""
    from rliable import metrics
    scores = np.asarray(scores, dtype=float)
    point = float(metrics.aggregate_iqm(scores[:, None]))
    if len(scores) < 2 or np.ptp(scores) == 0:
        return point, point, point
    res = scipy.stats.bootstrap((scores,), lambda x, axis: scipy.stats.trim_mean(x, 0.25, axis=axis),
                                confidence_level=0.95, n_resamples=2000, method="percentile",
                                random_state=np.random.default_rng(seed))
    return point, float(res.confidence_interval.low), float(res.confidence_interval.high)


def prob_improvement(x: np.ndarray, y: np.ndarray, seed: int = 0, n_boot: int = 2000) -> tuple[float, float, float]:
    """P(X > Y) (rliable.metrics.probability_of_improvement) with a 95% bootstrap interval.

    The bootstrap uses the same statistic in closed form, U / (n m) with ties counting half
    (what rliable computes through scipy's Mann-Whitney), vectorised over resamples.
    """
    from rliable import metrics
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    point = float(metrics.probability_of_improvement(x[:, None], y[:, None]))
    rng = np.random.default_rng(seed)
    bx = x[rng.integers(0, len(x), (n_boot, len(x)))][:, :, None]
    by = y[rng.integers(0, len(y), (n_boot, len(y)))][:, None, :]
    boots = ((bx > by) + 0.5 * (bx == by)).mean(axis=(1, 2))
    return point, float(np.percentile(boots, 2.5)), float(np.percentile(boots, 97.5))


def pct_change(tsc: float, vanilla: float) -> float:
    """TSC against vanilla in percent; negative figures (rewards) count an increase as positive."""
    return float("nan") if vanilla == 0 else 100.0 * (tsc - vanilla) / abs(vanilla)


# ---- summary ---------------------------------------------------------------------------------

def summarize(name: str, cfg: LearnerConfig, trainer: Trainer, rollouts: list[dict], wall: float) -> dict:
    terms = TASK_TERMS[name]
    ret, mean, steps = curves(trainer, "return"), curves(trainer, "mean"), curves(trainer, "steps")
    task = curves(trainer, "task", terms)
    total_steps = np.nansum(steps, axis=1)
    out: dict = {"experiment": name, "episodes": cfg.episodes, "agents": len(trainer.specs),
                 "wall_s": wall, "env_steps": int(trainer.total_steps.sum()),
                 "steps_per_s": float(trainer.total_steps.sum() / max(wall, 1e-9)), "variants": {}}
    for variant in VARIANTS:
        idx = [i for i, s in enumerate(trainer.specs) if s.label == variant]
        seeds = []
        for i in idx:
            s, ro = trainer.specs[i], rollouts[i]
            row = {"seed": s.seed, "group": s.group, "final_episode_return": float(ret[i, -1]),
                   "final_return": float(final_window(ret[i:i + 1])[0]),
                   "final_mean_reward": float(final_window(mean[i:i + 1])[0]),
                   "final_task_return": float(final_window(task[i:i + 1])[0]),
                   "final_episode_steps": float(steps[i, -1]), "steps": int(total_steps[i]),
                   "wall_s": float(trainer.finished_wall_s[i] or wall),
                   "policy_return": ro["return"], "policy_steps": ro["steps"]}
            fin = ro["final"]
            if "wheel_deg" in fin:
                row["final_wheel_deg"] = fin["wheel_deg"]
            if "palm_dist_m" in fin:
                row["final_palm_dist_m"] = fin["palm_dist_m"]
            if s.group:
                row.update(lr=s.actor_lr, gamma=s.gamma, batch_size=s.batch_size)
            seeds.append(row)
        out["variants"][variant] = {"seeds": seeds}
    out["comparison"] = compare(name, out["variants"])
    if name == "exp2":
        out["acceptance"] = exp2_acceptance(out["variants"]["tsc"]["seeds"])
    if name == "sweep":
        out["sensitivity"] = sensitivity(trainer)
    return out


def compare(name: str, variants: dict) -> dict:
    """Ours beside the paper's percentage changes, plus IQM/CI and probability of improvement."""
    t, v = variants["tsc"]["seeds"], variants["vanilla"]["seeds"]
    col = lambda rows, k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    figures = {"average reward": "final_mean_reward", "total reward": "final_return",
               "steps": "steps", "training time": "wall_s"}
    rows = {}
    for label, key in figures.items():
        if name != "exp2" and label == "total reward":
            continue
        a, b = col(t, key), col(v, key)
        rows[label] = {"paper_pct": PAPER.get(name, {}).get(label), "ours_pct": pct_change(a.mean(), b.mean()),
                       "tsc_mean": float(a.mean()), "vanilla_mean": float(b.mean())}
    stats = {}
    for label, key, higher in (("task return (final)", "final_task_return", True),
                               ("own return (final)", "final_return", True),
                               ("training steps", "steps", False)):
        a, b = col(t, key), col(v, key)
        if not higher:
            a, b = -a, -b                  # P(improvement) is about "better", fewer steps are better
        tsc_iqm, van_iqm = iqm_ci(col(t, key)), iqm_ci(col(v, key))
        stats[label] = {"tsc_iqm": tsc_iqm, "vanilla_iqm": van_iqm, "p_improvement": prob_improvement(a, b)}
    return {"pct": rows, "stats": stats}


def exp2_acceptance(tsc_rows: list[dict], target_deg: float = 30.0, tol_deg: float = 2.0,
                    max_dist_m: float = 0.03) -> dict:
    ok = [abs(r.get("final_wheel_deg", math.nan) - target_deg) <= tol_deg
          and r.get("final_palm_dist_m", math.inf) < max_dist_m for r in tsc_rows]
    return {"criterion": f"wheel {target_deg:g} +- {tol_deg:g} deg and l_l + l_r < {max_dist_m * 100:g} cm",
            "passed_seeds": int(sum(ok)), "seeds": len(ok), "per_seed": ok,
            "met": bool(sum(ok) >= min(3, len(ok)) and len(ok) > 0)}


def sensitivity(trainer: Trainer) -> dict:
    """Std across Table 5 groups per episode (Figures 33-34) and its averages, per variant."""
    mean, steps = curves(trainer, "mean"), curves(trainer, "steps")
    out = {}
    for variant in VARIANTS:
        idx = [i for i, s in enumerate(trainer.specs) if s.label == variant]
        sd_r, sd_s = np.nanstd(mean[idx], axis=0), np.nanstd(steps[idx], axis=0)
        out[variant] = {"std_mean_reward_per_episode": sd_r.tolist(), "std_steps_per_episode": sd_s.tolist(),
                        "avg_std_mean_reward": float(np.nanmean(sd_r)), "avg_std_steps": float(np.nanmean(sd_s)),
                        "final_std_mean_reward": float(np.nanstd(final_window(mean[idx]))),
                        "episodes_tsc_lower_std": None}
    lower = np.nanstd(mean[[i for i, s in enumerate(trainer.specs) if s.label == "tsc"]], axis=0) < \
        np.nanstd(mean[[i for i, s in enumerate(trainer.specs) if s.label == "vanilla"]], axis=0)
    out["tsc"]["episodes_tsc_lower_std"] = float(lower.mean())
    return out


# ---- figures ---------------------------------------------------------------------------------

def _band(ax, a: np.ndarray, label: str, color: str) -> None:
    x = np.arange(1, a.shape[1] + 1)
    ax.plot(x, np.nanmean(a, axis=0), color=color, label=f"{label} (mean)")
    ax.fill_between(x, np.nanmin(a, axis=0), np.nanmax(a, axis=0), color=color, alpha=0.2, label=f"{label} min/max")


def plot(name: str, cfg: LearnerConfig, trainer: Trainer, rollouts: list[dict], out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    colors = {"tsc": "tab:green", "vanilla": "tab:blue"}
    labels = {"tsc": "DDPG with TSC", "vanilla": "vanilla DDPG"}
    idx = {v: [i for i, s in enumerate(trainer.specs) if s.label == v] for v in VARIANTS}
    files: list[str] = []

    def save(fig, fname: str, title: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=90)
        plt.close(fig)
        files.append(fname)

    def banded(field: str, fname: str, title: str, ylabel: str, terms=()) -> None:
        a = curves(trainer, field, terms)
        fig, ax = plt.subplots(figsize=(7, 4))
        for v in VARIANTS:
            _band(ax, a[idx[v]], labels[v], colors[v])
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
        save(fig, fname, title)

    def per_variant_stat(field: str, fname: str, title: str, ylabel: str, stat) -> None:
        a = curves(trainer, field)
        fig, ax = plt.subplots(figsize=(7, 4))
        for v in VARIANTS:
            ax.plot(np.arange(1, a.shape[1] + 1), stat(a[idx[v]], axis=0), color=colors[v], label=labels[v])
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
        save(fig, fname, title)

    def wall_per_seed(fname: str, title: str) -> None:
        a = curves(trainer, "wall")
        fig, ax = plt.subplots(figsize=(7, 4))
        for k, v in enumerate(VARIANTS):
            tot = np.nansum(a[idx[v]], axis=1)
            xs = np.arange(len(tot)) + 1 + 0.4 * k
            ax.bar(xs, tot, width=0.4, color=colors[v], label=labels[v])
            ax.axhline(tot.mean(), color=colors[v], linestyle=":")
        ax.set_xlabel("run (seed)")
        ax.set_ylabel("training wall time, s (batched: shared clock)")
        ax.legend(fontsize=8)
        save(fig, fname, title)

    if name == "exp1":
        banded("return", "fig21_accumulated_reward.png", "Fig. 21: accumulated reward per episode", "episode return")
        banded("mean", "fig22_average_reward.png", "Fig. 22: average reward per step", "mean reward per step")
        a = curves(trainer, "return")
        fig, ax = plt.subplots(figsize=(7, 4))
        for v in VARIANTS:
            tot = np.nancumsum(a[idx[v]], axis=1)
            _band(ax, tot, labels[v], colors[v])
        ax.set_xlabel("episode")
        ax.set_ylabel("total reward over all track points so far")
        ax.legend(fontsize=8)
        save(fig, "fig23_total_reward.png", "Fig. 23: total reward of all points")
        banded("steps", "fig24_steps.png", "Fig. 24: training steps per episode", "steps")
        wall_per_seed("fig25_training_time.png", "Fig. 25: training time")
        per_variant_stat("mean", "fig26_var_average_reward.png", "Fig. 26: variance of average reward",
                         "variance across seeds", np.nanvar)
        per_variant_stat("steps", "fig27_var_steps.png", "Fig. 27: variance of training steps",
                         "variance across seeds", np.nanvar)
    elif name == "exp2":
        banded("mean", "fig28_average_reward.png", "Fig. 28: average reward per step", "mean reward per step")
        banded("return", "fig29_accumulated_reward.png", "Fig. 29: accumulated reward per episode", "episode return")
        banded("steps", "fig30_steps.png", "Fig. 30: training steps per episode", "steps")
        wall_per_seed("fig31_training_time.png", "Fig. 31: training time")
        plot_policy(plt, trainer, rollouts, idx, out, save)
    else:
        per_variant_stat("mean", "fig33_std_average_reward.png",
                         "Fig. 33: std of average reward across the 17 groups", "std across groups", np.nanstd)
        per_variant_stat("steps", "fig34_std_steps.png", "Fig. 34: std of training steps across the 17 groups",
                         "std across groups", np.nanstd)
    return files


def plot_policy(plt, trainer: Trainer, rollouts: list[dict], idx: dict, out: Path, save) -> None:
    """Fig. 32: the trained TSC policy (best seed) over one noise-free episode."""
    from twin.robot import BHR_JOINTS
    best = max(idx["tsc"], key=lambda i: rollouts[i]["return"])
    ro = rollouts[best]
    period = 0.125
    t = (np.arange(len(ro["info"])) + 1) * period
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    wheel = [i.get("wheel_deg", np.nan) for i in ro["info"]]
    axes[0, 0].plot(t, wheel)
    axes[0, 0].axhline(30.0, color="grey", linestyle=":")
    axes[0, 0].set(title="(a) steering wheel angle", xlabel="s", ylabel="deg")
    axes[0, 1].plot(t, [i.get("palm_dist_left_m", np.nan) * 100 for i in ro["info"]], label="l_l")
    axes[0, 1].plot(t, [i.get("palm_dist_right_m", np.nan) * 100 for i in ro["info"]], label="l_r")
    axes[0, 1].set(title="(b) palm to grip distance", xlabel="s", ylabel="cm")
    axes[0, 1].legend()
    q = np.degrees(np.array(ro["joints_rad"])) if ro["joints_rad"] else np.full((len(t), 6), np.nan)
    for k in range(3):
        axes[1, 0].plot(t, q[:, k], label=BHR_JOINTS[k])
        axes[1, 1].plot(t, q[:, 3 + k], label=BHR_JOINTS[3 + k])
    axes[1, 0].set(title="(c) left arm joints", xlabel="s", ylabel="deg")
    axes[1, 1].set(title="(d) right arm joints", xlabel="s", ylabel="deg")
    axes[1, 0].legend(fontsize=7)
    axes[1, 1].legend(fontsize=7)
    save(fig, "fig32_policy.png", f"Fig. 32: trained TSC policy, seed {trainer.specs[best].seed}")


# ---- report ----------------------------------------------------------------------------------

def _f(x, fmt="{:.3g}") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "n/a"
    return fmt.format(x)


def report(name: str, cfg: LearnerConfig, s: dict, figures: list[str], out: Path) -> str:
    lines = [f"# {name}: vanilla DDPG vs DDPG with TSC on the twin", "",
             f"{s['agents']} agents trained at once (batched), {cfg.episodes} episodes each, env `{cfg.env_id}` "
             f"task `{cfg.task or '-'}`; {s['env_steps']} env steps (each with an update after "
             f"{cfg.learning_starts}) in {s['wall_s']:.0f} s ({s['steps_per_s']:.0f} agent-steps/s).", ""]
    full = {"exp1": 300, "exp2": 500, "sweep": 500}[name]
    if cfg.episodes < full:
        lines += [f"**Reduced budget: {cfg.episodes} of the paper's {full} episodes.** Read the figures below as a "
                  f"snapshot of early training, not as a replication of the paper's end-of-training numbers.", ""]
    if name in PAPER:
        lines += ["## The paper's percentage changes beside ours (TSC vs vanilla, last tenth of training)", "",
                  "| figure | paper | ours | TSC | vanilla |", "|---|---|---|---|---|"]
        for label, r in s["comparison"]["pct"].items():
            lines.append(f"| {label} | {_f(r['paper_pct'], '{:+.2f}%')} | {_f(r['ours_pct'], '{:+.2f}%')} | "
                         f"{_f(r['tsc_mean'])} | {_f(r['vanilla_mean'])} |")
        lines += ["", "Rewards are each variant's own reward (TSC's includes r_p, as in the paper); steps are "
                  "total env steps of training; training time is when the agent finished, on the batch's shared "
                  "clock (all agents step together, so it tracks steps rather than a separate run's time).", ""]
    lines += ["## Robust statistics over seeds (rliable definitions)", "",
              "IQM = interquartile mean with a 95% percentile-bootstrap interval; P(TSC > vanilla) is the "
              "probability of improvement (Mann-Whitney), with a 95% bootstrap interval. With this few seeds the "
              "intervals are wide: read them before the means.", "",
              "| figure | TSC IQM [95% CI] | vanilla IQM [95% CI] | P(TSC better) [95% CI] |", "|---|---|---|---|"]
    for label, st in s["comparison"]["stats"].items():
        t, v, p = st["tsc_iqm"], st["vanilla_iqm"], st["p_improvement"]
        lines.append(f"| {label} | {_f(t[0])} [{_f(t[1])}, {_f(t[2])}] | {_f(v[0])} [{_f(v[1])}, {_f(v[2])}] | "
                     f"{p[0]:.2f} [{p[1]:.2f}, {p[2]:.2f}] |")
    lines.append("")
    lines += ["## Per seed", "", "| variant | seed | group | final return | task return | steps | wall s | policy return"
              + (" | wheel deg | l_l+l_r m |" if name != "exp1" else " |"),
              "|---|---|---|---|---|---|---|---" + ("|---|---|" if name != "exp1" else "|")]
    for variant in VARIANTS:
        for r in s["variants"][variant]["seeds"]:
            row = (f"| {variant} | {r['seed']} | {r['group'] or '-'} | {_f(r['final_return'])} | "
                   f"{_f(r['final_task_return'])} | {r['steps']} | {r['wall_s']:.0f} | {_f(r['policy_return'])}")
            if name != "exp1":
                row += f" | {_f(r.get('final_wheel_deg'), '{:.1f}')} | {_f(r.get('final_palm_dist_m'), '{:.3f}')} |"
            else:
                row += " |"
            lines.append(row)
    lines.append("")
    if name == "exp2":
        acc = s["acceptance"]
        lines += ["## Acceptance: the trained TSC policy turns the wheel", "",
                  f"{acc['criterion']}: {acc['passed_seeds']} of {acc['seeds']} TSC seeds "
                  f"({'met' if acc['met'] else 'NOT met'}; the target is 3 of 4).", ""]
        van = s["variants"]["vanilla"]["seeds"]
        van_ok = sum(abs(r.get("final_wheel_deg", math.nan) - 30) <= 2 and r.get("final_palm_dist_m", 1) < 0.03
                     for r in van)
        lines += [f"Vanilla DDPG meets the same criterion in {van_ok} of {len(van)} seeds.", ""]
    if name == "sweep":
        sens = s["sensitivity"]
        lines += ["## Sensitivity to hyperparameters (Table 5, Figures 33-34)", "",
                  "| variant | mean std of avg reward | mean std of steps | std of final avg reward |", "|---|---|---|---|"]
        for v in VARIANTS:
            lines.append(f"| {v} | {_f(sens[v]['avg_std_mean_reward'])} | {_f(sens[v]['avg_std_steps'])} | "
                         f"{_f(sens[v]['final_std_mean_reward'])} |")
        counts = {v: exp2_acceptance(s["variants"][v]["seeds"])["passed_seeds"] for v in VARIANTS}
        lines += ["", f"Trained policies that turn the wheel to 30 +- 2 deg with l_l + l_r < 3 cm: TSC in "
                  f"{counts['tsc']} of 17 groups, vanilla in {counts['vanilla']} of 17 (a sensitivity figure "
                  f"that does not depend on the reward's scale)."]
        lines += ["", f"TSC's spread across groups is the smaller one in "
                  f"{100 * sens['tsc']['episodes_tsc_lower_std']:.0f}% of episodes (the paper: 'most of the time').",
                  ""]
    lines += ["## Where we fall short of the paper", ""] + shortfalls(name, s) + [""]
    lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def shortfalls(name: str, s: dict) -> list[str]:
    out = []
    for label, r in s["comparison"].get("pct", {}).items():
        paper, ours = r["paper_pct"], r["ours_pct"]
        if paper is None or not math.isfinite(ours):
            continue
        better_is_up = label in ("average reward", "total reward")
        if (ours < paper) if better_is_up else (ours > paper):
            out.append(f"- {label}: the paper reports {paper:+.2f}%, we measure {ours:+.2f}%.")
    if name == "exp2" and not s["acceptance"]["met"]:
        out.append(f"- TSC policy reaches the wheel target in only {s['acceptance']['passed_seeds']} of "
                   f"{s['acceptance']['seeds']} seeds.")
    stats = s["comparison"]["stats"].get("task return (final)")
    if stats:
        p, lo, hi = stats["p_improvement"]
        if hi < 0.5:
            out.append(f"- Task reward alone ({' + '.join(TASK_TERMS[name])}, without the TSC term): vanilla is "
                       f"better, P(TSC better) = {p:.2f} [{lo:.2f}, {hi:.2f}]. TSC pays for following the "
                       f"demonstration's timing; the paper compares only each variant's own reward.")
        elif lo <= 0.5:
            out.append(f"- Task reward alone: P(TSC better) = {p:.2f} [{lo:.2f}, {hi:.2f}]; the interval includes "
                       f"0.5, so these seeds do not establish an improvement.")
    if name == "exp2":
        steps = s["comparison"]["pct"].get("steps")
        if steps and steps["ours_pct"] == 0:
            out.append("- Steps and training time cannot differ here: our exp2 episodes always run 200 steps "
                       "(the env never ends one early), and all agents train on one shared clock.")
    if name == "sweep":
        sens = s["sensitivity"]
        frac = sens["tsc"]["episodes_tsc_lower_std"]
        if frac < 0.5:
            out.append(f"- Sensitivity: TSC's average reward spreads less across the 17 groups in only {100 * frac:.0f}% "
                       f"of episodes (mean std {sens['tsc']['avg_std_mean_reward']:.3g} vs vanilla "
                       f"{sens['vanilla']['avg_std_mean_reward']:.3g}); the paper finds it smaller most of the time. "
                       f"Part of it is scale: TSC's reward includes r3, whose range (-90..+46 per step) dwarfs "
                       f"vanilla's, so the same relative spread is a larger absolute one.")
        if sens["tsc"]["avg_std_steps"] == 0 and sens["vanilla"]["avg_std_steps"] == 0:
            out.append("- Figure 34 is flat at 0: our exp2 episodes always last 200 steps, so steps cannot vary.")
    return out or ["- nothing measured here contradicts the paper's direction of effect."]


def rewrite_report(name: str, out: Path) -> None:
    """report.md again from a finished run's config.json, summary.json and figures (no training)."""
    cfg = LearnerConfig(**json.loads((out / "config.json").read_text())["config"])
    summary = json.loads((out / "summary.json").read_text())
    figures = sorted(p.name for p in out.glob("fig*.png"))
    (out / "report.md").write_text(report(name, cfg, summary, figures, out))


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
