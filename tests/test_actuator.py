"""Actuator in-process: real canopen master + emulated CiA 402 drives on python-can's virtual
bus, with an independent sniffer bus on the same channel. Safety is checked from the frames
the sniffer saw, not from what the actuator says about itself."""
from __future__ import annotations

import contextlib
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
from services.actuator.__main__ import BusSink
from emulators.drives import DriveEmulator
from services.actuator.master import DriveMaster, FrameTap
from services.actuator.safety import MAX_PLAN_DURATION_S, MAX_PLAN_POINTS, PlanRejected
from services.actuator.streaming import ActuatorCore, DriveWatch, StreamConfig
from conftest import wait_until
from twin import robot_config

logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)
CFG = robot_config.load()
DT = CFG.cycle_s
IDS = [j.node_id for j in CFG.joints]
LO = np.array([CFG.to_counts(j.min_rad) for j in CFG.joints])
HI = np.array([CFG.to_counts(j.max_rad) for j in CFG.joints])
VMAX_COUNTS = np.array([j.max_vel * CFG.counts_per_rad * DT for j in CFG.joints])
AMAX_COUNTS = np.array([j.max_acc * CFG.counts_per_rad * DT * DT for j in CFG.joints])   # per cycle^2


class Sniffer(can.Listener):
    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.frames: list[can.Message] = []
        self.syncs = 0
        self.notifier = can.Notifier(self.bus, [self], timeout=0.1)

    def on_message_received(self, msg):
        self.frames.append(msg)
        if msg.arbitration_id == 0x80:
            self.syncs += 1

    def wait_syncs(self, n: int, timeout: float = 20.0) -> None:
        """Until n more SYNCs (cycles) have crossed the wire: the frames of the cycles before are in."""
        target = self.syncs + n
        wait_until(lambda: self.syncs >= target, timeout, f"{n} more SYNCs on the wire")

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
        self.reported: list[can.Message] = []   # every frame the actuator reports (tsc/can/frames)

    def cycle(self, *a):
        self.reported.extend(a[3])
        if self.forward:
            self.forward.cycle(*a)

    def status(self, msg):
        self.statuses.append(msg)

    def say(self, level, text):
        self.said.append((time.monotonic(), text))

    def wait(self, pred, timeout=30.0, since: int | None = None):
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
    def __init__(self, mode="plan", forward=None, watchdog_s=0.05, paced=True, **stream):
        self.channel = f"test-{uuid.uuid4().hex[:8]}"
        self.emu = DriveEmulator(CFG, can.Bus(interface="virtual", channel=self.channel))
        self.sniffer = Sniffer(self.channel)
        self.master = DriveMaster(CFG, can.Bus(interface="virtual", channel=self.channel), FrameTap())
        self.sink = RecSink(forward)
        self.core = ActuatorCore(CFG, self.master, self.sink, StreamConfig(mode=mode, watchdog_s=watchdog_s, **stream),
                                 f"virtual:{self.channel}", in_process=self.emu if paced else None)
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


def assert_safe(targets, following: bool = False):
    """No set-point on the wire outside the limits, and no two consecutive ones of a drive
    further apart than the velocity limit allows in one cycle (+1 count: each target is rounded
    to counts). following=True (the drives followed throughout: no e-stop or fault in the
    sequence) checks the acceleration limit on every three consecutive targets as well (+2 counts)."""
    n = 0
    for i, node in enumerate(IDS):
        t = np.array([x[2] for x in targets[node]])
        n += len(t)
        assert t.min() >= LO[i] and t.max() <= HI[i], f"node {node}: set-point outside limits"
        step = np.abs(np.diff(t))
        k = int(step.argmax())
        assert step.max() <= VMAX_COUNTS[i] + 1.0, \
            f"node {node}: targets {t[k]} -> {t[k + 1]}: step {step.max()} > {VMAX_COUNTS[i]:.1f} counts"
        if following:
            acc = np.abs(np.diff(t, 2))
            k = int(acc.argmax())
            assert acc.max() <= AMAX_COUNTS[i] + 2.0, \
                f"node {node}: targets {t[k:k + 3]}: second difference {acc.max()} > {AMAX_COUNTS[i]:.1f} counts"
    return n


