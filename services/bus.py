"""The one shared helper: a typed Zenoh bus over the topic registry.

    with Bus.open("shelf", config_from_args(args)) as bus:
        pub = bus.publisher("tsc/shelf/joints")
        pub.put(msg)                                   # seq + stamp travel in the attachment
        bus.subscribe("tsc/demo/*", on_demo)           # on_demo(msg, meta), already decoded
        bus.wait_for_shutdown()                        # SIGINT/SIGTERM

Every publication carries a 16-byte attachment: sequence number (u64, per publisher, from 0)
and stamp (i64 ns, bus time unless the caller gives one). Subscribers get both in `Meta`
and can count gaps. Bus time (services/clock.py) is the wall clock corrected by the process's
measured offset to the reference host's: on one host, the wall clock itself. A payload that does not decode as its registered type is logged, counted
in `bus.rejected[key]`, and dropped; the subscriber keeps running.

Default session: peer mode, TCP on 127.0.0.1, multicast scouting off. Every process listens on
the well-known port (the first one to bind it wins, the others carry on) plus an ephemeral port,
and connects to the well-known port; gossip then meshes the peers, so no router is needed.
`--zenoh-port` (or TSC_ZENOH_PORT) picks the port, so tests can each use a fresh one;
`--connect`/`--listen` or a JSON5 file (`--zenoh-config`) reach other hosts.

Across hosts (a deployment file, services/launch/deploy.py) the same holds per host: every service
listens on its host's address (`--address`, TSC_ADDRESS) instead of loopback, the host's first
service holds the well-known port there, and each connects to every host's (TSC_CONNECT). Peers,
not routers: every link is then between the two services themselves, so each checks the sender's
own certificate against the access control (services/security.py), with no broker to trust.
"""
from __future__ import annotations

import argparse
import faulthandler
import itertools
import json
import logging
import os
import signal
import socket
import struct
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Callable, NamedTuple

import zenoh
from foxglove_schemas_protobuf.Log_pb2 import Log
from google.protobuf.message import DecodeError, Message

from schemas import topics
from services import clock, security

log = logging.getLogger("tsc.bus")

DEFAULT_PORT = 7447
LOOPBACK = "127.0.0.1"
DROP_WAIT_US = 50_000
# A peer that lost its link retries its connects at most this often: a mended cable re-joins within
# about this (zenoh's default backs off to 4 s). Gossip then re-meshes the host's other services.
RETRY_MAX_MS = 1000
# Across hosts a session whose link is gone is closed after this lease (zenoh's default 10 s), so a
# peer behind a pulled cable is declared gone in 3 s and a mended one re-joins by reconnecting
# (RETRY_MAX_MS) rather than waiting out TCP's retransmission back-off. Loopback keeps the default.
LEASE_MS_ACROSS_HOSTS = 3000
# zenoh's own log (Rust, to stdout): only a refused TLS handshake (no certificate, another CA), so an
# intruder at the door shows in the output of whichever service it knocked on. RUST_LOG overrides.
ZENOH_LOG = "zenoh_link_tls::unicast=warn"
SUBSCRIBER_QUEUE = 4096   # samples a typed subscription buffers before zenoh applies back-pressure
_ATTACHMENT = struct.Struct("<Qq")  # seq, stamp_ns


# ---- configuration ---------------------------------------------------------------------

