"""Emulated CiA 402 drives: CANopen slaves (canopen LocalNode) with the real object dictionary.

Each drive: NMT slave, SDO server, RPDO/TPDO mapping taken from whatever the master wrote by
SDO (read back when NMT starts it), the CiA 402 state machine driven by the controlword, CSP
(mode 8): the target 0x607A received before a SYNC is latched at that SYNC, a first-order motor
(time constant 0x2000) moves toward it, the sync TPDOs are sent. Faults (EMCY sent, statusword
FAULT): following error beyond 0x6065 for longer than 0x6066, a target outside 0x607D, or a
fault drill (an EMCY code written to 0x2001). Quick stop decelerates at 0x6085. Two more drills
for the twin's watch, written by SDO as the fault drill is: 0x2002 = 1 blocks the joint (the
motor stops moving, its following error grows until the drive faults), 0x2003 = 1 silences the
drive (no TPDO any more).

A process of its own, as real drives are: the actuator meets it on a CAN bus that crosses
processes (python-can's udp_multicast, services/canbus.py), and it answers every SYNC on its
own clock (the motor advances one configured period per SYNC). A SYNC it takes in later than one
cycle after it arrived is counted and reported (stdout, at most every 30 s, and the totals at
exit): the figure of a drive emulator falling behind, which the actuator cannot tell from a slow
bus. When the actuator restarts, the drives go back through NMT (pre-operational, PDO mapping by
SDO, operational) and the CiA 402 state machine, as a drive would.

    python -m emulators.drives                           # the drives of this run's emulated bus
    python -m emulators.drives --can socketcan:vcan0     # on a virtual SocketCAN interface
    python -m emulators.drives --rt-priority 60 --cpu 1  # as a real-time process, pinned
    python -m emulators.drives --nodes 1,2,3,4,5         # drive 6 never boots (the actuator names it)
    python -m emulators.drives --device-type 0x191       # not CiA 402 drives (the actuator refuses them)
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import struct
import sys
import threading
import time

import can
import canopen

from services import canbus, realtime
from services.actuator.cia402 import (CSP, EMCY_FOLLOWING_ERROR, EMCY_POSITION_LIMIT, STATUSWORD,
                                      SW_FOLLOWING_ERROR, SW_TARGET_FOLLOWED, emcy_text)
from services.bus import setup_logging
from twin import robot_config
from twin.robot_config import RobotConfig

log = logging.getLogger("tsc.actuator.emulator")

class EmulatedDrive:
    def __init__(self, node_id: int, eds: str, start_counts: int = 0):
        self.node = canopen.LocalNode(node_id, eds)
        self.id = node_id
        self.state = "SWITCH ON DISABLED"   # after the automatic transitions 0 and 1
        self.position = float(start_counts)
        self.velocity = 0.0
        self.latched_target = float(start_counts)
        self.over_window_s = 0.0
        self.syncs = 0
        self.blocked = False   # drill: the joint jams (the motor does not move whatever the target)
        self.silent = False    # drill: the drive stops sending TPDOs
        self._last_cw = 0
        self._tpdos: list = []
        self.tpdos_sent = 0
        self._lock = threading.RLock()
        self._cache: dict[tuple[int, int], object] = {}
        self.node.add_write_callback(self._on_write)
        self._store(0x6064, 0, "<i", start_counts)
        self._store(0x607A, 0, "<i", start_counts)
        self._publish_statusword()

    # object dictionary helpers
    def _store(self, index: int, sub: int, fmt: str, value) -> None:
        self.node.data_store.setdefault(index, {})[sub] = struct.pack(fmt, value)
        self._cache.pop((index, sub), None)

    def _get(self, index: int, sub: int = 0):
        """Decoded object value, cached until something writes that object."""
        key = (index, sub)
        if key not in self._cache:
            self._cache[key] = self._decode(index, sub)
        return self._cache[key]

    def _decode(self, index: int, sub: int):
        od = self.node.object_dictionary[index]
        if not isinstance(od, canopen.objectdictionary.ODVariable):
            od = od[sub]
        return od.decode_raw(self.node.get_data(index, sub))

    def _publish_statusword(self) -> None:
        sw = STATUSWORD[self.state]
        if self.state == "OPERATION ENABLED" and self._get(0x6061) == CSP:
            sw |= SW_TARGET_FOLLOWED
        if self.over_window_s > 0:
            sw |= SW_FOLLOWING_ERROR
        self._store(0x6041, 0, "<H", sw)

    # NMT start: take the PDO mapping the master configured by SDO
    def on_nmt(self, can_id, data, timestamp) -> None:
        if self.node.nmt.state == "OPERATIONAL" and not self._tpdos:
            self.node.rpdo.read()
            self.node.tpdo.read()
            for rpdo in self.node.rpdo.map.values():
                if rpdo.enabled:
                    rpdo.add_callback(self._on_rpdo)
            self._tpdos = [t for t in self.node.tpdo.map.values() if t.enabled and 1 <= (t.trans_type or 0) <= 240]
        elif self.node.nmt.state != "OPERATIONAL" and self._tpdos:
            for rpdo in self.node.rpdo.map.values():
                if rpdo.enabled:
                    self.node.network.unsubscribe(rpdo.cob_id, rpdo.on_message)
            self._tpdos = []

    def _on_rpdo(self, pdo_map) -> None:
        for var in pdo_map:
            if var.length:
                self.node.set_data(var.index, var.subindex, bytes(var.get_data()))

    # controlword and friends
    def _on_write(self, index, subindex, od, data) -> None:
        with self._lock:
            # LocalNode stores the bytes after its callbacks run: decode from `data` meanwhile
            self._cache[(index, subindex)] = od.decode_raw(bytes(data))
            if index == 0x6040:
                self._controlword(struct.unpack("<H", bytes(data))[0])
            elif index == 0x6060:
                mode = struct.unpack("<b", bytes(data))[0]
                self._store(0x6061, 0, "<b", mode)
                self._publish_statusword()
            elif index == 0x2001:
                code = struct.unpack("<H", bytes(data))[0]
                if code:
                    self.fault(code)
            elif index == 0x2002 and bytes(data)[0]:
                self.block()
            elif index == 0x2003 and bytes(data)[0]:
                self.silence()

    def _controlword(self, cw: int) -> None:
        rising_reset = (cw & 0x80) and not (self._last_cw & 0x80)
        self._last_cw = cw
        s = self.state
        if s == "FAULT":
            if rising_reset:
                self.state = "SWITCH ON DISABLED"
                self._store(0x603F, 0, "<H", 0)
                self._store(0x1001, 0, "<B", 0)
                self.over_window_s = 0.0
                self.node.emcy.reset()
        elif cw & 0x02 == 0:                                   # disable voltage
            self.state = "SWITCH ON DISABLED"
        elif cw & 0x06 == 0x02:                                # quick stop
            self.state = "QUICK STOP ACTIVE" if s in ("OPERATION ENABLED", "QUICK STOP ACTIVE") else "SWITCH ON DISABLED"
        elif cw & 0x87 == 0x06:                                # shutdown
            if s in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED"):
                self.state = "READY TO SWITCH ON"
        elif cw & 0x8F == 0x07:                                # switch on
            if s in ("READY TO SWITCH ON", "OPERATION ENABLED"):
                self.state = "SWITCHED ON"
        elif cw & 0x8F == 0x0F:                                # enable operation
            if s in ("SWITCHED ON", "QUICK STOP ACTIVE"):
                # CSP takes the target as is: start from where the motor is, not from a stale target
                self.latched_target = self.position
                self.state = "OPERATION ENABLED"
        self._publish_statusword()

    def fault(self, code: int, emcy: bool = True) -> None:
        """Go to FAULT with error code `code`; emcy=False: a drive whose EMCY is lost (or that
        never sends one), so the master can only tell from the statusword."""
        with self._lock:
            if self.state == "FAULT":
                return
            self.state = "FAULT"
            self.velocity = 0.0
            self._store(0x603F, 0, "<H", code)
            self._store(0x1001, 0, "<B", 0x01)
            # The EMCY goes out before any TPDO can show FAULT (on_sync waits for this lock), as
            # a drive sends it: the master then names the fault by its code, not by the statusword.
            if emcy:
                self.node.emcy.send(code, 0x01)
            self._publish_statusword()
        log.warning("drive %d: fault 0x%04X (%s)", self.id, code, emcy_text(code))

    def block(self) -> None:
        with self._lock:
            self.blocked = True
        log.warning("drive %d: blocked (drill): the motor no longer moves", self.id)

    def silence(self) -> None:
        with self._lock:
            self.silent = True
        log.warning("drive %d: silent (drill): no more TPDOs", self.id)

    # one SYNC: latch, move, report
    def on_sync(self, dt: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        with self._lock:
            self.syncs += 1
            prev = self.position
            if self.state == "OPERATION ENABLED" and self._get(0x6061) == CSP:
                target = self._get(0x607A)
                lo, hi = self._get(0x607D, 1), self._get(0x607D, 2)
                if not lo <= target <= hi:
                    self.fault(EMCY_POSITION_LIMIT)
                else:
                    self.latched_target = float(target)
                    tau = max(self._get(0x2000), 1) / 1000.0
                    if not self.blocked:
                        self.position += (self.latched_target - self.position) * (1.0 - math.exp(-dt / tau))
                    ferr = self.latched_target - self.position
                    self.over_window_s = self.over_window_s + dt if abs(ferr) > self._get(0x6065) else 0.0
                    if self.over_window_s * 1000.0 > self._get(0x6066):
                        self.fault(EMCY_FOLLOWING_ERROR)
                    self._store(0x60F4, 0, "<i", int(round(ferr)))
            elif self.state == "QUICK STOP ACTIVE":
                decel = float(self._get(0x6085))
                v = self.velocity
                v = math.copysign(max(abs(v) - decel * dt, 0.0), v)
                self.position += v * dt
            self.velocity = (self.position - prev) / dt
            self._store(0x6064, 0, "<i", int(round(self.position)))
            self._publish_statusword()
            for tpdo in () if self.silent else self._tpdos:
                if self.syncs % tpdo.trans_type == 0:
                    for var in tpdo:
                        if var.length:
                            var.set_data(self.node.get_data(var.index, var.subindex))
                    tpdo.transmit()
                    self.tpdos_sent += 1


class DriveEmulator:
    """The drives of one robot config on one CAN bus (its own canopen Network)."""

    def __init__(self, cfg: RobotConfig, bus: can.BusABC, start_rad: dict[str, float] | None = None):
        self.cfg = cfg
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = 0.1   # receive thread's poll; bounds how long closing takes
        self.drives: dict[int, EmulatedDrive] = {}
        start_rad = start_rad or {}
        for j in cfg.joints:
            d = EmulatedDrive(j.node_id, str(cfg.eds), cfg.to_counts(start_rad.get(j.name, 0.0)))
            d._store(0x2000, 0, "<H", int(round(cfg.motor_time_constant_s * 1000)))
            self.network.add_node(d.node)
            self.network.subscribe(0, d.on_nmt)   # after the node's own NMT handler
            self.drives[j.node_id] = d
        self.syncs_answered = 0   # SYNCs every drive has answered (an in-process master paces itself by it)
        self.late_syncs = 0       # SYNCs taken in more than one cycle after they arrived
        self.lag_max_s = 0.0      # the longest such wait
        self.network.subscribe(0x80, self._on_sync)
        self.network.connect()

    def _on_sync(self, can_id, data, timestamp) -> None:
        # The motor model advances one configured period per SYNC, not by wall time: the
        # emulated drive is a discrete plant, so a late SYNC can't make it jump. How late it is
        # taken in is measured against its arrival (the receiving socket's timestamp).
        lag = time.time() - timestamp if timestamp else 0.0
        if lag > self.cfg.cycle_s:
            self.late_syncs += 1
            self.lag_max_s = max(self.lag_max_s, lag)
        for d in self.drives.values():
            d.on_sync(self.cfg.cycle_s)
        self.syncs_answered += 1

    def report(self) -> str:
        return (f"{self.syncs_answered} SYNCs answered, {self.late_syncs} taken in more than one cycle late "
                f"(longest {self.lag_max_s * 1000:.1f} ms)")

    def owed(self, syncs_sent: int, tpdos_received: int) -> float:
        """SYNCs these drives still owe a master in this process that has sent `syncs_sent` and
        taken in `tpdos_received` TPDOs: ones this thread has not answered yet, or answers the
        master's receive thread has not taken in yet (per drive). Totals, so a drive that fell
        silent or stopped by NMT owes nothing: DriveWatch deals with it."""
        unanswered = syncs_sent - self.syncs_answered
        untaken = (sum(d.tpdos_sent for d in self.drives.values()) - tpdos_received) / len(self.drives)
        return max(unanswered, untaken)

    def drive(self, joint: str) -> EmulatedDrive:
        return self.drives[next(j.node_id for j in self.cfg.joints if j.name == joint)]

    def close(self) -> None:
        self.network.disconnect()


def main(args: argparse.Namespace) -> int:
    setup_logging("drives", args.verbose)
    if not args.verbose:
        logging.getLogger("canopen").setLevel(logging.WARNING)
    try:
        spec = canbus.parse_can(args.can or canbus.run_spec())
    except ValueError as e:
        print(f"emulators.drives: {e}", file=sys.stderr, flush=True)
        return 2
    # Real-time levers first: the threads canopen starts below inherit the policy and the CPU.
    for refused in realtime.apply(args.rt_priority, args.cpu, whole_process=True):
        print(f"emulators.drives: {refused}; going on without it", flush=True)
    cfg = robot_config.load(args.robot)
    if args.nodes:
        unknown = sorted(set(args.nodes) - {j.node_id for j in cfg.joints})
        if unknown:
            print(f"emulators.drives: --nodes {', '.join(map(str, unknown))}: not a node id of {args.robot}",
                  file=sys.stderr, flush=True)
            return 2
        cfg = dataclasses.replace(cfg, joints=tuple(j for j in cfg.joints if j.node_id in args.nodes))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        can_bus = canbus.open_bus(spec, **({"bitrate": args.bitrate} if args.bitrate else {}))
    except canbus.BusOpenError as e:   # one line: the cause and its fix
        print(f"emulators.drives: {e}", file=sys.stderr, flush=True)
        return 2
    emu = DriveEmulator(cfg, can_bus)
    for d in emu.drives.values():   # another device at these node ids, for the actuator's bring-up checks
        if args.device_type is not None:
            d._store(0x1000, 0, "<I", args.device_type)
        if args.product_code is not None:
            d._store(0x1018, 2, "<I", args.product_code)
    realtime.freeze_gc()
    print(f"emulators.drives: {len(emu.drives)} CiA 402 drives (nodes "
          f"{', '.join(str(i) for i in emu.drives)}) on {spec}", flush=True)
    reported, said = 0, 0.0
    try:
        while not stop.wait(1.0):
            if emu.late_syncs > reported and time.monotonic() - said >= 30.0:
                reported, said = emu.late_syncs, time.monotonic()
                print(f"emulators.drives: falling behind: {emu.report()}", flush=True)
    finally:
        emu.close()
        can_bus.shutdown()
        print(f"emulators.drives: stopped: {emu.report()}", flush=True)
    return 0


def node_ids(text: str) -> set[int]:
    try:
        return {int(t) for t in text.split(",") if t.strip()}
    except ValueError:
        raise argparse.ArgumentTypeError(f"--nodes {text!r}: expected node ids, e.g. 1,2,3") from None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m emulators.drives", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default=str(robot_config.DEFAULT_ROBOT),
                    help="robot config JSON: node ids, EDS file, limits (default %(default)s)")
    ap.add_argument("--can", default="",
                    help="the bus, INTERFACE[:CHANNEL][,KEY=VALUE...] (services/canbus.py), e.g. socketcan:vcan0; "
                         "default: this run's emulated bus, " + canbus.RUN_SPEC_HELP)
    ap.add_argument("--bitrate", type=int, default=0, help="CAN bitrate in bit/s where the interface needs one")
    ap.add_argument("--nodes", type=node_ids, metavar="ID,ID...",
                    help="emulate only these node ids of the robot config (default: all): a drive that never boots")
    ap.add_argument("--device-type", type=lambda t: int(t, 0), metavar="N",
                    help="answer 0x1000 (device type) with N instead of the EDS's 0x00020192 (CiA 402 servo): e.g. "
                         "0x00000191, a CiA 401 I/O module at the drives' node ids")
    ap.add_argument("--product-code", type=lambda t: int(t, 0), metavar="N",
                    help="answer 0x1018:2 (product code) with N instead of the EDS's 0x402: another drive model")
    realtime.add_args(ap, "the drives' threads")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
