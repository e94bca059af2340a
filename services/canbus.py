"""One way to name and open a CAN bus, shared by the actuator and the drives that answer it.

A bus is named `INTERFACE[:CHANNEL][,KEY=VALUE...]`: a python-can interface, its channel, and any
of that interface's keyword arguments (python-can's own tools take them as --bus-kwargs):

    socketcan:can0                          the real robot (SYNC from the kernel's broadcast manager)
    pcan:PCAN_USBBUS1,bitrate=1000000       an adapter that sets its own bitrate
    udp_multicast:239.74.163.2,port=43113   emulated drives in another process (python -m emulators.drives)
    virtual:tsc                             one process only (unit tests: master and drives in-process)

`udp_multicast` is how emulated drives stand apart from the actuator as real drives do: each frame
is a UDP datagram to a multicast group, so it crosses processes (IPv4 or IPv6). Each run takes its
own port (the launcher: the run's Zenoh port; tests: a free one), so parallel runs never share a
bus. python-can delivers a sender's own frames back to it on that interface (the kernel loops the
group back to every socket of the host, ours included) and cannot yet leave them out
(receive_own_messages=True is unsupported, False is not honoured); `SelfFilteringUdpBus` does.
"""
from __future__ import annotations

import collections
import difflib
import errno
import logging
import os
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import can
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.udp_multicast.utils import pack_message

EMULATED_GROUP = UdpMulticastBus.DEFAULT_GROUP_IPv4   # 239.74.163.2: administratively scoped, one hop


@dataclass(frozen=True)
class CanSpec:
    interface: str
    channel: str
    kwargs: dict = field(default_factory=dict)

    def __str__(self) -> str:
        extra = "".join(f",{k}={v}" for k, v in self.kwargs.items())
        return f"{self.interface}:{self.channel}{extra}"

    @property
    def emulated_elsewhere(self) -> bool:
        """Drives in another process on this host: they share its CPUs, not its interpreter."""
        return self.interface == "udp_multicast"


def _value(text: str):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def parse_can(spec: str) -> CanSpec:
    """`INTERFACE[:CHANNEL][,KEY=VALUE...]` -> CanSpec; ValueError names what is wrong."""
    head, *pairs = spec.split(",")
    interface, _, channel = head.partition(":")
    if not interface:
        raise ValueError(f"--can {spec!r}: expected INTERFACE[:CHANNEL][,KEY=VALUE...]")
    kwargs = {}
    for pair in pairs:
        key, eq, value = pair.partition("=")
        if not eq or not key:
            raise ValueError(f"--can {spec!r}: {pair!r} is not KEY=VALUE")
        kwargs[key.strip()] = _value(value.strip())
    if not channel:
        channel = {"virtual": "tsc", "udp_multicast": EMULATED_GROUP}.get(interface, "")
    return CanSpec(interface, channel, kwargs)


def emulated_spec(port: int) -> str:
    """The bus of a run's emulated drives: the group, on the run's own port."""
    return f"udp_multicast:{EMULATED_GROUP},port={port}"


RUN_SPEC_HELP = (f"udp_multicast:{EMULATED_GROUP},port=P with P this run's port (TSC_ZENOH_PORT, else 7447), "
                 "where `python -m emulators.drives` answers")


def run_spec() -> str:
    """The default bus of the actuator and the drive emulator: the emulated bus of this run, on the
    one port a run is known by (the launcher sets TSC_ZENOH_PORT for every process it starts)."""
    return emulated_spec(int(os.environ.get("TSC_ZENOH_PORT") or 7447))


class BusOpenError(Exception):
    """A bus that cannot be opened; its text is one line: what stops it, then (in brackets) the fix."""


def open_bus(spec: CanSpec, **extra) -> can.BusABC:
    """The bus `spec` names (extra: e.g. bitrate from a flag); udp_multicast without its own echo.

    Raises BusOpenError, one line naming the cause and the fix, for whatever python-can raises at this
    door (an interface not installed or misspelt, a vendor library missing, no SocketCAN, no such
    channel, no permission); python-can's warnings while opening are shown only if it opens."""
    kwargs = {**spec.kwargs, **extra}
    with _held_warnings() as held:
        try:
            if spec.interface == "udp_multicast":
                bus = SelfFilteringUdpBus(channel=spec.channel, fd=False, **kwargs)
            else:
                bus = can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise BusOpenError(f"cannot open CAN bus {spec}: {why_not_open(spec, e)}") from e
        except (NameError, TypeError) as e:
            if not _from_the_interface(spec, e):
                raise   # ours or python-can's own bug, not the door
            raise BusOpenError(f"cannot open CAN bus {spec}: {why_not_open(spec, e)}") from e
    for record in held:
        logging.getLogger(record.name).handle(record)
    return bus


