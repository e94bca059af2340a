"""The twin as the gate and the watchdog: sim and actuator as real processes on a real bus.

Whether a drive moved is read from the CAN frames the actuator reports (RPDO1 of every node:
controlword and target position), not from its status.
"""
from __future__ import annotations

import json
import math
import re
import struct
import threading
import time

import numpy as np
import pytest

from conftest import wait_matched, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from twin import robot_config
from twin.demo import load_csv
from twin.plan_check import plan_digest
from twin.plan_verifier import PlanVerifier
from twin.robot import BHR_JOINTS
from twin.bhr import BHRConfig
from twin.task import load_task

CFG = robot_config.load()
TASK = load_task("steer_left_30")
STARTUP_S = 90.0
WAIT_S = 30.0


def demo_plan(name: str = "good", duration_s: float = 5.0, points: int = 41) -> tsc.Trajectory:
    """The shipped demonstration as a plan: turns the wheel 30 deg with the palms on the grips."""
    q = load_csv(TASK.demo_path("csv")).resample(points)
    return plan_of(name, np.linspace(0.0, duration_s, points), q)


def plan_of(name: str, t, q) -> tsc.Trajectory:
    tr = tsc.Trajectory(name=name, source="test", joint_names=list(BHR_JOINTS), period_s=0.125)
    for ti, row in zip(t, q):
        tr.points.add(t_s=float(ti), positions_rad=[float(x) for x in row])
    return tr


def moved_to(name: str, deg: list[float], duration_s: float = 5.0, points: int = 41) -> tsc.Trajectory:
    """From the zero pose to `deg` (all six joints) along a cosine, inside the drives' limits."""
    s = (1 - np.cos(np.pi * np.linspace(0, 1, points))) / 2
    return plan_of(name, np.linspace(0.0, duration_s, points), np.outer(s, np.radians(deg)))


class Inbox:
    """Every message of one key with its stamp, for waiting on."""

    def __init__(self, bus, key: str):
        self.items: list = []
        self.lock = threading.Lock()
        bus.subscribe(key, self._on)

    def _on(self, msg, meta):
        with self.lock:
            self.items.append((msg, meta.stamp_ns))

    def find(self, pred):
        with self.lock:
            return next((m for m, _ in reversed(self.items) if pred(m)), None)

    def wait(self, pred, what: str, timeout: float = WAIT_S):
        try:
            return wait_until(lambda: self.find(pred), timeout, what)
        except AssertionError:
            with self.lock:
                last = self.items[-1][0] if self.items else None
            raise AssertionError(f"timed out after {timeout} s waiting for {what}; last: {last}") from None


class CanTargets:
    """RPDO1 frames the actuator sent: (timestamp_s, node, controlword, target counts)."""

    def __init__(self, bus):
        self.rows: list[tuple[float, int, int, int]] = []
        self.lock = threading.Lock()
        bus.subscribe(topics.CAN_FRAMES, self._on)

    def _on(self, msg, meta):
        with self.lock:
            for f in msg.frames:
                if not f.is_rx and 0x201 <= f.arbitration_id <= 0x27F and len(f.data) >= 6:
                    cw, target = struct.unpack_from("<Hi", f.data)
                    self.rows.append((f.timestamp_s, f.arbitration_id - 0x200, cw, target))

    def count(self) -> int:
        with self.lock:
            return len(self.rows)

    def targets(self, since: int = 0) -> dict[int, set[int]]:
        with self.lock:
            out: dict[int, set[int]] = {}
            for _, node, _, target in self.rows[since:]:
                out.setdefault(node, set()).add(target)
            return out

    def first_quick_stop(self, after_s: float) -> float | None:
        with self.lock:
            return next((t for t, _, cw, _ in self.rows if t >= after_s and cw & 0x06 == 0x02), None)


