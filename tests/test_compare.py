"""`make compare ARGS=--quick`: every method x demonstration x seed trains, is judged on the task's
own reward, and the table and paired statistics are what agents.csv says."""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import compare
from conftest import assert_report_regenerates

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("compare")
    p = subprocess.run([sys.executable, "-m", "experiments.compare", "--quick", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    return out


def test_quick_compare_trains_every_cell_and_reports_what_it_measured(quick_run):
    out = quick_run
    rows = list(csv.DictReader((out / "agents.csv").open()))
    summary = json.loads((out / "summary.json").read_text())
    # every method with a demo once per demo, the demo-free ones once; every seed in every cell
    methods = [*compare.BASELINES, *compare.QUICK_METHODS]
    want = {(m, d, s) for m in methods for d in (compare.QUICK_DEMOS if compare.uses_demo(m)
                                                 else [""]) for s in compare.QUICK["seeds"]}
    assert {(r["method"], r["demo"], int(r["seed"])) for r in rows} == want
    learners = [r for r in rows if r["method"] in compare.METHODS]
    assert all(int(r["episodes"]) == compare.QUICK["episodes"] for r in learners)
    assert all(int(r["episodes"]) == 0 for r in rows if r["method"] in compare.BASELINES)
    # episodes.csv: every training episode of every agent, once, and the agents' figures come from them
    eps = list(csv.DictReader((out / "episodes.csv").open()))
    assert len(eps) == len(learners) * compare.QUICK["episodes"]
    assert len({(e["method"], e["demo"], e["seed"], e["episode"]) for e in eps}) == len(eps)
    # SAC's and RLPD's temperature over training, episode by episode (the others have none)
    assert all(float(e["alpha"]) > 0 for e in eps if e["method"] in ("sac+tsc", "rlpd"))
    assert all(e["alpha"] == "" for e in eps if e["method"] == "ddpg")
    for r in learners:
        mine = [e for e in eps if (e["method"], e["demo"], e["seed"]) == (r["method"], r["demo"], r["seed"])]
        assert int(r["env_steps_total"]) == sum(int(e["steps"]) for e in mine) == int(mine[-1]["total_steps"])
        assert float(r["final_return"]) == pytest.approx(float(mine[-1]["return"]))    # the last tenth of 3: 1
    # the shelf take was made through the real shelf path, and it is further from the oracle than the oracle
    assert (out / "takes" / "offset.demo.pb").exists()
    assert summary["demo_error_deg"]["oracle"] < 1e-3 and summary["demo_error_deg"]["shelf:offset"] > 2.0
    # the table is agents.csv aggregated, cell by cell
    for cell in summary["table"]:
        mine = [r for r in rows if r["method"] == cell["method"] and (r["demo"] or "-") == cell["demo"]]
        assert cell["seeds"] == len(mine) == len(compare.QUICK["seeds"])
        for c in ("paper", "strict"):
            assert cell[f"ever_{c}"][0] == np.mean([r[f"ever_{c}"] == "True" for r in mine])
            assert cell[f"ever_{c}"][1] <= cell[f"ever_{c}"][0] <= cell[f"ever_{c}"][2]
        assert cell["task_return_mean"] == pytest.approx(np.mean([float(r["task_return"]) for r in mine]))
        assert cell["balanced_return_mean"] == pytest.approx(np.mean([float(r["balanced_return"]) for r in mine]))
        assert cell["final_wheel_error_deg_median"] == pytest.approx(
            np.median([float(r["final_wheel_error_deg"]) for r in mine]))
    # the trivial answers, judged by the same protocol: zero action never succeeds, the oracle replayed
    # open-loop does at once (it is the twin's own IK solution); a learner is placed against both
    cells = {(c["method"], c["demo"]): c for c in summary["table"]}
    assert cells[("zero", "-")]["ever_paper"][0] == 0.0
    assert cells[("replay", "oracle")]["ever_strict"][0] == 1.0 and cells[("replay", "oracle")]["episodes_to_strict"][0] == 0
    for r in rows:
        assert math.isfinite(float(r["task_return"])) and float(r["task_return"]) < 0
    # evaluations.csv: the protocol's looks during training (none in 3 episodes of an every-10 protocol)
    assert (out / "evaluations.csv").exists() and summary["protocol"]["starts"] == 5
    # the paper's four exp2 figures beside ours, measured the same way (ddpg+tsc on the oracle vs ddpg)
    from experiments.stats import PAPER, pct_change
    paper = summary["paper"]
    assert paper["paper_pct"] == PAPER["exp2"] and set(paper["ours_pct"]) == set(PAPER["exp2"])
    tsc = [r for r in rows if r["method"] == "ddpg+tsc" and r["demo"] == "oracle"]
    van = [r for r in rows if r["method"] == "ddpg"]
    mean = lambda rs, k: np.mean([float(r[k]) for r in rs])  # noqa: E731
    assert paper["ours_pct"]["total reward"] == pytest.approx(pct_change(mean(tsc, "final_return"), mean(van, "final_return")))
    assert paper["ours_pct"]["steps"] == pytest.approx(
        pct_change(mean(tsc, "mean_steps_last_tenth"), mean(van, "mean_steps_last_tenth")))
    # DDPGfD and BC pretraining are set against TSC on the same demo, seed by seed
    pairs = {(c["a"], c["b"], c["demo"]) for c in summary["comparisons"]}
    for other in ("ddpg+fd", "ddpg+bc", "ddpg+pbrs"):
        assert {("ddpg+tsc", other, d) for d in compare.QUICK_DEMOS} <= pairs
        assert {(other, "ddpg", d) for d in compare.QUICK_DEMOS} <= pairs
    report = (out / "report.md").read_text()
    assert "Not tuned" in report and "| *replay* | oracle |" in report
    assert "Beside the paper" in report and "| total reward | +18.74 % |" in report
    assert report.count("\n| ddpg+tsc | ") >= 2 and "Paired by seed" in report
    assert (out / summary["figure"]).stat().st_size > 1000


def test_the_report_regenerates_from_its_summary(quick_run, tmp_path):
    before = (quick_run / "report.md").read_text()
    (quick_run / "report.md").write_text("stale")
    p = subprocess.run([sys.executable, "-m", "experiments.compare", "--report-only", "--out", str(quick_run)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert (quick_run / "report.md").read_text() == before


def test_paired_statistics_pair_by_seed():
    """Differences are taken seed by seed, a demo-free baseline pairs with every demo, and P(a > b)
    is rliable's over the per-seed values."""
    rows = [{"method": "ddpg+tsc", "demo": "oracle", "seed": s, "task_return": -100.0 + 10 * s} for s in range(4)]
    rows += [{"method": "ddpg", "demo": "", "seed": s, "task_return": -130.0 + 10 * s} for s in range(4)]
    rows += [{"method": "ddpg+tsc", "demo": "shelf:offset", "seed": s, "task_return": -140.0 + 10 * s} for s in range(4)]
    c = compare.paired(rows, "ddpg+tsc", "ddpg", "oracle", "task_return")
    assert c["seeds"] == 4 and c["mean_diff"] == pytest.approx(30.0) and c["ci95"] == pytest.approx([30.0, 30.0])
    assert c["p_improvement"] == pytest.approx(15.5 / 16)   # P(X > Y) of {-100..-70} vs {-130..-100}, a tie half
    worse = compare.paired(rows, "ddpg+tsc", "ddpg", "shelf:offset", "task_return")
    assert worse["mean_diff"] == pytest.approx(-10.0)
    assert compare.paired(rows[:1] + rows[4:5], "ddpg+tsc", "ddpg", "oracle", "task_return") is None  # one seed


def test_the_committed_reference_report_regenerates_from_its_summary(tmp_path):
    """recordings/reference/compare-*: what a user compares against without rerunning; its report.md is
    exactly what --report-only writes from its summary.json."""
    refs = sorted((ROOT / "recordings" / "reference").glob("compare-*/summary.json"))
    assert refs, "no reference compare run under recordings/reference/"
    for summary in refs:
        assert_report_regenerates(summary.parent, tmp_path, ["experiments.compare"])
        data = json.loads(summary.read_text())
        assert len(data["seeds"]) >= 10 and data["table"] and data["comparisons"]
        assert (summary.parent / data["figure"]).exists() and (summary.parent / "agents.csv").exists()
        # every learner's every episode is there (an agent that succeeded stopped early; baselines train none)
        eps = list(csv.DictReader((summary.parent / "episodes.csv").open()))
        agents = list(csv.DictReader((summary.parent / "agents.csv").open()))
        count: dict = {}
        for e in eps:
            count[(e["method"], e["demo"], e["seed"])] = count.get((e["method"], e["demo"], e["seed"]), 0) + 1
        assert len(agents) == data["agents"] and len(count) == sum(a["method"] in compare.METHODS for a in agents)
        for a in agents:
            assert count.get((a["method"], a["demo"], a["seed"]), 0) == int(a["episodes"])


def test_the_tuning_budget_gives_every_method_its_grid_and_runs_it_with_its_best_cell(tmp_path):
    """--tune: each method trains on every cell of its grid (reward scale x its noise) on the tuning
    seeds, and the comparison then runs it with the cell of the best mean task return."""
    methods = ["ddpg", "ddpg+tsc", "ddpg+fd", "td3"]
    args = compare.build_parser().parse_args(
        ["--methods", *methods, "--demos", "oracle", "--seeds", "0", "1", "--episodes", "1", "--max-episode-steps", "20",
         "--learning-starts", "10", "--bc-pretrain-steps", "10", "--tune", "--tune-seeds", "7", "8",
         "--tune-episodes", "2", "--out", str(tmp_path)])
    assert compare.main(args) == 0
    rows = list(csv.DictReader((tmp_path / "agents.csv").open()))
    summary = json.loads((tmp_path / "summary.json").read_text())
    tuning = summary["tuning"]
    assert set(tuning["methods"]) == set(methods) and tuning["seeds"] == [7, 8] and tuning["episodes"] == 2
    for m, t in tuning["methods"].items():
        assert [c["settings"] for c in t["cells"]] == compare.tune_cells(m) and len(t["cells"]) == 4
        assert all(math.isfinite(c["task_return_mean"]) for c in t["cells"])
        best = max(t["cells"], key=lambda c: (c["success_rate_strict"], c["success_rate"], c["balanced_return_mean"]))
        assert t["chosen"] == best["settings"]
        (group,) = {r["group"] for r in rows if r["method"] == m}
        assert all(f"{k}={v}" in group.split() for k, v in t["chosen"].items()), group
    # the grids differ between cells, so the returns do (a grid that changed nothing would tie)
    assert len({c["task_return_mean"] for c in tuning["methods"]["ddpg"]["cells"]}) == 4
    report = (tmp_path / "report.md").read_text()
    assert "The tuning budget" in report and report.count("**") == 2 * len(methods)


def test_a_killed_compare_leaves_no_shelf_take_running(tmp_path):
    """SIGTERM while the shelf takes are made: compare exits, and the emulator and shelf service it
    started for them exit with it (they outlived it once, holding a core for an hour)."""
    import os
    import signal
    import time
    p = subprocess.Popen([sys.executable, "-m", "experiments.compare", "--quick", "--out", str(tmp_path)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "through the shelf path" in p.stdout.readline()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not _children(p.pid):
            time.sleep(0.1)
        kids = _children(p.pid)
        assert kids, "the takes started no process"
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 143
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(os.path.exists(f"/proc/{k}") for k in kids):
            time.sleep(0.1)
        assert not [k for k in kids if os.path.exists(f"/proc/{k}")], "a take's process outlived compare"
    finally:
        p.kill()


def _children(pid: int) -> list[int]:
    """The processes whose parent is pid (from /proc; ignores ones that just ended)."""
    import os
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


def test_a_resumed_compare_ends_where_a_straight_one_does(tmp_path, capsys):
    """--resume: a compare of 1 episode, resumed to 2, gives the straight 2-episode run's agents.csv
    and episodes.csv (but for the training clock), its learners loaded from <out>/learners/; a run
    resumed once it had finished trains nothing more and is judged alike; config.json keeps the
    first command and lists the resumed ones."""
    common = ["--methods", "ddpg+tsc", "td3", "--demos", "oracle", "--seeds", "0", "1", "--max-episode-steps", "20",
              "--learning-starts", "10", "--hidden", "16"]

    def run(out, *extra):
        assert compare.main(compare.build_parser().parse_args([*common, "--out", str(out), *extra])) == 0
        rows = [{k: v for k, v in r.items() if k != "train_wall_s_batch"}
                for r in csv.DictReader((out / "agents.csv").open())]
        return rows, list(csv.DictReader((out / "episodes.csv").open()))

    straight = run(tmp_path / "straight", "--episodes", "2")
    run(tmp_path / "resumed", "--episodes", "1")
    assert sorted(p.name for p in (tmp_path / "resumed" / "learners").iterdir()) == ["ddpg.pt", "td3.pt"]
    capsys.readouterr()
    resumed = run(tmp_path / "resumed", "--episodes", "2", "--resume")
    said = capsys.readouterr().out
    assert "compare: ddpg: resumed" in said and "compare: td3: resumed" in said and "at episodes [1, 1]" in said
    assert resumed == straight and len(straight[1]) == 2 * 2 * 2
    again = run(tmp_path / "resumed", "--episodes", "2", "--resume")
    assert capsys.readouterr().out.count("at episodes [2, 2]") == 2
    assert again == straight
    # its time is its sessions' together: two before this one, and this one
    summary = json.loads((tmp_path / "resumed" / "summary.json").read_text())
    assert len(summary["wall_s_sessions"]) == 3 and summary["wall_s"] == pytest.approx(sum(summary["wall_s_sessions"]))
    config = json.loads((tmp_path / "resumed" / "config.json").read_text())
    assert "--resume" not in config["argv"] and len(config["resumed_argv"]) == 2


def test_a_method_with_settings_of_its_own_trains_in_a_group_of_its_own():
    """ddpg+tsc+anneal is DDPG+TSC with lambda annealed: its agents must not join plain ddpg's batch (whose
    config has no annealing), and its envs carry the schedule."""
    groups = compare.plan_agents(["ddpg", "ddpg+tsc", "ddpg+tsc+anneal"], ["oracle"], [0, 1])
    (anneal,) = [g for g in groups.values() if any(a["method"] == "ddpg+tsc+anneal" for a in g["agents"])]
    assert anneal["overrides"]["tsc_anneal_episodes"] == compare.ANNEAL_EPISODES
    assert {a["method"] for a in anneal["agents"]} == {"ddpg+tsc+anneal"}
    assert all("tsc_anneal_episodes" not in g["overrides"] for g in groups.values() if g is not anneal)
    from learning.config import load_config
    cfg = load_config("exp2").replace(**anneal["overrides"])
    from twin.task import load_task
    env = compare.make_env(cfg, "tsc", load_task("steer_left_30").demo_path("csv"))
    while not hasattr(env, "anneal_episodes"):
        env = env.env
    assert env.anneal_episodes == compare.ANNEAL_EPISODES


def test_set_types_a_method_field_as_its_flag_does_and_refuses_what_it_cannot():
    """--set METHOD:FIELD=VALUE parses VALUE with the field's own CLI parser (learning.config.field_parser):
    a bool that is no boolean, a list field, an unknown method are one line each, not a silent value."""
    assert compare.method_settings(["rlpd:critic_ensemble=2", "sac:sac_autotune=false", "sac:sac_alpha=0.01"],
                                   ["rlpd", "sac"]) == {"rlpd": {"critic_ensemble": 2},
                                                        "sac": {"sac_autotune": False, "sac_alpha": 0.01}}
    for bad, says in (("sac:sac_autotune=maybe", "not a boolean"), ("sac:tsc_eta=1", "several values"),
                      ("td3:episodes=3", "METHOD one of"), ("sac:episodes=x", "invalid literal")):
        with pytest.raises(SystemExit, match=says):
            compare.method_settings([bad], ["sac"])


def test_demo_names_take_parameterised_variants_canonically_and_refuse_malformed_ones(tmp_path, capsys):
    """--demos shelf:offset=4 / shelf:pace=0.5: a parameterised shelf variant, named canonically (one
    motion, one name and one take), next to the named ones; a malformed one ends compare before it
    makes its run folder or any take."""
    assert compare.demo_names(["oracle", "shelf:offset=4.0", "shelf:pace=0.50", "shelf:fast", "shelf:offset=4"]) == \
        ["oracle", "shelf:offset=4", "shelf:pace=0.5", "shelf:fast"]
    for bad, says in (("shelf:offset=abc", "'abc' is not a number"), ("shelf:pace=0", "from 0.1 to 10"),
                      ("shelf:speed=2", "no parameterised variant 'speed'"), ("shelf:offest", "no demo variant"),
                      ("offset=4", "want oracle, shelf:"), ("csv:offset=4", "want oracle, shelf:")):
        with pytest.raises(SystemExit, match=says):
            compare.demo_names([bad])
    out = tmp_path / "run"
    with pytest.raises(SystemExit, match="shelf:offset=x"):
        compare.main(compare.build_parser().parse_args(["--demos", "oracle", "shelf:offset=x", "--out", str(out)]))
    assert not out.exists()


def test_a_parameterised_variant_is_taken_through_the_shelf_path_under_its_name(tmp_path):
    """shelf:pace=2 (a turn of 2 s, not the oracle's 4) is played by the shelf emulator and taken by the
    shelf service over a real bus, filed as pace=2.demo.pb: the take carries the pace (its turn half as
    long as the oracle motion's) and the shelf's own error (the motion alone is the oracle, resampled)."""
    from twin import demo as demo_format
    from twin import demo_variants as dv
    files = compare.demo_files(["shelf:pace=2.0"], tmp_path, 1)
    (take_path,) = files["shelf:pace=2"]
    assert take_path == tmp_path / "pace=2.demo.pb" and (tmp_path / "pace=2.csv").exists()
    take = demo_format.load(take_path)
    assert take.source.startswith("shelf:")
    info = json.loads((tmp_path / "takes.json").read_text())["pace=2"]
    assert info["motion_error_deg"] == pytest.approx(dv.demo_error_deg(dv.variant("pace=2"), dv.oracle()))
    assert 0.2 < info["take_error_deg"] < 3.0 and "2x" in info["imperfection"]

    def turn_s(d):   # how long the main joint takes from 10 % to 90 % of its way
        q = d.positions_rad[:, int(np.argmax(np.ptp(d.positions_rad, axis=0)))]
        way = (q - q[0]) / (q[-1] - q[0])
        return float(d.t_s[np.argmax(way > 0.9)] - d.t_s[np.argmax(way > 0.1)])
    assert turn_s(take) == pytest.approx(turn_s(dv.variant("pace=2")), abs=0.3)
    assert turn_s(take) < 0.7 * turn_s(dv.oracle())
