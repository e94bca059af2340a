"""The learner as a real process on the bus: demo in, metrics and a plan out; bad demos rejected;
--demo-file, --resume, the best-seed plan, progress lines while it trains."""
from __future__ import annotations

import json
import re
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import wait_matched, wait_until
from schemas.gen import tsc_pb2 as tsc
from learning.config import LearnerConfig
from learning.train import AgentSpec, Trainer, make_env
from twin.demo import Demo, load_csv
from twin.robot import BHR_JOINTS, PLANAR_JOINTS
from twin.trajectory import smooth_chatter

ROOT = Path(__file__).resolve().parent.parent
# Upper bounds, not sleeps: start-up of a torch + MuJoCo + zenoh process took over 90 s at load 29 on
# the 2-core machine; a passing wait returns the moment its fact is seen.
SLOW = 240
TINY = ("--budget-steps", "120", "--max-episode-steps", "40", "--learning-starts", "20", "--hidden", "32",
        "--no-progress", "--step-every", "5")


class Collector:
    def __init__(self, bus, key):
        self.items, self.lock = [], threading.Lock()
        bus.subscribe(key, self._on)

    def _on(self, msg, meta):
        with self.lock:
            self.items.append(msg)

    def wait(self, n=1, timeout=SLOW):
        wait_until(lambda: len(self.items) >= n, timeout, f"{n} message(s)")
        return self.items


def steer_demo(name: str) -> Demo:
    return load_csv(ROOT / "twin" / "demos" / "steer_left_30.csv", name=name)


def checkpoint(run_dir: Path) -> dict:
    return torch.load(run_dir / "checkpoint.pt", weights_only=False, map_location="cpu")


def trainer_from_checkpoint(ck: dict, **cfg_changes) -> Trainer:
    """A fresh in-process Trainer with the service's own config and agents (the checkpoint holds both)."""
    cfg = LearnerConfig(**ck["cfg"]).replace(**cfg_changes)
    specs = [AgentSpec(**d) for d in ck["specs"]]
    return Trainer(cfg, specs, [make_env(cfg, s.tsc) for s in specs])