@pytest.fixture
def rig(bus, start_service, tmp_path):
    """Start the sim (no mirror) and the actuator; return (start, inboxes)."""
    class Rig:
        verdicts = Inbox(bus, topics.PLAN_VERDICT)
        statuses = Inbox(bus, topics.ACTUATOR_STATUS)
        watch = Inbox(bus, topics.TWIN_WATCH)
        can = CanTargets(bus)
        plans = bus.publisher(topics.PLAN_CANDIDATE)

        def start(self, sim_args=(), act_args=()):
            self.sim = start_service("services.sim", "--no-mirror", *sim_args) if sim_args is not None else None
            self.drives = start_service("emulators.drives")   # the drives: a process of their own
            self.act = start_service("services.actuator", *act_args)
            if self.sim is not None:
                self.sim.wait_for_output("sim: ready", timeout=STARTUP_S)
            self.act.wait_for_output("actuator: drives operation enabled", timeout=STARTUP_S)
            self.statuses.wait(lambda s: s.mode == "idle", "the actuator idle")
            wait_until(lambda: self.can.count() > 0, WAIT_S, "the actuator's CAN frames")
            wait_matched(self.plans)
            return self

    return Rig()


def test_bad_plans_are_refused_and_nothing_moves_a_good_one_plays_watched(rig):
    r = rig.start()
    start = r.can.targets()
    assert all(len(v) == 1 for v in start.values()), f"the drives moved before any plan: {start}"

    fast = demo_plan("too_fast", duration_s=0.3)                           # 30 deg of wheel in 0.3 s
    outside = demo_plan("outside_limits")
    outside.points[20].positions_rad[2] = math.radians(70.0)               # l_elbow_pitch beyond 60 deg
    bad = [
        (outside, "joint_limits", "l_elbow_pitch at 70.00 deg"),
        (moved_to("palms_off", [0, 0, 40, 0, 0, 40]), "task", "palms"),      # elbows lift the palms off
        (moved_to("into_rim", [-20, -5, 10, -20, -5, 10]), "contacts", "touches rim"),
        (fast, "drive_limits", "velocity"),
    ]
    for k, (plan, check, text) in enumerate(bad, 1):
        r.plans.put(plan)
        v = r.verdicts.wait(lambda v: v.plan_name == plan.name, f"the verdict on {plan.name}")
        failed = {c.check: list(c.reasons) for c in v.checks if not c.passed}
        assert not v.approved and check in failed, (plan.name, failed)
        assert any(text in why for why in failed[check]), (plan.name, failed)
        assert v.plan_sha256 == plan_digest(plan)
        st = r.statuses.wait(lambda s: s.plans_rejected == k, f"the actuator to refuse {plan.name}")
        assert f"plan {plan.name}: rejected by the twin" in st.last_rejection and check in st.last_rejection
    assert r.can.targets() == start, "a refused plan moved a drive"

    good = demo_plan("good")
    r.plans.put(good)
    v = r.verdicts.wait(lambda v: v.plan_name == "good", "the verdict on the good plan")
    assert v.approved and not v.reasons, list(v.reasons)
    assert v.plan_sha256 == plan_digest(good) and v.verify_s < 5.0
    assert abs(math.degrees(v.final_wheel_rad) - 30.0) < 1.0
    assert len(v.verified.points) == len(good.points)
    done = r.statuses.wait(lambda s: s.mode == "done" and s.plan == "good", "the good plan to finish", timeout=60)
    assert done.plan_sha256 == v.plan_sha256 and done.gate == "twin"
    moved = r.can.targets()
    assert all(len(moved[n]) > 10 for n in (1, 4)), "the good plan did not move the drives"
    w = r.watch.wait(lambda m: m.state == "done" and m.plan_sha256 == v.plan_sha256, "the twin's watch to end")
    assert w.samples > 500 and w.max_divergence_rad < w.tolerance_rad

    # A copy of the approved plan, same name, one point changed: another digest, its own verdict.
    tampered = demo_plan("good")
    tampered.points[30].positions_rad[3] = math.radians(-25.0)
    n = r.can.count()
    r.plans.put(tampered)
    st = r.statuses.wait(lambda s: s.plans_rejected == len(bad) + 1, "the actuator to refuse the tampered copy")
    assert plan_digest(tampered) != v.plan_sha256
    assert "plan good: rejected by the twin" in st.last_rejection and "r_shoulder_pitch" in st.last_rejection
    after = r.can.targets(since=n)
    assert all(len(t) == 1 for t in after.values()), f"the tampered copy moved a drive: {after}"