def test_six_drives_enable_and_follow_a_plan(rig):
    assert rig.master.states() == ["OPERATION ENABLED"] * 6
    plan = sine_plan(seconds=2.0)
    rig.core.submit_plan(plan)
    done = rig.sink.wait(lambda s: s.mode == "done", timeout=40)
    assert done.reason == "plan sine finished" and done.plan_to_first_setpoint_ms > 0
    rig.sniffer.wait_syncs(25)      # the drives' answers to the plan's last SYNCs are in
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
    assert_safe(rig.sniffer.targets(), following=True)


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
    rig.sniffer.wait_syncs(50)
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
        r.sniffer.wait_syncs(75)
        assert r.core.player.rejected >= 300
        n_plan = assert_safe(r.sniffer.targets())
    finally:
        r.close()

    m = Rig(mode="mirror")
    holds, resumes = [], []
    # (monotonic, wall - monotonic) through the run: the frames are stamped by the wall clock, the
    # holds by the monotonic one, so each cut is placed with the offset of its own moment. With one
    # offset taken at the end, this test failed 9 loop runs in a row (half an hour, then passing
    # again) with every cut's segment running into the resumed motion: what a wall clock being
    # adjusted during the run does, since that moves the offset.
    clock: list[tuple[float, float]] = []

    def to_wall(t_mono: float) -> float:
        i = min(range(len(clock)), key=lambda j: abs(clock[j][0] - t_mono))
        return t_mono + clock[i][1]

    try:
        pos = np.zeros(6)
        last_valid = 0.0
        for k in range(400):
            mono = time.monotonic()
            clock.append((mono, time.time() - mono))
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
            if k % 40 == 39:                          # a stream cut of 90 cycles (>= 0.36 s, in cycles
                m.sniffer.wait_syncs(90)              # so that a starved host still holds long enough)
                holds.append(last_valid)
                events += 1
            elif k % 100 == 50:                       # the source dies, then comes back
                m.core.set_source_alive(False)
                time.sleep(0.1)
                m.core.set_source_alive(True)
                events += 1
            else:
                time.sleep(0.01)
        m.sniffer.wait_syncs(50)
        assert m.core.mirror.samples_rejected >= 90
        n_mirror = assert_safe(m.sniffer.targets())
        # Watchdog: the hold is decided at the first cycle start past 50 ms of silence, so
        # within 50 ms + one cycle of the last valid sample, plus that cycle's own lateness.
        # (every cut either holds the drives or finds them held already: checked per cut below)
        silent_holds = [e for e in m.core.mirror.hold_events if e[3]]
        assert silent_holds
        for decided, last_rx, late, _ in silent_holds:
            assert decided - last_rx <= 0.050 + DT + late + 0.001, (decided - last_rx, late)
        hold_times = [t for t, text in m.sink.said if text.startswith("actuator: hold:")]
        # ... and, from the wire: once braked (v/a = 0.12 s = 30 cycles), set-points stay put
        # until the stream resumes.
        targets = m.sniffer.targets()
        brake_cycles = int(math.ceil(max(j.max_vel / j.max_acc for j in CFG.joints) / DT)) + 2
        checked = 0
        for t_last, t_resume in zip(holds, resumes):
            # the hold this cut caused; or, if a hiccup just before it had already held the
            # drives (no new hold then), that earlier one
            after = [h for h in hold_times if h >= t_last]
            h = to_wall(min(after) if after else max(h for h in hold_times if h < t_last))
            resumed = to_wall(t_resume)
            for n in IDS:
                stamps = [x[0] for x in targets[n]]
                i0 = next(i for i, t in enumerate(stamps) if t >= h)
                i1 = next((i for i, t in enumerate(stamps) if t >= resumed), len(stamps))
                seg = [x[2] for x in targets[n][i0 + brake_cycles:i1]]
                assert len(set(seg)) <= 1, f"node {n} still moving while held: {seg[:5]}..."
                checked += len(seg)
        assert checked > 300
        assert m.core.mirror.holds >= len(holds)
    finally:
        m.close()
    assert events >= 1000
    assert n_plan + n_mirror > 8000      # ~15000 on a quiet host; the cuts alone are 5400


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
        n_wire = len(r.sniffer.frames)   # no SYNC after halt(), so nothing more on the wire
        wait_until(lambda: sum(len(b.frames) for b in got) >= n_wire, 20, f"{n_wire} frames published")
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
    drive6 = rig.emu.drives[6].node
    wait_until(lambda: int.from_bytes(drive6.get_data(0x6065, 0), "little") == 1, 20, "drive 6 took the new window")
    mark = len(rig.sink.statuses)
    rig.core.submit_plan(sine_plan(seconds=1.0))
    st = rig.sink.wait(lambda s: s.mode == "fault", since=mark)
    assert "drive 6 (r_elbow_pitch) fault 0x8611 following error" in st.reason
    st = rig.sink.wait(lambda s: sum(d.state == "QUICK STOP ACTIVE" for d in s.drives) == 5)
    assert [d.node_id for d in st.drives if d.fault] == [6] and st.drives[5].error_code == 0x8611