@pytest.mark.timeout(600)
def test_service_trains_on_demo_and_publishes_plan(bus, start_service, tmp_path):
    plans, episodes = Collector(bus, "tsc/plan/candidate"), Collector(bus, "tsc/learner/episode")
    steps = Collector(bus, "tsc/learner/step")
    runs = tmp_path / "runs"
    svc = start_service("services.learner", "--once", *TINY, "--seeds", "0", "1", "2",
                        "--plan-dir", str(tmp_path / "plans"), "--run-dir", str(runs), "--skills", str(tmp_path / "skills"))
    svc.wait_for_output("learner: waiting for demonstrations", timeout=SLOW)
    # first a demonstration of the wrong robot: counted, logged, skipped
    bad = Demo("wrong_robot", list(PLANAR_JOINTS), [0.0, 1.0], [[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]])
    bad_pub = bus.publisher("tsc/demo/wrong_robot")
    wait_matched(bad_pub, SLOW)
    bad_pub.put(bad.to_proto())
    svc.wait_for_output("1 rejected so far", timeout=SLOW)
    # then garbage on the demo key: the bus layer rejects it, the service keeps going
    bus.session.put("tsc/demo/garbage", b"\xff\xfe not a protobuf")
    bus.publisher("tsc/demo/take_7").put(steer_demo("take_7").to_proto())
    out = svc.wait_for_output("learner: plan published", timeout=SLOW)
    assert "take_7" in out
    plan = plans.wait(1)[0]
    assert svc.proc.wait(timeout=60) == 0        # --once
    assert list(plan.joint_names) == list(BHR_JOINTS)
    # 0.125 s apart, or stretched just enough to keep the drives' limits (learning/plan.py: keep_drive_limits)
    stretch = json.loads((runs / "take_7" / "summary.json").read_text())["plan_stretch"]
    assert stretch >= 1.0 and plan.period_s == pytest.approx(0.125 * stretch)
    assert len(plan.points) == 41                 # start pose + 40 steps
    assert plan.points[1].t_s == pytest.approx(0.125 * stretch)
    assert all(len(p.positions_rad) == 6 for p in plan.points)
    saved = tsc.Trajectory.FromString(Path(plan.path).read_bytes())
    assert saved == plan and Path(plan.path).name == "take_7.plan.pb"

    # per agent 3 episodes of 40 steps; an update at every step from 20 on: 21, 61, 101 after each
    eps = episodes.wait(9)
    assert len(eps) == 9
    for agent in range(3):
        mine = [e for e in eps if e.agent == agent]
        assert [e.episode for e in mine] == [0, 1, 2] and [e.updates for e in mine] == [21, 61, 101]
    assert all(e.steps == 40 and e.run == "learner-take_7" for e in eps)
    # each agent named as plots name it: its variant and seed
    assert {(e.agent, e.variant, e.seed) for e in eps} == {(0, "tsc", 0), (1, "tsc", 1), (2, "tsc", 2)}
    assert {(s.agent, s.variant, s.seed) for s in steps.items} <= {(0, "tsc", 0), (1, "tsc", 1), (2, "tsc", 2)}
    # the episode figures are the env's last step, not the 0.0 a missing value would read as
    ck = checkpoint(runs / "take_7")
    by_key = {(r["agent"], r["episode"]): r for r in ck["records"]}
    for e in eps:
        fin = by_key[(e.agent, e.episode)]["final_info"]
        assert e.final_palm_dist_m == fin["palm_dist_left_m"] + fin["palm_dist_right_m"] > 0
        assert e.final_wheel_deg == fin["wheel_deg"]
        assert e.reward_terms["r3"] == by_key[(e.agent, e.episode)]["reward_terms"]["r3"]
    assert steps.items and steps.items[-1].global_step > 0

    # the evidence that it trained and what training bought, for make up's e2e and for people
    summary = json.loads((runs / "take_7" / "summary.json").read_text())
    assert summary["updates"] == [101, 101, 101] and summary["env_steps"] == [120, 120, 120]
    assert len(summary["untrained_return"]) == len(summary["trained_return"]) == 3
    # the plan is the best seed's noise-free rollout: recompute every actor's from the checkpoint
    trained = trainer_from_checkpoint(ck)
    trained.load(runs / "take_7" / "checkpoint.pt")
    rollouts = trained.evaluate()
    returns = [r["return"] for r in rollouts]
    assert summary["trained_return"] == returns
    best = int(np.argmax(returns))
    assert best != 0, "seeds 0, 1, 2 were picked so that the best actor is not the first one"
    assert summary["best_agent"] == best and summary["best_seed"] == best
    assert plan.source == f"learner-take_7:seed{best}" and f"seed {best}" in out
    # from the start pose, its chatter taken out (twin.trajectory.smooth_chatter; the ends kept)
    path = np.vstack([list(plan.points[0].positions_rad), rollouts[best]["joints_rad"]])
    np.testing.assert_array_equal([p.positions_rad for p in plan.points], smooth_chatter(path))
    assert summary["plan_smoothed_max_deg"] == pytest.approx(np.degrees(np.abs(smooth_chatter(path) - path).max()))
    assert f"smoothed, at most {summary['plan_smoothed_max_deg']:.2f} deg off the rollout" in out
    # and the untrained figures are the untrained actors' (a fresh Trainer starts from them)
    assert summary["untrained_return"] == [r["return"] for r in trainer_from_checkpoint(ck).evaluate()]
    assert summary["untrained_plan_return"] == summary["untrained_return"][best]
    assert f"(untrained {summary['untrained_plan_return']:.2f}), 101 updates" in out


@pytest.mark.timeout(900)
def test_service_demo_file_and_resume_equal_a_straight_run(start_service, tmp_path):
    """--demo-file trains at start-up without a bus message; a second process with --resume carries on
    from the first one's checkpoint and ends exactly where one uninterrupted run ends."""
    demo_file = steer_demo("file_take").save(tmp_path / "file_take.demo.pb")
    runs, plans = tmp_path / "runs", tmp_path / "plans"
    common = ("--demo-file", str(demo_file), "--once", "--max-episode-steps", "40", "--learning-starts", "20",
              "--hidden", "32", "--no-progress", "--plan-dir", str(plans), "--run-dir", str(runs), "--skills", str(tmp_path / "skills"))
    first = start_service("services.learner", *common, "--budget-steps", "80")
    first.wait_for_output("learner: plan published file_take", timeout=SLOW)
    assert first.proc.wait(timeout=60) == 0
    after_two = checkpoint(runs / "file_take")
    assert after_two["episode"].tolist() == [2] and after_two["updates"].tolist() == [61]

    second = start_service("services.learner", *common, "--budget-steps", "120", "--resume")
    out = second.wait_for_output("learner: plan published file_take", timeout=SLOW)
    assert second.proc.wait(timeout=60) == 0
    assert f"learner: resumed {runs / 'file_take' / 'checkpoint.pt'} at episode [2]" in out
    resumed = checkpoint(runs / "file_take")
    assert resumed["episode"].tolist() == [3] and resumed["updates"].tolist() == [101]
    assert resumed["records"][:2] == after_two["records"]        # the first two episodes were kept, not rerun

    straight = trainer_from_checkpoint(resumed)
    straight.run(max_steps=120)
    mine = straight.agent.state_dict()
    for k in ("actor", "critic", "actor_target", "critic_target"):
        for p, q in zip(mine[k], resumed["agent"][k]):
            assert torch.equal(p, q), f"{k} differs between resumed and straight"
    for k in ("actor_opt", "critic_opt"):
        for p, q in zip(mine[k]["m"] + mine[k]["v"], resumed["agent"][k]["m"] + resumed["agent"][k]["v"]):
            assert torch.equal(p, q), f"{k} moments differ"
    for k in ("obs", "act", "rew", "next_obs", "done"):
        assert torch.equal(straight.replay.state_dict()[k], resumed["replay"][k])
    assert [r.episode_return for r in straight.records] == [r["episode_return"] for r in resumed["records"]]
    assert [r.bit_generator.state for r in straight.noise.rngs] == resumed["noise"]["rngs"]