def test_a_plan_without_the_twins_approval_is_refused(rig):
    """Sent straight to the actuator (no twin verifies): refused once the wait for a verdict is over."""
    r = rig.start(sim_args=None, act_args=("--approval-wait", "1.5"))
    start = r.can.targets()
    r.plans.put(demo_plan("straight"))
    st = r.statuses.wait(lambda s: s.plans_rejected == 1, "the actuator to refuse the plan")
    assert "no verdict from the twin within 1.5 s" in st.last_rejection and st.plans_waiting == 0
    n = r.can.count()
    wait_until(lambda: r.can.count() > n + 6 * 25, WAIT_S, "0.1 s more of CAN frames")
    assert r.can.targets() == start, "an unapproved plan moved a drive"


def test_an_approval_for_another_robot_config_is_refused(rig, tmp_path):
    """The sim runs another robot config than the actuator (the same joints and limits under another
    name): the twin approves the plan for its config, and the actuator refuses that approval, counted
    and reported naming both configs; nothing moves."""
    other = json.loads(robot_config.DEFAULT_ROBOT.read_text())
    other["name"] = "BHR-6 arms, another lab"
    other["eds"] = str((robot_config.DEFAULT_ROBOT.parent / other["eds"]).resolve())
    (tmp_path / "other.json").write_text(json.dumps(other))
    r = rig.start(sim_args=("--robot", str(tmp_path / "other.json")))
    start = r.can.targets()
    r.plans.put(demo_plan("good"))
    v = r.verdicts.wait(lambda v: v.plan_name == "good", "the verdict")
    assert v.approved and v.robot == other["name"], (v.robot, list(v.reasons))
    st = r.statuses.wait(lambda s: s.plans_rejected == 1, "the actuator to refuse the approval")
    why = f"plan good: the twin approved it for robot config {other['name']!r}, this actuator drives {CFG.name!r}"
    assert why in st.last_rejection and st.mode == "idle" and st.plans_waiting == 0, st
    r.act.wait_for_output(f"actuator: refused {why}")
    n = r.can.count()
    wait_until(lambda: r.can.count() > n + 6 * 25, WAIT_S, "0.1 s more of CAN frames")
    assert r.can.targets() == start, "an approval for another robot config moved a drive"


def test_a_self_collision_is_rejected(rig, tmp_path):
    """A wider chest box (a robot whose limits do not keep its arms off its body): the twin sees
    the upper arms inside it; the same plan in the shipped world touches nothing."""
    task = json.loads(TASK.path.read_text())
    task["world_config"] = {"chest_half_width_m": 0.11}
    task["demo"] = {"csv": str(TASK.demo_path("csv"))}
    (tmp_path / "wide_chest.json").write_text(json.dumps(task))
    r = rig.start(sim_args=("--task", str(tmp_path / "wide_chest.json")))
    start = r.can.targets()
    hug = moved_to("hug", [-20, -5, -10, -20, -5, -10])
    r.plans.put(hug)
    v = r.verdicts.wait(lambda v: v.plan_name == "hug", "the verdict")
    contacts = next(c for c in v.checks if c.check == "contacts")
    assert not v.approved and not contacts.passed
    assert any("arm-body" in why and "chest" in why for why in contacts.reasons), list(contacts.reasons)
    r.statuses.wait(lambda s: s.plans_rejected == 1, "the actuator to refuse it")
    assert r.can.targets() == start
    shipped = PlanVerifier(CFG, TASK, BHRConfig()).verify(hug).verdict
    assert next(c for c in shipped.checks if c.check == "contacts").passed


