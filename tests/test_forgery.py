"""Forgeries on a TLS bus: an authenticated identity that is not the twin streams the mirror's joints.

Mirror mode follows tsc/twin/joints, whose one producer in the registry is the sim. A process with a
certificate our CA signed, but for another identity (here the viewer's), can reach the actuator's
subscriber: only the access control (services/security.py) stands between its samples and the drives.
The actuator runs as a real process with `--tls`, on the emulated drives; what it sends them is read
from tsc/can/frames, the set-points as they went onto the CAN bus.
"""
from __future__ import annotations

import math
import struct
import threading
import time

import pytest
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from conftest import wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security
from services.bus import Bus, make_config
from twin import robot_config

CFG = robot_config.load()        # the actuator's default --robot, as started below
STARTUP_S = 90
# Far from where the emulated drives stand after bring-up (0 rad) and inside every joint's limits: 10-30 deg is
# a move of 0.2-0.5 s at the config's 60 deg/s, well inside the ~1 s each stream lasts.
FAR_DEG = [10.0, 5.0, 30.0, -10.0, 5.0, 30.0]
STREAM_S = 1.0


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki") / "site"
    security.make_certs(d)
    return d


def open_as(site, name: str, port: int) -> Bus:
    return Bus.open(name, make_config(port=port, tls_dir=site, identity=name))


class Watch:
    """The actuator's RPDO1 targets (node -> counts, in order) and its statuses, as they arrive."""

    def __init__(self, bus: Bus):
        self.lock = threading.Lock()
        self.rows: list[tuple[int, int]] = []
        self.statuses: list[tsc.ActuatorStatus] = []
        bus.subscribe(topics.CAN_FRAMES, self._frames)
        bus.subscribe(topics.ACTUATOR_STATUS, self._status)

    def _frames(self, msg, meta):
        with self.lock:
            for f in msg.frames:   # RPDO1 0x201..0x27F: controlword, then the target position
                if not f.is_rx and 0x201 <= f.arbitration_id <= 0x27F and len(f.data) >= 6:
                    self.rows.append((f.arbitration_id - 0x200, struct.unpack_from("<Hi", f.data)[1]))

    def _status(self, msg, meta):
        with self.lock:
            self.statuses.append(msg)

    def mark(self) -> int:
        """How many RPDO1s so far: targets(since=mark) are those sent from now on."""
        with self.lock:
            return len(self.rows)

    def targets(self, since: int, until: int | None = None) -> dict[int, set[int]]:
        with self.lock:
            out: dict[int, set[int]] = {}
            for node, target in self.rows[since:until]:
                out.setdefault(node, set()).add(target)
            return out

    def find(self, pred, since: int = 0) -> tsc.ActuatorStatus | None:
        """The newest status that `pred` holds for, of those after the first `since`; or None."""
        with self.lock:
            return next((s for s in reversed(self.statuses[since:]) if pred(s)), None)

    def status(self, pred, what: str, since: int = 0, timeout: float = 20.0) -> tsc.ActuatorStatus:
        try:
            return wait_until(lambda: self.find(pred, since), timeout, what)
        except AssertionError:
            with self.lock:
                last = self.statuses[-1] if self.statuses else None
            raise AssertionError(f"timed out after {timeout} s waiting for {what}; last status: {last}") from None

    def next_status(self, what: str) -> tsc.ActuatorStatus:
        """The first status published after this call: counters as they stand from now, not before."""
        with self.lock:
            since = len(self.statuses) + 1   # the one in flight may have been made before this call
        return self.status(lambda s: True, what, since=since)

    def cycles(self, since: int, n: int, what: str) -> None:
        """Wait until the actuator has sent `n` more cycles of RPDO1s (one per drive) after `since`."""
        wait_until(lambda: self.mark() >= since + n * len(CFG.joints), 20, what)

    def still(self, n: int = 25) -> list[float] | None:
        """The pose (deg, joint order) if the last `n` cycles' targets stood still on every drive, else None."""
        with self.lock:
            rows = self.rows[-n * len(CFG.joints):]
        last: dict[int, set[int]] = {}
        for node, target in rows:
            last.setdefault(node, set()).add(target)
        if len(rows) < n * len(CFG.joints) or len(last) < len(CFG.joints) or any(len(v) > 1 for v in last.values()):
            return None
        return [math.degrees(next(iter(last[j.node_id])) / CFG.counts_per_rad) for j in CFG.joints]

    def settled(self, what: str) -> list[float]:
        """Wait until the targets stand still on every drive (0.1 s of cycles); that pose."""
        return wait_until(self.still, 20, what)


def span(watch: Watch, since: int) -> dict[int, tuple[int, int, int]]:
    """Per drive, the first, lowest and highest target since `since`: a failure's message, short."""
    with watch.lock:
        rows = watch.rows[since:]
    first = {}
    for node, target in rows:
        first.setdefault(node, target)
    return {n: (first[n], min(t for m, t in rows if m == n), max(t for m, t in rows if m == n)) for n in sorted(first)}


def near(pose: list[float] | None, deg: list[float], tol_deg: float = 0.5) -> bool:
    return pose is not None and all(abs(x - d) <= tol_deg for x, d in zip(pose, deg))