def add_bus_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("bus (Zenoh)")
    g.add_argument("--zenoh-config", metavar="FILE.json5",
                   help="full Zenoh config file; overrides the defaults below")
    g.add_argument("--zenoh-port", type=int, default=int(os.environ.get("TSC_ZENOH_PORT", DEFAULT_PORT)),
                   help="well-known loopback port the peers meet on (env TSC_ZENOH_PORT, default %(default)s)")
    g.add_argument("--address", default=os.environ.get("TSC_ADDRESS") or LOOPBACK,
                   help="this host's address the services listen on (env TSC_ADDRESS, default %(default)s: "
                        "this host only)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   default=[e for e in os.environ.get("TSC_CONNECT", "").split(",") if e],
                   help="extra endpoint to connect to, e.g. tls/10.0.0.2:7447 (repeatable; env TSC_CONNECT, "
                        "comma-separated)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="extra endpoint to listen on (repeatable)")
    g.add_argument("--tls", metavar="DIR", default=os.environ.get("TSC_TLS_DIR") or None,
                   help="mutual TLS with the identity's certificate from DIR, and the registry's access control "
                        "(env TSC_TLS_DIR; make one with `python -m services.security certs DIR`)")
    g.add_argument("--identity", metavar="NAME", default=os.environ.get("TSC_IDENTITY") or None,
                   help="the certificate's name under --tls (env TSC_IDENTITY; default: this service's name)")


def make_config(port: int = DEFAULT_PORT, connect: list[str] | None = None,
                listen: list[str] | None = None, config_file: str | None = None,
                tls_dir: str | os.PathLike | None = None, identity: str | None = None,
                address: str = LOOPBACK) -> zenoh.Config:
    """The session config. With `tls_dir`, every link is TLS with mutual authentication as
    `identity`, and the registry's access control applies (services/security.py)."""
    if config_file:
        conf = zenoh.Config.from_file(config_file)
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        # Losing the race for the well-known port is normal: someone else is the meeting point.
        conf.insert_json5("listen/exit_on_failure", "false")
        proto = "tls" if tls_dir else "tcp"
        hub = f"{proto}/{address}:{port}"
        conf.insert_json5("listen/endpoints", json.dumps([hub, f"{proto}/{address}:0", *(listen or [])]))
        conf.insert_json5("connect/endpoints", json.dumps([hub, *(connect or [])]))
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": RETRY_MAX_MS,
                                                       "period_increase_factor": 2}))
        if address != LOOPBACK:
            conf.insert_json5("transport/link/tx/lease", str(LEASE_MS_ACROSS_HOSTS))
        # DROP streams wait this long (µs) for room in the tx queue before dropping. Zenoh's 1 ms
        # default is shorter than this machine's 5-20 ms scheduling hiccups, so a starved network
        # thread cost 200 Hz shelf streams messages under load; 50 ms still never stalls a
        # producer for long, and sustained congestion still drops (and the recorder counts it).
        conf.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(DROP_WAIT_US))
    if tls_dir:
        name = identity or _service_name()
        security.check_identity(Path(tls_dir), name)   # a clear error now, not a silent handshake retry
        conf.insert_json5("transport/link/tls", json.dumps(security.tls_config(Path(tls_dir), name)))
        # TLS links only: a peer that gossips a plain TCP locator must not lure us into an
        # unauthenticated link (the rules would deny its ingress, but our egress would reach it).
        conf.insert_json5("transport/link/protocols", '["tls"]')
        conf.insert_json5("access_control", json.dumps(security.access_control()))
    return conf