@contextmanager
def _held_warnings():
    """python-can's log records while a bus opens, kept from the console: an interface logs why it
    cannot work at import ("Kvaser canlib is unavailable.") and unrelated asides ("uptime library
    not available"); a failed open says it in one line instead, an open that worked lets them through."""
    logger, held = logging.getLogger("can"), []

    class Hold(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            held.append(record)

    handler, propagate = Hold(), logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield held
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _from_the_interface(spec: CanSpec, e: Exception) -> bool:
    """A NameError or TypeError at the door that is the interface's, not a bug of ours: raised in the
    interface's own module (kvaser without its library: its functions were never defined), or a call
    of its constructor with arguments it does not take (socketcand:can0 without host and port)."""
    if isinstance(e, TypeError):
        return "__init__()" in str(e)
    tb = e.__traceback__
    while tb.tb_next is not None:
        tb = tb.tb_next
    return f"{os.sep}can{os.sep}interfaces{os.sep}" in tb.tb_frame.f_code.co_filename


# python-can interfaces whose vendor library is a separate install: what it is, and where it comes from
VENDOR_LIBRARY = {
    "pcan": ("the PEAK PCAN-Basic library (libpcanbasic) is not installed",
             "install PEAK's PCAN-Basic API for Linux from peak-system.com"),
    "kvaser": ("the Kvaser CANlib library (libcanlib.so) is not installed",
               "install Kvaser's Linux drivers and SDK from kvaser.com"),
    "iscan": ("the IS-CAN driver (iscandrv) is not installed", "install it from the adapter's maker"),
    "neousys": ("the Neousys WDT_DIO driver is not installed", "install it from Neousys"),
}
# the pip package of a module (or of an interface) python-can imports only when it is asked for
PIP_PACKAGE = {"usb": "pyusb", "gs_usb": "gs_usb", "ics": "python-ics", "neovi": "python-ics",
               "canalystii": "canalystii", "cantact": "cantact", "serial": "pyserial"}
OTHER = "or pick another --can"


def why_not_open(spec: CanSpec, e: BaseException) -> str:
    """One line for what python-can raised at the door: the cause, then (in brackets) the fix."""
    iface, text = spec.interface, " ".join(str(e).split())
    code = getattr(e, "errno", None) or getattr(e, "error_code", None) or getattr(e.__cause__, "errno", None)
    if isinstance(e, can.CanInterfaceNotImplementedError) and text.startswith("Unknown interface type"):
        near = difflib.get_close_matches(iface, can.VALID_INTERFACES, n=3, cutoff=0.6)
        known = f"did you mean {' or '.join(near)}?" if near else f"it has {', '.join(sorted(can.VALID_INTERFACES))}"
        return f"python-can has no interface {iface!r} ({known} INTERFACE is what comes before the colon)"
    if isinstance(e, ImportError) or any(t in text for t in ("No module named", "module is not installed",
                                                              "Please install")):
        module = getattr(e, "name", None) or _module_named(text) or iface
        return (f"python-can's {iface} interface needs a Python package that is not installed ({text}) "
                f"(`.venv/bin/pip install {PIP_PACKAGE.get(module, module)}`, {OTHER})")
    if iface in VENDOR_LIBRARY and (isinstance(e, (NameError, can.CanInterfaceNotImplementedError))
                                    or "not found" in text or "could not be loaded" in text):
        what, where = VENDOR_LIBRARY[iface]
        return f"{what} ({where}, {OTHER})"
    if isinstance(e, can.CanInterfaceNotImplementedError):
        return f"python-can's {iface} interface cannot work on this host ({text}) ({OTHER})"
    if iface == "socketcan" and code == errno.EAFNOSUPPORT:
        return ("this host's kernel offers no SocketCAN (AF_CAN: address family not supported) (on the "
                "robot's host `modprobe can_raw`; without CAN hardware leave --can out: the emulated drives)")
    if iface == "socketcan" and code in (errno.ENODEV, errno.ENXIO):
        return (f"this host has no CAN interface {spec.channel!r} (`ip -details link show type can` lists "
                f"those it has: adapter plugged in, driver loaded? a test bus: `ip link add dev "
                f"{spec.channel} type vcan && ip link set {spec.channel} up`)")
    if iface == "socketcan" and code == errno.ENETDOWN:
        return f"CAN interface {spec.channel!r} is down (`ip link set {spec.channel} up type can bitrate BITRATE`)"
    if code in (errno.EACCES, errno.EPERM):
        return (f"no permission ({text}) (the device needs read and write for this user: a udev rule or a "
                f"group, e.g. `usermod -aG dialout $USER` for a serial adapter, then log in again)")
    if code == errno.EBUSY:
        return f"the adapter is busy ({text}) (another process holds it: `fuser -v DEVICE` names it; stop it)"
    if code == errno.ENOENT:
        return f"no such device ({text}) (is the adapter plugged in? `ls /dev/serial/by-id/`)"
    if iface == "udp_multicast" and isinstance(e, can.CanInitializationError):
        # python-can says "could not create or configure socket"; the usual cause is a host (or
        # network namespace) with no route for multicast at all
        return (f"{text} ({e.__cause__ or 'no detail'}): does this host route multicast? Without a network, "
                "keep it on loopback: `ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo`")
    if isinstance(e, TypeError):
        return (f"python-can's {iface} interface does not take these arguments ({text}) (give its arguments "
                f"as ,KEY=VALUE after the channel: `python -m can.logger --help` and python-can's page of it)")
    return f"{type(e).__name__}: {text} ({OTHER})"


def why_not_sent(e: can.CanError) -> str:
    """One line for a frame the bus refused (at bring-up: before any drive could answer)."""
    code = getattr(e, "error_code", None) or getattr(e.__cause__, "errno", None)
    if code == errno.ENETDOWN:
        return (f"the CAN interface is down ({e}) (bus-off, or never brought up: `ip -details link show CHANNEL`; "
                f"`ip link set CHANNEL up type can bitrate BITRATE restart-ms 100` brings it up and back from bus-off)")
    return (f"the CAN bus refuses frames ({e}): bus-off, or no node acknowledges them (check the wiring, the "
            f"120 ohm termination at both ends, the bitrate, the drives' power; SocketCAN: `ip -details "
            f"-statistics link show CHANNEL` shows BUS-OFF, `restart-ms 100` lets it recover)")


def _module_named(text: str) -> str | None:
    for quote in ("'", '"'):
        _, sep, rest = text.partition(f"No module named {quote}")
        if sep:
            return rest.partition(quote)[0].split(".")[0]
    return None


class SelfFilteringUdpBus(UdpMulticastBus):
    """python-can's udp_multicast bus that does not receive the frames it sent itself, as a CAN
    controller does not. A frame is a msgpack of the message, its sender's timestamp included, so
    the bytes of one we sent identify it; another sender's frame with the same bytes would need
    the same id, data and timestamp to the nanosecond."""

    ECHOES = 4096   # frames sent and not yet seen back (a reader gone for 16 s at 250 Hz x 6 drives)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._sent: collections.Counter = collections.Counter()
        self._order: collections.deque = collections.deque()
        self._echo_lock = threading.Lock()
        self.own_dropped = 0
        # The parent's receive path unpacks what its socket wrapper returns: an echo of ours is
        # answered as "nothing yet" there, and everything else goes through unchanged.
        raw_recv = self._multicast.recv
        self._multicast.recv = lambda timeout: None if (r := raw_recv(timeout)) and self._own(r[0]) else r

    def _own(self, data: bytes) -> bool:
        with self._echo_lock:
            if not self._sent.get(data):
                return False
            self._sent[data] -= 1
            if not self._sent[data]:
                del self._sent[data]
            self.own_dropped += 1
            return True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.timestamp == 0.0:
            # a timestamp makes each frame's bytes its own (a SYNC carries no data at all)
            msg.timestamp = time.time()
        data = pack_message(msg)
        with self._echo_lock:   # before sending: the echo can arrive before send() returns
            self._sent[data] += 1
            self._order.append(data)
            if len(self._order) > self.ECHOES:
                old = self._order.popleft()   # its echo never came (or came long ago): forget it
                if self._sent.get(old, 0) > 1:
                    self._sent[old] -= 1
                else:
                    self._sent.pop(old, None)
        self._multicast.send(data, timeout)
