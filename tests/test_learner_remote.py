"""--remote-sim: training against the sim service in lock-step gives the in-process result."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import wait_matched, wait_until

SLOW = 240   # upper bound for a process start-up on the loaded 2-core machine (returns as soon as seen)

from learning.config import load_config
from learning.train import Trainer, agent_specs, make_env


@pytest.mark.timeout(600)
def test_remote_sim_training_matches_in_process(bus, start_service):
    sim = start_service("services.sim", "--no-mirror", "--no-plan")
    sim.wait_for_output("sim: ready", timeout=SLOW)
    cfg = load_config("exp2", episodes=2, max_episode_steps=60, learning_starts=30, hidden=32, seeds=[5])
    results = []
    for remote in (False, True):
        specs = agent_specs(cfg, ("tsc", "vanilla"))
        envs = [make_env(cfg, s.tsc, bus if remote else None) for s in specs]
        trainer = Trainer(cfg, specs, envs)
        records = trainer.run()
        results.append((trainer, records, trainer.evaluate()))
    (local, rec_l, ro_l), (remote, rec_r, ro_r) = results
    assert type(remote.envs[0].unwrapped).__name__ == "RemoteEnv"
    assert len(rec_l) == len(rec_r) == 4
    for a, b in zip(rec_l, rec_r):
        assert (a.label, a.episode, a.steps) == (b.label, b.episode, b.steps)
        assert a.episode_return == pytest.approx(b.episode_return, rel=1e-9, abs=1e-9)
        assert a.reward_terms.keys() == b.reward_terms.keys()
        assert a.final_info["wheel_deg"] == pytest.approx(b.final_info["wheel_deg"], abs=1e-9)
    for p, q in zip(local.agent.actor + local.agent.critic, remote.agent.actor + remote.agent.critic):
        assert torch.equal(p, q)
    for a, b in zip(ro_l, ro_r):
        assert np.allclose(a["joints_rad"], b["joints_rad"], atol=1e-12)
        assert a["return"] == pytest.approx(b["return"], rel=1e-9)


@pytest.mark.timeout(600)
def test_service_plans_over_remote_sim(bus, start_service, tmp_path):
    from pathlib import Path

    from twin.demo import load_csv
    root = Path(__file__).resolve().parent.parent
    sim = start_service("services.sim", "--no-mirror", "--no-plan")
    sim.wait_for_output("sim: ready", timeout=SLOW)
    plans = []
    bus.subscribe("tsc/plan/candidate", lambda msg, meta: plans.append(msg))
    svc = start_service("services.learner", "--once", "--remote-sim", "--budget-steps", "60",
                        "--max-episode-steps", "30", "--learning-starts", "20", "--hidden", "16", "--no-progress",
                        "--plan-dir", str(tmp_path / "plans"), "--run-dir", str(tmp_path / "runs"), "--skills", str(tmp_path / "skills"))
    svc.wait_for_output("learner: waiting for demonstrations", timeout=SLOW)
    pub = bus.publisher("tsc/demo/remote_take")
    wait_matched(pub, SLOW)
    pub.put(load_csv(root / "twin" / "demos" / "steer_left_30.csv", name="remote_take").to_proto())
    svc.wait_for_output("learner: plan published remote_take", timeout=SLOW)
    assert svc.proc.wait(timeout=60) == 0
    wait_until(lambda: plans, 10, "the plan on tsc/plan/candidate")
    # 0.125 s apart, or stretched just enough to keep the drives' limits (learning/plan.py: keep_drive_limits)
    summary = json.loads((tmp_path / "runs" / "remote_take" / "summary.json").read_text())
    assert summary["plan_stretch"] >= 1.0
    assert len(plans[0].points) == 31 and plans[0].period_s == pytest.approx(0.125 * summary["plan_stretch"])
