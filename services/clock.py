"""Time across hosts: this process's clock offset to the reference clock, measured over the bus.

    python -m services.launch.clock measure     # this host against the reference, like `chronyc tracking`
    python -m services.launch.clock serve       # a reference for services run by hand, without the conductor

Several checks compare a stamp made on one host with a clock read on another (the mirror watchdog,
an approval's age, the recorder's times). So every stamp on the bus is **bus time**: the process's
wall clock plus its measured offset to the reference, the conducting host's wall clock (the
conductor answers `tsc/clock/sync`). Across hosts each process measures its own offset with NTP's
four-timestamp exchange, a burst of BURST every PERIOD_S, keeping the exchange with the lowest round
trip (NTP's clock filter: the least queued, so the least asymmetric). From t1 (sent, ours), t2
(received, the reference's), t3 (answered, the reference's) and t4 (received, ours):

    offset      = ((t2 - t1) + (t3 - t4)) / 2     the reference's clock minus ours
    round trip  = (t4 - t1) - (t3 - t2)
    uncertainty = round trip / 2 + DRIFT_PPM * age   the true offset lies within offset +- this, however
                                                     the round trip splits between the two ways

Each process publishes what it measured on `tsc/clock/offset/<service>` (recorded like every stream;
`tsc nodes`, the viewer and the run summary show it). A process measures its own clock, not its
host's: one shifted by `faketime` measures its shift, and nothing trusts a neighbour's figure.

On one host (every endpoint on loopback) there is one clock: nothing is measured, bus time is the
wall clock, and no check asks for a measurement. TSC_CLOCK_SYNC=on|off overrides that choice.

Why not zenoh's own timestamps: its hybrid logical clock (uhlc) orders events (each stamp unique,
never behind one seen before) but measures no offset; its physical part follows the fastest clock
it has seen within its 500 ms `delta`, so elapsed-time checks against it would inherit that host's
error. A sample stamped more than `delta` ahead is rejected: zenoh 1.10 logs an ERROR for every such
sample and re-stamps it with the receiver's clock (`timestamping/drop_future_timestamp: true` drops
it instead), so the sender's time is lost either way; a receiver without timestamping keeps the
sender's stamp, however far ahead. A watchdog needs elapsed time, so an offset it is.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from dataclasses import dataclass

from schemas import topics
from schemas.gen import tsc_pb2 as tsc

log = logging.getLogger("tsc.clock")

PERIOD_S = 2.0             # a burst every: an estimate is never older than this, plus a burst
BURST = 8                  # exchanges per burst; the lowest round trip is kept
EXCHANGE_TIMEOUT_S = 1.0   # an exchange not answered within this is counted and skipped
DRIFT_PPM = 100.0          # how fast two quartz clocks may drift apart (a cheap crystal: +-50 ppm each)
STALE_S = 10.0             # an estimate older than this is no longer believed: unmeasured
WARN_OFFSET_S = 1.0        # a host this far off is corrected, and told loudly to run chrony/PTP
WARN_EVERY_S = 60.0        # ... at its first measurement, and again this often while it stays off
ENV_SYNC = "TSC_CLOCK_SYNC"   # on | off; unset: measure when any endpoint leaves loopback
ENV_HOST = "TSC_HOST"         # the deployment's name for this host (services/launch/deploy.py sets it)

_time_ns = time.time_ns
REFERENCE = topics.service(topics.CLOCK_SYNC).server   # who answers tsc/clock/sync: the conductor


def host_name() -> str:
    return os.environ.get(ENV_HOST) or socket.gethostname()


@dataclass
class Estimate:
    """One kept exchange: the offset, its round trip, and when (monotonic) it was measured."""
    offset_ns: int
    rtt_ns: int
    at_mono: float
    reference: str

    def uncertainty_ns(self, now_mono: float) -> int:
        return int(self.rtt_ns / 2 + DRIFT_PPM * 1e-6 * max(0.0, now_mono - self.at_mono) * 1e9)


class Clock:
    """This process's bus time: the wall clock plus the measured offset (0 until measured)."""

    def __init__(self) -> None:
        self.offset_ns = 0
        self.state = "one host"       # one host | reference | unmeasured | measured
        self.estimate: Estimate | None = None
        self.bursts = 0
        self.unanswered = 0
        self.exchanges = 0
        self._lock = threading.Lock()
        self._sync: ClockSync | None = None
        self._warned_at = -WARN_EVERY_S

    def now_ns(self) -> int:
        return _time_ns() + self.offset_ns

    @property
    def across_hosts(self) -> bool:
        """True where stamps from other hosts' clocks arrive: checks then ask for a measurement."""
        return self.state != "one host"

    def uncertainty_ns(self) -> int | None:
        """How far bus time may be from the reference's clock now: 0 on one host or at the reference,
        None when unmeasured (no answer yet, or none for STALE_S)."""
        if self.state in ("one host", "reference"):
            return 0
        e = self.estimate
        if e is None or time.monotonic() - e.at_mono > STALE_S:
            return None
        return e.uncertainty_ns(time.monotonic())

    def update(self, e: Estimate, exchanges: int) -> None:
        """A burst's best exchange. It replaces the estimate unless the one held, aged by its drift, is
        still the tighter and agrees with it: a burst through a congested link (every exchange queued)
        must not widen the uncertainty that the mirror watchdog's tolerance is judged against. Two
        estimates that disagree beyond both uncertainties mean the clock itself was stepped: the new one."""
        now = time.monotonic()
        with self._lock:
            old = self.estimate
            first = old is None
            self.bursts += 1
            self.exchanges = exchanges
            if old is not None and old.uncertainty_ns(now) < e.uncertainty_ns(now) and \
                    abs(old.offset_ns - e.offset_ns) <= old.uncertainty_ns(now) + e.uncertainty_ns(now):
                return
            self.estimate = e
            if self.state != "reference":
                self.offset_ns, self.state = e.offset_ns, "measured"
        far = abs(e.offset_ns) > WARN_OFFSET_S * 1e9
        if first or (far and now - self._warned_at >= WARN_EVERY_S):
            if far:
                self._warned_at = now
            log.log(logging.WARNING if far else logging.INFO, "clock: %s", self.describe())

    def describe(self) -> str:
        """One line: the offset, its uncertainty, and what to do when it is large."""
        u = self.uncertainty_ns()
        if self.state == "one host":
            return "one host: the wall clock is bus time"
        if self.state == "reference":
            return f"the reference clock ({host_name()})"
        if u is None:
            why = "no answer from the reference yet" if self.estimate is None else \
                f"no answer from the reference for {time.monotonic() - self.estimate.at_mono:.0f} s"
            return f"unmeasured ({why}: is the conductor running?)"
        e = self.estimate
        off = e.offset_ns / 1e6
        line = (f"this clock is {abs(off):.3f} ms {'behind' if off > 0 else 'ahead of'} {e.reference}, "
                f"+- {u / 1e6:.3f} ms (round trip {e.rtt_ns / 1e6:.3f} ms); corrected on the bus")
        if abs(e.offset_ns) > WARN_OFFSET_S * 1e9:
            line += (f"; more than {WARN_OFFSET_S:g} s: synchronise the hosts' clocks (chrony or PTP, "
                     "docs/deploy.md#time-across-hosts): TLS certificate validity and device times use the raw clock")
        return line

    def status(self, service: str, tolerance_ns: int = 0) -> tsc.ClockOffset:
        e, u = self.estimate, self.uncertainty_ns()
        msg = tsc.ClockOffset(service=service, host=host_name(), state=self.state if u is not None else "unmeasured",
                              offset_ns=self.offset_ns, uncertainty_ns=u or 0, bursts=self.bursts,
                              unanswered=self.unanswered, exchanges=self.exchanges, tolerance_ns=tolerance_ns)
        if self.state == "reference":
            msg.reference = f"{service}@{host_name()}"
        elif e is not None:
            msg.reference, msg.rtt_ns = e.reference, e.rtt_ns
            msg.measured_ns = self.now_ns() - int((time.monotonic() - e.at_mono) * 1e9)
        return msg


