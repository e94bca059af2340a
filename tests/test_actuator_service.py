"""Actuator as a real process (`python -m services.actuator`) on the test's Zenoh port."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from collections import Counter

import can
import pytest
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from conftest import wait_matched, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, make_config
from twin import robot_config

CFG = robot_config.load()
ROOT = robot_config.ROBOTS_DIR.parents[1]


class Statuses:
    def __init__(self, bus: Bus):
        self.items: list[tsc.ActuatorStatus] = []
        self.lock = threading.Lock()
        bus.subscribe("tsc/actuator/status", self._on)

    def _on(self, msg, meta):
        with self.lock:
            self.items.append(msg)

    def find(self, pred) -> tsc.ActuatorStatus | None:
        with self.lock:
            return next((st for st in reversed(self.items) if pred(st)), None)

    def wait(self, pred, timeout=30.0) -> tsc.ActuatorStatus:
        try:
            return wait_until(lambda: self.find(pred), timeout, "a matching tsc/actuator/status")
        except AssertionError:
            raise AssertionError(f"no matching status in {timeout} s; last: {self.items[-1] if self.items else None}")


class Inbox:
    """Every message of one key, for waiting on."""

    def __init__(self, bus: Bus, key: str):
        self.items: list = []
        bus.subscribe(key, lambda msg, meta: self.items.append(msg))

    def find(self, pred):
        return next((m for m in reversed(list(self.items)) if pred(m)), None)


def plan(name: str, seconds: float = 1.5) -> tsc.Trajectory:
    tr = tsc.Trajectory(name=name, source="test", joint_names=list(CFG.joint_names), period_s=0.125)
    for k in range(int(seconds / 0.125) + 1):
        s = (1 - math.cos(2 * math.pi * k * 0.125 / seconds)) / 2
        tr.points.add(t_s=k * 0.125, positions_rad=[math.radians(4) * s * (1 if i % 2 else -1) for i in range(6)])
    return tr


def test_help_explains_every_flag():
    out = subprocess.run([sys.executable, "-m", "services.actuator", "--help"], cwd=ROOT, capture_output=True,
                         text=True, env={"PYTHONPATH": str(ROOT)}, timeout=30).stdout
    for flag in ("--can", "--robot", "--mode", "--watchdog-ms", "--can-log", "--fault-drill", "--zenoh-port",
                 "--drill", "--no-twin", "--approval-wait", "--approval-max-age", "--drive-silence-ms",
                 "--rt-priority", "--cpu", "--bare-loop", "--no-gc-in-slack"):
        assert flag in out
    out = subprocess.run([sys.executable, "-m", "emulators.drives", "--help"], cwd=ROOT,
                         capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)}, timeout=30).stdout
    assert all(flag in out for flag in ("--can", "--robot", "--rt-priority", "--cpu")) and "udp_multicast" in out


def test_the_actuator_refuses_a_bus_no_drive_can_answer(start_service):
    act = start_service("services.actuator", "--can", "virtual")
    act.wait_for_output("reaches only buses inside this process")
    assert act.proc.wait(30) == 2


def test_plan_estop_recording_and_can_log(start_service, start_drives, bus, tmp_path):
    mcap_path, log_path = tmp_path / "run.mcap", tmp_path / "frames.asc"
    statuses = Statuses(bus)
    recorder = Inbox(bus, topics.RECORDER_STATUS)
    seen: list[tsc.CanFrames] = []
    bus.subscribe(topics.CAN_FRAMES, lambda msg, meta: seen.append(msg))
    rec = start_service("services.recorder", "--out", str(mcap_path), "--topics", "tsc/can/frames",
                        "tsc/actuator/status")
    rec.wait_for_output("recorder: recording")
    # Drives only, no twin: what is tested here is playback, e-stop and logging (the gate: test_plan_verifier.py).
    start_drives()
    act = start_service("services.actuator", "--can-log", str(log_path), "--no-twin")
    act.wait_for_output("actuator: drives operation enabled", timeout=90)
    statuses.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    plans, estop = bus.publisher(topics.PLAN_CANDIDATE), bus.publisher(topics.ESTOP)
    release = bus.publisher(topics.ESTOP_RELEASE)
    for pub in (plans, estop, release):
        wait_matched(pub)

    bad = plan("bad")
    bad.points[2].positions_rad[1] = float("nan")
    plans.put(bad)
    st = statuses.wait(lambda s: s.plans_rejected == 1)
    assert "non-finite" in st.last_rejection and st.mode == "idle"

    plans.put(plan("wave"))
    act.wait_for_output("actuator: plan wave finished, max tracking error")
    done = statuses.wait(lambda s: s.mode == "done")
    assert done.reason == "plan wave finished" and done.plan == "wave" and done.gate == "off (--no-twin)"
    assert 0 < done.tracking_error_max_rad < math.radians(1.0)
    assert 0 < done.plan_to_first_setpoint_ms < 1000
    assert all(abs(d.position_rad - p) < 2e-3 for d, p in zip(done.drives, plan("wave").points[-1].positions_rad))

    estop.put(tsc.EStop(engage=True, reason="test e-stop"))
    st = statuses.wait(lambda s: s.mode == "estop" and all(d.state == "QUICK STOP ACTIVE" for d in s.drives))
    assert st.reason == "test e-stop"
    # A release on the stop key is no release (anyone may stop; only operators, on their own key, release)
    estop.put(tsc.EStop(engage=False, reason="not a release"))
    act.wait_for_output(f"engage=false on {topics.ESTOP} ignored")
    n = len(statuses.items)
    st = statuses.wait(lambda s: len(statuses.items) > n + 1)   # a status sent after the refusal
    assert st.mode == "estop" and st.estop, st
    release.put(tsc.EStopRelease(reason="clear"))
    statuses.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    last = statuses.items[-1]

    assert act.stop() == 0
    # the recorder has written every message the test received (its status counts them, 1 Hz)
    on_bus = lambda: len(seen) + len(statuses.items)
    wait_until(lambda: recorder.find(lambda m: m.counters["written"] == on_bus()), 30,
               "the recorder to have written what the test received")
    assert rec.stop() == 0

    with open(mcap_path, "rb") as f:
        recorded = [proto for _, ch, _, proto in make_reader(f, decoder_factories=[DecoderFactory()])
                    .iter_decoded_messages() if ch.topic == "tsc/can/frames"]
    key = lambda batches: Counter((fr.arbitration_id, fr.data, fr.is_rx) for b in batches for fr in b.frames)
    in_mcap, on_bus = key(recorded), key(seen)
    assert in_mcap == on_bus
    assert sum(in_mcap.values()) >= last.frames_sent + last.frames_received
    assert sum(n for (cid, _, rx), n in in_mcap.items() if cid == 0x80) >= last.cycles
    # the python-can log has them all too (plus the SDO quick-stop sent while closing)
    logged = Counter((m.arbitration_id, bytes(m.data), m.is_rx) for m in can.LogReader(str(log_path)))
    assert not in_mcap - logged
    # ... and python-can's player takes it (sent as fast as it goes, to a virtual bus)
    played = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c", "replay",
                             "--ignore-timestamps", "-g", "0", str(log_path)], cwd=ROOT, capture_output=True,
                            text=True, timeout=120)
    assert played.returncode == 0, played.stderr


def test_drive_emulator_killed_mid_plan_quick_stops_and_names_the_drives(start_service, start_drives, bus):
    """The drives are another process: when it dies mid-plan, every drive falls silent at once,
    and the actuator stops within its silence span (0.3 s) and says which drives went silent."""
    statuses = Statuses(bus)
    drives = start_drives()
    act = start_service("services.actuator", "--no-twin", "--status-hz", "10")
    act.wait_for_output("actuator: drives operation enabled", timeout=90)
    plans = bus.publisher(topics.PLAN_CANDIDATE)
    wait_matched(plans)
    plans.put(plan("long", seconds=8.0))
    playing = statuses.wait(lambda s: s.mode == "plan")
    drives.proc.kill()
    st = statuses.wait(lambda s: s.mode == "fault")
    assert "silent: no TPDO for 75 cycles" in st.reason, st.reason
    assert all(f"{j.node_id} ({j.name})" in st.reason for j in CFG.joints), st.reason
    # stopped at its silence span (75 cycles), not at the end of the 8 s plan
    assert st.cycles - playing.cycles < 8.0 / CFG.cycle_s / 2, (playing.cycles, st.cycles)
    assert f"actuator: fault: {st.reason}" in act.output()   # said, not only in the status
    assert act.stop() == 0


@pytest.mark.parametrize("how", ["stopped", "killed"])
def test_actuator_restart_brings_the_drives_back(start_service, start_drives, bus, how):
    """The drives outlive the actuator, as real ones do: a new actuator takes them through NMT
    (pre-operational, PDO mapping by SDO, operational) and the CiA 402 state machine again, from
    the pose the first one left them in, whether it stopped cleanly (a quick stop by SDO) or was
    killed (the drives still OPERATION ENABLED, holding)."""
    statuses = Statuses(bus)
    drives = start_drives()
    plans = bus.publisher(topics.PLAN_CANDIDATE)
    first = start_service("services.actuator", "--no-twin", "--status-hz", "10")
    first.wait_for_output("actuator: drives operation enabled", timeout=90)
    wait_matched(plans)
    plans.put(plan("out", seconds=1.0))
    first.wait_for_output("actuator: plan out finished")
    left = statuses.wait(lambda s: s.mode == "done")
    if how == "killed":
        first.proc.kill()
        first.proc.wait()
    else:
        assert first.stop() == 0
    with statuses.lock:
        statuses.items.clear()
    second = start_service("services.actuator", "--no-twin", "--status-hz", "10")
    second.wait_for_output("actuator: drives operation enabled", timeout=90)
    st = statuses.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    # The pose the first left them in, within 2 mrad: "done" may be read while a drive still settles
    # the last millirad (rounding both to 3 decimals failed on 0.000 vs -0.001 under load).
    assert [d.position_rad for d in st.drives] == pytest.approx([d.position_rad for d in left.drives], abs=2e-3)
    wait_matched(plans)
    plans.put(plan("again", seconds=1.0))
    second.wait_for_output("actuator: plan again finished")
    assert statuses.wait(lambda s: s.mode == "done").tracking_error_max_rad < math.radians(1.0)
    assert second.stop() == 0 and drives.proc.poll() is None


class Feeder(threading.Thread):
    """Streams tsc/twin/joints every 10 ms from its own session while `kind` says so: "good"
    samples, "nan" (garbage, counts as silence) or "off"."""

    def __init__(self, bus: Bus):
        super().__init__(daemon=True)
        self.pub = bus.publisher(topics.TWIN_JOINTS)
        self.kind, self.sent, self.done = "off", 0, threading.Event()

    def run(self):
        t0 = time.monotonic()
        while not self.done.is_set():
            if self.kind != "off":
                x = float("nan") if self.kind == "nan" else math.radians(3) * math.sin(time.monotonic() - t0)
                self.pub.put(JointStates(joints=[JointState(name=n, position=x) for n in CFG.joint_names]))
                self.sent += 1
            time.sleep(0.01)


def test_mirror_watchdog_and_liveliness(start_service, start_drives, bus, zenoh_port):
    """The samples come from one session, the source's liveliness token from another: the
    liveliness loss is tested while the stream goes on (so the 50 ms watchdog cannot win the
    race to the hold), and the watchdog while the source stays alive."""
    statuses = Statuses(bus)
    start_drives()
    act = start_service("services.actuator", "--mode", "mirror", "--mirror-source", "feeder", "--status-hz", "10")
    act.wait_for_output("actuator: drives operation enabled", timeout=90)
    source = Bus.open("feeder", make_config(port=zenoh_port))       # holds tsc/@alive/feeder
    data = Bus.open("feeder-data", make_config(port=zenoh_port))
    feeder = Feeder(data)
    try:
        # the actuator watches the source's liveliness before it subscribes to the joints
        wait_matched(feeder.pub)
        feeder.start()
        feeder.kind = "good"
        statuses.wait(lambda s: s.mode == "mirror")
        feeder.kind = "nan"                                        # garbage counts as silence
        st = statuses.wait(lambda s: s.mode == "hold" and s.samples_rejected >= 10)
        assert "silent" in st.reason and st.watchdog_holds >= 1
        feeder.kind = "good"
        resumed = statuses.wait(lambda s: s.mode == "mirror" and s.watchdog_holds >= 1)
        source.close()                                             # the source dies; its stream goes on
        st = statuses.wait(lambda s: s.mode == "hold" and s.reason == "source liveliness lost")
        assert all(d.state == "OPERATION ENABLED" for d in st.drives)   # held, not dropped
        assert st.watchdog_holds > resumed.watchdog_holds
        # ... and stays held while good samples keep coming (0.2 s of cycles later)
        sent = feeder.sent
        later = statuses.wait(lambda s: s.cycles >= st.cycles + 50 and feeder.sent > sent + 10)
        assert later.mode == "hold" and later.samples_rejected == st.samples_rejected
    finally:
        feeder.done.set()
        source.close()
        data.close()
    assert act.stop() == 0


def test_fault_drill_stops_every_drive(start_service, start_drives, bus):
    statuses = Statuses(bus)
    start_drives()
    act = start_service("services.actuator", "--fault-drill", "5@0.5:0x4310", "--no-twin")
    act.wait_for_output("actuator: drives operation enabled", timeout=90)
    plans = bus.publisher(topics.PLAN_CANDIDATE)
    wait_matched(plans)
    plans.put(plan("long", seconds=6.0))
    st = statuses.wait(lambda s: s.mode == "fault" and sum(d.state == "QUICK STOP ACTIVE" for d in s.drives) == 5)
    assert "drive 5 (r_shoulder_roll) fault 0x4310" in st.reason
    assert [d.node_id for d in st.drives if d.fault] == [5]
    assert "fault: drive 5" in act.output()
    plans.put(plan("refused"))
    st = statuses.wait(lambda s: s.plans_rejected == 1)
    assert "drives stopped" in st.last_rejection
    assert act.stop() == 0


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_stop_during_bring_up_ends_the_actuator_at_once(start_service, sig):
    """No drive answers (their process not started, or stopped in the same Ctrl-C): bring-up would wait
    out --boot-wait (20 s). A stop then ends it within a second, exit 0, saying so (make up's Ctrl-C
    at a random moment once found it still waiting after the launcher's 4 s)."""
    act = start_service("services.actuator")
    act.wait_for_output("actuator: bringing up 6 drives on udp_multicast", timeout=60)
    time.sleep(0.5)   # into its first SDO's wait
    t0 = time.monotonic()
    rc = act.stop(getattr(signal, sig), timeout=10.0)
    took = time.monotonic() - t0
    out = act.output()
    assert rc == 0 and took < 2.0, (rc, took, out[-3000:])
    assert f"actuator: {sig} during bring-up: stopped before the drives were enabled" in out and "Traceback" not in out