def test_a_mirror_sample_is_aged_in_bus_time_both_ways_and_not_at_all_without_a_measured_clock():
    """The watchdog's age is bus time against bus time (services/clock.py): a sample stamped more than
    the watchdog ahead of this clock is no fresher for it (a clock ahead would pass stale samples), and
    while the two clocks cannot be compared (clock_why) no sample counts, however it is stamped."""
    m = Rig(mode="mirror")
    try:
        msg = JointStates()
        for name in CFG.joint_names:
            msg.joints.append(JointState(name=name, position=0.0))
        now = time.time_ns()
        m.core.mirror_sample(msg, now)                         # fresh: followed
        with pytest.raises(PlanRejected, match="stale joint sample"):
            m.core.mirror_sample(msg, now - int(0.2e9))
        with pytest.raises(PlanRejected, match="ms ahead of this clock"):
            m.core.mirror_sample(msg, now + int(0.2e9))
        with pytest.raises(PlanRejected, match="its age cannot be told: sim's clock is unmeasured"):
            m.core.mirror_sample(msg, time.time_ns(), clock_why="sim's clock is unmeasured")
        assert m.core.mirror.samples_rejected == 3
    finally:
        m.close()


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
        stamps = np.array([x[0] for x in targets])
        steps = np.diff(pts)
        moving = np.flatnonzero(steps)
        # steady part: from 0.2 s after the first movement to 0.2 s before the last (past the
        # first sample interval; in seconds, since a loaded host runs fewer cycles a second)
        first, last = stamps[moving[0]], stamps[moving[-1]]
        keep = np.flatnonzero((stamps[1:] >= first + 0.2) & (stamps[1:] <= last - 0.2))
        part = slice(keep[0], keep[-1] + 1)
        seg = steps[part]
        assert len(seg) > 50             # ~420 cycles on a quiet host
        # Dashing to each sample at the velocity limit and waiting would stall ~85 % of the
        # cycles; the margin left is for this shared machine's hiccups delaying samples.
        stalled = float(np.mean(seg == 0))
        assert stalled < 0.35, f"set-point stalls in {stalled:.0%} of the cycles between samples"
        # The interpolation runs on the wall clock, so its speed is per second, not per cycle
        # (a loaded host runs fewer, longer cycles): median of step / time between the frames.
        dt = np.diff(stamps)[part]
        speed = np.median(seg[dt > 0] / dt[dt > 0])
        expected = math.radians(4.0) * CFG.counts_per_rad
        assert abs(speed - expected) < 0.4 * expected, (speed, expected)
        assert m.core.mirror.holds <= 1   # one 300 ms stall of this shared machine is possible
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


# ---- refused plans, pre-emption, unnamed joints ------------------------------------------

def _dense_plan_bytes(name: str, points: int, dt: float) -> bytes:
    """A valid Trajectory of `points` points, dt apart, serialised without a Python loop per
    point (tsc.Trajectory field 4 = TrajectoryPoint{1: t_s double, 2: packed positions})."""
    pt = np.dtype([("tag", "u1"), ("len", "u1"), ("t_tag", "u1"), ("t", "<f8"),
                   ("q_tag", "u1"), ("q_len", "u1"), ("q", "<f8", (6,))])
    a = np.zeros(points, dtype=pt)
    a["tag"], a["len"], a["t_tag"], a["q_tag"], a["q_len"] = 0x22, pt.itemsize - 2, 0x09, 0x12, 48
    a["t"] = np.arange(points) * dt
    head = tsc.Trajectory(name=name, joint_names=list(CFG.joint_names)).SerializeToString()
    return head + a.tobytes()


def test_duplicate_joints_too_many_points_and_too_long_plans_are_refused(rig):
    dup = sine_plan(name="dup")
    dup.joint_names[3] = dup.joint_names[0]
    crowded = tsc.Trajectory.FromString(_dense_plan_bytes("crowded", MAX_PLAN_POINTS + 1, 1e-3))
    assert len(crowded.points) == MAX_PLAN_POINTS + 1 and crowded.points[-1].t_s < MAX_PLAN_DURATION_S
    long_ = tsc.Trajectory(name="long", joint_names=list(CFG.joint_names))
    long_.points.add(t_s=0.0, positions_rad=[0.0] * 6)
    long_.points.add(t_s=MAX_PLAN_DURATION_S + 1.0, positions_rad=[0.01] * 6)
    before = rig.sniffer.syncs
    for plan, why in ((dup, "duplicate joint names"), (crowded, f"more than {MAX_PLAN_POINTS}"),
                      (long_, f"more than {MAX_PLAN_DURATION_S:.0f} s")):
        with pytest.raises(PlanRejected, match=why):
            rig.core.submit_plan(plan)
        st = rig.sink.wait(lambda s: s.last_rejection.startswith(f"plan {plan.name}:"))
        assert why in st.last_rejection and st.mode == "idle"
    assert rig.sink.statuses[-1].plans_rejected == 3
    rig.sniffer.wait_syncs(50)
    t = rig.sniffer.targets()
    assert rig.sniffer.syncs > before
    assert all(len({x[2] for x in t[n]}) == 1 for n in IDS), "a refused plan moved a drive"


def _goal_plan(name: str, goal: dict[str, float], seconds: float) -> tsc.Trajectory:
    """Straight from 0 to `goal` (only the joints named) in `seconds`."""
    tr = tsc.Trajectory(name=name, joint_names=list(goal), period_s=0.125)
    for k in range(int(seconds / 0.125) + 1):
        s = k * 0.125 / seconds
        tr.points.add(t_s=k * 0.125, positions_rad=[s * x for x in goal.values()])
    return tr