def _service_name() -> str:
    """The identity of `python -m services.<name>[.<module>]`: the service's folder, <name>.

    The conductor (services/launch/conductor.py) is the launcher's,
    the take CLI the shelf's. The experiments (`python -m experiments`, experiments/*.py) are the
    learner's: they train as it does, query the lock-step sim and publish tsc/learner/episode.
    """
    main = Path(sys.argv[0]).resolve()
    try:
        if main.relative_to(Path(__file__).resolve().parent.parent).parts[0] == "experiments":
            return "learner"
    except (ValueError, IndexError):   # not a file of this repository (python -c, an installed script)
        pass
    parts = main.parts
    if "services" in parts[:-1]:
        i = len(parts) - 1 - parts[::-1].index("services")
        if i + 1 < len(parts) - 1:
            return parts[i + 1]
    return main.parent.name if main.name == "__main__.py" else main.stem


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """The session config a service's flags ask for. An identity that cannot join (no certificate,
    one our CA did not sign, a key others can read) ends the process here, saying why: exit 2."""
    try:
        return make_config(args.zenoh_port, args.connect, args.listen, args.zenoh_config,
                           getattr(args, "tls", None), getattr(args, "identity", None),
                           getattr(args, "address", LOOPBACK))
    except security.IdentityError as e:
        print(f"{_service_name()}: cannot join the bus: {e}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def _endpoints(config: zenoh.Config) -> list[str]:
    """The endpoints a session config reaches other processes by: its connect endpoints, and in peer
    or router mode its listen endpoints too (a client listens on none, whatever zenoh's defaults say).
    A JSON5 file may give them per mode ({router: [...], peer: [...]})."""
    mode = json.loads(config.get_json("mode") or "null") or "peer"
    out: list[str] = []
    for key in ("connect/endpoints",) if mode == "client" else ("listen/endpoints", "connect/endpoints"):
        value = json.loads(config.get_json(key) or "[]")
        if isinstance(value, dict):
            value = value.get(mode, [])
        out.extend(value if isinstance(value, list) else [value])
    return out


def free_port() -> int:
    """A free loopback TCP port: a private meeting point for a test's or benchmark's sessions."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- messages with metadata ------------------------------------------------------------

class Meta(NamedTuple):  # a tuple, not a dataclass: built for every message received
    key: str
    seq: int          # publisher's sequence number, -1 when the sender used no attachment
    stamp_ns: int     # publisher's stamp, 0 when unknown
    recv_ns: int      # local receive time (bus time: services/clock.py)


def pack_attachment(seq: int, stamp_ns: int) -> bytes:
    return _ATTACHMENT.pack(seq, stamp_ns)


def unpack_attachment(att: zenoh.ZBytes | bytes | None) -> tuple[int, int]:
    if att is None:
        return -1, 0
    raw = att if isinstance(att, (bytes, bytearray)) else att.to_bytes()
    if len(raw) != _ATTACHMENT.size:
        return -1, 0
    return _unpack(raw)


_pack, _unpack = _ATTACHMENT.pack, _ATTACHMENT.unpack
_now_ns = clock.now_ns   # bus time: every stamp and receive time on the bus


class GapCounter:
    """Counts missing sequence numbers per key (used by subscribers and the recorder)."""

    def __init__(self) -> None:
        self.last: dict[str, int] = {}
        self.gaps: Counter[str] = Counter()
        self.received: Counter[str] = Counter()

    def see(self, key: str, seq: int) -> int:
        self.received[key] += 1
        if seq < 0:
            return 0
        prev = self.last.get(key)
        self.last[key] = seq
        if prev is None or seq <= prev:  # first message, or the publisher restarted
            return 0
        missing = seq - prev - 1
        self.gaps[key] += missing
        return missing


# ---- the bus ---------------------------------------------------------------------------

class TypedPublisher:
    def __init__(self, bus: "Bus", key: str, topic: topics.Topic):
        self.key, self.topic = key, topic
        self._type = topic.msg
        self._seq = itertools.count()  # next() is atomic under the GIL: no lock on the hot path
        qos = dict(reliability=zenoh.Reliability.RELIABLE)
        if topic.reliable:
            qos["congestion_control"] = zenoh.CongestionControl.BLOCK
        self._pub = bus.session.declare_publisher(key, **qos)

    def put(self, msg: Message, stamp_ns: int | None = None) -> int:
        if type(msg) is not self._type:
            raise TypeError(f"{self.key} carries {self.topic.schema_name}, not {type(msg).__name__}")
        seq = next(self._seq)
        self._pub.put(msg.SerializeToString(), attachment=_pack(seq, stamp_ns or _now_ns()))
        return seq

    def put_bytes(self, payload: bytes, stamp_ns: int | None = None, seq: int | None = None) -> int:
        """Publish an already-serialised payload (replay uses this, keeping the recorded seq)."""
        if seq is None:
            seq = next(self._seq)
        else:
            self._seq = itertools.count(seq + 1)
        self._pub.put(payload, attachment=_pack(seq, stamp_ns or _now_ns()))
        return seq

    def matched(self) -> bool:
        """True once at least one subscriber somewhere matches this key."""
        return self._pub.matching_status.matching

    def wait_matched(self, timeout: float = 10.0) -> bool:
        """Block until a subscriber matches (zenoh's matching status), up to `timeout` s.

        A message put before any subscriber has met the publisher is simply gone; waiting on
        matching replaces a guessed "let the peers meet" sleep.
        """
        deadline = time.monotonic() + timeout
        while not self.matched():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)
        return True

    def undeclare(self) -> None:
        self._pub.undeclare()


class RawDrain:
    """Raw samples of several key expressions, queued by zenoh's threads in FIFO handlers (which
    enqueue without taking the GIL) and taken by the caller's own loop between its other duties:
    the recorder's and the Foxglove bridge's way in, which want bytes and attachments as they came,
    not decoded messages. A full FIFO makes reliable BLOCK publishers wait instead of losing data."""

    def __init__(self, session: zenoh.Session, keyexprs: list[str], capacity: int):
        self.subs = [session.declare_subscriber(k, zenoh.handlers.FifoChannel(capacity)) for k in keyexprs]

    def take(self, handle: Callable[[str, bytes, "zenoh.ZBytes | None", int], None], limit: int = 10000) -> int:
        """handle(key, payload, attachment, receive time ns) for up to `limit` queued samples, each
        FIFO in turn; returns how many (0: nothing was waiting, the caller may sleep)."""
        got = 0
        for sub in self.subs:
            while got < limit:
                sample = sub.try_recv()
                if sample is None:
                    break
                got += 1
                handle(str(sample.key_expr), sample.payload.to_bytes(), sample.attachment, _now_ns())
        return got

    def undeclare(self) -> None:
        for sub in self.subs:
            sub.undeclare()


class Bus:
    """One Zenoh session of one service, typed through schemas.topics."""

    def __init__(self, service: str, session: zenoh.Session, across_hosts: bool = False):
        self.service = service
        self.session = session
        self.across_hosts = across_hosts   # endpoints beyond loopback: the clock is measured (services/clock.py)
        self.rejected: Counter[str] = Counter()   # payloads that failed to decode, per key
        self.shutdown = threading.Event()
        self._publishers: dict[str, TypedPublisher] = {}
        self._entities: list = []
        self._drains: list[threading.Thread] = []   # one per typed subscription
        self._typed: list[zenoh.Subscriber] = []     # the typed subscriptions, undeclared first on close
        self._token = session.liveliness().declare_token(f"{topics.ALIVE}/{service}")
        self._log_pub: TypedPublisher | None = None
        self._reject_log_at: dict[str, float] = {}
        self.clock_sync = clock.attach(self) if across_hosts else None

    @classmethod
    def open(cls, service: str, config: zenoh.Config | None = None) -> "Bus":
        os.environ.setdefault("NO_COLOR", "1")   # zenoh's log lines into files and pipes, without ANSI codes
        zenoh.init_log_from_env_or(ZENOH_LOG)
        config = config or make_config()
        return cls(service, zenoh.open(config), clock.sync_wanted(_endpoints(config)))

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.session.is_closed():
            return
        try:
            self._token.undeclare()
        except Exception:  # session may already be tearing down
            pass
        clock.detach(self.clock_sync)
        # The typed subscriptions first: undeclaring one ends its drain thread's recv(), and the
        # thread is joined while the session is still open. Closed first, a handler still running
        # published into a closed session ("session closed" tracebacks on every Ctrl-C), and a
        # drain thread that outlived the session met the interpreter's exit (the sim died of
        # SIGSEGV once in 20 loaded runs). A daemon thread still inside zenoh's recv() at exit is
        # killed by a forced unwind that the Rust frames refuse ("FATAL: exception not rethrown").
        me = threading.current_thread()
        for sub in self._typed:
            try:
                sub.undeclare()
            except Exception:  # the session may already be tearing down
                pass
        deadline = time.monotonic() + 2.0
        for t in self._drains:
            if t is not me:
                t.join(max(0.0, deadline - time.monotonic()))
        self.session.close()
        for t in self._drains:   # any handler that was still blocked when the deadline passed
            if t is not me:
                t.join(1.0)

    # publishing
    def publisher(self, key: str) -> TypedPublisher:
        if key not in self._publishers:
            self._publishers[key] = TypedPublisher(self, key, topics.topic(key))
        return self._publishers[key]

    def publish(self, key: str, msg: Message, stamp_ns: int | None = None) -> int:
        return self.publisher(key).put(msg, stamp_ns)

    # subscribing
    def raw_drain(self, keyexprs: list[str], capacity: int) -> RawDrain:
        """Untyped samples of `keyexprs` for the caller's own loop to take (RawDrain.take)."""
        return RawDrain(self.session, keyexprs, capacity)

    def subscribe(self, keyexpr: str, callback: Callable[[Message, Meta], None],
                  queue: int = SUBSCRIBER_QUEUE) -> zenoh.Subscriber:
        """Typed subscription: callback(msg, meta), in order, from the subscription's own thread.

        Undecodable payloads are counted and dropped. `undeclare()` on the returned subscriber
        (or closing the bus) ends the thread.
        """
        # A FIFO drained by our own thread, not a zenoh callback: 1.5x the messages/s of a callback
        # (BENCHMARKS.md, bus). The thread must block on `sub.handler.recv()`: blocking on
        # `sub.recv()` holds a borrow of the subscriber, and undeclaring it then aborts the process.
        sub = self.session.declare_subscriber(keyexpr, zenoh.handlers.FifoChannel(queue))
        t = threading.Thread(target=self._drain, args=(keyexpr, sub.handler, callback),
                             name=f"{self.service} {keyexpr}", daemon=True)
        t.start()
        self._drains.append(t)
        self._typed.append(sub)
        self._entities.append(sub)
        return sub

    def _drain(self, keyexpr: str, handler, callback: Callable[[Message, Meta], None]) -> None:
        lookup, recv, now_ns, make_meta = topics.topic, handler.recv, _now_ns, tuple.__new__
        # A concrete key (the common case) has one type and one key: skip the per-sample key
        # expression object and registry lookup (0.45 us of a ~3 us message).
        fixed = None
        if "*" not in keyexpr:
            try:
                fixed = lookup(keyexpr).msg
            except topics.UnknownTopic:
                pass  # every sample is rejected below, with the reason
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # undeclared, or the session closed
                return
            recv_ns = now_ns()
            key = keyexpr if fixed is not None else str(sample.key_expr)
            try:
                msg = (fixed or lookup(key).msg).FromString(sample.payload.to_bytes())
            except (DecodeError, topics.UnknownTopic, RuntimeError) as e:
                self.reject(key, e)
                continue
            seq, stamp = unpack_attachment(sample.attachment)
            try:
                callback(msg, make_meta(Meta, (key, seq, stamp, recv_ns)))
            except Exception:  # a bug in one handler must not end the subscription
                log.exception("%s: handler for %s failed", self.service, key)

    def subscribe_raw(self, keyexpr: str, callback: Callable[[zenoh.Sample], None]) -> zenoh.Subscriber:
        sub = self.session.declare_subscriber(keyexpr, callback)
        self._entities.append(sub)
        return sub

    def reject(self, key: str, why: Exception | str) -> None:
        """Count and log (at most once a second per key) a payload that failed to decode."""
        self.rejected[key] += 1
        now = time.monotonic()
        if now - self._reject_log_at.get(key, 0.0) >= 1.0:
            self._reject_log_at[key] = now
            log.warning("%s: rejected payload on %s (%s); %d rejected so far on this key",
                        self.service, key, why, self.rejected[key])

    # request/reply
    def serve(self, key: str, handler: Callable[[Message], Message]) -> zenoh.Queryable:
        """Queryable: handler(request) -> reply, both typed by the registry's Service entry."""
        spec = topics.service(key)

        def on_query(query: zenoh.Query) -> None:
            try:
                answer(query)
            finally:
                # Answered: end the query now. A logged exception's traceback holds this frame, and with
                # it the query, which zenoh would otherwise close only when the asker's timeout ends it.
                query.drop()

        def answer(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                request = spec.request.FromString(payload)
            except DecodeError as e:
                self.reject(key, e)
                query.reply_err(f"request does not decode as {spec.request.DESCRIPTOR.full_name}: {e}")
                return
            try:
                reply = handler(request)
            except Exception as e:
                log.exception("%s: handler for %s failed", self.service, key)
                query.reply_err(f"{type(e).__name__}: {e}")
                return
            query.reply(query.key_expr, reply.SerializeToString())

        q = self.session.declare_queryable(key, on_query)
        self._entities.append(q)
        return q

    def call(self, key: str, request: Message, timeout: float = 5.0) -> Message:
        """Send one request and return the first reply; raises on error or silence."""
        spec = topics.service(key)
        replies = self.session.get(key, payload=request.SerializeToString(), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return spec.reply.FromString(reply.ok.payload.to_bytes())
            raise RuntimeError(f"{key}: {reply.err.payload.to_bytes().decode(errors='replace')}")
        raise TimeoutError(f"{key}: no reply within {timeout} s (is the {spec.server} service running?)")

    def call_until(self, key: str, request: Message, timeout: float = 10.0) -> Message:
        """`call`, retried until `timeout` s while nobody has answered.

        Right after opening, the session may not have met the service yet: the get then returns at
        once with no reply (TimeoutError). A service too busy to answer in time shows as zenoh's own
        "Timeout" error reply; both are retried. Any other error reply is the service's: raised.
        """
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            try:
                return self.call(key, request, timeout=max(0.5, left))
            except TimeoutError:
                pass
            except RuntimeError as e:
                if not str(e).endswith(": Timeout"):
                    raise
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{key}: no reply within {timeout} s")
            time.sleep(0.1)

    def querier(self, key: str, timeout: float = 5.0) -> "Querier":
        return Querier(self, key, timeout)

    # liveliness
    def watch_alive(self, service: str, callback: Callable[[str, bool], None]) -> zenoh.Subscriber:
        """callback(service, alive) when `service`'s token (a name or `*`) appears or goes."""

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            callback(name, sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(f"{topics.ALIVE}/{service}", on_token, history=True)
        self._entities.append(sub)
        return sub

    def alive(self, service: str = "*", timeout: float = 1.0) -> set[str]:
        got = self.session.liveliness().get(f"{topics.ALIVE}/{service}", timeout=timeout)
        return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in got if r.ok is not None}

    # logging onto the bus
    def log(self, level: int, text: str) -> None:
        log.log(level, "%s: %s", self.service, text)
        if self._log_pub is None:
            self._log_pub = self.publisher(topics.log_key(self.service))
        msg = Log(level=FOXGLOVE_LEVEL.get(level, Log.INFO), message=text, name=self.service)
        msg.timestamp.FromNanoseconds(_now_ns())
        self._log_pub.put(msg)

    # shutdown
    def install_signal_handlers(self) -> threading.Event:
        """SIGINT/SIGTERM set `bus.shutdown`; the service's loop then returns and closes."""

        def handler(signum, _frame):
            log.info("%s: %s, shutting down", self.service, signal.Signals(signum).name)
            self.shutdown.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        return self.shutdown

    def wait_for_shutdown(self, timeout: float | None = None) -> bool:
        return self.shutdown.wait(timeout)


class Querier:
    """A declared querier for a hot request/reply loop (lock-step sim): skips per-call setup."""

    def __init__(self, bus: Bus, key: str, timeout: float):
        self.spec = topics.service(key)
        self.key = key
        self.timeout = timeout
        self._q = bus.session.declare_querier(key, timeout=timeout)

    def matched(self) -> bool:
        """True once a queryable somewhere matches this key (zenoh's matching status)."""
        return self._q.matching_status.matching

    def call(self, request: Message) -> Message:
        for reply in self._q.get(payload=request.SerializeToString()):
            if reply.ok is not None:
                return self.spec.reply.FromString(reply.ok.payload.to_bytes())
            raise RuntimeError(f"{self.key}: {reply.err.payload.to_bytes().decode(errors='replace')}")
        raise TimeoutError(f"{self.key}: no reply within {self.timeout} s (is the {self.spec.server} service running?)")


# logging level -> foxglove.Log level: the one map (the viewer maps foxglove's on to Rerun's)
FOXGLOVE_LEVEL = {logging.DEBUG: Log.DEBUG, logging.INFO: Log.INFO, logging.WARNING: Log.WARNING,
                  logging.ERROR: Log.ERROR, logging.CRITICAL: Log.FATAL}


def setup_logging(service: str, verbose: bool = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format=f"%(asctime)s {service} %(levelname)s %(message)s", datefmt="%H:%M:%S")
    # `kill -USR2 PID` prints every thread's stack: a service that does not stop says where it hangs
    # (the tests send it before they kill one, tests/conftest.py).
    faulthandler.register(signal.SIGUSR2, all_threads=True)
