"""Actuator in-process: real canopen master + emulated CiA 402 drives on python-can's virtual
bus, with an independent sniffer bus on the same channel. Safety is checked from the frames
the sniffer saw, not from what the actuator says about itself."""
from __future__ import annotations

import logging
import math
import struct
import time
import uuid

import can
import numpy as np
import pytest
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas.gen import tsc_pb2 as tsc
from services.actuator import config as robot_config
from services.actuator.__main__ import BusSink
from services.actuator.emulator import DriveEmulator
from services.actuator.master import DriveMaster, FrameTap
from services.actuator.safety import PlanRejected
from services.actuator.streaming import ActuatorCore, StreamConfig

logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)
CFG = robot_config.load()
DT = CFG.cycle_s
IDS = [j.node_id for j in CFG.joints]
LO = np.array([CFG.to_counts(j.min_rad) for j in CFG.joints])
HI = np.array([CFG.to_counts(j.max_rad) for j in CFG.joints])
VMAX_COUNTS = np.array([j.max_vel * CFG.counts_per_rad * DT for j in CFG.joints])


class Sniffer(can.Listener):
    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self.notifier = can.Notifier(self.bus, [self], timeout=0.1)

    def on_message_received(self, msg):
        self.frames.append(msg)

    def close(self):
        self.notifier.stop()
        self.bus.shutdown()

    def targets(self) -> dict[int, list[tuple[float, int, int]]]:
        """node -> [(time, controlword, target counts)] from the RPDO1 frames on the wire."""
        out = {i: [] for i in IDS}
        for f in list(self.frames):
            if 0x201 <= f.arbitration_id <= 0x27F and f.arbitration_id - 0x200 in out:
                cw, tgt = struct.unpack_from("<Hi", f.data)
                out[f.arbitration_id - 0x200].append((f.timestamp, cw, tgt))
        return out