def test_service_learns_from_the_demo_it_was_given_with_ddpgfd(start_service, tmp_path):
    """--demo-learning fd: the demo the service got (here --demo-file) is played into the demo memory,
    and every update after learning_starts drew from it (its stream moved by exactly that many draws)."""
    from learning.from_demo import agent_demo_rng
    demo_file = steer_demo("fd_take").save(tmp_path / "fd_take.demo.pb")
    runs = tmp_path / "runs"
    svc = start_service("services.learner", "--demo-file", str(demo_file), "--once", "--max-episode-steps", "40",
                        "--learning-starts", "20", "--hidden", "32", "--no-progress", "--budget-steps", "80",
                        "--demo-learning", "fd", "--plan-dir", str(tmp_path / "plans"), "--run-dir", str(runs), "--skills", str(tmp_path / "skills"))
    svc.wait_for_output("learner: plan published fd_take", timeout=SLOW)
    assert svc.proc.wait(timeout=60) == 0
    ckpt = checkpoint(runs / "fd_take")
    assert ckpt["cfg"]["demo_learning"] == "fd" and ckpt["updates"].tolist() == [61]
    rng = agent_demo_rng(ckpt["specs"][0]["seed"])
    for _ in range(61):
        rng.integers(0, 40, size=8)          # the demo is one episode of 40 steps; 8 draws per update
    assert ckpt["demos"]["rngs"][0] == rng.bit_generator.state


@pytest.mark.timeout(600)
def test_service_progress_lines_arrive_while_it_trains(start_service, tmp_path):
    """Into a file (as into make up's pipe) progress comes as whole lines during training, not at its end;
    Ctrl-C mid-training leaves a checkpoint and exit 0."""
    demo_file = steer_demo("long_take").save(tmp_path / "long_take.demo.pb")
    svc = start_service("services.learner", "--demo-file", str(demo_file), "--budget-steps", "1000000",
                        "--max-episode-steps", "40", "--learning-starts", "20", "--hidden", "16",
                        "--progress", "--progress-every-s", "0.3", "--checkpoint-every-s", "3600",
                        "--plan-dir", str(tmp_path / "plans"), "--run-dir", str(tmp_path / "runs"), "--skills", str(tmp_path / "skills"))
    svc.wait_for_output("learner: training on demo 'long_take'", timeout=SLOW)    # start-up is not training
    pattern = re.compile(r"^learner: progress (\d+)/\d+ episodes, (\d+) steps, (\d+) updates, .*$", re.M)
    try:
        lines = wait_until(lambda: (m := pattern.findall(svc.output())) and len(m) >= 3 and m, SLOW,
                           "three progress lines")
    except AssertionError as e:
        raise AssertionError(f"{e}; learner output:\n{svc.output()[-3000:]}") from None
    assert svc.proc.poll() is None                # training goes on: the lines came as it happened
    steps = [int(s) for _, s, _ in lines]
    assert steps == sorted(steps) and steps[-1] > steps[0]
    assert "\r" not in svc.output()                # whole lines: nothing a line reader holds back
    svc.proc.send_signal(signal.SIGINT)
    assert svc.proc.wait(timeout=60) == 0
    out = svc.output()
    assert "learner: interrupted; checkpoint in" in out and "plan published" not in out
    assert checkpoint(tmp_path / "runs" / "long_take")["total_steps"][0] >= steps[-1]


def test_service_help_explains_flags(monkeypatch):
    """The parser the service runs with (`main(build_parser().parse_args())`; the process tests above
    start it as `python -m services.learner`), so no extra interpreter start-up here."""
    from services.learner.__main__ import DEFAULT_BUDGET_STEPS, build_parser
    text = build_parser().format_help()
    for flag in ("--budget-steps", "--remote-sim", "--once", "--resume", "--zenoh-port", "--actor-lr", "--task",
                 "--tsc-lambda", "--tsc-eta", "--tsc-eps", "--progress-every-s", "--demo-file"):
        assert flag in text
    monkeypatch.delenv("BUDGET", raising=False)    # the one default of the training budget
    assert build_parser().parse_args([]).budget_steps == DEFAULT_BUDGET_STEPS == 20000