@pytest.mark.parametrize("kind", ["block", "silence"])
def test_a_drive_that_leaves_the_twins_prediction_is_stopped(rig, kind):
    """r_shoulder_pitch (node 4) jams or goes silent 1.5 s into the plan, while it moves ~4 deg/s."""
    r = rig.start(act_args=("--drill", f"{kind}:4@1.5"))
    r.plans.put(demo_plan("good"))
    v = r.verdicts.wait(lambda v: v.plan_name == "good", "the verdict")
    assert v.approved
    # Every drive that still answers reports the stop (a silent one cannot say anything).
    answering = (lambda d: d.node_id != 4) if kind == "silence" else (lambda d: True)
    st = r.statuses.wait(lambda s: s.mode in ("estop", "fault") and all(
        d.state in ("QUICK STOP ACTIVE", "FAULT") for d in s.drives if answering(d)), "the drives to stop", timeout=60)
    assert st.plan == "good" and "r_shoulder_pitch" in st.reason, st.reason
    if kind == "block":
        # The twin saw it first (the drive's own following-error window is 6 deg, the twin's 3).
        assert st.mode == "estop" and st.reason.startswith("twin: r_shoulder_pitch"), st.reason
        w = r.watch.wait(lambda m: m.state == "diverged", "the twin's divergence")
        assert int(np.argmax(w.divergence_rad)) == 3 and max(w.divergence_rad) > w.tolerance_rad
        stopped = wait_until(lambda: r.can.first_quick_stop(w.feedback_unix_ns / 1e9), WAIT_S, "a quick stop on CAN")
        latency_ms = (stopped - w.feedback_unix_ns / 1e9) * 1000
        print(f"divergence past tolerance -> quick stop on CAN: {latency_ms:.1f} ms")
        assert latency_ms < 100.0


def test_mirror_poses_pass_the_same_gate(bus, start_service):
    """A shelf pose outside the limits, or one with an arm in the wheel's rim, is not forwarded: the
    drives hold with the twin's reason, and follow again once the poses pass."""
    from twin import foxglove as fx

    statuses, gates = Inbox(bus, topics.ACTUATOR_STATUS), Inbox(bus, topics.TWIN_GATE)
    can = CanTargets(bus)
    sim = start_service("services.sim")
    start_service("emulators.drives")
    act = start_service("services.actuator", "--mode", "mirror")
    sim.wait_for_output("sim: ready", timeout=STARTUP_S)
    act.wait_for_output("actuator: drives operation enabled", timeout=STARTUP_S)
    shelf = bus.publisher(topics.SHELF_JOINTS)
    wait_matched(shelf)
    pose = {"deg": [2.0, 0.0, 2.0, -2.0, 0.0, 2.0]}
    stop = threading.Event()

    def stream():   # the shelf at 100 Hz
        while not stop.wait(0.01):
            shelf.put(fx.joint_states(BHR_JOINTS, np.radians(pose["deg"]), time.time_ns()))

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    try:
        statuses.wait(lambda s: s.mode == "mirror", "the drives to follow the twin")
        for deg, why in (([2.0, 0.0, 70.0, -2.0, 0.0, 2.0], "l_elbow_pitch at 70.0 deg is outside"),
                         ([-20.0, -5.0, 10.0, -20.0, -5.0, 10.0], "touches rim")):
            pose["deg"] = deg
            gates.wait(lambda g: not g.open and why in g.reason, f"the twin's gate to close ({why})")
            st = statuses.wait(lambda s: s.mode == "hold" and why in s.reason, f"the drives to hold ({why})")
            assert st.reason.startswith("twin: "), st.reason
            n = can.count()
            wait_until(lambda: can.count() > n + 6 * 50, WAIT_S, "0.2 s more of CAN frames")
            held = can.targets(since=n + 6 * 25)   # braking done: the targets stand still
            assert all(len(t) == 1 for t in held.values()), f"the drives moved on a pose the twin held back: {held}"
            pose["deg"] = [2.0, 0.0, 2.0, -2.0, 0.0, 2.0]
            gates.wait(lambda g: g.open, "the gate to open again")
            statuses.wait(lambda s: s.mode == "mirror" and s.reason.startswith("following"), "the drives to follow again")
    finally:
        stop.set()
        th.join(2)
    assert act.stop() == 0 and sim.stop() == 0