class RecSink:
    def __init__(self, forward=None):
        self.statuses: list[tsc.ActuatorStatus] = []
        self.said: list[tuple[float, str]] = []
        self.forward = forward

    def cycle(self, *a):
        if self.forward:
            self.forward.cycle(*a)

    def status(self, msg):
        self.statuses.append(msg)

    def say(self, level, text):
        self.said.append((time.monotonic(), text))

    def wait(self, pred, timeout=10.0, since: int | None = None):
        """A status matching pred among the latest few (or any after index `since`)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            recent = self.statuses[since:] if since is not None else self.statuses[-5:]
            for st in reversed(recent):
                if pred(st):
                    return st
            time.sleep(0.01)
        raise AssertionError(f"no such status within {timeout} s; last: {self.statuses[-1] if self.statuses else None}")


class Rig:
    def __init__(self, mode="plan", forward=None, watchdog_s=0.05):
        self.channel = f"test-{uuid.uuid4().hex[:8]}"
        self.emu = DriveEmulator(CFG, can.Bus(interface="virtual", channel=self.channel))
        self.sniffer = Sniffer(self.channel)
        self.master = DriveMaster(CFG, can.Bus(interface="virtual", channel=self.channel), FrameTap())
        self.sink = RecSink(forward)
        self.core = ActuatorCore(CFG, self.master, self.sink, StreamConfig(mode=mode, watchdog_s=watchdog_s),
                                 f"virtual:{self.channel}")
        self.core.start()

    def close(self):
        self.core.stop()
        self.emu.close()
        self.sniffer.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def sine_plan(name="sine", seconds=3.0, amp_deg=8.0):
    tr = tsc.Trajectory(name=name, joint_names=list(CFG.joint_names), period_s=0.125)
    for k in range(int(seconds / 0.125) + 1):
        t = k * 0.125
        # amplitude within 40 % of each joint's range: a plan the guard passes through unchanged
        tr.points.add(t_s=t, positions_rad=[min(math.radians(amp_deg), 0.4 * (CFG.joints[i].max_rad - CFG.joints[i].min_rad))
                                            * (1 - math.cos(2 * math.pi * t / seconds)) * (0.5 if i % 2 else -0.5)
                                            + (CFG.joints[i].min_rad + CFG.joints[i].max_rad) / 2
                                            for i in range(6)])
    return tr


def assert_safe(targets):
    """No set-point on the wire outside the limits or faster than the velocity limit."""
    n = 0
    for i, node in enumerate(IDS):
        t = np.array([x[2] for x in targets[node]])
        n += len(t)
        assert t.min() >= LO[i] and t.max() <= HI[i], f"node {node}: set-point outside limits"
        step = np.abs(np.diff(t))
        assert step.max() <= VMAX_COUNTS[i] + 1.0, f"node {node}: set-point step {step.max()} > {VMAX_COUNTS[i]}"
    return n


def test_six_drives_enable_and_follow_a_plan(rig):
    assert rig.master.states() == ["OPERATION ENABLED"] * 6
    plan = sine_plan(seconds=2.0)
    rig.core.submit_plan(plan)
    done = rig.sink.wait(lambda s: s.mode == "done", timeout=15)
    assert done.reason == "plan sine finished" and done.plan_to_first_setpoint_ms > 0
    time.sleep(0.1)
    # From the wire: actual (TPDO after SYNC k) vs the target latched at SYNC k
    # (the last RPDO before it). First-order motor, time constant tau: steady lag of a ramp
    # moving r counts per cycle is r (1 - a) / a with a = 1 - exp(-dt / tau).
    # The n-th TPDO of a drive answers the n-th SYNC (the drives are operational before the
    # first SYNC); the sniffer may see it after later SYNCs when the emulator thread lags.
    a = 1 - math.exp(-DT / CFG.motor_time_constant_s)
    latched_at_sync = {n: [] for n in IDS}
    actuals = {n: [] for n in IDS}
    last_rpdo = {n: None for n in IDS}
    rates = {n: [] for n in IDS}
    for f in list(rig.sniffer.frames):
        cid = f.arbitration_id
        if cid == 0x80:
            for n in IDS:
                latched_at_sync[n].append(last_rpdo[n])
        elif cid - 0x200 in last_rpdo:
            tgt = struct.unpack_from("<Hi", f.data)[1]
            if last_rpdo[cid - 0x200] is not None:
                rates[cid - 0x200].append(abs(tgt - last_rpdo[cid - 0x200]))
            last_rpdo[cid - 0x200] = tgt
        elif cid - 0x180 in actuals:
            actuals[cid - 0x180].append(struct.unpack_from("<Hi", f.data)[1])
    worst = {}
    for n in IDS:
        pairs = [(l, x) for l, x in zip(latched_at_sync[n], actuals[n]) if l is not None]
        assert len(pairs) > 400
        worst[n] = max(abs(l - x) for l, x in pairs)
    for n in IDS:
        expected = max(rates[n]) * (1 - a) / a
        assert worst[n] <= 1.15 * expected + 5, f"node {n}: following error {worst[n]} > model's {expected}"
    assert max(max(r) for r in rates.values()) > 100, "the plan did not move the drives"
    # Reported tracking error against the plan, same model bound (in rad).
    bound = max(max(r) for r in rates.values()) * (1 - a) / a / CFG.counts_per_rad
    assert 0 < done.tracking_error_max_rad <= 1.5 * bound + 1e-4
    assert all(0 < d.following_error_max_rad <= 1.5 * bound + 1e-4 for d in done.drives)
    goal = plan.points[-1].positions_rad
    rig.sink.wait(lambda s: np.allclose([d.position_rad for d in s.drives], goal, atol=2e-3))
    assert_safe(rig.sniffer.targets())


def test_bad_plans_are_rejected_before_anything_moves(rig):
    cases = {
        "nan": lambda tr: tr.points[3].positions_rad.__setitem__(2, float("nan")),
        "inf time": lambda tr: setattr(tr.points[2], "t_s", float("inf")),
        "reversed": lambda tr: setattr(tr.points[4], "t_s", 0.0),
        "unknown": lambda tr: tr.joint_names.__setitem__(0, "tail"),
        "short": lambda tr: tr.points[1].positions_rad.pop(),
    }
    before = len(rig.sniffer.targets()[1])
    for why, spoil in cases.items():
        tr = sine_plan(name=why)
        spoil(tr)
        with pytest.raises(PlanRejected):
            rig.core.submit_plan(tr)
    st = rig.sink.wait(lambda s: s.plans_rejected == len(cases))
    assert "not increasing" in st.last_rejection or "positions" in st.last_rejection
    time.sleep(0.2)
    t = rig.sniffer.targets()
    assert len(t[1]) > before                      # still cycling...
    for i, n in enumerate(IDS):                    # ...but nothing moved
        assert len({x[2] for x in t[n]}) == 1


def test_adversarial_plans_and_stream_cuts_stay_within_limits():
    """>= 1000 adversarial plans and mirror-stream events; set-points checked on the wire."""
    rng = np.random.default_rng(6)
    events = 0
    r = Rig(mode="plan")
    try:
        kinds = ["nan", "inf", "reversed", "unknown", "out_of_range", "jumps", "one_point", "dup_time", "ok"]
        for k in range(700):
            kind = kinds[k % len(kinds)]
            n = int(rng.integers(1, 12)) if kind != "one_point" else 1
            t = np.cumsum(rng.uniform(0.01, 0.2, n))
            q = rng.uniform(-0.5, 1.2, (n, 6))
            if kind == "out_of_range":
                q = rng.uniform(-10, 10, (n, 6))
            if kind == "jumps":
                q = np.where(np.arange(n)[:, None] % 2, 1.2, -0.5) * np.ones((n, 6))
            if kind == "nan":
                q[rng.integers(n), rng.integers(6)] = np.nan
            if kind == "inf":
                t[rng.integers(n)] = np.inf
            if kind == "reversed":
                t = t[::-1].copy() if n > 1 else np.array([np.nan])
            if kind == "dup_time" and n > 1:
                t[1] = t[0]
            names = list(CFG.joint_names) if kind != "unknown" else ["l_shoulder_pitch", "wheel", *CFG.joint_names[2:]]
            tr = tsc.Trajectory(name=f"adv{k}", joint_names=names)
            for ti, qi in zip(t, q):
                tr.points.add(t_s=float(ti), positions_rad=[float(x) for x in qi])
            try:
                r.core.submit_plan(tr)
            except PlanRejected:
                pass
            events += 1
            time.sleep(float(rng.uniform(0, 0.006)))
        time.sleep(0.3)
        assert r.core.plans_rejected >= 300
        n_plan = assert_safe(r.sniffer.targets())
    finally:
        r.close()

    m = Rig(mode="mirror")
    holds, resumes = [], []
    try:
        pos = np.zeros(6)
        last_valid = 0.0
        for k in range(400):
            msg = JointStates()
            kind = k % 8
            if kind == 0:
                pos = rng.uniform(-1, 2, 6)         # a jump, partly out of range
            else:
                pos = pos + rng.normal(0, 0.02, 6)
            if kind == 3:
                pos_send = pos.copy()
                pos_send[int(rng.integers(6))] = np.nan
            else:
                pos_send = pos
            for name, x in zip(CFG.joint_names, pos_send):
                msg.joints.append(JointState(name=name, position=float(x)))
            stamp = time.time_ns() - (int(0.5e9) if kind == 5 else 0)   # kind 5: stale
            try:
                m.core.mirror_sample(msg, stamp)
                last_valid = time.monotonic()
                if len(resumes) < len(holds):
                    resumes.append(last_valid)
            except PlanRejected:
                pass
            events += 1
            if k % 40 == 39:                          # a stream cut
                time.sleep(0.25)
                holds.append(last_valid)
                events += 1
            elif k % 100 == 50:                       # the source dies, then comes back
                m.core.set_source_alive(False)
                time.sleep(0.1)
                m.core.set_source_alive(True)
                events += 1
            else:
                time.sleep(0.01)
        time.sleep(0.2)
        assert m.core.samples_rejected >= 90
        n_mirror = assert_safe(m.sniffer.targets())
        # Watchdog: the hold is decided at the first cycle start past 50 ms of silence, so
        # within 50 ms + one cycle of the last valid sample, plus that cycle's own lateness.
        silent_holds = [e for e in m.core.hold_events if e[3]]
        assert len(silent_holds) >= len(holds)
        for decided, last_rx, late, _ in silent_holds:
            assert decided - last_rx <= 0.050 + DT + late + 0.001, (decided - last_rx, late)
        hold_times = [t for t, text in m.sink.said if text.startswith("actuator: hold: mirror stream silent")]
        # ... and, from the wire: once braked (v/a = 0.12 s = 30 cycles), set-points stay put
        # until the stream resumes.
        targets = m.sniffer.targets()
        wall_minus_mono = time.time() - time.monotonic()
        brake_cycles = int(math.ceil(max(j.max_vel / j.max_acc for j in CFG.joints) / DT)) + 2
        checked = 0
        for t_last, t_resume in zip(holds, resumes):
            h = min(h for h in hold_times if h >= t_last) + wall_minus_mono
            for n in IDS:
                stamps = [x[0] for x in targets[n]]
                i0 = next(i for i, t in enumerate(stamps) if t >= h)
                i1 = next((i for i, t in enumerate(stamps) if t >= t_resume + wall_minus_mono), len(stamps))
                seg = [x[2] for x in targets[n][i0 + brake_cycles:i1]]
                assert len(set(seg)) <= 1, f"node {n} still moving while held: {seg[:5]}..."
                checked += len(seg)
        assert checked > 300
        assert m.core.watchdog_holds >= len(holds)
    finally:
        m.close()
    assert events >= 1000
    assert n_plan + n_mirror > 10000


def test_estop_and_drive_fault_stop_every_drive(rig):
    rig.core.submit_plan(sine_plan(seconds=4.0))
    rig.sink.wait(lambda s: s.mode == "plan")
    rig.core.estop(True, "test button")
    st = rig.sink.wait(lambda s: all(d.state == "QUICK STOP ACTIVE" for d in s.drives))
    assert st.mode == "estop" and st.estop and st.reason == "test button"
    cws = {n: [x[1] for x in v] for n, v in rig.sniffer.targets().items()}
    assert all(0x0002 in c for c in cws.values())          # quick stop on the wire, every drive
    with pytest.raises(PlanRejected):
        rig.core.submit_plan(sine_plan())
    rig.core.estop(False)
    rig.sink.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))

    rig.core.submit_plan(sine_plan(seconds=4.0))
    rig.sink.wait(lambda s: s.mode == "plan")
    rig.emu.drives[3].fault(0x2310)
    st = rig.sink.wait(lambda s: s.mode == "fault" and
                       sum(d.state == "QUICK STOP ACTIVE" for d in s.drives) == 5)
    assert "drive 3 (l_elbow_pitch)" in st.reason and "0x2310" in st.reason
    bad = [d for d in st.drives if d.fault]
    assert [d.node_id for d in bad] == [3] and bad[0].error_code == 0x2310
    assert any(f.arbitration_id == 0x83 for f in rig.sniffer.frames)   # the EMCY
    rig.core.estop(False, "fault cleared")
    rig.sink.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    assert_safe(rig.sniffer.targets())     # stopping and re-enabling made no jumps either


def test_every_can_frame_is_published(bus):
    got: list[tsc.CanFrames] = []
    bus.subscribe("tsc/can/frames", lambda msg, meta: got.append(msg))
    r = Rig(forward=BusSink(bus, CFG.joint_names, "virtual:test"))
    try:
        r.core.submit_plan(sine_plan(seconds=0.5))
        r.sink.wait(lambda s: s.mode == "done")
        r.core.halt()
        time.sleep(0.5)
        wire = sorted((f.arbitration_id, bytes(f.data)) for f in r.sniffer.frames)
        published = sorted((f.arbitration_id, bytes(f.data)) for b in got for f in b.frames)
        assert len(wire) > 1000
        assert published == wire
        tx = sum(not f.is_rx for b in got for f in b.frames)
        assert tx == r.master.tap.sent and tx > 0
        assert any(f.arbitration_id == 0x603 for b in got for f in b.frames)   # bring-up SDO too
    finally:
        r.close()


def sdo_write(bus: can.BusABC, node: int, index: int, sub: int, value: int, size: int) -> None:
    """Expedited SDO download from outside the master (as a service tool on the bus would)."""
    cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    data = struct.pack("<BHB", cmd, index, sub) + value.to_bytes(size, "little", signed=value < 0).ljust(4, b"\0")
    bus.send(can.Message(arbitration_id=0x600 + node, data=data, is_extended_id=False))


def test_drive_limit_and_following_error_faults_come_as_emcy(rig):
    # The drive's own limit (0x607D) narrowed under the master: the next target is outside it.
    sdo_write(rig.sniffer.bus, 2, 0x607D, 2, -1000, 4)
    st = rig.sink.wait(lambda s: s.mode == "fault")
    assert "drive 2 (l_shoulder_roll) fault 0x8612" in st.reason
    assert any(f.arbitration_id == 0x82 and f.data[:2] == b"\x12\x86" for f in rig.sniffer.frames)
    sdo_write(rig.sniffer.bus, 2, 0x607D, 2, 2**31 - 1, 4)
    rig.core.estop(False, "limit restored")
    rig.sink.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    # A following-error window of 1 count with no time-out: the first motion trips it.
    sdo_write(rig.sniffer.bus, 6, 0x6066, 0, 0, 2)
    sdo_write(rig.sniffer.bus, 6, 0x6065, 0, 1, 4)
    time.sleep(0.05)
    mark = len(rig.sink.statuses)
    rig.core.submit_plan(sine_plan(seconds=1.0))
    st = rig.sink.wait(lambda s: s.mode == "fault", since=mark)
    assert "drive 6 (r_elbow_pitch) fault 0x8611 following error" in st.reason
    st = rig.sink.wait(lambda s: sum(d.state == "QUICK STOP ACTIVE" for d in s.drives) == 5)
    assert [d.node_id for d in st.drives if d.fault] == [6] and st.drives[5].error_code == 0x8611


def test_mirror_of_an_8_hz_twin_moves_smoothly():
    """The twin publishes at 8 Hz: between samples the set-point keeps moving (interpolated),
    it doesn't dash to each sample and stop. Watchdog widened to suit the 125 ms spacing."""
    m = Rig(mode="mirror", watchdog_s=0.3)
    try:
        t0 = time.monotonic()
        for k in range(17):
            x = math.radians(0.5) * k                    # 4 deg/s on every joint
            msg = JointStates()
            for name in CFG.joint_names:
                msg.joints.append(JointState(name=name, position=x))
            m.core.mirror_sample(msg, time.time_ns())
            time.sleep(max(0.0, t0 + (k + 1) * 0.125 - time.monotonic()))
        targets = m.sniffer.targets()[1]
        pts = np.array([x[2] for x in targets])
        steps = np.diff(pts)
        moving = np.flatnonzero(steps)
        seg = steps[moving[0] + 40:moving[-1] - 40]      # steady part, past the first interval
        assert len(seg) > 200
        # Dashing to each sample at the velocity limit and waiting would stall ~85 % of the
        # cycles; the margin left is for this shared machine's hiccups delaying samples.
        stalled = float(np.mean(seg == 0))
        assert stalled < 0.35, f"set-point stalls in {stalled:.0%} of the cycles between samples"
        expected = math.radians(4.0) * CFG.counts_per_rad * DT
        assert abs(np.median(seg) - expected) < 0.4 * expected, (np.median(seg), expected)
        assert m.core.watchdog_holds <= 1   # one 300 ms stall of this shared machine is possible
    finally:
        m.close()


def test_bring_up_names_the_drive_that_does_not_answer():
    from services.actuator.master import BringUpError
    master = DriveMaster(CFG, can.Bus(interface="virtual", channel=f"empty-{uuid.uuid4().hex[:6]}"), FrameTap())
    try:
        with pytest.raises(BringUpError, match=r"drive 1 \(l_shoulder_pitch\) does not answer SDO"):
            master.configure()
    finally:
        master.network.disconnect()
