"""The statistics of an experiment: per-episode curves, the summary, the comparison with the paper.

Robust figures over seeds follow rliable's definitions (interquartile mean with a percentile
bootstrap interval, probability of improvement); the paper's own figures are percentage changes
of TSC against vanilla at the end of training (PAPER). Nothing here trains, plots or writes files.
"""
from __future__ import annotations

import math

import numpy as np
import scipy.stats

from learning.config import LearnerConfig
from learning.train import Trainer

VARIANTS = ("tsc", "vanilla")

# The paper's percentage changes of TSC against vanilla at the last episode (sections 5.1, 5.2).
PAPER = {
    "exp1": {"average reward": 20.00, "steps": -8.99, "training time": -17.33},
    "exp2": {"average reward": 10.75, "total reward": 18.74, "steps": -5.63, "training time": -2.48},
}
# Reward terms that are the task itself (the TSC term r_p / r3 is the guidance on top).
TASK_TERMS = {"exp1": ("r_o", "r_d"), "exp2": ("r1", "r2"), "sweep": ("r1", "r2")}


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
    """Interquartile mean and its 95% percentile-bootstrap interval over runs (rliable.metrics).

    The interval is scipy's percentile bootstrap of the same statistic, not rliable.library's
    get_interval_estimates: that imports now (arch 7.2 with pandas 2.3, pinned), but through arch
    7.2 it returns another interval on each call with the same RandomState (measured: 2.25, 2.5,
    2.5 as the low end of three calls), and a report must come out the same twice."""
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

def rate_ci(successes: np.ndarray) -> tuple[float, float, float]:
    """A success rate over runs and its 95% Wilson score interval (scipy.stats.binomtest): unlike a
    bootstrap, it does not collapse to [0, 0] or [1, 1] when every run of a few failed or succeeded."""
    x = np.asarray(successes, dtype=bool)
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    ci = scipy.stats.binomtest(int(x.sum()), len(x)).proportion_ci(0.95, method="wilson")
    return float(x.mean()), float(ci.low), float(ci.high)


def median_ci(times: np.ndarray, seed: int = 0, n_boot: int = 2000) -> tuple[float, float, float]:
    """The median time to success over runs, a run that never succeeded counting as infinitely late
    (NaN in, inf inside: a censored time, so the median is "not reached" once half the runs failed),
    with a 95% percentile-bootstrap interval of the same statistic (inf where it is not reached)."""
    t = np.asarray(times, dtype=float)
    t = np.where(np.isnan(t), np.inf, t)
    if len(t) == 0:
        return math.nan, math.nan, math.nan
    point = float(np.median(t))
    rng = np.random.default_rng(seed)
    boots = np.sort(np.median(t[rng.integers(0, len(t), (n_boot, len(t)))], axis=1))
    lo, hi = boots[int(0.025 * (n_boot - 1))], boots[int(math.ceil(0.975 * (n_boot - 1)))]
    return point, float(lo), float(hi)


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
                 "steps_per_s": float(trainer.total_steps.sum() / max(wall, 1e-9)),
                 # 1: one batched Trainer, one clock; more: Ray groups (cluster.Merged), a clock each
                 "trainers": int(getattr(trainer, "trainers", 1)), "variants": {}}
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
                   # steps per episode over the last tenth: the paper's "steps" figure is per episode
                   "final_steps": float(final_window(steps[i:i + 1])[0]),
                   "wall_s": float(trainer.finished_wall_s[i] or wall),
                   "policy_return": ro["return"], "policy_steps": ro["steps"]}
            fin = ro["final"]
            if "wheel_deg" in fin:
                row["final_wheel_deg"] = fin["wheel_deg"]
            if "palm_dist_m" in fin:
                row["final_palm_dist_m"] = fin["palm_dist_m"]
            if "points_reached" in fin:
                row["policy_points_reached"] = fin["points_reached"]      # exp1: of the track's 50
            if s.group:
                row.update(lr=s.actor_lr, gamma=s.gamma, batch_size=s.batch_size)
            seeds.append(row)
        out["variants"][variant] = {"seeds": seeds}
    out["comparison"] = compare(name, out["variants"])
    if name == "exp2":
        out["acceptance"] = exp2_acceptance(out["variants"]["tsc"]["seeds"])
    if name in ("sweep", "exp1"):
        out["sensitivity"] = sensitivity(trainer)
    return out