def test_a_new_plan_pre_empts_the_one_playing(rig):
    slow = _goal_plan("slow", {n: math.radians(8) for n in CFG.joint_names}, seconds=4.0)
    rig.core.submit_plan(slow)
    rig.sink.wait(lambda s: s.mode == "plan" and s.plan == "slow")
    goal = {n: math.radians(-3) for n in CFG.joint_names}
    rig.core.submit_plan(_goal_plan("quick", goal, seconds=0.5))
    done = rig.sink.wait(lambda s: s.mode == "done", timeout=40, since=0)
    assert done.plan == "quick" and done.plans_done == 1, "the first plan played on to its end"
    assert not any(text.startswith("actuator: plan slow finished") for _, text in rig.sink.said)
    assert any(s.mode == "ramp" and s.plan == "quick" for s in rig.sink.statuses)
    end = CFG.to_counts(math.radians(-3))
    wait_until(lambda: all(abs(v[-1][2] - end) <= 1 for v in rig.sniffer.targets().values()), 30,
               "every drive's target at the new plan's last point")
    rig.sink.wait(lambda s: np.allclose([d.position_rad for d in s.drives], list(goal.values()), atol=2e-3))
    t = rig.sniffer.targets()
    assert_safe(t, following=True)     # the switch from one plan to the next made no jump


def test_joints_a_plan_does_not_name_hold_their_position(rig):
    pose = {j.name: 0.5 * (j.min_rad + j.max_rad) + math.radians(2) for j in CFG.joints}
    rig.core.submit_plan(_goal_plan("pose", pose, seconds=1.0))
    rig.sink.wait(lambda s: s.mode == "done" and s.plan == "pose", timeout=40)
    rig.sniffer.wait_syncs(10)
    mark = {n: len(v) for n, v in rig.sniffer.targets().items()}
    elbows = {"l_elbow_pitch": math.radians(40), "r_elbow_pitch": math.radians(5)}
    sub = tsc.Trajectory(name="elbows", joint_names=list(elbows))
    sub.points.add(t_s=0.0, positions_rad=[pose[n] for n in elbows])
    sub.points.add(t_s=1.0, positions_rad=list(elbows.values()))
    rig.core.submit_plan(sub)
    rig.sink.wait(lambda s: s.mode == "done" and s.plan == "elbows", timeout=40)
    ends = {CFG.joints[CFG.joint_names.index(n)].node_id: CFG.to_counts(x) for n, x in elbows.items()}
    # The two-point plan stops dead at its end, so the guard brakes past it under max_acc and comes
    # back: a target passing through the end is not there yet. Settled = the last 25 cycles (100 ms) on it.
    wait_until(lambda: all(len(x := rig.sniffer.targets()[n]) > 25 and all(abs(v[2] - c) <= 1 for v in x[-25:])
                           for n, c in ends.items()), 30, "the elbows' targets settled at the plan's last point")
    t = rig.sniffer.targets()
    for j in CFG.joints:
        seg = [x[2] for x in t[j.node_id][mark[j.node_id]:]]
        assert len(seg) > 250
        if j.name in elbows:
            assert abs(seg[-1] - CFG.to_counts(elbows[j.name])) <= 1, j.name
        else:
            assert set(seg) == {CFG.to_counts(pose[j.name])}, f"{j.name} moved though the plan does not name it"
    assert_safe(t, following=True)


# ---- the drives' faults, and the loop's own ----------------------------------------------

def _quick_stopped_on_wire(rig, after: int, nodes) -> bool:
    """Each of `nodes` was sent controlword 0x0002 and answered QUICK STOP ACTIVE, after frame `after`."""
    cw, state = set(), set()
    for f in list(rig.sniffer.frames)[after:]:
        cid = f.arbitration_id
        if cid - 0x200 in nodes and struct.unpack_from("<H", f.data)[0] == 0x0002:
            cw.add(cid - 0x200)
        elif cid - 0x180 in nodes and struct.unpack_from("<H", f.data)[0] & 0x6F == 0x07:
            state.add(cid - 0x180)
    return cw == state == set(nodes)


def test_a_silent_drive_faults_and_the_others_quick_stop(rig):
    rig.core.submit_plan(sine_plan(seconds=4.0))
    rig.sink.wait(lambda s: s.mode == "plan")
    mark = len(rig.sniffer.frames)
    # NMT stop to drive 4, as a tool on the bus would send it: it stops answering SYNC (no TPDO)
    rig.sniffer.bus.send(can.Message(arbitration_id=0x000, data=[0x02, 4], is_extended_id=False))
    st = rig.sink.wait(lambda s: s.mode == "fault", since=0)
    assert st.reason == f"drive 4 (r_shoulder_pitch) silent: no TPDO for {StreamConfig.drive_silence_cycles} cycles"
    others = [n for n in IDS if n != 4]
    wait_until(lambda: _quick_stopped_on_wire(rig, mark, others), 20, "every other drive quick-stopped")
    # not before the silence was long enough: SYNCs since the NMT stop, up to the fault's quick stop
    first_qs = next(i for i, f in enumerate(rig.sniffer.frames) if i >= mark and f.arbitration_id == 0x201
                    and struct.unpack_from("<H", f.data)[0] == 0x0002)
    assert sum(f.arbitration_id == 0x80 for f in rig.sniffer.frames[mark:first_qs]) > StreamConfig.drive_silence_cycles
    rig.sniffer.bus.send(can.Message(arbitration_id=0x000, data=[0x01, 4], is_extended_id=False))
    rig.core.estop(False, "drive 4 back")
    rig.sink.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    assert_safe(rig.sniffer.targets())


