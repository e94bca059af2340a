"""`tsc doctor`: the hardware as this host finds it, against what the robot and shelf configs say.

    tsc doctor [--shelf-port PATH] [--shelf ID] [--seconds S] [--can SPEC] [--robot FILE] [--json]
               [--no-shelf] [--no-can] [--read-only]

serial  the serial ports pyserial finds (device, description, VID:PID), and what the shelf port is.
shelf   --shelf-port (default /tmp/tsc-shelf-<zenoh port>, where the launcher's emulator serves) is
        opened, asked GET_VERSION, and greeted as the shelf service greets it (services/shelf/PROTOCOL.md):
        SET_RATE, START, --seconds s of frames through the service's own parser (services/shelf/protocol.py),
        STOP. Said: the firmware's VERSION answer (name, version, protocol, channels, highest rate; firmware
        older than the query does not answer it, which is said but is no fault), the ACKs, the protocol
        version in the frames' headers, the channel count, the rate by the board's clock and by ours, and
        the receiver's counters (bad CRC, malformed, seq gaps). A port that sends bytes but no valid frame is
        named by what it sent.
CAN     --can SPEC, the actuator's (services/canbus.py; default this run's emulated bus). SocketCAN:
        link up, bitrate, controller state and error counters (`ip -details -statistics -json link
        show DEV`); another python-can interface: what it reports (bus state, channel); the
        udp_multicast bus is said to be emulated (it has no controller to ask).
drives  on that bus, who answers (canopen's scanner: an SDO read of 0x1000 to every node id, and
        whatever else is heard), and per node by SDO: device type 0x1000 (low 16 bits: the profile,
        402 for a drive), identity 0x1018 (vendor, product, revision, serial), statusword 0x6041 (CiA
        402 state), error code 0x603F (named as the actuator names an EMCY), and the NMT state: from
        its heartbeat, else node guarding, else a heartbeat asked for a moment (0x1017 set to 100 ms
        and set back), the one write doctor makes; --read-only leaves it out.

Every finding is compared with --robot (a node per joint; the device type, vendor and product its
EDS names) and --shelf (channel count; the joints its channels drive must be the robot's): each
difference is one line of the verdict and the exit is 1; 0 when nothing differs; 2 for bad usage (a
config that does not load, a bad SPEC). Every step has a timeout: a missing port or a silent bus costs
seconds, never a hang. A section that cannot run says why and fails the verdict, since that hardware
was asked for; --no-shelf and --no-can (the drives too) leave hardware out. The shelf link has room
for one reader: stop the shelf service first (two readers split the bytes, and doctor's STOP halts
the board until the service's next START). The CAN bus is shared: doctor may run beside the actuator.
"""
from __future__ import annotations

import argparse
import collections
import configparser
import json
import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

ACK_TIMEOUT_S = 1.0      # a board answers a command within a frame period; 1 s is the service's own patience
IP_TIMEOUT_S = 3.0
OPEN_TIMEOUT_S = 5.0     # a vendor's CAN library can block in its open
SCAN_WAIT_S = 0.5        # replies to the scanner's 127 requests; configured nodes are asked again after
HEARTBEAT_PROBE_MS = 100
RATE_TOLERANCE = 0.10    # by the board's own clock, a rate off by more than this is not the one asked
HEAD_BYTES = 4096        # what a port sent is named by its first bytes
PROFILE_DRIVE = 402      # CiA 402: drives and motion control
CAN_GOOD_STATES = ("ERROR-ACTIVE",)


def say(text: str) -> None:
    """A diagnostic line on stderr (stdout carries the report)."""
    print(f"tsc doctor: {text}", file=sys.stderr, flush=True)


@dataclass
class Section:
    title: str
    lines: list[str] = field(default_factory=list)      # what was found, as said
    problems: list[str] = field(default_factory=list)   # every difference, and why a section could not run
    data: dict = field(default_factory=dict)            # the same, for --json
    skipped: str = ""                                    # left out on purpose: neither pass nor fail

    def record(self) -> dict:
        return {"skipped": self.skipped, "lines": self.lines, "problems": self.problems, **self.data}