def compare(name: str, variants: dict) -> dict:
    """Ours beside the paper's percentage changes, plus IQM/CI and probability of improvement."""
    t, v = variants["tsc"]["seeds"], variants["vanilla"]["seeds"]
    col = lambda rows, k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    # steps: per episode (the last tenth), as the paper's Figures 24 and 31 count them; runs summarised
    # before final_steps existed fall back to the total (upgrade_summary adds it from episodes.csv)
    figures = {"average reward": "final_mean_reward", "total reward": "final_return",
               "steps": "final_steps" if all("final_steps" in r for r in t + v) else "steps",
               "training time": "wall_s"}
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

def upgrade_summary(name: str, summary: dict, episodes_csv) -> bool:
    """A summary written before "final_steps" existed gets it from its run's episodes.csv (steps per
    episode over the last tenth, per agent) and its comparison again; True if anything changed."""
    import csv
    rows = [r for v in summary["variants"].values() for r in v["seeds"]]
    if all("final_steps" in r for r in rows):
        return False
    steps: dict[tuple, list] = {}
    with open(episodes_csv, newline="") as f:
        episodes = list(csv.DictReader(f))
    for e in episodes:
        steps.setdefault((e["label"], int(e["seed"]), int(e["group"])), []).append((int(e["episode"]), int(e["steps"])))
    for variant, v in summary["variants"].items():
        for r in v["seeds"]:
            mine = np.array([s for _, s in sorted(steps[(variant, r["seed"], r["group"])])], dtype=float)
            r["final_steps"] = float(final_window(mine[None])[0])
    summary["comparison"] = compare(name, summary["variants"])
    return True


def exp2_acceptance(tsc_rows: list[dict], target_deg: float = 30.0, tol_deg: float = 2.0,
                    max_dist_m: float = 0.03) -> dict:
    ok = [abs(r.get("final_wheel_deg", math.nan) - target_deg) <= tol_deg
          and r.get("final_palm_dist_m", math.inf) < max_dist_m for r in tsc_rows]
    return {"criterion": f"wheel {target_deg:g} +- {tol_deg:g} deg and l_l + l_r < {max_dist_m * 100:g} cm",
            "passed_seeds": int(sum(ok)), "seeds": len(ok), "per_seed": ok,
            "met": bool(sum(ok) >= min(3, len(ok)) and len(ok) > 0)}

def sensitivity(trainer: Trainer) -> dict:
    """Std across a variant's agents per episode, and its averages: across Table 5's groups for the
    sweep (Figures 33-34), across seeds for exp1 (Figures 26-27 plot its square)."""
    mean, steps = curves(trainer, "mean"), curves(trainer, "steps")
    out = {}
    for variant in VARIANTS:
        idx = [i for i, s in enumerate(trainer.specs) if s.label == variant]
        sd_r, sd_s = np.nanstd(mean[idx], axis=0), np.nanstd(steps[idx], axis=0)
        out[variant] = {"std_mean_reward_per_episode": sd_r.tolist(), "std_steps_per_episode": sd_s.tolist(),
                        "avg_std_mean_reward": float(np.nanmean(sd_r)), "avg_std_steps": float(np.nanmean(sd_s)),
                        "final_std_mean_reward": float(np.nanstd(final_window(mean[idx]))),
                        "episodes_tsc_lower_std": None}
    sd = {v: (out[v]["std_mean_reward_per_episode"], out[v]["std_steps_per_episode"]) for v in VARIANTS}
    out["tsc"]["episodes_tsc_lower_std"] = float(np.mean(np.less(sd["tsc"][0], sd["vanilla"][0])))
    out["tsc"]["episodes_tsc_lower_std_steps"] = float(np.mean(np.less(sd["tsc"][1], sd["vanilla"][1])))
    return out