@contextlib.contextmanager
def emulator_stalled(emu: DriveEmulator, answered: int = 0):
    """The emulated drives' thread stuck, as a starved host leaves it: its next SYNC waits on the
    lock of the drive after the first `answered` (those answer it: a stall mid-sweep), so no more
    drives answer until the block ends (the cycle thread goes on)."""
    locks = [d._lock for d in emu.drives.values()][answered:]
    for lock in locks:
        lock.acquire()
    try:
        yield
    finally:
        for lock in reversed(locks):
            lock.release()


@pytest.mark.parametrize("answered", [0, 1], ids=["between-sweeps", "mid-sweep"])
def test_every_emulated_drive_silent_at_once_is_a_host_stall_not_a_lost_drive(answered):
    """Drives in this process share its fate: all of them silent together (0.6 s, twice the
    single-drive span) is counted as a stall and the plan plays on, also when the stall caught
    their thread after it answered one drive's SYNC; one drive silent while the others answer is
    still a fault at the usual span, counted from the end of the stall."""
    rig = Rig(shared_fate_silence_cycles=1250)
    try:
        rig.core.submit_plan(sine_plan(seconds=6.0))
        rig.sink.wait(lambda s: s.mode == "plan")
        with emulator_stalled(rig.emu, answered):
            time.sleep(0.6)
        st = rig.sink.wait(lambda s: s.host_stalls == 1, since=0)
        assert st.mode == "plan", st.reason
        assert 300 < st.host_stall_max_ms < 2000, st.host_stall_max_ms
        rig.sink.wait(lambda s: s.mode in ("plan", "done") and all(d.state == "OPERATION ENABLED" for d in s.drives))
        rig.sniffer.bus.send(can.Message(arbitration_id=0x000, data=[0x02, 4], is_extended_id=False))
        st = rig.sink.wait(lambda s: s.mode == "fault", since=0)
        assert st.reason == f"drive 4 (r_shoulder_pitch) silent: no TPDO for {StreamConfig.drive_silence_cycles} cycles"
        assert not any(s.mode == "fault" for s in rig.sink.statuses if s.host_stalls == 0)
    finally:
        rig.close()


@contextlib.contextmanager
def emulator_slowed(emu: DriveEmulator, per_drive_s: float):
    """The emulated drives' thread slower than the cycle, as a starved host leaves it: each
    drive's answer to a SYNC takes `per_drive_s` longer (a sleep: the time other threads take)."""
    def slow(on_sync):
        def slower(dt):
            time.sleep(per_drive_s)
            on_sync(dt)
        return slower
    for d in emu.drives.values():
        d.on_sync = slow(d.on_sync)
    try:
        yield
    finally:
        for d in emu.drives.values():
            del d.on_sync   # the class's method again


@pytest.mark.parametrize("paced", [True, False], ids=["paced", "unpaced"])
def test_in_process_drives_slower_than_the_cycle_hold_its_sync_back(paced):
    """Emulated drives that need ~7 ms a SYNC against a 4 ms cycle: the cycle waits for them, so
    the feedback is never more than a few SYNCs old, the waits counted (drive_waits); without
    that pacing the same drives fall ever further behind (what e-stopped a make up on a slow
    machine: 1,700 SYNCs behind, the twin's watch comparing seconds-old positions)."""
    rig = Rig(paced=paced, shared_fate_silence_cycles=1250)
    try:
        rig.core.submit_plan(sine_plan(seconds=6.0))
        rig.sink.wait(lambda s: s.mode == "plan")
        owed = []
        with emulator_slowed(rig.emu, 0.001):
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                owed.append(rig.emu.owed(rig.master.syncs_sent, rig.master.tpdos_received()))
                time.sleep(0.02)
        if not paced:
            assert max(owed) > 50, max(owed)
            return
        # owed_syncs_max and the SYNC sent after the check, mostly; a scheduling hiccup of the
        # drives' thread longer than owed_stall_s lets a few more through, and they catch up
        assert np.median(owed) <= StreamConfig.owed_syncs_max + 1 and max(owed) <= 20, sorted(owed)[-10:]
        st = rig.sink.wait(lambda s: s.drive_waits > 50, since=0)
        assert st.mode == "plan" and st.host_stalls == 0, (st.mode, st.reason, st.host_stalls)
        assert st.drive_wait_max_ms <= StreamConfig.owed_wait_max_s * 1000 + 20, st.drive_wait_max_ms
    finally:
        rig.close()


