"""experiments.sensitivity: both grids train, each agent with its own cell, judged by the protocol."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import sensitivity
from learning.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def _tsc_wrapper(env):
    while not hasattr(env, "lam"):
        env = env.env
    return env


def test_each_agent_trains_with_its_own_cell():
    """Table 5's groups set the agent's rates, discount and batch; the TSC grid sets eq. 16's lambda,
    eta and eps in the agent's own env (a cell that reached no env would leave the task file's)."""
    cfg = load_config("exp2", seeds=[0], **{k: v for k, v in sensitivity.FULL.items() if k != "seeds"})
    agents = sensitivity.plan(cfg, quick=False)
    specs = sensitivity.specs_of(cfg, agents)
    t5 = [(a, s) for a, s in zip(agents, specs) if a["grid"] == "table5"]
    assert len(t5) == 17 * 2 and {(s.actor_lr, s.gamma, s.batch_size) for _, s in t5} == \
        {(g["lr"], g["gamma"], g["batch_size"]) for g in sensitivity.table5_groups()}
    grid = [a for a in agents if a["grid"] == "tsc"]
    assert len(grid) == 3 * 3 * 2
    envs = sensitivity.envs_of(cfg, grid[:4] + grid[-1:], ROOT / "twin" / "demos" / "steer_left_30.csv")
    for a, e in zip(grid[:4] + grid[-1:], envs):
        w = _tsc_wrapper(e)
        assert (w.lam, w.eps, list(w.eta)) == (a["tsc_lambda"], a["tsc_eps"], a["tsc_eta"])


def test_quick_run_writes_what_it_measured(tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.sensitivity", "--quick", "--out", str(tmp_path)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, (p.stdout + p.stderr)[-2000:]
    rows = list(csv.DictReader((tmp_path / "agents.csv").open()))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(rows) == summary["agents"] == 5
    assert set(summary["summary"]["grids"]) == {"table5/tsc", "table5/vanilla", "tsc/tsc"}
    for cell in summary["summary"]["cells"]:
        mine = [r for r in rows if (r["grid"], r["variant"], int(r["cell"])) == (cell["grid"], cell["variant"], cell["cell"])]
        assert cell["success"][0] == sum(r["ever_paper"] == "True" for r in mine) / len(mine)
    report = (tmp_path / "report.md").read_text()
    p = subprocess.run([sys.executable, "-m", "experiments.sensitivity", "--report-only", "--out", str(tmp_path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and (tmp_path / "report.md").read_text() == report


def test_ray_groups_keep_batch_sizes_apart():
    """Each group holds one batch size (a Trainer pads every agent to its largest), at most 40 agents."""
    cfg = load_config("exp2", seeds=[0, 1, 2], **{k: v for k, v in sensitivity.FULL.items() if k != "seeds"})
    agents = sensitivity.plan(cfg, quick=False)
    groups = sensitivity.by_batch_size(cfg, agents)
    assert sorted(i for g in groups for i in g) == list(range(len(agents)))
    for g in groups:
        assert len({agents[i].get("batch_size", cfg.batch_size) for i in g}) == 1 and len(g) <= 40
    assert len(groups) == 6            # 16, 32 (78 agents: two), 64, 128, 256


def test_the_committed_sensitivity_reference_regenerates_from_its_summary(tmp_path):
    from conftest import assert_report_regenerates
    ref = ROOT / "recordings" / "reference" / "sensitivity-50ep"
    assert_report_regenerates(ref, tmp_path, ["experiments.sensitivity"])
    summary = json.loads((ref / "summary.json").read_text())
    assert summary["agents"] == 156 and set(summary["summary"]["grids"]) == {"table5/tsc", "table5/vanilla", "tsc/tsc"}
    rows = list(csv.DictReader((ref / "agents.csv").open()))
    g = summary["summary"]["grids"]["table5/tsc"]
    cells = [c for c in summary["summary"]["cells"] if (c["grid"], c["variant"]) == ("table5", "tsc")]
    assert g["mean_success"] == pytest.approx(sum(c["success"][0] for c in cells) / len(cells)) and len(rows) == 156
