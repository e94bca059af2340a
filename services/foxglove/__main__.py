"""Foxglove bridge: the bus, live, in the Foxglove app (foxglove-sdk's WebSocket server).

    python -m services.foxglove                                  # ws://127.0.0.1:8765, every stream (tsc/**)
    python -m services.foxglove --ws-host 0.0.0.0 --keys 'tsc/twin/**' 'tsc/shelf/**'
    make up FOXGLOVE=1                                           # beside the rest of the set (FOXGLOVE=PORT)

In the Foxglove app: Open connection -> Foxglove WebSocket -> ws://localhost:8765.

Each key that arrives and that the registry (schemas/topics.py) knows gets one channel, advertised
on its first message: topic = the bus key (a family such as tsc/demo/<take> or tsc/log/<service>
gets one channel per concrete key), message encoding "protobuf", schema = the protobuf type's full
name and its FileDescriptorSet, the very schema the recorder writes into MCAP (twin/recording.py).
Payloads go on unchanged, log time = the publisher's stamp (the bus attachment; the arrival time
when there is none). A payload that does not decode as its key's type, or a key the registry does
not know, is not forwarded: it is counted per key, said once per key with the reason (here and on
tsc/log/foxglove), and the bridge goes on.

Status (tsc.ServiceStatus on tsc/foxglove/status, every --status-period s): forwarded, rejected,
unregistered, channels, clients (clients subscribed to at least one channel: the SDK reports
subscriptions, not connections), subscriptions, and rejected:<key> / unregistered:<key> per key.

Optional: `make up` starts it only with FOXGLOVE set, no deployment needs it (topics.OPTIONAL), and
it needs the extra: pip install -e '.[foxglove]' (foxglove-sdk; make's venv installs it).
"""
from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import Counter

from google.protobuf.message import DecodeError

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, add_bus_args, config_from_args, setup_logging, unpack_attachment
from twin.recording import ENCODING, schema_data

try:
    import foxglove
except ImportError:   # the optional extra is not installed: main() says so
    foxglove = None

log = logging.getLogger("tsc.foxglove")
QUEUE = 65536   # samples buffered per subscription (as the recorder's): then BLOCK publishers wait