def test_every_emulated_drive_silent_past_the_stall_span_is_a_fault():
    """Their thread died (here: stuck 1.5 s against a 1 s span): the drives stop, saying why."""
    rig = Rig(shared_fate_silence_cycles=250)
    try:
        rig.core.submit_plan(sine_plan(seconds=6.0))
        rig.sink.wait(lambda s: s.mode == "plan")
        with emulator_stalled(rig.emu):
            st = rig.sink.wait(lambda s: s.mode == "fault", since=0, timeout=10)
        assert st.reason == ("every drive silent: no TPDO for 250 cycles (the emulated drives' thread in this "
                             "process stopped answering)"), st.reason
        assert st.host_stalls == 1 and st.host_stall_max_ms > 1000
    finally:
        rig.close()


def test_a_fault_seen_only_in_the_statusword_stops_every_drive(rig):
    rig.core.submit_plan(sine_plan(seconds=4.0))
    rig.sink.wait(lambda s: s.mode == "plan")
    mark = len(rig.sniffer.frames)
    rig.emu.drives[2].fault(0x5441, emcy=False)      # its EMCY never reaches the master
    st = rig.sink.wait(lambda s: s.mode == "fault", since=0)
    assert st.reason == "drive 2 (l_shoulder_roll) reports FAULT (statusword 0x0218)"
    assert not any(f.arbitration_id == 0x82 for f in rig.sniffer.frames[mark:])    # no EMCY on the wire
    wait_until(lambda: _quick_stopped_on_wire(rig, mark, [n for n in IDS if n != 2]), 20,
               "every other drive quick-stopped")
    assert [d.node_id for d in rig.sink.wait(lambda s: s.mode == "fault").drives if d.fault] == [2]
    rig.core.estop(False, "fault cleared")
    rig.sink.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))


def test_an_exception_inside_a_cycle_quick_stops_and_faults(rig, caplog):
    caplog.set_level(logging.ERROR, logger="tsc.actuator")
    real_feedback, failing = rig.master.feedback, [False]

    def feedback():          # a bug in the loop, injected where every cycle starts
        if failing[0]:
            raise RuntimeError("injected")
        return real_feedback()

    rig.master.feedback = feedback
    rig.core.submit_plan(sine_plan(seconds=4.0))
    rig.sink.wait(lambda s: s.mode == "plan")
    mark = len(rig.sniffer.frames)
    failing[0] = True
    t0 = time.monotonic()
    st = rig.sink.wait(lambda s: s.mode == "fault", since=0)
    assert st.reason == "cycle failed: RuntimeError: injected"
    wait_until(lambda: _quick_stopped_on_wire(rig, mark, IDS), 20, "every drive quick-stopped")
    wait_until(lambda: rig.core.cycle_failures >= 300 and time.monotonic() - t0 > 1.5, 20, "300 failed cycles")
    failing[0] = False
    logged = [r.created for r in caplog.records if "cycle failed" in r.getMessage()]
    assert 1 <= len(logged) <= 1 + (time.monotonic() - t0) / 1.0, f"{len(logged)} log lines"
    assert all(b - a >= 0.99 for a, b in zip(logged, logged[1:])), "logged more often than once a second"
    assert sum("fault: cycle failed" in text for _, text in rig.sink.said) == 1
    with pytest.raises(PlanRejected, match="drives stopped"):
        rig.core.submit_plan(sine_plan())
    rig.core.estop(False, "bug fixed")
    rig.sink.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    assert_safe(rig.sniffer.targets())


# ---- the set-point guard under a flood of plans ------------------------------------------

def reported_targets(frames) -> dict[int, np.ndarray]:
    """node -> every RPDO1 target (counts) among the frames the actuator reported, in order."""
    out = {n: [] for n in IDS}
    for f in frames:
        if not f.is_rx and f.arbitration_id - 0x200 in out:
            out[f.arbitration_id - 0x200].append(struct.unpack_from("<Hi", f.data)[1])
    return {n: np.array(v) for n, v in out.items()}