def stream(bus: Bus, deg: list[float], seconds: float, until=lambda: False) -> int:
    """`deg` on tsc/twin/joints at 100 Hz for `seconds` or until `until()`, each sample freshly stamped,
    as the sim sends them (the actuator refuses a sample older than its 50 ms watchdog); how many were
    sent."""
    pub = bus.publisher(topics.TWIN_JOINTS)
    assert pub.wait_matched(10), f"{bus.service}: no subscriber of {topics.TWIN_JOINTS}"
    sample = JointStates(joints=[JointState(name=n, position=math.radians(x)) for n, x in zip(CFG.joint_names, deg)])
    end, sent = time.monotonic() + seconds, 0
    while time.monotonic() < end and not until():
        pub.put(sample)
        sent += 1
        time.sleep(0.01)
    return sent


def test_a_forged_mirror_stream_moves_nothing(site, start_service, start_drives, zenoh_port):
    """The viewer (authenticated, not the sim) streams a far pose on tsc/twin/joints while the sim is
    alive and its gate open, and the actuator had just followed the sim: no set-point the actuator
    sends changes, and none of the samples even reaches its validation (dropped on arrival). The sim
    then streams the same pose and the drives do move to it, so the check can fail."""
    start_drives()
    act = start_service("services.actuator", "--mode", "mirror", "--tls", str(site), "--status-hz", "10")
    act.wait_for_output("actuator: drives operation enabled", timeout=STARTUP_S)
    with open_as(site, "sim", zenoh_port) as sim, open_as(site, "viewer", zenoh_port) as viewer:
        watch = Watch(sim)
        here = watch.settled("the drives standing after bring-up")
        gate = sim.publisher(topics.TWIN_GATE)
        assert gate.wait_matched(10)
        gate.put(tsc.MirrorGate(open=True))
        # The sim's liveliness and open gate are in place where it counts, in the actuator, once it
        # follows the sim: a stream of the pose the drives stand at (nothing moves), then silence,
        # which the watchdog holds. The forgery below meets exactly this actuator. (Streamed until
        # it follows: on a loaded machine, samples late past the watchdog hold the drives a while.)
        stream(sim, here, 10.0, until=lambda: watch.find(lambda s: s.mode == "mirror"))
        watch.status(lambda s: s.mode == "mirror", "the drives to follow the sim")
        assert watch.settled("the hold's brake done") == pytest.approx(here, abs=0.01)
        # Counters from a status made after the sim's last sample had its effect (a loaded machine
        # delivers a late one after the first hold: it follows, or is refused as stale, and counts).
        held = watch.next_status("a status after the sim's stream")
        assert held.mode == "hold" and "silent" in held.reason, held

        # The forgery: the viewer's publisher matches the actuator's subscriber (declaring one is
        # everyone's right), so its samples do go out to the actuator.
        start = watch.mark()
        sent = stream(viewer, FAR_DEG, STREAM_S)
        watch.cycles(start, 50, "0.2 s more of set-points (samples in flight would act within a cycle)")
        during = watch.targets(start)
        assert sent > 50 and len(during) == len(CFG.joints), (sent, sorted(during))
        assert all(len(v) == 1 for v in during.values()), \
            f"a forged stream moved the drives (node: first, min, max counts): {span(watch, start)}"
        st = watch.next_status("a status after the forgery")
        # still held by the watchdog, and no sample reached the actuator's checks (they count rejects)
        assert st.mode == "hold" and st.watchdog_holds == held.watchdog_holds, st
        assert st.samples_rejected == held.samples_rejected, st

        # The positive control: the same samples from the sim move the drives to the far pose, all the
        # way (streamed until they stand there: 1 s is enough on an idle machine; on a loaded one, late
        # samples have the watchdog hold and resume them on the way, and the follower may overshoot).
        start = watch.mark()
        stream(sim, FAR_DEG, 10.0, until=lambda: near(watch.still(), FAR_DEG))
        moved = watch.targets(start)
        assert len(moved) == len(CFG.joints) and all(len(v) > 1 for v in moved.values()), \
            f"the sim's stream moved nothing either (node: first, min, max counts): {span(watch, start)}"
        now = watch.settled("the drives standing after the sim's stream")
        assert near(now, FAR_DEG), f"the drives stopped at {now}, not at the sim's {FAR_DEG}"
    assert act.stop() == 0


def test_the_audit_names_a_forged_mirror_stream(site, start_service, zenoh_port):
    """Where a person looks, the audit's status, names the viewer's refused puts on tsc/twin/joints
    (its refusals on the slow keys it does name: test_security.py, test_deploy.py's intruder)."""
    # The audit first, so that it holds the meeting port and every session meets it.
    audit = start_service("services.audit", "--tls", str(site))
    audit.wait_for_output("audit: watching", timeout=60)
    # The joints' one consumer, the actuator, subscribed: the viewer's puts go out to it (and the
    # rules drop them there: the test above).
    with open_as(site, "actuator", zenoh_port) as actuator, open_as(site, "viewer", zenoh_port) as viewer:
        actuator.subscribe(topics.TWIN_JOINTS, lambda m, meta: None)
        audits: list[tsc.SecurityAudit] = []
        actuator.subscribe(topics.AUDIT_STATUS, lambda m, meta: audits.append(m))
        stream(viewer, FAR_DEG, STREAM_S)

        def refused():
            return audits and ("viewer", "Put", topics.TWIN_JOINTS) in {(d.identity, d.action, d.key)
                                                                         for d in audits[-1].denials}
        wait_until(refused, 5, f"the audit to name the viewer's puts on {topics.TWIN_JOINTS}")
