"""The paper's figures of an experiment (Figures 21-34) as PNG files, from a trained Trainer."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from learning.config import LearnerConfig
from experiments.stats import VARIANTS, curves
from learning.train import Trainer


def _band(ax, a: np.ndarray, label: str, color: str) -> None:
    x = np.arange(1, a.shape[1] + 1)
    ax.plot(x, np.nanmean(a, axis=0), color=color, label=f"{label} (mean)")
    ax.fill_between(x, np.nanmin(a, axis=0), np.nanmax(a, axis=0), color=color, alpha=0.2, label=f"{label} min/max")

def plot(name: str, cfg: LearnerConfig, trainer: Trainer, rollouts: list[dict], out: Path) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    colors = {"tsc": "tab:green", "vanilla": "tab:blue"}
    algo = cfg.algo.upper()
    labels = {"tsc": f"{algo} with TSC", "vanilla": f"vanilla {algo}"}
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
        ax.set_ylabel("training wall time, s (batched: " +
                      ("shared clock)" if getattr(trainer, "trainers", 1) == 1 else "each Ray group's clock)"))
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
