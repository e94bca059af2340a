"""CANopen master for the CSP drives: bring-up by SDO/NMT, CiA 402 state machine, cyclic I/O.

Bring-up per node (all by SDO while pre-operational): check it answers (0x1000), map
RPDO1 = controlword 0x6040 + target position 0x607A and TPDO1 = statusword 0x6041 + position
actual 0x6064 + mode display 0x6061, both synchronous (transmission type 1); write the drive's
own limits (0x607D, config limits plus a margin, so the drive is a second line of defence),
following-error window 0x6065, interpolation period 0x60C2; select CSP (0x6060 = 8). Then NMT
start. Walking the state machine up to OPERATION ENABLED needs the cyclic exchange running
(the statusword arrives by TPDO on SYNC), so `enable()` is called once the cycle loop runs.

Every frame, sent or received, goes through `FrameTap` (published on tsc/can/frames, and
optionally written to a python-can log file).
"""
from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass, field

import can
import canopen
from canopen.profiles.p402 import BaseNode402, State402

from services.actuator.cia402 import CSP, emcy_text
from services.canbus import why_not_sent
from twin.robot_config import RobotConfig

log = logging.getLogger("tsc.actuator.master")

CW_QUICK_STOP = State402.CW_QUICK_STOP
CW_DISABLE_VOLTAGE = State402.CW_DISABLE_VOLTAGE
_TPDO1 = struct.Struct("<Hib")   # statusword, position actual, mode display (as mapped in configure)
_TARGET = struct.Struct("<i")    # 0x607A at byte 2 of RPDO1, after the controlword
SDO_TIMEOUT_S = 2.0


class BringUpError(RuntimeError):
    pass


class FrameTap(can.Listener):
    """Collects every CAN frame the master's bus sees or sends, for the cycle loop to drain."""

    def __init__(self, log_path: str | None = None):
        self._frames: list[can.Message] = []
        self._lock = threading.Lock()
        self.sent = 0
        self.received = 0
        self._writer = can.Logger(log_path) if log_path else None

    def on_message_received(self, msg: can.Message) -> None:
        msg.is_rx = True
        with self._lock:
            self.received += 1
            self._frames.append(msg)
            if self._writer:
                self._writer.on_message_received(msg)

    def on_sent(self, msg: can.Message) -> None:
        msg.is_rx = False
        with self._lock:
            self.sent += 1
            self._frames.append(msg)
            if self._writer:
                self._writer.on_message_received(msg)

    def drain(self) -> list[can.Message]:
        with self._lock:
            frames, self._frames = self._frames, []
        return frames

    def stop(self) -> None:
        if self._writer:
            with self._lock:
                self._writer.stop()
                self._writer = None


class TappedNetwork(canopen.Network):
    """canopen Network that shows each sent frame to the tap (python-can has no tx hook)."""

    NOTIFIER_CYCLE = 0.1   # the receive thread's poll; bounds how long closing takes

    def __init__(self, bus: can.BusABC, tap: FrameTap):
        super().__init__(bus)
        self.tap = tap
        self.listeners.append(tap)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        msg = can.Message(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=bytes(data),
                          is_remote_frame=remote, timestamp=time.time())
        with self.send_lock:
            self.bus.send(msg)
        self.tap.on_sent(msg)
        self.check()


@dataclass
class DriveFault:
    node_id: int
    joint: str
    code: int
    text: str
    at: float = field(default_factory=time.monotonic)

    def __str__(self) -> str:
        return f"drive {self.node_id} ({self.joint}) fault 0x{self.code:04X} {self.text}"