def test_a_flood_of_plans_never_steps_a_target_past_the_limits(rig):
    """Plans pre-empting each other at random moments (bang-bang between the joint limits,
    random poses, subsets), then e-stops and a drive fault in the middle of motion: from the
    frames the actuator reports, every consecutive pair of targets of every drive is within
    one cycle's velocity-limited step, and while the drives follow, every triple within the
    acceleration limit."""
    rng = np.random.default_rng(11)
    lo, hi = np.array([j.min_rad for j in CFG.joints]), np.array([j.max_rad for j in CFG.joints])

    def flood(cycles: int, tag: str) -> int:
        """Plans at random moments for `cycles` cycles (counted on the wire: a loaded host runs fewer a second)."""
        end, k = rig.sniffer.syncs + cycles, 0
        while rig.sniffer.syncs < end:
            kind = k % 3
            cols = list(range(6)) if kind < 2 else sorted(rng.choice(6, int(rng.integers(1, 6)), replace=False))
            tr = tsc.Trajectory(name=f"{tag}{k}", joint_names=[CFG.joint_names[c] for c in cols])
            for i in range(int(rng.integers(2, 9))):
                q = (hi if i % 2 else lo) if kind == 0 else rng.uniform(lo - 0.1, hi + 0.1)
                tr.points.add(t_s=0.125 * i, positions_rad=[float(q[c]) for c in cols])
            try:
                rig.core.submit_plan(tr)
            except PlanRejected:     # while stopped
                pass
            k += 1
            time.sleep(float(rng.choice([rng.uniform(0.0, 0.03), rng.uniform(0.15, 0.6)])))
        return k

    sent = flood(750, "a")
    rig.sniffer.wait_syncs(5)
    following = len(rig.sink.reported)
    for stop in ("estop", "fault"):
        rig.core.submit_plan(_goal_plan("full", {n: float(h) for n, h in zip(CFG.joint_names, hi)}, 0.125))
        wait_until(lambda: rig.core.mode in ("plan", "done") and np.abs(rig.core.guard.vel).max() > 0.9 * CFG.joints[0].max_vel,
                   30, "drives at full speed")
        if stop == "estop":
            rig.core.estop(True, "flood e-stop")
        else:
            rig.emu.drives[1].fault(0x2310)
        rig.sink.wait(lambda s: s.mode == stop, since=0)
        rig.core.estop(False, "go on")
        rig.sink.wait(lambda s: s.mode == "idle")
        sent += flood(200, stop)
    rig.sniffer.wait_syncs(5)
    assert sent > 20
    for frames, acc in ((rig.sink.reported[:following], True), (rig.sink.reported, False)):
        targets = reported_targets(frames)
        for i, n in enumerate(IDS):
            t = targets[n]
            assert len(t) > 500
            step = np.abs(np.diff(t))
            k = int(step.argmax())
            assert step.max() <= VMAX_COUNTS[i] + 1.0, \
                f"node {n}: targets {t[k]} -> {t[k + 1]}: {step.max() / VMAX_COUNTS[i]:.3f}x the per-cycle step"
            if not acc:
                assert step.max() > 0.95 * VMAX_COUNTS[i], "the flood never drove a joint at its velocity limit"
            else:
                a = np.abs(np.diff(t, 2))
                assert a.max() <= AMAX_COUNTS[i] + 2.0, f"node {n}: second difference {a.max()} counts"
    # what the actuator reports is what crossed the wire
    wire = {n: np.array([x[2] for x in v]) for n, v in rig.sniffer.targets().items()}
    assert all(len(wire[n]) >= len(targets[n]) - 13 for n in IDS)


def test_a_point_on_a_limit_to_within_one_encoder_count_is_not_out_of_range():
    """The actuator counts (and warns of) points past a joint limit as the twin's gate judges them:
    past it by more than one encoder count. The float32 env's 1e-7 rad past -5 deg is on the limit."""
    from services.actuator.safety import validate_plan
    from twin.plan_verifier import beyond_limits

    def at(offsets_rad):
        t = tsc.Trajectory(name="edge", joint_names=list(CFG.joint_names))
        for k, off in enumerate(offsets_rad):
            t.points.add(t_s=0.125 * k, positions_rad=(CFG.lo + off).tolist())
        return t

    on = [0.0, -1e-7, -0.5 * CFG.count_rad]
    past = [-2 * CFG.count_rad, -1e-3]
    assert validate_plan(at(on), CFG).out_of_range_points == 0
    assert validate_plan(at(on + past), CFG).out_of_range_points == 2
    q = np.array([CFG.lo + off for off in on + past])
    assert beyond_limits(q, CFG).any(axis=1).tolist() == [False] * 3 + [True] * 2


def test_actuator_and_sim_judge_plans_and_samples_by_one_rule():
    """twin.plan_check is the one rule: the actuator and the twin's gate (its "structure" check)
    give the same verdict, word for word, on each plan; a subset of the joints is valid for both."""
    from services.actuator.safety import validate_plan, validate_sample
    from twin.bhr import BHRConfig
    from twin.plan_verifier import PlanVerifier
    from twin.task import load_task

    verifier = PlanVerifier(CFG, load_task("steer_left_30"), BHRConfig())

    def tr(names, points):
        t = tsc.Trajectory(name="p", joint_names=names)
        for ts, q in points:
            t.points.add(t_s=ts, positions_rad=q)
        return t

    six, two = list(CFG.joint_names), ["l_elbow_pitch", "r_elbow_pitch"]
    plans = {
        "all six": tr(six, [(0.0, [0.0] * 6), (0.5, [0.1] * 6)]),
        "a subset": tr(two, [(0.0, [0.0] * 2), (0.5, [0.3, 0.2])]),
        "one point": tr(two, [(0.0, [0.1, 0.1])]),
        "duplicate": tr([*two, "l_elbow_pitch"], [(0.0, [0.0] * 3)]),
        "unknown": tr(["wheel"], [(0.0, [0.0])]),
        "no names": tr([], [(0.0, [])]),
        "no points": tr(six, []),
        "ragged": tr(two, [(0.0, [0.0])]),
        "nan": tr(two, [(0.0, [0.0, float("nan")])]),
        "inf time": tr(two, [(float("inf"), [0.0, 0.0])]),
        "not increasing": tr(two, [(0.5, [0.0, 0.0]), (0.5, [0.1, 0.1])]),
        "too long": tr(two, [(0.0, [0.0, 0.0]), (MAX_PLAN_DURATION_S + 1, [0.1, 0.1])]),
    }
    verdicts = {}
    for why, plan in plans.items():
        try:
            validate_plan(plan, CFG)
            actuator = None
        except PlanRejected as e:
            actuator = str(e)
        verdicts[why] = actuator
        structure = next(c for c in verifier.verify(plan).verdict.checks if c.check == "structure")
        assert list(structure.reasons) == ([] if actuator is None else [actuator]), why
    assert [w for w, v in verdicts.items() if v is None] == ["all six", "a subset", "one point"]

    def sample(pairs):
        return JointStates(joints=[JointState(name=n, position=x) for n, x in pairs])

    assert validate_sample(sample([("r_elbow_pitch", 0.2)]), CFG) == {5: 0.2}
    for bad in ([], [("wheel", 0.0)], [("r_elbow_pitch", 0.1), ("r_elbow_pitch", 0.2)],
                [("r_elbow_pitch", float("nan"))]):
        with pytest.raises(PlanRejected):
            validate_sample(sample(bad), CFG)