def conducted_run(bus, start_service, zenoh_port, tmp_path, plan: tsc.Trajectory, *act_args: str):
    """The conductor, the shelf, the twin and the drives as real processes; this test is the learner
    (its liveliness token and its candidate, once the take is announced). The conductor's output."""
    from services.bus import Bus, make_config

    link = tmp_path / "shelf-link"
    start_service("emulators.shelf", "--link", str(link), "--lead-in", "0.5", "--at-end", "hold")
    start_service("services.shelf", "--port", str(link), "--demo-dir", str(tmp_path / "demos"))
    start_service("services.recorder", "--out", str(tmp_path / "run.mcap"))
    start_service("services.sim", "--no-mirror")
    start_service("emulators.drives")
    start_service("services.actuator", *act_args)
    with Bus.open("learner", make_config(port=zenoh_port)) as learner:
        demos = Inbox(learner, topics.DEMO)
        cond = start_service("services.launch.conductor", "--take-duration", "1", "--up-timeout", "60")
        demos.wait(lambda d: True, "the conductor's take", timeout=120)
        plans = learner.publisher(topics.PLAN_CANDIDATE)
        wait_matched(plans)
        plans.put(plan)
        assert cond.proc.wait(90) == 1, cond.output()[-3000:]
    return cond.output()


def test_a_rejected_plan_ends_the_run_non_zero_and_nothing_moves(bus, start_service, zenoh_port, tmp_path):
    can = CanTargets(bus)
    out = conducted_run(bus, start_service, zenoh_port, tmp_path, moved_to("palms_off", [0, 0, 40, 0, 0, 40]))
    assert "FAILED: the twin rejected plan 'palms_off'; no drive moved. Reasons: " in out, out[-3000:]
    assert "off the grips (l_l + l_r)" in out, out[-3000:]
    assert re.search(r"plan_verdict +REJECTED: task: ", out), out[-3000:]   # the summary says so too
    assert all(len(t) == 1 for t in can.targets().values()), "a drive moved"


def test_a_blocked_joint_ends_the_run_with_the_twins_reason(bus, start_service, zenoh_port, tmp_path):
    out = conducted_run(bus, start_service, zenoh_port, tmp_path, demo_plan("good"), "--drill", "block:4@1.5")
    assert "FAILED: the drives stopped during plan 'good' (estop): twin: r_shoulder_pitch" in out, out[-3000:]
    assert re.search(r"drives_stopped +estop: twin: r_shoulder_pitch", out), out[-3000:]
    assert re.search(r"plan_verdict +approved", out) and re.search(r"plan_gate +twin", out), out[-3000:]


def test_a_sharp_stop_the_drives_follow_closely_passes_a_path_they_cannot_follow_does_not():
    """A learned plan that runs into a joint limit stops there sharply: its set-points ask more than
    the drives' acceleration for a few milliseconds, and the actuator's own guard (played by the
    verifier) leaves the plan by a fraction of a degree: approved. Ten times as fast: rejected."""
    from twin.trajectory import resample
    from twin.plan_check import validate_plan as rule

    verifier = PlanVerifier(CFG, TASK, BHRConfig())
    demo = demo_plan("sharp")
    q = np.array([list(p.positions_rad) for p in demo.points])
    roll = np.concatenate([[0.0, -2.5], np.full(len(q) - 2, -5.0)])    # 20 deg/s into the -5 deg limit: ~600 deg/s²
    q[:, 4] = np.radians(roll)
    sharp = plan_of("sharp", [p.t_s for p in demo.points], q)
    sp = resample(rule(sharp, CFG.joint_names), np.zeros(6), CFG.cycle_s)
    acc = np.abs(np.diff(sp[:, 4], 2)) / CFG.cycle_s ** 2
    assert acc.max() > CFG.joints[4].max_acc, "the test plan must ask more than the drive's acceleration"
    v = verifier.verify(sharp).verdict
    assert next(c for c in v.checks if c.check == "drive_limits").passed, list(v.reasons)
    assert 0 < verifier.last_follow_error_rad < math.radians(1.0)
    fast = plan_of("fast", [p.t_s / 10 for p in demo.points], q)
    reasons = next(c for c in verifier.verify(fast).verdict.checks if c.check == "drive_limits").reasons
    assert any("the drives would leave the plan by" in r for r in reasons), list(reasons)