def bounded(fn, timeout: float, what: str):
    """fn() on a thread of its own, at most `timeout` s: a call into a driver may block for good."""
    box: dict = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:   # noqa: BLE001  (handed to the caller as raised)
            box["error"] = e

    t = threading.Thread(target=run, name=f"doctor-{what}", daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        raise TimeoutError(f"{what} did not return within {timeout:g} s")
    if "error" in box:
        raise box["error"]
    return box["value"]


# ---- serial ------------------------------------------------------------------------------

def check_serial(shelf_port: str | None) -> Section:
    from serial.tools import list_ports
    s = Section("serial")
    ports = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        ports.append({"device": p.device, "description": p.description, "hwid": p.hwid,
                      "vid_pid": f"{p.vid:04X}:{p.pid:04X}" if p.vid is not None else "",
                      "serial_number": p.serial_number or "", "manufacturer": p.manufacturer or ""})
    s.data["ports"] = ports
    if ports:
        s.lines.append(table([["DEVICE", "DESCRIPTION", "VID:PID", "HWID"]] +
                             [[p["device"], p["description"], p["vid_pid"] or "-", p["hwid"]] for p in ports]))
    else:
        s.lines.append("no serial port found (pyserial)")
    if shelf_port:
        real = os.path.realpath(shelf_port)
        listed = next((p for p in ports if os.path.realpath(p["device"]) == real), None)
        if not os.path.exists(shelf_port):
            where = "does not exist"
        elif listed:
            where = f"is {listed['device']} above" + (f" ({listed['vid_pid']})" if listed["vid_pid"] else "")
        elif real.startswith("/dev/pts/"):
            # an emulator's pty (python -m emulators.shelf): no USB device behind it for pyserial to list
            where = f"-> {real}, a pseudo-terminal (an emulator?), which pyserial does not list"
        else:
            where = f"-> {real}, not among the ports pyserial lists"
        s.data["shelf_port"] = {"path": shelf_port, "realpath": real, "exists": os.path.exists(shelf_port)}
        s.lines.append(f"shelf port {shelf_port} {where}")
    return s


# ---- shelf -------------------------------------------------------------------------------

def counting_parser():
    """The shelf service's own parser, also counting the bytes fed and keeping the first of them."""
    from services.shelf import protocol

    class CountingParser(protocol.FrameParser):
        def __init__(self) -> None:
            super().__init__()
            self.bytes_in = 0
            self.head = bytearray()

        def feed(self, data: bytes):
            self.bytes_in += len(data)
            if len(self.head) < HEAD_BYTES:
                self.head += data[:HEAD_BYTES - len(self.head)]
            return super().feed(data)

    return CountingParser()


def what_came(head: bytes, total: int) -> str:
    """Words for bytes in which no valid frame was found."""
    from services.shelf import protocol
    shown = head[:16].hex(" ")
    text = head[:64]
    printable = sum(32 <= b < 127 or b in (9, 10, 13) for b in text)
    kind = ""
    if text and printable >= 0.9 * len(text):
        kind = f", text {bytes(text).decode('ascii', 'replace')!r}"
    versions = {head[i + 2] for i in range(len(head) - 2) if head[i:i + 2] == protocol.SYNC}
    hint = ""
    if versions and protocol.VERSION not in versions:
        # a board of another protocol version: its frames are found by their sync, and refused
        hint = (f"; sync AA 55 followed by version byte(s) {', '.join(f'0x{v:02X}' for v in sorted(versions)[:4])}: "
                f"a board of another protocol version? (this host speaks {protocol.VERSION})")
    return f"{total} bytes, no valid frame: not a shelf? (first bytes {shown}{kind}{hint})"


def check_shelf(port: str, shelf, robot, rate_hz: int, seconds: float, baud: int = 921600) -> Section:
    """Greet the board as the service does, listen `seconds` s, compare with the shelf config."""
    import serial
    from services.shelf import protocol
    from services.shelf.link import SerialLink

    s = Section("shelf")
    s.data.update(port=port, shelf_config=shelf.shelf_id, config_channels=shelf.n_channels)
    # The configs first: they need no board.
    robot_joints = set(robot.joint_names)
    for c in shelf.mapped:
        if c.joint not in robot_joints:
            s.problems.append(f"shelf {shelf.shelf_id!r} channel {c.channel} ({c.name}) drives joint {c.joint!r}, "
                              f"which robot {robot.name!r} does not have")
    undriven = [j for j in robot.joint_names if j not in shelf.joint_names]
    if undriven:
        s.problems.append(f"shelf {shelf.shelf_id!r} drives no channel for robot {robot.name!r}'s joint(s) "
                          f"{', '.join(undriven)}: a demonstration cannot move them")
    s.lines.append(f"shelf config {shelf.shelf_id!r}: {shelf.n_channels} channels, {len(shelf.mapped)} drive "
                   f"robot joints ({', '.join(shelf.joint_names)})")
    if not os.path.exists(port):
        s.problems.append(f"shelf port {port} does not exist (board unplugged? another path: --shelf-port; "
                          f"no shelf here: --no-shelf)")
        return s
    link = SerialLink(port, baud)
    link.parser = counting_parser()
    acks: dict[int, int] = {}
    frames: list[tuple[float, object]] = []   # (host monotonic s, SAMPLES frame)
    versions: list = []                       # VERSION answers (protocol.VersionInfo)

    def pump(until: float, done=None) -> bool:
        while time.monotonic() < until:
            for f in link.read_frames():
                if f.type == protocol.ACK and len(f.values) >= 2:
                    acks[f.values[0]] = f.values[1]
                elif f.type == protocol.VERSION_INFO:
                    versions.append(protocol.decode_version(f.values))   # the parser let only sound ones by
                elif f.type == protocol.SAMPLES:
                    frames.append((time.monotonic(), f))
            if done is not None and done():
                return True
        return False

    t_open = time.monotonic()
    try:
        link.open()
    except (serial.SerialException, OSError, ValueError) as e:
        s.problems.append(f"shelf port {port} does not open: {one_line(e)}")
        return s
    listened = 0.0
    try:
        # First, while the board is idle; a late answer is still taken while doctor listens on.
        link.send(protocol.GET_VERSION)
        pump(time.monotonic() + ACK_TIMEOUT_S, lambda: bool(versions))
        link.send(protocol.SET_RATE, rate_hz)
        pump(time.monotonic() + ACK_TIMEOUT_S, lambda: protocol.SET_RATE in acks)
        link.send(protocol.START)
        t0 = time.monotonic()
        pump(t0 + ACK_TIMEOUT_S, lambda: protocol.START in acks or bool(frames))
        pump(time.monotonic() + seconds)
        listened = time.monotonic() - t0
        link.send(protocol.STOP)
        if acks:   # a board that acknowledged nothing so far will not start with STOP
            pump(time.monotonic() + ACK_TIMEOUT_S, lambda: protocol.STOP in acks)
    except (serial.SerialException, OSError) as e:
        s.problems.append(f"shelf port {port} failed while doctor talked to it: {one_line(e)}")
    finally:
        link.close()
    p = link.parser
    s.data.update(acks={protocol.TYPES.get(k, hex(k)): v for k, v in acks.items()}, bytes=p.bytes_in,
                  frames_valid=p.good, samples=len(frames), listened_s=round(listened, 3))

    def ack_text(t: int) -> str:
        name = protocol.TYPES[t]
        return f"{name} no ACK" if t not in acks else f"{name} {'ok' if acks[t] == 0 else 'REFUSED'}"

    if versions:
        v = versions[0]
        s.data["firmware"] = {"name": v.name, "version": v.version, "protocol": v.protocol,
                              "channels": v.channels, "max_rate_hz": v.max_rate_hz}
        s.lines.append(f"firmware: {v.name} {v.version or '(no version)'}, protocol {v.protocol}, {v.channels} "
                       f"channels, up to {v.max_rate_hz} Hz (its VERSION answer to GET_VERSION)")
        if v.channels != shelf.n_channels:
            s.problems.append(f"the board's firmware ({v.firmware}) says {v.channels} channels, shelf config "
                              f"{shelf.shelf_id!r} has {shelf.n_channels}")
    elif p.good:   # a shelf (it sends valid frames) that keeps its version to itself: said, no fault
        s.data["firmware"] = None
        s.lines.append(f"firmware: the device does not answer GET_VERSION (firmware before "
                       f"{protocol.VERSION_QUERY_SINCE}, which added it; the protocol byte of its frames is all "
                       f"it says of itself)")
    s.lines.append(f"handshake: {ack_text(protocol.SET_RATE)} ({rate_hz} Hz), {ack_text(protocol.START)}, "
                   f"{ack_text(protocol.STOP)}")
    if acks.get(protocol.SET_RATE, 0) != 0:
        s.problems.append(f"the board refused SET_RATE {rate_hz} Hz")
    if p.good == 0:
        if p.bytes_in == 0:
            s.problems.append(f"shelf port {port}: not a byte in {time.monotonic() - t_open:.1f} s after SET_RATE "
                              f"and START: the board does not answer (no firmware running? a UART at another baud "
                              f"than {baud}?)")
        else:
            s.problems.append(f"shelf port {port}: {what_came(bytes(p.head), p.bytes_in)}")
        return s
    s.lines.append(f"protocol version {protocol.VERSION}: the header of each of its {p.good} valid frames")
    s.data["protocol_version"] = protocol.VERSION
    if not frames:
        s.problems.append(f"shelf port {port}: the board answers commands but sent no SAMPLES frame in {listened:.1f} s")
        return s
    widths = collections.Counter(len(f.values) for _, f in frames)
    s.data["channels"] = dict(widths)
    s.lines.append("channels: " + ", ".join(f"{n} ({k} frames)" for n, k in sorted(widths.items())) +
                   f"; shelf config {shelf.shelf_id!r}: {shelf.n_channels}")
    if set(widths) != {shelf.n_channels}:
        s.problems.append(f"the board sends {'/'.join(str(n) for n in sorted(widths))} channels, shelf config "
                          f"{shelf.shelf_id!r} has {shelf.n_channels} (the service drops every such frame)")
    gaps, span_us, reboots = 0, 0, 0
    for (_, a), (_, b) in zip(frames, frames[1:]):
        step = (b.time_us - a.time_us) % (1 << 32)
        if step >= 1 << 31:
            # the clock went back: the board rebooted (as the service tells it); a new sequence
            reboots += 1
            continue
        gaps += (b.seq - a.seq - 1) % 65536
        span_us += step
    host_span = frames[-1][0] - frames[0][0]
    board_hz = (len(frames) - 1 - reboots) / (span_us / 1e6) if span_us else None
    host_hz = (len(frames) - 1) / host_span if host_span > 0 else None
    s.data.update(rate_board_hz=board_hz, rate_host_hz=host_hz, rate_asked_hz=rate_hz, bad_crc=p.bad_crc,
                  malformed=p.malformed, gaps=gaps, false_syncs=p.false_syncs, bytes_skipped=p.bytes_skipped,
                  reboots=reboots)
    fmt = lambda hz: f"{hz:.1f} Hz" if hz else "-"   # noqa: E731
    s.lines.append(f"rate: {fmt(board_hz)} by the board's clock, {fmt(host_hz)} here ({len(frames)} frames in "
                   f"{listened:.1f} s; asked {rate_hz} Hz)")
    if board_hz and acks.get(protocol.SET_RATE) == 0 and abs(board_hz - rate_hz) > RATE_TOLERANCE * rate_hz:
        s.problems.append(f"the board streams at {board_hz:.1f} Hz by its own clock after acknowledging "
                          f"SET_RATE {rate_hz} Hz")
    s.lines.append(f"errors: {p.bad_crc} bad CRC, {p.malformed} malformed, {gaps} lost (seq gaps); "
                   f"{p.false_syncs} false syncs, {p.bytes_skipped} bytes skipped")
    if reboots:
        s.problems.append(f"the board's clock restarted {reboots} time(s) while doctor listened: it rebooted")
    if protocol.SET_RATE not in acks or protocol.START not in acks:
        s.problems.append("the board streams but did not acknowledge " +
                          " and ".join(protocol.TYPES[t] for t in (protocol.SET_RATE, protocol.START) if t not in acks) +
                          " (firmware that sends no ACK? another reader on the port, the shelf service?)")
    if p.bad_crc or p.malformed or gaps:
        s.problems.append(f"shelf link errors in {listened:.1f} s: {p.bad_crc} bad CRC, {p.malformed} malformed, "
                          f"{gaps} frames lost")
    return s


# ---- CAN ---------------------------------------------------------------------------------

def ip_link(dev: str) -> dict | str:
    """`ip -details -statistics -json link show DEV` as a dict, or why there is none."""
    try:
        r = subprocess.run(["ip", "-details", "-statistics", "-json", "link", "show", "dev", dev],
                           capture_output=True, text=True, timeout=IP_TIMEOUT_S)
    except FileNotFoundError:
        return "`ip` (iproute2) is not installed: no link state to read"
    except subprocess.TimeoutExpired:
        return f"`ip link show {dev}` did not answer within {IP_TIMEOUT_S:g} s"
    if r.returncode:
        return f"no interface {dev} ({' '.join(r.stderr.split()) or 'ip exited ' + str(r.returncode)})"
    try:
        return json.loads(r.stdout)[0]
    except (ValueError, IndexError) as e:
        return f"`ip -json link show {dev}` printed what does not parse ({e})"


def socketcan_findings(link: dict, dev: str, bitrate: int | None) -> tuple[list[str], list[str], dict, bool]:
    """(lines, problems, data, usable) of one `ip -details -statistics -json` link record."""
    lines, problems = [], []
    flags = link.get("flags") or []
    up = "UP" in flags
    info = link.get("linkinfo") or {}
    kind = info.get("info_kind", "")
    d = info.get("info_data") or {}
    x = info.get("info_xstats") or {}
    stats = link.get("stats64") or link.get("stats") or {}
    rx, tx = stats.get("rx") or {}, stats.get("tx") or {}
    data = {"device": dev, "kind": kind, "up": up, "operstate": link.get("operstate"), "state": d.get("state"),
            "bitrate": (d.get("bittiming") or {}).get("bitrate"),
            "sample_point": (d.get("bittiming") or {}).get("sample_point"),
            "berr_counter": d.get("berr_counter"), "restart_ms": d.get("restart_ms"), "xstats": x,
            "rx": {k: rx.get(k) for k in ("packets", "errors", "dropped", "over_errors") if k in rx},
            "tx": {k: tx.get(k) for k in ("packets", "errors", "dropped") if k in tx}}
    lines.append(f"{dev}: {'up' if up else 'DOWN'} (operstate {link.get('operstate', '?')}), kind {kind or '?'}")
    if not up:
        problems.append(f"CAN interface {dev} is down (`ip link set {dev} up type can bitrate B`)")
    if kind == "vcan":
        lines.append("virtual SocketCAN (vcan): no controller, so no bitrate, bus state or error counters")
    elif kind != "can":
        problems.append(f"{dev} is a {kind or link.get('link_type', '?')} interface, not a CAN controller")
    else:
        state, bt = d.get("state", "?"), d.get("bittiming") or {}
        berr = d.get("berr_counter") or {}
        lines.append(f"controller state {state}, bitrate {bt.get('bitrate', '?')} bit/s (sample point "
                     f"{bt.get('sample_point', '?')}), error counters tx {berr.get('tx', '?')} rx {berr.get('rx', '?')}"
                     f", restart-ms {d.get('restart_ms', '?')}")
        if x:
            lines.append("since up: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in x.items()))
        if state not in CAN_GOOD_STATES:
            why = {"BUS-OFF": "it sends nothing (wiring, termination, or a bitrate no node shares)",
                   "ERROR-PASSIVE": "error counters at 128 or more: frames are failing",
                   "ERROR-WARNING": "error counters at 96 or more: frames are failing",
                   "STOPPED": "the controller is stopped"}.get(state, "not error-active")
            problems.append(f"CAN controller {dev} is {state}: {why}")
        if bitrate and bt.get("bitrate") and int(bt["bitrate"]) != bitrate:
            problems.append(f"CAN interface {dev} runs at {bt['bitrate']} bit/s, {bitrate} expected (--bitrate)")
    if rx or tx:
        lines.append(f"traffic: rx {rx.get('packets', '?')} frames ({rx.get('errors', 0)} errors, "
                     f"{rx.get('dropped', 0)} dropped), tx {tx.get('packets', '?')} ({tx.get('errors', 0)} errors, "
                     f"{tx.get('dropped', 0)} dropped)")
    usable = up and (kind == "vcan" or (kind == "can" and d.get("state") != "BUS-OFF"))
    return lines, problems, data, usable


def check_can(spec, bitrate: int | None):
    """(Section, the open bus or None). The bus is opened once, for the drives too."""
    import can
    from services import canbus
    s = Section("CAN")
    s.data.update(spec=str(spec), interface=spec.interface, channel=spec.channel)
    s.lines.append(f"bus {spec}")
    usable = True
    if spec.interface == "socketcan":
        link = ip_link(spec.channel)
        if isinstance(link, str):
            s.problems.append(f"CAN interface {spec.channel}: {link}")
            usable = not link.startswith("no interface")   # without `ip`, the bus may still carry the drives
        else:
            lines, problems, data, usable = socketcan_findings(link, spec.channel, bitrate)
            s.lines += lines
            s.problems += problems
            s.data["link"] = data
    elif spec.emulated_elsewhere:
        s.lines.append(f"emulated: UDP multicast group {spec.channel} port {spec.kwargs.get('port', '?')} "
                       f"(python -m emulators.drives): no controller, so no bitrate, bus state or error counters")
        s.data["emulated"] = True
    if not usable:
        s.data["opened"] = False
        return s, None
    try:
        bus = bounded(lambda: canbus.open_bus(spec), OPEN_TIMEOUT_S, f"opening {spec}")
    except Exception as e:   # noqa: BLE001  (an interface raises what it likes at its door: each is a finding)
        why = one_line(e)   # canbus may already say which bus, and the fix
        s.problems.append(why if why.startswith("cannot open CAN bus") else f"CAN bus {spec} does not open: {why}")
        s.data["opened"] = False
        return s, None
    s.data["opened"] = True
    if spec.interface not in ("socketcan", "udp_multicast"):
        try:
            state = bus.state.name
        except (NotImplementedError, AttributeError, can.CanError):
            state = "not reported"
        s.data.update(bus_state=state, channel_info=str(getattr(bus, "channel_info", "")))
        s.lines.append(f"python-can {spec.interface}: bus state {state}, channel {bus.channel_info}")
        if state in ("PASSIVE", "ERROR"):
            s.problems.append(f"CAN bus {spec}: python-can reports bus state {state}")
    return s, bus


# ---- drives ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Expected:
    """What the robot config's EDS says its drives are (None: it does not say)."""
    eds: str
    device_type: int | None
    vendor: int | None
    product: int | None


def expected_from(robot) -> Expected:
    import canopen
    od = canopen.import_od(str(robot.eds))

    def default(index: int, sub: int | None = None) -> int | None:
        try:
            var = od[index] if sub is None else od[index][sub]
            v = var.default
        except (KeyError, TypeError):
            return None
        # 0 in an EDS's identity is "not assigned": it names no vendor or product to hold a drive to
        return v if isinstance(v, int) and (v or sub is None) else None

    return Expected(robot.eds.name, default(0x1000), default(0x1018, 1), default(0x1018, 2))


def u(data: bytes) -> int:
    return int.from_bytes(bytes(data[:4]), "little")


def read_node(node, timeout: float) -> dict:
    """One node's objects by SDO; {"answers": False} when 0x1000 gets no reply."""
    import canopen
    node.sdo.RESPONSE_TIMEOUT = timeout
    out: dict = {"node": node.id}
    try:
        out["device_type"] = u(node.sdo.upload(0x1000, 0))
    except canopen.SdoCommunicationError as e:
        return {**out, "answers": False, "why": one_line(e)}
    except canopen.SdoAbortedError as e:
        out["device_type"], out["device_type_error"] = None, one_line(e)
    out["answers"] = True
    for key, index, sub in (("vendor", 0x1018, 1), ("product", 0x1018, 2), ("revision", 0x1018, 3),
                            ("serial", 0x1018, 4), ("statusword", 0x6041, 0), ("error_code", 0x603F, 0),
                            ("error_register", 0x1001, 0), ("heartbeat_ms", 0x1017, 0)):
        try:
            out[key] = u(node.sdo.upload(index, sub))
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError):
            out[key] = None    # a drive without that object: said as "-", judged where it matters
    return out


@dataclass
class Heard:
    """What the bus said: SDO reads per node, NMT states and how each was learnt, EMCYs."""
    ids: list[int]                                     # the nodes asked: configured, and found by the scanner
    results: dict[int, dict] = field(default_factory=dict)
    nmt: dict[int, int] = field(default_factory=dict)  # node -> NMT state byte (heartbeat / guarding reply)
    how: dict[int, str] = field(default_factory=dict)
    emcys: list[tuple[int, int, int]] = field(default_factory=list)   # (node, error code, error register)
    found_late: list[int] = field(default_factory=list)              # heard only while we read
    not_restored: list[str] = field(default_factory=list)


def listen(bus, configured: list[int], sdo_timeout: float, read_only: bool) -> Heard:
    """Scan, read every node by SDO, learn NMT states; the bus is shut when it returns."""
    import canopen
    lock = threading.Lock()
    nmt: dict[int, int] = {}
    emcys: list[tuple[int, int, int]] = []

    def on_heartbeat(can_id: int, data: bytearray, _ts: float) -> None:
        if data:
            with lock:
                nmt[can_id - 0x700] = data[0] & 0x7F   # bit 7: node guarding's toggle

    def on_emcy(can_id: int, data: bytearray, _ts: float) -> None:
        if len(data) >= 3:
            code = int.from_bytes(bytes(data[:2]), "little")
            if code:   # 0x0000: an error reset, not an error
                with lock:
                    emcys.append((can_id - 0x80, code, data[2]))

    # canopen logs each SDO timeout it aborts ("Transfer aborted by client"): the report says it, once
    logging.getLogger("canopen").setLevel(logging.CRITICAL)
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.1
    for nid in range(1, 128):
        network.subscribe(0x700 + nid, on_heartbeat)
        network.subscribe(0x80 + nid, on_emcy)
    network.connect()
    try:
        network.scanner.search()
        time.sleep(SCAN_WAIT_S)
        h = Heard(sorted(set(configured) | set(network.scanner.nodes)), nmt=nmt, emcys=emcys)
        nodes = {nid: network.add_node(canopen.RemoteNode(nid, canopen.ObjectDictionary())) for nid in h.ids}

        def read(nid: int) -> None:
            h.results[nid] = read_node(nodes[nid], sdo_timeout)

        # in parallel: a silent bus costs one SDO timeout (and canopen's one retry), not one per node
        threads = [threading.Thread(target=read, args=(nid,), daemon=True) for nid in h.ids]
        for t in threads:
            t.start()
        for t in threads:
            t.join(4 * sdo_timeout + 2.0)
        answering = [nid for nid in h.ids if h.results.get(nid, {}).get("answers")]
        h.how = {nid: "heartbeat" for nid in nmt}
        # A drive that sends no heartbeat may answer node guarding (a remote frame on 0x700 + id).
        quiet = [nid for nid in answering if nid not in nmt]
        for nid in quiet:
            network.send_message(0x700 + nid, b"", remote=True)
        wait_until(lambda: all(n in nmt for n in quiet), 0.3)
        h.how.update({nid: "node guarding" for nid in quiet if nid in nmt})
        # Else it is asked for a heartbeat for a moment, and 0x1017 is set back as it was.
        asked = [nid for nid in quiet if nid not in nmt and h.results[nid].get("heartbeat_ms") is not None]
        if asked and not read_only:
            written = []
            try:
                for nid in asked:
                    try:
                        nodes[nid].sdo.download(0x1017, 0, HEARTBEAT_PROBE_MS.to_bytes(2, "little"))
                        written.append(nid)
                    except (canopen.SdoAbortedError, canopen.SdoCommunicationError):
                        pass   # a drive that refuses: its NMT state stays unsaid
                wait_until(lambda: all(n in nmt for n in written), 3 * HEARTBEAT_PROBE_MS / 1000 + 0.5)
            finally:
                for nid in written:
                    was = h.results[nid]["heartbeat_ms"]
                    try:
                        nodes[nid].sdo.download(0x1017, 0, was.to_bytes(2, "little"))
                    except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as e:
                        h.not_restored.append(f"node {nid}: its heartbeat time 0x1017 could not be set back to "
                                              f"{was} ms: {one_line(e)}")
            h.how.update({nid: "heartbeat asked for" for nid in written if nid in nmt})
        h.found_late = sorted(set(network.scanner.nodes) - set(h.ids))
    finally:
        network.disconnect()
    return h


def check_drives(bus, robot, robot_path: str, expected: Expected, sdo_timeout: float, read_only: bool) -> Section:
    from canopen.nmt import NMT_STATES
    from services.actuator.cia402 import emcy_text, state_name

    s = Section("drives")
    joint_of = {j.node_id: j.name for j in robot.joints}
    s.lines.append(f"robot {robot.name!r} ({robot_path}): nodes " +
                   ", ".join(f"{n} {j}" for n, j in joint_of.items()))
    named = lambda what, v: f"{what} 0x{v:08X}" if v is not None else f"{what} not named"   # noqa: E731
    s.lines.append(f"its EDS {expected.eds}: " + ", ".join(
        (named("device type", expected.device_type), named("vendor", expected.vendor),
         named("product", expected.product))))
    h = listen(bus, list(joint_of), sdo_timeout, read_only)
    s.problems += h.not_restored
    rows = [["NODE", "JOINT", "DEVICE TYPE", "VENDOR", "PRODUCT", "REVISION", "SERIAL", "NMT", "CiA 402 STATE",
             "ERROR 0x603F"]]
    hexs = lambda v: "-" if v is None else f"0x{v:08X}"   # noqa: E731
    drives = []
    for nid in h.ids:
        r = h.results.get(nid) or {"node": nid, "answers": False, "why": "no reply"}
        joint = joint_of.get(nid, "")
        nmt = NMT_STATES.get(h.nmt[nid], f"0x{h.nmt[nid]:02X}") if nid in h.nmt else None
        r.update(joint=joint, nmt=nmt, nmt_from=h.how.get(nid, ""),
                 state=state_name(r["statusword"]) if r.get("statusword") is not None else None)
        drives.append(r)
        label = f"node {nid}" + (f" ({joint})" if joint else "")
        if not r["answers"]:
            rows.append([str(nid), joint, "no answer", "", "", "", "", nmt or "-", "", ""])
            if joint:
                extra = f"; it sends heartbeats ({nmt}) but no SDO reply" if nmt else ""
                s.problems.append(f"{label} does not answer (no SDO reply to 0x1000 within {sdo_timeout:g} s, "
                                  f"asked twice){extra}")
            continue
        code = r.get("error_code")
        err = "-" if code is None else ("0" if code == 0 else f"0x{code:04X} {emcy_text(code)}")
        rows.append([str(nid), joint or "(none)", hexs(r["device_type"]), hexs(r.get("vendor")), hexs(r.get("product")),
                     hexs(r.get("revision")), hexs(r.get("serial")),
                     f"{nmt} ({h.how.get(nid)})" if nmt else "not said", r["state"] or "-", err])
        if not joint:
            s.problems.append(f"node {nid} answers but robot {robot.name!r} names no joint for it ({robot_path})")
            continue
        s.problems += judge_drive(label, r, expected, emcy_text)
    s.lines.append(table(rows))
    s.lines.append("NMT state: from its heartbeat, node guarding, or a heartbeat asked for a moment " +
                   ("(--read-only: not asked)" if read_only else "(0x1017 then set back)"))
    for nid in h.found_late:
        s.problems.append(f"node {nid} was heard on the bus but robot {robot.name!r} names no joint for it ({robot_path})")
    for nid, code, reg in h.emcys:
        s.lines.append(f"EMCY from node {nid}: 0x{code:04X} ({emcy_text(code)}), error register 0x{reg:02X}")
        s.problems.append(f"node {nid}" + (f" ({joint_of[nid]})" if nid in joint_of else "") +
                          f" sent EMCY 0x{code:04X} ({emcy_text(code)}) while doctor listened")
    s.data.update(robot=robot.name, robot_config=robot_path, expected=expected.__dict__, nodes=drives,
                  emcy=[{"node": n, "code": c, "register": g} for n, c, g in h.emcys])
    return s


def judge_drive(label: str, r: dict, expected: Expected, emcy_text) -> list[str]:
    """A configured node that answered, against its EDS and the profile: what differs."""
    out = []
    dt = r.get("device_type")
    if dt is None:
        out.append(f"{label}: its device type 0x1000 does not read ({r.get('device_type_error')})")
    else:
        eds_says = (f"the robot config's EDS {expected.eds} says 0x{expected.device_type:08X}"
                    if expected.device_type is not None and dt != expected.device_type else "")
        if dt & 0xFFFF != PROFILE_DRIVE:
            out.append(f"{label}: device type 0x{dt:08X} is not a CiA 402 drive (profile {dt & 0xFFFF} = "
                       f"0x{dt & 0xFFFF:04X}; a drive's is 402 = 0x0192)" + (f"; {eds_says}" if eds_says else ""))
        elif eds_says:
            out.append(f"{label}: device type 0x{dt:08X}, {eds_says}")
    for key, want in (("vendor", expected.vendor), ("product", expected.product)):
        got = r.get(key)
        if want is not None and got is not None and got != want:
            out.append(f"{label}: {key} 0x{got:08X}, the robot config's EDS {expected.eds} says 0x{want:08X}")
    code = r.get("error_code")
    if code:
        out.append(f"{label}: fault 0x{code:04X} ({emcy_text(code)}) in its error code 0x603F")
    elif r.get("state") in ("FAULT", "FAULT REACTION ACTIVE"):
        out.append(f"{label}: in {r['state']} (statusword 0x{r['statusword']:04X}), error code 0")
    if r.get("nmt") == "STOPPED":
        out.append(f"{label}: NMT STOPPED")
    return out


# ---- the report --------------------------------------------------------------------------

def one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def table(rows: list[list[str]], indent: str = "") -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join(indent + "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def wait_until(pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True


def doctor(args: argparse.Namespace, robot, robot_path: str, expected: Expected, shelf, spec) -> list[Section]:
    sections = [check_serial(None if args.no_shelf else args.shelf_port)]
    if args.no_shelf:
        sections.append(Section("shelf", skipped="left out (--no-shelf)"))
    else:
        say(f"shelf: greeting {args.shelf_port} and listening {args.seconds:g} s")
        # Each step has its own timeout; this bound is for a driver that blocks in a call pyserial
        # cannot time out (an open, a close).
        limit = args.seconds + 3 * ACK_TIMEOUT_S + 10.0
        sections.append(guarded("shelf", limit, lambda: check_shelf(args.shelf_port, shelf, robot, args.rate,
                                                                      args.seconds, args.baud)))
    if args.no_can:
        sections += [Section("CAN", skipped="left out (--no-can)"), Section("drives", skipped="left out (--no-can)")]
        return sections
    say(f"CAN: {spec}")
    can_section, bus = check_can(spec, args.bitrate or spec.kwargs.get("bitrate"))
    sections.append(can_section)
    if bus is None:
        d = Section("drives")
        d.problems.append("drives not checked: no usable CAN bus (the CAN line before this)")
        sections.append(d)
        return sections
    say(f"drives: scanning node ids 1-127, SDO timeout {args.sdo_timeout:g} s")
    # SDO waits are bounded by --sdo-timeout; a send is not (python-can blocks while a controller's
    # queue is full, as on a bus where no node acknowledges): the whole section is.
    limit = 4 * args.sdo_timeout + SCAN_WAIT_S + 3 * HEARTBEAT_PROBE_MS / 1000 + 10.0
    d = guarded("drives", limit, lambda: check_drives(bus, robot, robot_path, expected, args.sdo_timeout,
                                                       args.read_only))
    if d.problems and not d.lines:   # it failed under us: the bus may still be open
        try:
            bus.shutdown()
        except Exception:   # noqa: BLE001  (shutting down what already failed: nothing more to say)
            pass
    sections.append(d)
    return sections


def guarded(title: str, limit: float, check) -> Section:
    """check() as a Section, or a Section saying why it did not finish."""
    try:
        return bounded(check, limit, title)
    except TimeoutError as e:
        why = f"{title} not checked: {e} (a driver call blocked)"
    except Exception as e:   # noqa: BLE001  (the hardware failed under us: the section's failure, said)
        why = f"{title} not checked: {type(e).__name__}: {one_line(e)}"
    s = Section(title)
    s.problems.append(why)
    return s


def cmd_doctor(args: argparse.Namespace) -> int:
    from services import canbus
    from twin import robot_config
    from twin.shelf_model import ShelfConfig

    if args.seconds <= 0 or args.sdo_timeout <= 0 or not 1 <= args.rate <= 1000:
        say("--seconds and --sdo-timeout must be positive, --rate 1..1000 Hz")
        return 2
    args.shelf_port = args.shelf_port or f"/tmp/tsc-shelf-{args.zenoh_port}"
    robot_path = str(args.robot or robot_config.DEFAULT_ROBOT)
    try:
        robot = robot_config.load(robot_path)
        shelf = ShelfConfig.load(args.shelf)
        # the actuator's default bus: this run's emulated one, on the port the run is known by
        spec = canbus.parse_can(args.can or canbus.emulated_spec(args.zenoh_port))
        expected = expected_from(robot)
    except (OSError, ValueError, KeyError, configparser.Error) as e:
        say(one_line(e))
        return 2
    sections = doctor(args, robot, robot_path, expected, shelf, spec)
    problems = [(s.title, p) for s in sections for p in s.problems]
    if args.json:
        print(json.dumps({"ok": not problems, "problems": [p for _, p in problems],
                          "sections": {s.title.lower(): s.record() for s in sections}}, indent=1, default=str))
        return 1 if problems else 0
    for s in sections:
        print(s.title)
        for line in [s.skipped] if s.skipped else s.lines or ["could not run: see the verdict"]:
            print("\n".join("  " + x for x in line.splitlines()))
        print()
    print("verdict")
    if not problems:
        left = [s.title for s in sections if s.skipped]
        print(f"  ok: nothing differs from robot {robot.name!r} and shelf {shelf.shelf_id!r}; checked "
              + ", ".join(s.title for s in sections if not s.skipped) + (f"; left out {', '.join(left)}" if left else ""))
        return 0
    print(f"  {len(problems)} mismatch(es):")
    for title, p in problems:
        print(f"  - {title}: {p}")
    return 1


def add_parser(sub, parents) -> None:
    from services.shelf import protocol
    p = sub.add_parser("doctor", parents=parents, help="check the serial ports, the shelf, the CAN bus and the drives "
                       "against the robot and shelf configs", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shelf-port", metavar="PATH",
                   help="the shelf board's serial device (default /tmp/tsc-shelf-<zenoh port>, the launcher's)")
    p.add_argument("--shelf", default="default", metavar="ID",
                   help="shelf config id (twin/shelves/<id>.json) or a JSON path (default %(default)s)")
    p.add_argument("--seconds", type=float, default=3.0, metavar="S",
                   help="listen to the shelf this long for its rate and errors (default %(default)s)")
    p.add_argument("--rate", type=int, default=protocol.DEFAULT_RATE_HZ, metavar="HZ",
                   help="the rate to ask of the board (default %(default)s, the service's)")
    p.add_argument("--baud", type=int, default=921600, help="baud rate of a real UART bridge (default %(default)s)")
    p.add_argument("--can", metavar="SPEC", default="",
                   help="the CAN bus, INTERFACE[:CHANNEL][,KEY=VALUE...] as the actuator takes it "
                        "(default: this run's emulated bus, udp_multicast on the zenoh port)")
    p.add_argument("--bitrate", type=int, default=0, help="the bitrate a SocketCAN link must run at (default: any)")
    p.add_argument("--robot", metavar="FILE", help="the robot config (default twin/robots/bhr.json)")
    p.add_argument("--sdo-timeout", type=float, default=1.0, metavar="S",
                   help="wait this long for each SDO reply (canopen asks twice; default %(default)s)")
    p.add_argument("--read-only", action="store_true",
                   help="write nothing to the drives (a drive with no heartbeat then has no NMT state to say)")
    p.add_argument("--no-shelf", action="store_true", help="leave the shelf out")
    p.add_argument("--no-can", action="store_true", help="leave the CAN bus and the drives out")
    p.add_argument("--json", action="store_true", help="the report as one JSON object")
    p.set_defaults(func=cmd_doctor)
