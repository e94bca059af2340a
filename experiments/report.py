"""report.md of an experiment: the paper's figures beside ours, robust statistics, per-seed rows,
where we fall short; written from the summary alone, so a finished run's report can be rewritten
(`--report-only`) without training again."""
from __future__ import annotations

import json
import math
from pathlib import Path

from learning.config import LearnerConfig
from experiments.stats import PAPER, TASK_TERMS, VARIANTS, exp2_acceptance, upgrade_summary


def _f(x, fmt="{:.3g}") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "n/a"
    return fmt.format(x)

def report(name: str, cfg: LearnerConfig, s: dict, figures: list[str], out: Path) -> str:
    algo = cfg.algo.upper()
    trainers = s.get("trainers", 1)
    how = "at once (batched)" if trainers == 1 else f"in {trainers} batched groups on a Ray cluster"
    lines = [f"# {name}: vanilla {algo} vs {algo} with TSC on the twin", "",
             f"{s['agents']} agents trained {how}, {cfg.episodes} episodes each, env `{cfg.env_id}` "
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
        clock = ("the batch's shared clock (all agents step together, so it tracks steps rather than a separate "
                 "run's time)" if trainers == 1 else
                 f"its group's clock ({trainers} Ray groups, each a batched trainer on one CPU: a group's agents "
                 f"step together, and agents of different groups are timed on different clocks)")
        per_episode = all("final_steps" in r for v in s["variants"].values() for r in v["seeds"])
        lines += ["", "Rewards are each variant's own reward (TSC's includes r_p, as in the paper); steps are "
                  + ("per episode (the last tenth, as the paper's)" if per_episode else "total env steps of training")
                  + f"; training time is when the agent finished, on {clock}.", ""]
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
              + (" | wheel deg | l_l+l_r m |" if name != "exp1" else " | policy points |"),
              "|---|---|---|---|---|---|---|---|---" + ("|---|" if name != "exp1" else "|")]
    for variant in VARIANTS:
        for r in s["variants"][variant]["seeds"]:
            row = (f"| {variant} | {r['seed']} | {r['group'] or '-'} | {_f(r['final_return'])} | "
                   f"{_f(r['final_task_return'])} | {r['steps']} | {r['wall_s']:.0f} | {_f(r['policy_return'])}")
            if name != "exp1":
                row += f" | {_f(r.get('final_wheel_deg'), '{:.1f}')} | {_f(r.get('final_palm_dist_m'), '{:.3f}')} |"
            else:
                row += f" | {_f(r.get('policy_points_reached'), '{:.0f}')} |"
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
        lines += [f"Vanilla {algo} meets the same criterion in {van_ok} of {len(van)} seeds.", ""]
    if name == "sweep":
        sens = s["sensitivity"]
        lines += ["## Sensitivity to hyperparameters (Table 5, Figures 33-34)", ""] + spread_table(sens)
        counts = {v: exp2_acceptance(s["variants"][v]["seeds"])["passed_seeds"] for v in VARIANTS}
        lines += ["", f"Trained policies that turn the wheel to 30 +- 2 deg with l_l + l_r < 3 cm: TSC in "
                  f"{counts['tsc']} of 17 groups, vanilla in {counts['vanilla']} of 17 (a sensitivity figure "
                  f"that does not depend on the reward's scale)."]
        lines += ["", f"TSC's spread across groups is the smaller one in "
                  f"{100 * sens['tsc']['episodes_tsc_lower_std']:.0f}% of episodes (the paper: 'most of the time').",
                  ""]
    if name == "exp1" and "sensitivity" in s:       # (a summary written before it had none)
        sens = s["sensitivity"]
        lines += ["## Spread across seeds (Figures 26-27)", ""] + spread_table(sens)
        lines += ["", f"TSC's spread across seeds is the smaller one in "
                  f"{100 * sens['tsc']['episodes_tsc_lower_std']:.0f}% of episodes for the average reward and "
                  f"{100 * sens['tsc']['episodes_tsc_lower_std_steps']:.0f}% for the steps (the paper's Figures "
                  f"26-27: smaller with TSC).", ""]
    lines += ["## Where we fall short of the paper", ""] + shortfalls(name, s) + [""]
    lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)

def spread_table(sens: dict) -> list[str]:
    """stats.sensitivity's averages as a table, a row per variant (the sweep's groups, exp1's seeds)."""
    return (["| variant | mean std of avg reward | mean std of steps | std of final avg reward |", "|---|---|---|---|"]
            + [f"| {v} | {_f(sens[v]['avg_std_mean_reward'])} | {_f(sens[v]['avg_std_steps'])} | "
               f"{_f(sens[v]['final_std_mean_reward'])} |" for v in VARIANTS])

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
                       "(the env never ends one early), and the agents of a batch train on one shared clock.")
    if name == "exp1" and "sensitivity" in s:
        sens = s["sensitivity"]["tsc"]
        for what, key in (("average reward", "episodes_tsc_lower_std"), ("steps", "episodes_tsc_lower_std_steps")):
            if sens[key] < 0.5:
                out.append(f"- Spread across seeds: TSC's {what} varies less than vanilla's in only "
                           f"{100 * sens[key]:.0f}% of episodes; the paper's Figures 26-27 find it smaller.")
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
    if (out / "episodes.csv").exists() and upgrade_summary(name, summary, out / "episodes.csv"):
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
    figures = sorted(p.name for p in out.glob("fig*.png"))
    (out / "report.md").write_text(report(name, cfg, summary, figures, out))