CLOCK = Clock()       # one per process: every bus of the process stamps with it
now_ns = CLOCK.now_ns


def sync_wanted(endpoints: list[str]) -> bool:
    """Measure when TSC_CLOCK_SYNC says so, or when any endpoint reaches beyond loopback."""
    forced = os.environ.get(ENV_SYNC, "").lower()
    if forced in ("on", "1", "yes"):
        return True
    if forced in ("off", "0", "no"):
        return False
    local = ("127.", "localhost", "[::1]", "::1")
    return any(not e.split("/", 1)[-1].startswith(local) for e in endpoints)


def exchange(t1: int, reply: tsc.ClockSyncReply, t4: int) -> tuple[int, int]:
    """(offset, round trip) of one four-timestamp exchange, in ns (the equations above)."""
    offset = ((reply.t2_ns - t1) + (reply.t3_ns - t4)) // 2
    rtt = (t4 - t1) - (reply.t3_ns - reply.t2_ns)
    return offset, rtt


class ClockSync:
    """The measuring thread of a process: a burst every PERIOD_S, the best exchange kept, published."""

    def __init__(self, bus, clock: Clock = CLOCK, period_s: float = PERIOD_S, burst: int = BURST,
                 tolerance_ns=lambda: 0):
        self.bus, self.clock, self.period_s, self.burst = bus, clock, period_s, burst
        self.tolerance_ns = tolerance_ns   # the owner's checks' bound, for the published status
        self.stop = threading.Event()
        self._querier = bus.session.declare_querier(topics.CLOCK_SYNC, timeout=EXCHANGE_TIMEOUT_S)
        self._pub = bus.publisher(topics.clock_key(bus.service))
        self.thread = threading.Thread(target=self._run, name=f"{bus.service} clock", daemon=True)

    def start(self) -> "ClockSync":
        self.thread.start()
        return self

    def measure_once(self) -> Estimate | None:
        """One burst: the exchange with the lowest round trip, or None if none was answered."""
        best: Estimate | None = None
        answered = 0
        request = tsc.ClockSyncRequest()
        for _ in range(self.burst):
            if self.stop.is_set():
                break
            request.t1_ns = t1 = _time_ns()
            reply = None
            for r in self._querier.get(payload=request.SerializeToString()):
                if r.ok is not None and reply is None:
                    reply = tsc.ClockSyncReply.FromString(r.ok.payload.to_bytes())
            t4 = _time_ns()
            if reply is None or reply.t1_ns != t1:
                self.clock.unanswered += 1
                continue
            answered += 1
            offset, rtt = exchange(t1, reply, t4)
            if best is None or rtt < best.rtt_ns:
                best = Estimate(offset, rtt, time.monotonic(), f"{REFERENCE}@{reply.host}")
        if best is not None:
            self.clock.update(best, answered)
        return best

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                self.measure_once()
                self._pub.put(self.clock.status(self.bus.service, self.tolerance_ns()))
            except Exception as e:   # a closing session, say: the next burst tries again
                if self.stop.is_set() or self.bus.session.is_closed():
                    return
                log.warning("clock: a burst failed: %s", e)
            self.stop.wait(self.period_s)

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive() and self.thread is not threading.current_thread():
            self.thread.join(EXCHANGE_TIMEOUT_S * 2)
        try:
            self._querier.undeclare()
        except Exception:   # the session may already be tearing down
            pass


