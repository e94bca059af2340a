"""The sim service as a real process: lock-step over the bus, mirror mode, plan check, recording."""
from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import twin.envs  # noqa: F401
from conftest import wait_matched
from schemas.gen import tsc_pb2 as tsc
from twin.remote import RemoteEnv
from twin import foxglove as fx
from twin.contract import step_info
from twin.bhr import BHRWorld
from twin.plan_check import plan_digest
from twin.demo import load_csv
from twin.robot import BHR_JOINTS
from twin.task import DEMO_CSV_DIR


class Inbox:
    """Collects decoded messages of one key from a bus subscription."""

    def __init__(self, bus, key):
        self.msgs, self.cv = [], threading.Condition()
        bus.subscribe(key, self._on)

    def _on(self, msg, meta):
        with self.cv:
            self.msgs.append(msg)
            self.cv.notify_all()

    def wait_for(self, pred, timeout=60.0, poke=None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.cv:
                for m in self.msgs:
                    if pred(m):
                        return m
                self.cv.wait(0.1)
            if poke:
                poke()
        raise AssertionError(f"no matching message in {timeout} s ({len(self.msgs)} received)")


def _start_sim(start_service, *args):
    p = start_service("services.sim", *args)
    p.wait_for_output("sim: ready", timeout=180)    # an upper bound for start-up on a loaded machine
    return p


def test_lockstep_full_episode_over_the_bus_matches_in_process(bus, start_service):
    _start_sim(start_service, "--no-mirror", "--no-plan")
    remote = RemoteEnv(bus, "tsc/BHRSteer-v0", task="steer_left_30", tsc=True)
    remote_planar = RemoteEnv(bus, "tsc/PlanarTrack-v0", task="exp1_arc", tsc=True)   # a second session
    local = gym.make("tsc/BHRSteer-v0", task="steer_left_30", tsc=True)
    local_planar = gym.make("tsc/PlanarTrack-v0", task="exp1_arc", tsc=True)
    assert remote.action_space == local.action_space and remote.observation_space == local.observation_space
    assert remote.control_period_s == 0.125

    o_r, i_r = remote.reset(seed=11, options={"init_noise_deg": 0.5})
    o_l, i_l = local.reset(seed=11, options={"init_noise_deg": 0.5})
    assert o_r.tobytes() == o_l.tobytes() and step_info(i_r) == step_info(i_l)
    np.testing.assert_array_equal(remote.start_joints_rad, local.unwrapped.start_joints_rad)
    p_r, _ = remote_planar.reset(seed=5)
    p_l, _ = local_planar.reset(seed=5)
    assert p_r.tobytes() == p_l.tobytes()
    rng = np.random.default_rng(0)
    steps = 0
    while True:
        a = rng.uniform(remote.action_space.low, remote.action_space.high)
        r = remote.step(a)
        l = local.step(a)
        assert r[0].tobytes() == l[0].tobytes(), f"observation differs at step {steps}"
        assert r[1:4] == l[1:4]
        assert step_info(r[4]) == step_info(l[4])        # every field of the typed contract, exactly
        b = rng.uniform(-0.03, 0.03, 3)          # interleave the other session
        pr, pl = remote_planar.step(b), local_planar.step(b)
        assert pr[0].tobytes() == pl[0].tobytes() and pr[1] == pl[1] and step_info(pr[4]) == step_info(pl[4])
        steps += 1
        if r[2] or r[3]:
            break
    assert steps == 200 and r[3] and not r[2]


def test_lockstep_bad_requests_get_errors_and_the_service_keeps_going(bus, start_service):
    _start_sim(start_service, "--no-mirror", "--no-plan", "--publish-hz", "50")
    status, task_in, joints_in = Inbox(bus, "tsc/sim/status"), Inbox(bus, "tsc/twin/task"), Inbox(bus, "tsc/twin/joints")
    reply = bus.call("tsc/sim/reset", tsc.SimResetRequest(env_id="CartPole-v1", seed=0))
    assert "not a twin env" in reply.error
    reply = bus.call("tsc/sim/reset", tsc.SimResetRequest(env_id="tsc/BHRSteer-v0", task="no_such_task", seed=0))
    assert "unknown task" in reply.error
    reply = bus.call("tsc/sim/reset", tsc.SimResetRequest(env_id="tsc/BHRSteer-v0", options_json="[1,", seed=0))
    assert reply.error
    reply = bus.call("tsc/sim/step", tsc.SimStepRequest(action=[0.0] * 6, session="nobody"))
    assert "send tsc/sim/reset first" in reply.error
    ok = bus.call("tsc/sim/reset", tsc.SimResetRequest(env_id="tsc/BHRSteer-v0", seed=0, session="s"))
    assert not ok.error and len(ok.observation) == 10
    reply = bus.call("tsc/sim/step", tsc.SimStepRequest(action=[0.0] * 3, session="s"))
    assert "needs (6,)" in reply.error
    reply = bus.call("tsc/sim/step", tsc.SimStepRequest(action=[float("nan")] * 6, session="s"))
    assert "NaN" in reply.error
    good = bus.call("tsc/sim/step", tsc.SimStepRequest(action=[0.01] * 6, session="s"))
    assert not good.error and set(good.info.reward_terms) >= {"r1", "r2", "r3"}
    assert good.info.step == 1 and len(good.info.theta_cmd_rad) == 6 and good.info.HasField("wheel_deg")
    s = status.wait_for(lambda m: m.counters.get("steps", 0) >= 1)
    assert s.counters["step_errors"] == 3 and s.counters["reset_errors"] == 3
    # lock-step shows the training twin (task, tf) but keeps exploration off tsc/twin/joints
    m = task_in.wait_for(lambda m: m.mode == "lockstep")
    assert m.task == "steer_left_30" and set(m.reward_terms) >= {"r1", "r2", "r3"}
    assert joints_in.msgs == []


def _shelf_poke(pub, q):
    return lambda: pub.put(fx.joint_states(BHR_JOINTS, q))


def test_mirror_follows_shelf_joints_and_publishes_the_twin(bus, start_service):
    _start_sim(start_service, "--no-plan", "--publish-hz", "20")
    task_in, tf_in, scene_in = Inbox(bus, "tsc/twin/task"), Inbox(bus, "tsc/twin/tf"), Inbox(bus, "tsc/twin/scene")
    joints_in, status = Inbox(bus, "tsc/twin/joints"), Inbox(bus, "tsc/sim/status")
    demo = load_csv(DEMO_CSV_DIR / "steer_left_30.csv")
    pub = bus.publisher("tsc/shelf/joints")
    wait_matched(pub)                       # the sim's subscription has met us: no sample is lost
    for q in demo.positions_rad[::5]:       # the demonstration, as the shelf would stream it (200 Hz)
        pub.put(fx.joint_states(BHR_JOINTS, q))
        time.sleep(0.005)
    final = demo.positions_rad[-1]
    m = task_in.wait_for(lambda m: m.mode == "mirror" and abs(math.degrees(m.wheel_rad) - 30) < 0.5,
                         poke=_shelf_poke(pub, final))
    assert m.palm_dist_left_m + m.palm_dist_right_m < 0.01 and m.task == "steer_left_30"
    assert m.reward_terms["r1"] == pytest.approx(-0.5 * abs(math.degrees(m.wheel_rad) - 30))
    w = BHRWorld()
    moving = {fx.body_name(w.model, b) for b in fx.moving_bodies(w.model)}
    tf = tf_in.wait_for(lambda t: len(t.transforms) > 0)
    assert {t.child_frame_id for t in tf.transforms} == moving and all(t.parent_frame_id == "world"
                                                                     for t in tf.transforms)
    scene = scene_in.wait_for(lambda s: len(s.entities) > 0)
    assert {e.frame_id for e in scene.entities} >= moving and sum(len(e.cylinders) for e in scene.entities) > 10
    js = joints_in.wait_for(lambda j: abs(j.joints[0].position - final[0]) < 1e-12)
    assert [j.name for j in js.joints] == list(BHR_JOINTS)
    # bad samples are counted, not followed
    bad = fx.joint_states(BHR_JOINTS, [float("nan")] * 6)
    pub.put(bad)
    pub.put(fx.joint_states(["elbow_of_someone_else"], [0.1]))
    s = status.wait_for(lambda m: m.counters.get("mirror_rejected", 0) >= 2)
    assert s.counters["mirror_rejected"] == 2 and s.counters["mirror_samples"] >= 1


def test_the_gate_verifies_candidates_and_publishes_verdicts(bus, start_service):
    _start_sim(start_service, "--no-mirror")
    task_in, status = Inbox(bus, "tsc/twin/task"), Inbox(bus, "tsc/sim/status")
    verdicts = Inbox(bus, "tsc/plan/verdict")
    demo = load_csv(DEMO_CSV_DIR / "steer_left_30.csv")
    ref = demo.resample(41)
    plan = tsc.Trajectory(name="demo_as_plan", source="test", joint_names=list(BHR_JOINTS), period_s=0.125)
    for k, q in enumerate(ref):
        plan.points.add(t_s=0.125 * k, positions_rad=q.tolist())
    broken = tsc.Trajectory(name="broken", joint_names=list(BHR_JOINTS))
    broken.points.add(t_s=0.0, positions_rad=[0.0] * 5)
    pub = bus.publisher("tsc/plan/candidate")
    wait_matched(pub)
    pub.put(broken)
    pub.put(plan)
    v = verdicts.wait_for(lambda m: m.plan_name == "demo_as_plan", timeout=60)
    assert v.approved and v.plan_sha256 == plan_digest(plan) and v.verify_s < 2.0
    assert abs(math.degrees(v.final_wheel_rad) - 30) < 0.5 and v.max_palm_dist_m < 0.01
    assert [c.check for c in v.checks] == ["structure", "timing", "joint_limits", "drive_limits", "contacts", "task"]
    bad = verdicts.wait_for(lambda m: m.plan_name == "broken")
    assert not bad.approved and list(bad.reasons) == ["structure: plan broken: point 0 has 5 positions for 6 joints"]
    done = task_in.wait_for(lambda m: m.mode == "verified" and m.plan_name == "demo_as_plan")
    assert done.wheel_final_error_rad == pytest.approx(done.wheel_rad - done.wheel_target_rad)
    s = status.wait_for(lambda m: m.counters.get("plans_checked", 0) >= 2)
    assert s.counters["plans_rejected"] == 1 and s.counters["plans_approved"] == 1


def test_mirror_recording_converts_to_rerun_transforms(bus, start_service, tmp_path):
    rerun_cli = Path(sys.executable).parent / "rerun"
    assert rerun_cli.exists(), "rerun-sdk (pinned in pyproject.toml) provides the rerun CLI"
    out = tmp_path / "mirror.mcap"
    # only the Foxglove-schema streams: the rerun importer rejects a whole file if any tsc.proto schema
    # in it is invalid for it, and the twin's 3D lives in these three anyway
    rec = start_service("services.recorder", "--out", str(out), "--topics", "tsc/twin/tf", "tsc/twin/scene",
                        "tsc/twin/joints")
    _start_sim(start_service, "--no-plan", "--publish-hz", "20", "--scene-period", "1")
    tf_in, rec_status = Inbox(bus, "tsc/twin/tf"), Inbox(bus, "tsc/recorder/status")
    demo = load_csv(DEMO_CSV_DIR / "steer_left_30.csv")
    pub = bus.publisher("tsc/shelf/joints")
    wait_matched(pub)
    for q in demo.positions_rad[::4]:       # a shelf stream at 100 Hz
        pub.put(fx.joint_states(BHR_JOINTS, q))
        time.sleep(0.01)
    tf_in.wait_for(lambda t: len(t.transforms) > 0, poke=_shelf_poke(pub, demo.positions_rad[-1]))
    # stop only once the recorder says it has written all three streams (its status, once a second)
    rec_status.wait_for(lambda m: m.counters.get("channels", 0) >= 3 and m.counters.get("written", 0) >= 10,
                        timeout=60, poke=_shelf_poke(pub, demo.positions_rad[-1]))
    rec.stop()
    assert out.exists() and out.stat().st_size > 0, rec.output()
    rrd = tmp_path / "mirror.rrd"
    res = subprocess.run([str(rerun_cli), "mcap", "convert", str(out), "-o", str(rrd)], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0 and rrd.exists(), res.stderr[-2000:]
    import rerun.chunk as rc

    frames, parents = set(), set()
    for chunk in rc.RrdReader(str(rrd)).stream():
        batch = chunk.to_record_batch()
        if "Transform3D:child_frame" in batch.schema.names:
            for v in batch.column("Transform3D:child_frame").to_pylist():
                frames.update(v or [])
            for v in batch.column("Transform3D:parent_frame").to_pylist():
                parents.update(v or [])
    w = BHRWorld()
    assert frames == {fx.body_name(w.model, b) for b in fx.moving_bodies(w.model)}
    assert parents == {"world"}


def test_lockstep_sessions_are_independent_and_the_oldest_is_evicted(bus):
    from collections import Counter

    from services.sim.server import LockStep, TwinPublisher

    counters: Counter = Counter()
    ls = LockStep(bus, TwinPublisher(bus, 8.0), counters, max_sessions=2)
    for name in ("a", "b"):
        assert not ls.reset(tsc.SimResetRequest(env_id="tsc/PlanarTrack-v0", seed=0, session=name)).error
    ls.step(tsc.SimStepRequest(action=[0.02, 0.0, 0.0], session="a"))
    ra = ls.step(tsc.SimStepRequest(action=[0.0] * 3, session="a"))
    rb = ls.step(tsc.SimStepRequest(action=[0.0] * 3, session="b"))
    assert ra.observation != rb.observation            # a moved, b did not
    missing = ls.reset(tsc.SimResetRequest(env_id="tsc/PlanarTrack-v0", session="c", options_json='{"demo": "/nope.csv", "tsc": true}'))
    assert missing.error and set(ls.sessions) == {"a", "b"}     # a failed reset evicts nobody
    assert not ls.reset(tsc.SimResetRequest(env_id="tsc/PlanarTrack-v0", seed=0, session="c")).error
    assert set(ls.sessions) == {"b", "c"} and counters["sessions_evicted"] == 1
    assert "send tsc/sim/reset first" in ls.step(tsc.SimStepRequest(action=[0.0] * 3, session="a")).error


def test_help_explains_every_flag():
    out = subprocess.run([sys.executable, "-m", "services.sim", "--help"], cwd=Path(__file__).resolve().parent.parent,
                         capture_output=True, text=True, timeout=60).stdout
    for flag in ("--task", "--robot", "--publish-hz", "--approval-valid-s", "--watch-tolerance-deg", "--no-mirror",
                 "--no-plan", "--lockstep-joints", "--zenoh-port"):
        assert flag in out, flag
