"""Actuator as a real process (`python -m services.actuator`) on the test's Zenoh port."""
from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from collections import Counter

import can
import zenoh
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from schemas.gen import tsc_pb2 as tsc
from services.actuator import config as robot_config
from services.bus import Bus, make_config

CFG = robot_config.load()
ROOT = robot_config.ROBOTS_DIR.parents[2]


class Statuses:
    def __init__(self, bus: Bus):
        self.items: list[tsc.ActuatorStatus] = []
        self.lock = threading.Lock()
        bus.subscribe("tsc/actuator/status", self._on)

    def _on(self, msg, meta):
        with self.lock:
            self.items.append(msg)

    def wait(self, pred, timeout=15.0) -> tsc.ActuatorStatus:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for st in reversed(self.items):
                    if pred(st):
                        return st
            time.sleep(0.02)
        raise AssertionError(f"no matching status in {timeout} s; last: {self.items[-1] if self.items else None}")


def plan(name: str, seconds: float = 1.5) -> tsc.Trajectory:
    tr = tsc.Trajectory(name=name, source="test", joint_names=list(CFG.joint_names), period_s=0.125)
    for k in range(int(seconds / 0.125) + 1):
        s = (1 - math.cos(2 * math.pi * k * 0.125 / seconds)) / 2
        tr.points.add(t_s=k * 0.125, positions_rad=[math.radians(4) * s * (1 if i % 2 else -1) for i in range(6)])
    return tr


def test_help_explains_every_flag():
    out = subprocess.run([sys.executable, "-m", "services.actuator", "--help"], cwd=ROOT, capture_output=True,
                         text=True, env={"PYTHONPATH": str(ROOT)}, timeout=30).stdout
    for flag in ("--can", "--robot", "--mode", "--watchdog-ms", "--can-log", "--fault-drill", "--zenoh-port"):
        assert flag in out
    out = subprocess.run([sys.executable, "-m", "services.actuator.emulator", "--help"], cwd=ROOT,
                         capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)}, timeout=30).stdout
    assert "--can" in out and "virtual" in out


def test_plan_estop_recording_and_can_log(start_service, bus, tmp_path):
    mcap_path, log_path = tmp_path / "run.mcap", tmp_path / "frames.asc"
    statuses = Statuses(bus)
    seen: list[tsc.CanFrames] = []
    bus.subscribe("tsc/can/frames", lambda msg, meta: seen.append(msg))
    rec = start_service("services.recorder", "--out", str(mcap_path), "--topics", "tsc/can/frames",
                        "tsc/actuator/status")
    rec.wait_for_output("recorder: recording")
    act = start_service("services.actuator", "--can-log", str(log_path))
    act.wait_for_output("actuator: drives operation enabled", timeout=30)
    statuses.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))

    bad = plan("bad")
    bad.points[2].positions_rad[1] = float("nan")
    bus.publish("tsc/plan/trajectory", bad)
    st = statuses.wait(lambda s: s.plans_rejected == 1)
    assert "non-finite" in st.last_rejection and st.mode == "idle"

    bus.publish("tsc/plan/trajectory", plan("wave"))
    act.wait_for_output("actuator: plan wave finished, max tracking error")
    done = statuses.wait(lambda s: s.mode == "done")
    assert done.reason == "plan wave finished" and done.plan == "wave"
    assert 0 < done.tracking_error_max_rad < math.radians(1.0)
    assert 0 < done.plan_to_first_setpoint_ms < 1000
    assert all(abs(d.position_rad - p) < 2e-3 for d, p in zip(done.drives, plan("wave").points[-1].positions_rad))

    bus.publish("tsc/actuator/estop", tsc.EStop(engage=True, reason="test e-stop"))
    st = statuses.wait(lambda s: s.mode == "estop" and all(d.state == "QUICK STOP ACTIVE" for d in s.drives))
    assert st.reason == "test e-stop"
    bus.publish("tsc/actuator/estop", tsc.EStop(engage=False, reason="clear"))
    statuses.wait(lambda s: s.mode == "idle" and all(d.state == "OPERATION ENABLED" for d in s.drives))
    last = statuses.items[-1]

    assert act.stop() == 0
    time.sleep(0.5)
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


def test_standalone_emulator_runs_as_a_service(start_service, bus):
    emu = start_service("services.actuator.emulator", "--can", "virtual:standalone")
    emu.wait_for_output("actuator-emulator: 6 CiA 402 drives (nodes 1, 2, 3, 4, 5, 6) on virtual:standalone")
    deadline = time.monotonic() + 10
    while "actuator-emulator" not in bus.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert "actuator-emulator" in bus.alive()
    assert emu.stop() == 0


def test_mirror_watchdog_and_liveliness(start_service, zenoh_port):
    observer = Bus.open("observer", make_config(port=zenoh_port))
    statuses = Statuses(observer)
    act = start_service("services.actuator", "--mode", "mirror", "--mirror-source", "feeder", "--status-hz", "10")
    act.wait_for_output("actuator: drives operation enabled", timeout=30)
    feeder = Bus.open("feeder", make_config(port=zenoh_port))
    try:
        def stream(seconds: float, nan: bool = False):
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                x = math.radians(3) * math.sin(time.monotonic() - t0)
                msg = JointStates(joints=[JointState(name=n, position=float("nan") if nan else x)
                                          for n in CFG.joint_names])
                try:
                    feeder.publish("tsc/twin/joints", msg)
                except zenoh.ZError:        # the feeder was closed under us: that is the point
                    return
                time.sleep(0.01)

        stream(0.6)
        statuses.wait(lambda s: s.mode == "mirror")
        stream(0.3, nan=True)                       # garbage counts as silence
        st = statuses.wait(lambda s: s.mode == "hold")
        assert "silent" in st.reason and st.watchdog_holds >= 1 and st.samples_rejected >= 10
        stream(0.4)
        statuses.wait(lambda s: s.mode == "mirror" and s.watchdog_holds >= 1)
        threading.Thread(target=stream, args=(1.0,), daemon=True).start()
        time.sleep(0.2)
        feeder.close()                              # the source dies mid-stream
        st = statuses.wait(lambda s: s.mode == "hold" and "liveliness" in s.reason)
        assert all(d.state == "OPERATION ENABLED" for d in st.drives)   # held, not dropped
    finally:
        observer.close()
        feeder.close()
    assert act.stop() == 0


def test_fault_drill_stops_every_drive(start_service, bus):
    statuses = Statuses(bus)
    act = start_service("services.actuator", "--fault-drill", "5@0.5:0x4310")
    act.wait_for_output("actuator: drives operation enabled", timeout=30)
    bus.publish("tsc/plan/trajectory", plan("long", seconds=6.0))
    st = statuses.wait(lambda s: s.mode == "fault" and sum(d.state == "QUICK STOP ACTIVE" for d in s.drives) == 5)
    assert "drive 5 (r_shoulder_roll) fault 0x4310" in st.reason
    assert [d.node_id for d in st.drives if d.fault] == [5]
    assert "fault: drive 5" in act.output()
    bus.publish("tsc/plan/trajectory", plan("refused"))
    st = statuses.wait(lambda s: s.plans_rejected == 1)
    assert "drives stopped" in st.last_rejection
    assert act.stop() == 0
