"""The learner as a real process on the bus: demo in, metrics and a plan out; bad demos rejected."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from schemas.gen import tsc_pb2 as tsc
from twin.demo import Demo, load_csv
from twin.robot import BHR_JOINTS, PLANAR_JOINTS

ROOT = Path(__file__).resolve().parent.parent
TINY = ("--budget-steps", "120", "--max-episode-steps", "40", "--learning-starts", "20", "--hidden", "32",
        "--no-progress", "--step-every", "5")


class Collector:
    def __init__(self, bus, key):
        self.items, self.event = [], threading.Event()
        bus.subscribe(key, self._on)

    def _on(self, msg, meta):
        self.items.append(msg)
        self.event.set()

    def wait(self, n=1, timeout=60.0):
        deadline = time.monotonic() + timeout
        while len(self.items) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.items


def steer_demo_message(name: str) -> tsc.Demonstration:
    demo = load_csv(ROOT / "twin" / "demos" / "steer_left_30.csv", name=name)
    return demo.to_proto()


@pytest.mark.timeout(120)
def test_service_trains_on_demo_and_publishes_plan(bus, start_service, tmp_path):
    plans, episodes = Collector(bus, "tsc/plan/trajectory"), Collector(bus, "tsc/learner/episode")
    steps = Collector(bus, "tsc/learner/step")
    svc = start_service("services.learner", "--once", *TINY, "--plan-dir", str(tmp_path / "plans"),
                        "--run-dir", str(tmp_path / "runs"))
    svc.wait_for_output("learner: waiting for demonstrations", timeout=60)
    time.sleep(0.5)  # let the subscription reach us
    # first a demonstration of the wrong robot: counted, logged, skipped
    bad = Demo("wrong_robot", list(PLANAR_JOINTS), [0.0, 1.0], [[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]])
    bus.publisher("tsc/demo/wrong_robot").put(bad.to_proto())
    svc.wait_for_output("1 rejected so far", timeout=60)
    # then garbage on the demo key: the bus layer rejects it, the service keeps going
    bus.session.put("tsc/demo/garbage", b"\xff\xfe not a protobuf")
    bus.publisher("tsc/demo/take_7").put(steer_demo_message("take_7"))
    out = svc.wait_for_output("learner: plan published", timeout=90)
    assert "take_7" in out
    plan = plans.wait(1)[0]
    assert svc.proc.wait(timeout=30) == 0        # --once
    assert list(plan.joint_names) == list(BHR_JOINTS)
    assert plan.period_s == pytest.approx(0.125)
    assert len(plan.points) == 41                 # start pose + 40 steps
    assert plan.points[1].t_s == pytest.approx(0.125)
    assert all(len(p.positions_rad) == 6 for p in plan.points)
    saved = tsc.Trajectory.FromString(Path(plan.path).read_bytes())
    assert saved == plan and Path(plan.path).name == "take_7.plan.pb"
    eps = episodes.wait(3)
    assert len(eps) == 3 and [e.episode for e in eps] == [0, 1, 2]
    assert all(e.steps == 40 and e.run == "learner-take_7" for e in eps)
    assert "r3" in eps[0].reward_terms and eps[0].final_palm_dist_m >= 0
    assert steps.items and steps.items[-1].global_step > 0


@pytest.mark.timeout(60)
def test_service_help_explains_flags():
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "services.learner", "--help"], cwd=ROOT, capture_output=True,
                       text=True, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=60)
    assert p.returncode == 0
    for flag in ("--budget-steps", "--remote-sim", "--once", "--resume", "--zenoh-port", "--actor-lr", "--task"):
        assert flag in p.stdout