class Clients:
    """The SDK's server listener: which client is subscribed to which channel. The SDK calls
    on_unsubscribe for each of a client's subscriptions when it disconnects."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: dict[int, set[int]] = {}   # client id -> channel ids

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self._subs.setdefault(client.id, set()).add(channel.id)

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            subs = self._subs.get(client.id, set())
            subs.discard(channel.id)
            if not subs:
                self._subs.pop(client.id, None)

    def counts(self) -> tuple[int, int]:
        """(clients with a subscription, subscriptions)."""
        with self._lock:
            return len(self._subs), sum(len(s) for s in self._subs.values())


class Bridge:
    """Bus samples -> one Foxglove channel per registered key; counts what it could not forward."""

    def __init__(self, bus: Bus):
        self.bus = bus
        self.channels: dict[str, foxglove.Channel] = {}
        self.schemas: dict[str, foxglove.Schema] = {}
        self.forwarded: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.unregistered: Counter[str] = Counter()

    def take(self, key: str, payload: bytes, attachment, recv_ns: int) -> bool:
        try:
            topic = topics.topic(key)
        except topics.UnknownTopic:
            self.unregistered[key] += 1
            if self.unregistered[key] == 1:
                self.bus.log(logging.WARNING, f"not forwarding {key}: the key is not in the topic registry "
                                              "(schemas/topics.py); further messages on it are only counted")
            return False
        try:
            topic.msg.FromString(payload)   # a payload the app cannot decode would only show as an error there
        except (DecodeError, RuntimeError) as e:
            self.rejected[key] += 1
            if self.rejected[key] == 1:
                self.bus.log(logging.WARNING, f"not forwarding a payload of {len(payload)} bytes on {key}: not a "
                                              f"{topic.schema_name} ({e}); further ones on this key are only counted")
            return False
        channel = self.channels.get(key) or self._advertise(key, topic)
        _seq, stamp = unpack_attachment(attachment)
        channel.log(payload, log_time=stamp if stamp > 0 else recv_ns)
        self.forwarded[key] += 1
        return True

    def _advertise(self, key: str, topic: topics.Topic) -> foxglove.Channel:
        name = topic.schema_name
        schema = self.schemas.get(name)
        if schema is None:
            schema = self.schemas[name] = foxglove.Schema(name=name, encoding=ENCODING, data=schema_data(topic.msg))
        channel = self.channels[key] = foxglove.Channel(key, schema=schema, message_encoding=ENCODING)
        log.info("foxglove: advertised %s (%s)", key, name)
        return channel

    def status(self, clients: Clients, url: str) -> tsc.ServiceStatus:
        n_clients, n_subs = clients.counts()
        st = tsc.ServiceStatus(service="foxglove", state="serving", message=url)
        st.counters.update({"forwarded": sum(self.forwarded.values()), "rejected": sum(self.rejected.values()),
                            "unregistered": sum(self.unregistered.values()), "channels": len(self.channels),
                            "clients": n_clients, "subscriptions": n_subs,
                            **{f"rejected:{k}": v for k, v in self.rejected.items()},
                            **{f"unregistered:{k}": v for k, v in self.unregistered.items()}})
        return st


def main(args: argparse.Namespace) -> int:
    setup_logging("foxglove", args.verbose)
    if foxglove is None:
        print("foxglove: foxglove-sdk is not installed: pip install -e '.[foxglove]' (make venv installs it)",
              file=sys.stderr, flush=True)
        return 2
    zconf = config_from_args(args)
    clients = Clients()
    try:
        server = foxglove.start_server(name="tsc-twin", host=args.ws_host, port=args.ws_port, server_listener=clients)
    except Exception as e:   # the SDK's RuntimeError, e.g. the port is taken
        print(f"foxglove: cannot serve on ws://{args.ws_host}:{args.ws_port}: {e}", file=sys.stderr, flush=True)
        return 2
    url = f"ws://{args.ws_host}:{server.port}"
    try:
        with Bus.open("foxglove", zconf) as bus:
            stop = bus.install_signal_handlers()
            bridge = Bridge(bus)
            drain = bus.raw_drain(args.keys, QUEUE)
            status_pub = bus.publisher(topics.FOXGLOVE_STATUS)
            print(f"foxglove: serving the bus on {url}", flush=True)
            status_pub.put(bridge.status(clients, url))
            last_status = time.monotonic()
            while not stop.is_set():
                got = drain.take(bridge.take)
                now = time.monotonic()
                if now - last_status >= args.status_period:
                    last_status = now
                    status_pub.put(bridge.status(clients, url))
                if got == 0:
                    time.sleep(0.002)
            drain.undeclare()
    finally:
        server.stop()
    print(f"foxglove: forwarded {sum(bridge.forwarded.values())} messages on {len(bridge.channels)} channels to "
          f"{url}; rejected {sum(bridge.rejected.values())}, unregistered {sum(bridge.unregistered.values())}",
          flush=True)
    for key, n in sorted(bridge.rejected.items()):
        print(f"  {key}: {n} rejected (payload not a {topics.topic(key).schema_name})")
    for key, n in sorted(bridge.unregistered.items()):
        print(f"  {key}: {n} not forwarded (key not in the topic registry)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.foxglove", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ws-host", default="127.0.0.1",
                    help="address the WebSocket server binds (default %(default)s: this host only; 0.0.0.0: every one)")
    ap.add_argument("--ws-port", type=int, default=8765, help="WebSocket port (default %(default)s; 0: any free one)")
    ap.add_argument("--keys", nargs="+", default=[topics.ALL], metavar="KEYEXPR",
                    help="key expressions to serve (default %(default)s)")
    ap.add_argument("--status-period", type=float, default=1.0, metavar="S",
                    help=f"seconds between statuses on {topics.FOXGLOVE_STATUS} (default %(default)s)")
    ap.add_argument("-v", "--verbose", action="store_true")
    add_bus_args(ap)
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
