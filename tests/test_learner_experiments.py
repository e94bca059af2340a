"""Smoke tests of the experiments through the `make`-level entry point (tiny budgets), and the
report statistics."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import paper, stats

ROOT = Path(__file__).resolve().parent.parent


def run_make_level(experiment: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    """What `make <experiment> ARGS=...` runs: python -m experiments <experiment> ..."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "experiments", experiment, "--quick",
                           "--no-progress", "--out", str(out), *extra],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)


@pytest.mark.timeout(600)
@pytest.mark.parametrize("experiment,extra", [
    ("exp1", ("--episodes", "1", "--max-episode-steps", "120")),
    ("exp2", ("--episodes", "2", "--max-episode-steps", "40", "--learning-starts", "30")),
])
def test_experiment_smoke_both_variants(tmp_path, experiment, extra):
    out = tmp_path / experiment
    p = run_make_level(experiment, out, *extra)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["variants"]) == {"tsc", "vanilla"}
    for v in ("tsc", "vanilla"):
        seeds = summary["variants"][v]["seeds"]
        assert [s["seed"] for s in seeds] == [0, 1]
        for s in seeds:
            assert np.isfinite(s["final_episode_return"]) and s["steps"] > 0 and s["wall_s"] > 0
    if experiment == "exp2":
        # The summary's wheel angle and palm distances are the trained policy's, not a default: replay
        # each agent's rollout actions through a fresh twin env and land on the same figures exactly.
        import gymnasium as gym

        import twin.envs  # noqa: F401
        from twin.contract import step_info
        rollouts = json.loads((out / "rollouts.json").read_text())
        rows = {(v, s["seed"]): s for v in ("tsc", "vanilla") for s in summary["variants"][v]["seeds"]}
        for ro in rollouts:
            env = gym.make("tsc/BHRSteer-v0", task="steer_left_30", max_episode_steps=40)
            env.reset(seed=ro["seed"] + 10_000_000)
            for a in ro["actions"]:
                si = step_info(env.step(np.array(a))[4])
            row = rows[(ro["label"], ro["seed"])]
            assert row["final_wheel_deg"] == si.wheel_deg == ro["final"]["wheel_deg"]
            assert row["final_palm_dist_m"] == si.palm_dist_left_m + si.palm_dist_right_m > 0
            assert row["policy_return"] == pytest.approx(ro["return"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["experiment"] == experiment and len(cfg["agents"]) == 4
    rows = paper.read_episodes_csv(out / "episodes.csv")
    n_ep = int(extra[1])
    assert len(rows) == 4 * n_ep
    assert {r["label"] for r in rows} == {"tsc", "vanilla"}
    # the TSC agents were paid the r_p term, the vanilla ones were not
    assert any(float(r["r_p"]) != 0.0 for r in rows if r["label"] == "tsc")
    assert all(float(r["r_p"]) == 0.0 for r in rows if r["label"] == "vanilla")
    report = (out / "report.md").read_text()
    assert "paper" in report and "IQM" in report and "P(TSC better)" in report
    figs = {"exp1": ["fig21_accumulated_reward.png", "fig24_steps.png", "fig26_var_average_reward.png",
                     "fig27_var_steps.png"],
            "exp2": ["fig28_average_reward.png", "fig29_accumulated_reward.png", "fig32_policy.png"]}[experiment]
    for f in figs:
        assert (out / f).stat().st_size > 5000, f
        assert f in report
    if experiment == "exp1":
        # the trained policies' track points, and Figures 26-27 as numbers
        assert all(0 <= s["policy_points_reached"] <= 50 for v in ("tsc", "vanilla")
                   for s in summary["variants"][v]["seeds"])
        sens = summary["sensitivity"]["tsc"]
        assert len(sens["std_steps_per_episode"]) == n_ep and 0 <= sens["episodes_tsc_lower_std_steps"] <= 1
        assert "## Spread across seeds (Figures 26-27)" in report and "| policy points |" in report
    if experiment == "exp2":
        assert "acceptance" in summary and summary["acceptance"]["seeds"] == 2
        rollouts = json.loads((out / "rollouts.json").read_text())
        assert len(rollouts[0]["joints_rad"]) == 40 and len(rollouts[0]["joints_rad"][0]) == 6
        check_report_only(out, summary)


def check_report_only(out: Path, summary: dict) -> None:
    """--report-only rewrites report.md from summary.json and the figures, and trains nothing."""
    summary["variants"]["tsc"]["seeds"][1]["final_return"] = -12345.0     # a figure only the summary has
    (out / "summary.json").write_text(json.dumps(summary))
    untouched = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name != "report.md"}
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, "-m", "experiments", "exp2", "--report-only",
                        "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"exp2: rewrote {out}/report.md" in p.stdout
    report = (out / "report.md").read_text()
    assert "| tsc | 1 | - | -1.23e+04 |" in report and "fig32_policy.png" in report
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name != "report.md"} == untouched
    p = subprocess.run([sys.executable, "-m", "experiments", "exp2", "--report-only"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode != 0 and "--report-only needs --out RUN_DIR" in p.stderr


@pytest.mark.timeout(300)
def test_sweep_smoke_runs_table5_groups(tmp_path):
    out = tmp_path / "sweep"
    p = run_make_level("sweep", out, "--episodes", "2", "--max-episode-steps", "20", "--learning-starts", "10")
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["variants"]["tsc"]["seeds"]) == 17 and len(summary["variants"]["vanilla"]["seeds"]) == 17
    groups = summary["variants"]["tsc"]["seeds"]
    assert (groups[0]["lr"], groups[0]["gamma"], groups[0]["batch_size"]) == (0.001, 0.6, 32)
    assert (groups[16]["lr"], groups[16]["gamma"], groups[16]["batch_size"]) == (0.005, 0.9, 256)
    sens = summary["sensitivity"]
    assert len(sens["tsc"]["std_mean_reward_per_episode"]) == 2
    assert (out / "fig33_std_average_reward.png").exists() and (out / "fig34_std_steps.png").exists()


def test_statistics_follow_rliable_definitions():
    scores = np.array([1.0, 2.0, 3.0, 4.0, 100.0, 5.0, 6.0, 7.0])
    iqm, lo, hi = stats.iqm_ci(scores)
    assert iqm == pytest.approx(np.mean(np.sort(scores)[2:6]))       # middle half, outlier ignored
    assert lo <= iqm <= hi
    assert stats.iqm_ci(scores) == (iqm, lo, hi), "the same interval every time"
    # rliable.library imports (arch 7.2 with pandas 2.3, pinned) and brackets the same IQM
    import warnings
    from rliable import library
    from rliable import metrics as rm
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        points, ci = library.get_interval_estimates({"x": scores[:, None]}, lambda s: np.array([rm.aggregate_iqm(s)]),
                                                    reps=2000, random_state=np.random.RandomState(0))
    assert points["x"][0] == pytest.approx(iqm) and ci["x"][0, 0] <= iqm <= ci["x"][1, 0]
    p, plo, phi = stats.prob_improvement(np.array([5.0, 6, 7, 8]), np.array([1.0, 2, 3, 4]))
    assert p == 1.0 and phi == 1.0
    p, _, _ = stats.prob_improvement(np.array([1.0, 2, 3, 4]), np.array([1.0, 2, 3, 4]))
    assert p == 0.5
    # the closed form used for the bootstrap is rliable's statistic
    from rliable import metrics
    x, y = np.array([3.0, 1.0, 4.0, 1.0, 5.0]), np.array([2.0, 7.0, 1.0, 8.0])
    p, _, _ = stats.prob_improvement(x, y)
    assert p == pytest.approx(((x[:, None] > y[None]) + 0.5 * (x[:, None] == y[None])).mean())
    assert p == pytest.approx(metrics.probability_of_improvement(x[:, None], y[:, None]))
    assert stats.pct_change(-80.0, -100.0) == pytest.approx(20.0)   # less negative is better
    acc = stats.exp2_acceptance([{"final_wheel_deg": 29.0, "final_palm_dist_m": 0.02},
                                       {"final_wheel_deg": 31.9, "final_palm_dist_m": 0.01},
                                       {"final_wheel_deg": 33.0, "final_palm_dist_m": 0.01},
                                       {"final_wheel_deg": 30.0, "final_palm_dist_m": 0.029}])
    assert acc["passed_seeds"] == 3 and acc["met"]


@pytest.mark.timeout(200)
def test_experiment_resume_continues_from_checkpoint(tmp_path):
    from learning.config import load_config
    cfg = load_config("exp2", episodes=1, seeds=[0], max_episode_steps=20, learning_starts=10, hidden=16)
    paper.run_experiment("exp2", cfg, tmp_path, progress=False)
    first = paper.read_episodes_csv(tmp_path / "episodes.csv")
    assert len(first) == 2
    started = json.loads((tmp_path / "config.json").read_text())["argv"]
    s = paper.run_experiment("exp2", cfg.replace(episodes=2), tmp_path, progress=False, resume=True)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["config"]["episodes"] == 2                              # the config it now ran with,
    assert config["argv"] == started and config["resumed_argv"] == [sys.argv]   # and how it began
    rows = paper.read_episodes_csv(tmp_path / "episodes.csv")
    assert len(rows) == 4 and sorted(int(r["episode"]) for r in rows) == [0, 0, 1, 1]
    assert rows[:2] == first                                  # the first episodes were kept, not rerun
    assert s["variants"]["tsc"]["seeds"][0]["steps"] == 40


@pytest.mark.timeout(600)
def test_experiment_remote_sim_equals_in_process(bus, start_service, zenoh_port, tmp_path):
    """--remote-sim steps every agent's env in the sim service (its step counter shows it) and the
    episodes come out as in-process, return for return."""
    statuses = []
    bus.subscribe("tsc/sim/status", lambda msg, meta: statuses.append(msg))
    start_service("services.sim", "--no-mirror", "--no-plan").wait_for_output("sim: ready", timeout=180)
    tiny = ("--episodes", "1", "--seeds", "0", "--max-episode-steps", "20", "--learning-starts", "10",
            "--hidden", "16")
    # the in-process run through the same CLI, in this process (no second interpreter start-up)
    args = ["exp2", "--quick", "--no-progress", "--out", str(tmp_path / "local"), *tiny]
    assert paper.main(paper.build_parser().parse_args(args)) == 0
    remote = run_make_level("exp2", tmp_path / "remote", *tiny, "--remote-sim", "--zenoh-port", str(zenoh_port))
    assert remote.returncode == 0, remote.stderr[-3000:]
    assert json.loads((tmp_path / "remote" / "config.json").read_text())["remote_sim"] is True
    rows_l = paper.read_episodes_csv(tmp_path / "local" / "episodes.csv")
    rows_r = paper.read_episodes_csv(tmp_path / "remote" / "episodes.csv")
    assert len(rows_l) == len(rows_r) == 2
    for a, b in zip(rows_l, rows_r):
        assert (a["label"], a["episode"], a["steps"]) == (b["label"], b["episode"], b["steps"])
        assert a["episode_return"] == b["episode_return"] and a["r3"] == b["r3"]
    # 2 agents x (20 training + 20 evaluation steps) went through the service
    from conftest import wait_until
    wait_until(lambda: statuses and statuses[-1].counters.get("steps", 0) >= 80, 60, "the sim's step counter")
    assert statuses[-1].counters["steps"] == 80


def test_the_committed_exp1_reference_regenerates_from_its_summary(tmp_path):
    """recordings/reference/exp1-300ep, the full Table 2 schedule (a 2-group Ray run): its report.md is
    what --report-only writes from its summary, and episodes.csv holds each agent's 300 episodes once."""
    import csv
    from conftest import assert_report_regenerates
    ref = ROOT / "recordings" / "reference" / "exp1-300ep"
    assert_report_regenerates(ref, tmp_path, ["experiments", "exp1"])
    summary = json.loads((ref / "summary.json").read_text())
    assert summary["episodes"] == 300 and summary["trainers"] == 2
    eps = list(csv.DictReader((ref / "episodes.csv").open()))
    assert sorted((int(r["agent"]), int(r["episode"])) for r in eps) == [(a, e) for a in range(10) for e in range(300)]
    assert sum(int(r["steps"]) for r in eps) == summary["env_steps"]


def test_the_committed_sweep_reference_regenerates_from_its_summary(tmp_path):
    """recordings/reference/sweep-500ep, the full Table 5 schedule the README compares with the paper:
    its report.md is exactly what --report-only writes from its summary, config and figures, and
    episodes.csv holds every agent's every episode."""
    import csv
    from conftest import assert_report_regenerates
    ref = ROOT / "recordings" / "reference" / "sweep-500ep"
    assert_report_regenerates(ref, tmp_path, ["experiments", "sweep"])
    summary = json.loads((ref / "summary.json").read_text())
    groups = {v: len(summary["variants"][v]["seeds"]) for v in ("tsc", "vanilla")}
    assert groups == {"tsc": 17, "vanilla": 17}
    eps = list(csv.DictReader((ref / "episodes.csv").open()))
    assert len(eps) == 34 * 500


def test_the_committed_exp2_reference_regenerates_from_its_summary(tmp_path):
    """recordings/reference/exp2-500ep, the full Table 4 schedule (4 + 4 seeds x 500 episodes) the
    README quotes: its report.md is what --report-only writes, and episodes.csv holds every episode."""
    import csv
    from conftest import assert_report_regenerates
    ref = ROOT / "recordings" / "reference" / "exp2-500ep"
    assert_report_regenerates(ref, tmp_path, ["experiments", "exp2"])
    summary = json.loads((ref / "summary.json").read_text())
    assert summary["episodes"] == 500 and {v: len(summary["variants"][v]["seeds"]) for v in ("tsc", "vanilla")} == \
        {"tsc": 4, "vanilla": 4}
    eps = list(csv.DictReader((ref / "episodes.csv").open()))
    assert len(eps) == 8 * 500 and sum(int(r["steps"]) for r in eps) == summary["env_steps"]