def attach(bus) -> ClockSync | None:
    """Start measuring for `bus`, whose endpoints leave this host (Bus.open calls this)."""
    if CLOCK.state == "reference":
        return None
    with CLOCK._lock:
        if CLOCK._sync is not None:      # a second bus in the process: one measurement serves both
            return None
        if CLOCK.state == "one host":
            CLOCK.state = "unmeasured"
        CLOCK._sync = ClockSync(bus)
    return CLOCK._sync.start()


def detach(sync: ClockSync | None) -> None:
    if sync is None:
        return
    sync.close()
    with CLOCK._lock:
        if CLOCK._sync is sync:
            CLOCK._sync = None


def answer(request: tsc.ClockSyncRequest) -> tsc.ClockSyncReply:
    """The reference's side of one exchange (`bus.serve(topics.CLOCK_SYNC, clock.answer)`): t2 as the
    request reaches us, t3 as the reply leaves, both this wall clock, which is the reference."""
    t2 = _time_ns()
    reply = tsc.ClockSyncReply(t1_ns=request.t1_ns, t2_ns=t2, host=host_name())
    reply.t3_ns = _time_ns()
    return reply


def become_reference(bus) -> None:
    """This process's wall clock is the reference (the conductor's): its own measurement, if any, stops,
    and across hosts it announces itself on tsc/clock/offset/<service>, the figure the others are against.
    The caller serves tsc/clock/sync with `answer`."""
    detach(CLOCK._sync)
    with CLOCK._lock:
        CLOCK.state, CLOCK.offset_ns = "reference", 0
    if not bus.across_hosts:
        return
    pub = bus.publisher(topics.clock_key(bus.service))

    def announce() -> None:
        while not bus.shutdown.wait(PERIOD_S) and not bus.session.is_closed():
            try:
                pub.put(CLOCK.status(bus.service))
            except Exception:   # the session closing
                return

    threading.Thread(target=announce, name=f"{bus.service} clock reference", daemon=True).start()


class ClockBook:
    """The other processes' clocks as they publish them (tsc/clock/offset/*): whom a check may believe."""

    def __init__(self) -> None:
        self._latest: dict[str, tuple[tsc.ClockOffset, float]] = {}
        self._lock = threading.Lock()

    def see(self, msg: tsc.ClockOffset, _meta=None) -> None:
        with self._lock:
            self._latest[msg.service] = (msg, time.monotonic())

    def of(self, service: str) -> tsc.ClockOffset | None:
        with self._lock:
            got = self._latest.get(service)
        if got is None or time.monotonic() - got[1] > STALE_S:
            return None
        return got[0]

    def all(self) -> dict[str, tsc.ClockOffset]:
        with self._lock:
            return {k: m for k, (m, at) in self._latest.items() if time.monotonic() - at <= STALE_S}

    def why_not(self, service: str, tolerance_ns: int) -> str:
        """'' when `service`'s stamps may be compared with our clock within `tolerance_ns`; else why not."""
        if not CLOCK.across_hosts:
            return ""
        own = CLOCK.uncertainty_ns()
        if own is None:
            return f"this host's clock is {CLOCK.describe()}"
        other = self.of(service)
        if other is None:
            return f"{service}'s clock is unmeasured (no tsc/clock/offset/{service} for {STALE_S:g} s)"
        if other.state == "unmeasured":
            return f"{service}'s clock on {other.host} is unmeasured (no answer from the reference)"
        total = own + other.uncertainty_ns
        if total > tolerance_ns:
            return (f"the clocks of this host and {service}'s ({other.host}) agree only within +- {total / 1e6:.1f} ms, "
                    f"more than the {tolerance_ns / 1e6:g} ms this check tolerates: synchronise them (chrony/PTP)")
        return ""
