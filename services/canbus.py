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
import os
import threading
import time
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


def open_bus(spec: CanSpec, **extra) -> can.BusABC:
    """The bus `spec` names (extra: e.g. bitrate from a flag); udp_multicast without its own echo."""
    kwargs = {**spec.kwargs, **extra}
    if spec.interface == "udp_multicast":
        try:
            return SelfFilteringUdpBus(channel=spec.channel, fd=False, **kwargs)
        except can.CanInitializationError as e:
            # python-can says "could not create or configure socket"; the usual cause is a host
            # (or network namespace) with no route for multicast at all
            raise can.CanInitializationError(
                f"{e} ({e.__cause__ or 'no detail'}): does this host route multicast? Without a network, "
                "keep it on loopback: `ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo`") from e
    return can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)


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