def test_a_plan_too_fast_for_the_drives_is_stretched_until_they_keep_every_limit():
    """The learner's retiming (twin.trajectory.stretch_for_limits, applied by keep_drive_limits before
    a plan is published): a path the drives can't follow at its tempo is played just slow enough that
    its set-points keep every velocity and acceleration limit, and the verifier then passes its
    drive_limits with nothing for the guard to do. A plan already within them keeps its times."""
    from learning.plan import keep_drive_limits
    from twin.plan_check import validate_plan as rule
    from twin.trajectory import limit_ratios, resample

    verifier = PlanVerifier(CFG, TASK, BHRConfig())
    demo = demo_plan("sharp")
    q = np.array([list(p.positions_rad) for p in demo.points])
    q[:, 4] = np.radians(np.concatenate([[0.0, -2.5], np.full(len(q) - 2, -5.0)]))
    fast = plan_of("fast", [p.t_s / 4 for p in demo.points], q)
    assert not next(c for c in verifier.verify(fast).verdict.checks if c.check == "drive_limits").passed
    duration = fast.points[-1].t_s
    k = keep_drive_limits(fast, CFG)
    # 20 deg/s into the limit at a quarter of the time asks ~10,000 deg/s^2 of 500: about sqrt(20) slower
    assert 3.0 < k < 6.0, k
    assert fast.points[-1].t_s == pytest.approx(duration * k) and fast.period_s == pytest.approx(0.125 * k)
    sp = resample(rule(fast, CFG.joint_names), np.zeros(6), CFG.cycle_s)
    rv, ra = limit_ratios(sp, CFG.cycle_s, CFG.vmax, CFG.amax)
    assert rv.max() <= 1.0 and ra.max() <= 1.0, (rv.max(), ra.max())
    assert ra.max() > 0.97, "the least stretch, not any: the worst cycle sits near the limit"
    v = verifier.verify(fast).verdict
    assert next(c for c in v.checks if c.check == "drive_limits").passed, list(v.reasons)
    assert verifier.last_follow_error_rad == 0.0
    good = demo_plan("good")
    before = [p.t_s for p in good.points]
    assert keep_drive_limits(good, CFG) == 1.0 and [p.t_s for p in good.points] == before


def test_the_learner_takes_an_actors_chatter_out_of_its_plan_and_keeps_its_ends():
    """A DDPG actor can learn to flip its action every step, and its rollout then zigzags by a degree
    or two every 0.125 s (one `make up` of ~20 did: stretched x5.3 to the drives' limits, 131 s, over
    the task's 120 s, and the twin refused it). The learner's plan_message takes the zigzag out
    (twin.trajectory.smooth_chatter) and keeps the path, its start pose and its end pose, so the plan
    plays at the rollout's tempo and the twin approves it; --raw-plan's smooth=False keeps the zigzag."""
    from learning.plan import keep_drive_limits, plan_message

    verifier = PlanVerifier(CFG, TASK, BHRConfig())
    path = np.array([list(p.positions_rad) for p in demo_plan("calm", 25.0, 201).points])
    zigzag = path.copy()
    zigzag[1:-1, 1] += np.radians(0.9) * (-1.0) ** np.arange(len(path) - 2)   # l_shoulder_roll, as in that run
    rollout = {"joints_rad": zigzag[1:].tolist()}                               # the env's joints after each step

    raw = plan_message(rollout, "raw", "test", 0.125, zigzag[0], smooth=False)
    assert np.array_equal([list(p.positions_rad) for p in raw.points], zigzag)
    assert keep_drive_limits(raw, CFG) > 2.0, "the zigzag alone asks over 4x the drives' acceleration"

    plan = plan_message(rollout, "smooth", "test", 0.125, zigzag[0])
    q = np.array([list(p.positions_rad) for p in plan.points])
    assert [p.t_s for p in plan.points] == pytest.approx(0.125 * np.arange(len(path)))
    assert np.array_equal(q[0], zigzag[0]) and np.array_equal(q[-1], zigzag[-1])
    # Off the demo's own path (what is left of the zigzag and what smoothing did to the path, together):
    # hundredths of a degree, and a quarter of the zigzag beside each kept end, where one neighbour is still.
    off = np.degrees(np.abs(q - path).max(axis=1))
    assert off[2:-2].max() < 0.05 and off.max() <= 0.9 / 4 + 1e-9, off
    assert keep_drive_limits(plan, CFG) == 1.0
    v = verifier.verify(plan).verdict
    assert v.approved, list(v.reasons)
