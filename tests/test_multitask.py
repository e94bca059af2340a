"""make multitask (experiments/multitask.py, issue #29 point 6) in its --smoke mode: takes through the
real shelf path (emulator, pty, shelf service, a take over a bus on a free port of its own), the four
arms of training per task on a tiny budget, the skills kept, and the compositions. Checks what it
wrote, not that it ran: every row's fields and their agreement, the control take refused, the
discontinuous composition refused for its discontinuity, the sanity checks through the gate."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.multitask import ARMS, ROW_FIELDS
from twin import demo as demo_format
from twin.skills import SkillLibrary

ROOT = Path(__file__).resolve().parents[1]


# 50-110 s of takes through the shelf path and training: make soak's, so make test keeps under 15 min.
@pytest.mark.soak
def test_smoke_run_writes_every_row_and_refuses_what_it_must(tmp_path):
    out = tmp_path / "mt"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run = subprocess.run([sys.executable, "-m", "experiments.multitask", "--smoke", "--out", str(out)], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    assert res["smoke"] and res["seeds"] == [0, 1] and res["budget_steps"] == 800 and res["wall_s"] > 0
    assert len(res["commit"]) == 40

    # takes: one per smoke target, each teaching a task of its side, and the control take refused
    by_label = {t["label"]: t for t in res["takes"]}
    assert set(by_label) == {"take_steer_left_30", "take_steer_right_30", "take_control_still"}
    for lab, side in (("take_steer_left_30", "left"), ("take_steer_right_30", "right")):
        t = by_label[lab]
        assert t["refused"] is None and t["task"].startswith(f"steer_{side}_"), t
        assert abs(t["attempts"][-1]["motion_wheel_deg"] - t["target_deg"]) <= 0.5, t    # the bisection
        assert abs(t["take_wheel_deg"]) > 20 and t["samples"] > 100
        take = demo_format.load(out / t["demo"])     # taken by the shelf service, not the motion's CSV
        assert "kalman" in take.filter["model"].lower() and take.calibration["shelf_id"], take.filter
        assert len(take.t_s) == t["samples"] and take.source != "" and not take.source.startswith("file:")
    control = by_label["take_control_still"]
    assert control["task"] is None and "nothing moved" in control["refused"], control
    tasks = sorted(t["task"] for t in res["takes"] if t["task"])
    assert sorted(res["tasks"]) == tasks

    # rows: every task x arm, every field, and the fields agree with each other
    assert {(r["task"], r["arm"]) for r in res["rows"]} == {(t, a) for t in tasks for a in ARMS}
    for r in res["rows"]:
        assert set(ROW_FIELDS) <= set(r), set(ROW_FIELDS) - set(r)
        assert r["seeds"] == [0, 1] and r["n"] == 2 and len(r["passed"]) == len(r["passed_at_step"]) == 2
        assert r["passed"] == [s >= 0 for s in r["passed_at_step"]]
        assert [s is not None for s in r["passed_at_s"]] == r["passed"]
        assert r["successes"] == sum(r["passed"]) and r["success_rate"] == r["successes"] / 2
        assert all(0 < s <= 800 for s in r["steps_trained"]) and r["gate_checks"] >= 1
        assert len(r["start_passed"]) == 2 and r["passed_before_update"] <= r["successes"]
        if r["start"] == "scratch":
            assert not any(r["start_passed"]), r         # an untrained actor does not pass the gate
        other = next(t for t in tasks if t != r["task"])
        assert r["warm_from"] == (other if r["start"] == "warm" else "")
    readme = (out / "README.md").read_text()
    for r in res["rows"]:
        assert f"| {r['task']} | {r['arm']} |" in readme

    # the trivial answers through the same gate: the take itself passes, holding still does not
    for name, t in res["tasks"].items():
        assert t["sanity"]["open_loop"]["approved"], (name, t["sanity"]["open_loop"])
        assert not t["sanity"]["zero_motion"]["approved"], (name, t["sanity"]["zero_motion"])

    # the skills kept, one per task, and the compositions
    lib = SkillLibrary(out / "skills")
    assert lib.names() == tasks
    for n in tasks:
        s = lib.get(n)
        assert s.plan().points and s.last_verdict() is not None and s.path("policy").exists()
    left = by_label["take_steer_left_30"]["task"]
    right = by_label["take_steer_right_30"]["task"]
    comps = {tuple(c["parts"]): c for c in res["compositions"]}
    assert set(comps) == {(left, f"back:{left}"), (left, right)}
    assert comps[(left, f"back:{left}")]["outcome"] in ("approved", "rejected")   # untrained here: either
    bad = comps[(left, right)]
    assert bad["outcome"] == "refused" and bad["as_expected"] and "discontinuous" in bad["reason"], bad