def test_the_twin_verifies_a_subset_plan_with_the_other_joints_held():
    """The gate's servoed twin under the shared rule: the joints a plan does not name stay at the
    twin's start pose, the named ones end where the plan does."""
    from twin.bhr import BHRConfig
    from twin.plan_verifier import PlanVerifier
    from twin.task import load_task

    plan = tsc.Trajectory(name="elbows", joint_names=["r_elbow_pitch", "l_elbow_pitch"])
    for k in range(9):
        plan.points.add(t_s=0.125 * k, positions_rad=[math.radians(2.5 * k), math.radians(5.0 * k)])
    checked = PlanVerifier(CFG, load_task("steer_left_30"), BHRConfig()).verify(plan)
    assert len(checked.verdict.verified.points) == 9
    assert next(c for c in checked.verdict.checks if c.check == "joint_limits").passed
    q = np.degrees(checked.path[-1])
    np.testing.assert_allclose(q[[0, 1, 3, 4]], 0.0, atol=0.2)       # held at the start pose (servoed)
    np.testing.assert_allclose(q[[2, 5]], [40.0, 20.0], atol=1.0)    # l_elbow, r_elbow followed


def test_an_approval_for_another_robot_config_is_refused_naming_both():
    """The real matcher: a verdict names the robot config the twin judged the plan against, and one
    for another config is refused (its limits are not these drives'), whichever of candidate and
    verdict comes first, approved or not; the same verdict for this config plays."""
    from services.actuator.approval import ApprovalMatcher
    from twin.plan_check import plan_digest

    traj = tsc.Trajectory(name="wave", joint_names=["l_shoulder_pitch"])
    traj.points.add(t_s=0.0, positions_rad=[0.0])
    traj.points.add(t_s=1.0, positions_rad=[0.1])

    def verdict(robot: str, approved: bool = True) -> tsc.PlanVerdict:
        return tsc.PlanVerdict(plan_name="wave", plan_sha256=plan_digest(traj), robot=robot, approved=approved,
                               reasons=[] if approved else ["joint_limits: too far"], valid_for_s=60.0,
                               issued_unix_ns=time.time_ns())

    for first in ("candidate", "verdict"):
        for v in (verdict("BHR-6 arms, another lab"), verdict("BHR-6 arms, another lab", approved=False),
                  verdict("")):
            matcher = ApprovalMatcher(CFG.name)
            if first == "candidate":
                assert matcher.candidate(traj, time.time_ns()) == []
                [d] = matcher.verdict(v)
            else:
                assert matcher.verdict(v) == []
                [d] = matcher.candidate(traj, time.time_ns())
            said = "approved" if v.approved else "rejected"
            assert d.refused == (f"plan wave: the twin {said} it for robot config {v.robot!r}, this actuator "
                                 f"drives {CFG.name!r}; give the sim and the actuator the same --robot"), d.refused
        matcher = ApprovalMatcher(CFG.name)
        matcher.candidate(traj, time.time_ns())
        [d] = matcher.verdict(verdict(CFG.name))
        assert d.refused == "" and d.digest == plan_digest(traj)


def test_every_drive_of_a_process_killed_mid_sweep_is_named():
    """Drives in another process: killed after it answered the last SYNC for drives 1-3 and before
    4-6, those three are a cycle fresher when the others cross the silence span. The stop names all
    six (a loop of the service test saw only the first three named, 2 runs in 20)."""
    watch = DriveWatch(CFG, silence_cycles=75)
    watch.observe([0x0237] * 6)
    assert watch.check([], [1] * 6) is None
    why, cycles = None, 0
    while why is None and cycles < 200:
        why, cycles = watch.check([], [2, 2, 2, 1, 1, 1]), cycles + 1
    assert why == ("drives 4 (r_shoulder_pitch), 5 (r_shoulder_roll), 6 (r_elbow_pitch) silent: no TPDO for 75 "
                   "cycles; 1 (l_shoulder_pitch), 2 (l_shoulder_roll), 3 (l_elbow_pitch) silent for 75 cycles too")
