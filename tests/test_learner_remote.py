"""--remote-sim: training against the sim service in lock-step gives the in-process result."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from services.learner.config import load_config
from services.learner.train import Trainer, agent_specs, make_env


@pytest.mark.timeout(120)
def test_remote_sim_training_matches_in_process(bus, start_service):
    sim = start_service("services.sim", "--no-mirror", "--no-plan")
    sim.wait_for_output("sim: ready", timeout=60)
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