class DriveMaster:
    def __init__(self, cfg: RobotConfig, bus: can.BusABC, tap: FrameTap, kernel_sync: bool = False,
                 boot_wait_s: float = 0.0):
        self.cfg = cfg
        self.boot_wait_s = boot_wait_s
        self.tap = tap
        self.network = TappedNetwork(bus, tap)
        self.kernel_sync = kernel_sync
        self.nodes: list[BaseNode402] = []
        self.faults: list[DriveFault] = []   # EMCYs not yet handled by the cycle loop
        self._faults_lock = threading.Lock()
        self.last_emcy: dict[int, int] = {}
        for j in cfg.joints:
            node = BaseNode402(j.node_id, str(cfg.eds))
            # canopen's 0.3 s SDO timeout aborted bring-up when the host was busy (2 cores at load
            # 30 needed more than 1 s); a drive that does not answer at all is named within 4 s
            node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
            self.network.add_node(node)
            node.emcy.add_callback(lambda e, j=j: self._on_emcy(j.node_id, j.name, e))
            self.nodes.append(node)
        self.network.connect()
        self._rpdo = [n.rpdo[1] for n in self.nodes]
        self._tpdo = [n.tpdo[1] for n in self.nodes]
        # per drive (TPDOs received, position, statusword), replaced as one tuple so a reader
        # never pairs a new position with an old count
        self._fb: list[tuple[int, int, int]] = [(0, 0, 0)] * len(self.nodes)
        for i, t in enumerate(self._tpdo):
            t.add_callback(lambda m, i=i: self._on_tpdo(i, m))
        # With a kernel-timed SYNC the cycle loop runs off the SYNC's loopback copy.
        self.sync_count = 0
        self.syncs_sent = 0       # SYNCs this process sent (not the kernel broadcast manager's)
        self._sync_stamp = 0.0
        self._sync_seen = threading.Event()
        if kernel_sync:
            self.network.subscribe(0x80, self._on_sync)

    # ---- bring-up ------------------------------------------------------------------------
    def configure(self) -> list[int]:
        """SDO/NMT part of bring-up; returns the drives' actual positions (counts).

        BringUpError names the drive and the fix: one that never answers, one that is not the drive the
        robot config's EDS describes (device type 0x1000, identity 0x1018), a bus that refuses frames."""
        try:
            return self._configure()
        except can.CanError as e:   # a send refused (SDO retries included): the bus, not one drive
            raise BringUpError(why_not_sent(e)) from e

    def _configure(self) -> list[int]:
        self.network.nmt.state = "PRE-OPERATIONAL"
        actual = []
        # Drives powered up with us (or their emulator started beside us) may still be booting:
        # each gets until `boot_wait_s` after the first request to answer its first SDO.
        deadline = time.monotonic() + self.boot_wait_s
        for j, node in zip(self.cfg.joints, self.nodes):
            while True:
                try:
                    device_type = node.sdo[0x1000].raw
                    break
                except canopen.SdoAbortedError as e:
                    raise BringUpError(f"drive {j.node_id} ({j.name}) refuses to read its device type 0x1000 "
                                       f"({e}) (not a CANopen drive: is node id {j.node_id} right?)") from e
                except canopen.SdoCommunicationError as e:
                    if time.monotonic() >= deadline:
                        raise BringUpError(
                            f"drive {j.node_id} ({j.name}) does not answer SDO: it never booted within {self.boot_wait_s:g} s "
                            f"({e}) (is it powered and on this bus, at node id {j.node_id} and the bus's bitrate? "
                            f"a booting drive sends 0x{0x700 + j.node_id:03X} once: candump shows it; slow boot: "
                            f"--boot-wait)") from e
                    self.network.nmt.state = "PRE-OPERATIONAL"   # a drive that booted meanwhile missed it
            self._check_identity(j, node, device_type)
            rpdo, tpdo = node.rpdo[1], node.tpdo[1]
            for m in (rpdo, node.rpdo[2], tpdo, node.tpdo[2]):
                m.clear()
                m.enabled = False
            rpdo.cob_id, node.rpdo[2].cob_id = 0x200 + j.node_id, 0x300 + j.node_id
            tpdo.cob_id, node.tpdo[2].cob_id = 0x180 + j.node_id, 0x280 + j.node_id
            rpdo.add_variable(0x6040)
            rpdo.add_variable(0x607A)
            tpdo.add_variable(0x6041)
            tpdo.add_variable(0x6064)
            tpdo.add_variable(0x6061)
            for m in (rpdo, tpdo):
                m.trans_type = 1
                m.enabled = True
            for m in (rpdo, node.rpdo[2], tpdo, node.tpdo[2]):
                m.save()
            margin = self.cfg.drive_limit_margin_rad
            node.sdo[0x607D][1].raw = self.cfg.to_counts(j.min_rad - margin)
            node.sdo[0x607D][2].raw = self.cfg.to_counts(j.max_rad + margin)
            node.sdo[0x6065].raw = self.cfg.to_counts(self.cfg.following_error_window_rad)
            node.sdo[0x60C2][1].raw = int(round(self.cfg.cycle_s * 1000))
            node.sdo[0x60C2][2].raw = -3
            if not node.sdo[0x6502].raw & 0x80:
                raise BringUpError(f"drive {j.node_id} ({j.name}) does not support CSP (0x6502)")
            node.sdo[0x6060].raw = CSP
            if node.sdo[0x6061].raw != CSP:
                raise BringUpError(f"drive {j.node_id} ({j.name}) did not switch to CSP (0x6061)")
            pos = node.sdo[0x6064].raw
            actual.append(pos)
            node.setup_402_state_machine(read_pdos=False)
            node.tpdo_values[0x6064] = pos
            self._fb[len(actual) - 1] = (0, pos, node.sdo[0x6041].raw)
            self._rpdo_set(node, CW_DISABLE_VOLTAGE, pos)
        self.network.nmt.state = "OPERATIONAL"
        if self.kernel_sync:
            # SocketCAN broadcast manager: the kernel times the SYNC, not this process.
            self.network.sync.start(self.cfg.cycle_s)
        return actual

    def _check_identity(self, j, node: BaseNode402, device_type: int) -> None:
        """The drive at this node id is the one the EDS describes: a CiA 402 device of its device
        type, and its vendor-ID and product code where the EDS gives them (0 there: any)."""
        eds = self.cfg.eds.name
        want = node.sdo[0x1000].od.default
        if device_type & 0xFFFF != 402 or (want is not None and device_type != want):
            profile = device_type & 0xFFFF
            what = (f"not a CiA 402 drive: its device type 0x1000 is 0x{device_type:08X} (profile CiA {profile})"
                    if profile != 402 else f"another drive: its device type 0x1000 is 0x{device_type:08X}")
            raise BringUpError(f"drive {j.node_id} ({j.name}) is {what}, the robot config's {eds} says "
                               f"0x{want:08X} (is node id {j.node_id} this joint's drive? else fix node_id in "
                               f"the robot config, or give this drive its own EDS)")
        for sub, name in ((1, "vendor-ID"), (2, "product code")):
            want = node.sdo[0x1018][sub].od.default
            if not want:
                continue
            try:
                got = node.sdo[0x1018][sub].raw
            except canopen.SdoAbortedError as e:
                got = f"unreadable ({e})"
            if got != want:
                got = f"0x{got:08X}" if isinstance(got, int) else got
                raise BringUpError(f"drive {j.node_id} ({j.name}) is another device: its {name} 0x1018:{sub} is "
                                   f"{got}, the robot config's {eds} says 0x{want:08X} (is node id {j.node_id} "
                                   f"this joint's drive? else fix node_id in the robot config, or give this "
                                   f"drive its own EDS)")

    def enable(self, timeout: float = 15.0) -> None:
        """Walk every drive to OPERATION ENABLED (needs the cycle loop running). 15 s: the 5 s
        it had ran out on a 2-core host at load 30 (each transition waits for a TPDO)."""
        deadline = time.monotonic() + timeout
        # Judge each drive by a statusword it sent after this call: a drive that has just sent
        # its EMCY may still show OPERATION ENABLED in the last TPDO, and "enabling" it then
        # would succeed against a stale word while it sits in FAULT.
        since = [f[0] for f in self._fb]
        while any(f[0] < c + 2 for f, c in zip(self._fb, since)):
            if time.monotonic() > deadline:
                silent = [j for j, f, c in zip(self.cfg.joints, self._fb, since) if f[0] < c + 2]
                raise BringUpError(f"drive {silent[0].node_id} ({silent[0].name}) sends no TPDO")
            time.sleep(self.cfg.cycle_s)
        for j, node in zip(self.cfg.joints, self.nodes):
            while True:
                try:
                    if node.state == "FAULT":
                        node.controlword = 0x0000
                        time.sleep(2 * self.cfg.cycle_s)
                        node.controlword = 0x0080   # fault reset: rising edge of bit 7
                        time.sleep(3 * self.cfg.cycle_s)
                    node.state = "OPERATION ENABLED"
                    break
                except RuntimeError as e:
                    if time.monotonic() > deadline:
                        raise BringUpError(f"drive {j.node_id} ({j.name}) stuck in {node.state}: {e}") from e

    def quick_stop_all(self) -> None:
        for node in self.nodes:
            if node.state != "FAULT":
                node.rpdo_pointers[0x6040].raw = CW_QUICK_STOP

    def transmit_controlwords(self) -> None:
        """Send every RPDO now (controlword + the target already in it): a quick stop set by
        quick_stop_all() goes out at once instead of with the next cycle's targets."""
        for rpdo in self._rpdo:
            rpdo.transmit()

    # ---- cyclic I/O ----------------------------------------------------------------------
    def _rpdo_set(self, node: BaseNode402, controlword: int | None, target: int) -> None:
        if controlword is not None:
            node.rpdo_pointers[0x6040].raw = controlword
        node.rpdo_pointers[0x607A].raw = target

    def _on_sync(self, can_id, data, timestamp) -> None:
        self.sync_count += 1
        self._sync_stamp = timestamp
        self._sync_seen.set()

    def wait_sync(self, timeout: float) -> float | None:
        """Kernel SYNC mode: block until the next SYNC; its bus timestamp, None on timeout."""
        if not self._sync_seen.wait(timeout):
            return None
        self._sync_seen.clear()
        return self._sync_stamp

    def send_sync(self) -> None:
        if not self.kernel_sync:
            self.network.send_message(0x80, b"")
            self.syncs_sent += 1

    def send_targets(self, targets: list[int]) -> None:
        # RPDO1 is [controlword u16][target i32] (mapped that way in configure); packing the
        # target straight into the map's buffer keeps the controlword the state machine set.
        for rpdo, c in zip(self._rpdo, targets):
            _TARGET.pack_into(rpdo.data, 2, c)
            rpdo.transmit()

    def _on_tpdo(self, i: int, m) -> None:
        sw, pos = _TPDO1.unpack_from(m.data)[:2]
        self._fb[i] = (self._fb[i][0] + 1, pos, sw)

    def feedback(self) -> tuple[list[int], list[int], list[int]]:
        """(positions in counts, statuswords, TPDOs received so far) per drive, as last received.

        On SYNC from this process the n-th TPDO answers the n-th SYNC, so the count tells which
        set-point the position belongs to even when the host falls behind."""
        fb = list(self._fb)
        return [f[1] for f in fb], [f[2] for f in fb], [f[0] for f in fb]

    def tpdos_received(self) -> int:
        """TPDOs received so far, all drives together."""
        return sum(f[0] for f in self._fb)

    def receive_threads(self) -> list:
        """The threads that take the drives' frames in (python-can's Notifier readers): the cycle's
        other half, which the actuator raises with it."""
        notifier = self.network.notifier
        return [t for t in getattr(notifier, "_readers", []) if hasattr(t, "native_id")]

    def states(self) -> list[str]:
        return [n.state for n in self.nodes]

    # ---- faults --------------------------------------------------------------------------
    def _on_emcy(self, node_id: int, joint: str, err: canopen.emcy.EmcyError) -> None:
        if err.code & 0xFF00 == 0:   # error reset
            self.last_emcy[node_id] = 0
            return
        self.last_emcy[node_id] = err.code
        with self._faults_lock:
            self.faults.append(DriveFault(node_id, joint, err.code, emcy_text(err.code)))

    def take_faults(self) -> list[DriveFault]:
        with self._faults_lock:
            out, self.faults = self.faults, []
        return out

    def close(self) -> None:
        try:
            if self.kernel_sync:
                self.network.sync.stop()
            for node in self.nodes:
                # a drive that never sent us its statusword (bring-up stopped before it) is not
                # asked by SDO: one that never booted would hold closing up 2 s, and warn
                if 0x6041 in node.tpdo_values and node.state == "OPERATION ENABLED":
                    node.sdo[0x6040].raw = CW_QUICK_STOP
        except Exception as e:  # the bus may already be gone; closing must still finish
            log.warning("closing: could not quick-stop the drives: %s", e)
        self.network.disconnect()
        self.tap.stop()

