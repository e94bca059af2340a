"""Audit: what the bus's access control refused, made visible (like SROS2's security logging).

    python -m services.audit --tls recordings/certs      # make up starts it; TLS=1 gives it work

Zenoh checks every message against the rules (services/security.py) where it arrives, and says so
only in its own trace log. This service subscribes to the protected, low-rate keys (plans,
verdicts, e-stop and its release, statuses, logs; and the mirror stream a drive follows) and declares the lock-step and take queryables,
so whatever anyone sends there also reaches it, and its zenoh refuses what the rules refuse. It
reads its own zenoh log (stdout, at trace level for the access-control module only), counts each
refusal by identity, action, key and interface, and publishes them on tsc/audit/status once a
second, saying each new kind of refusal in its log (tsc/log/audit). TLS handshakes it refused (no
certificate, another CA) are counted too; every service's zenoh warns about those on its output.

Without --tls there is no access control, and nothing to audit: it says so and idles.
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import sys
import threading
from dataclasses import dataclass, field

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import bus as busmod
from services import clock
from services.bus import Bus, add_bus_args, config_from_args, setup_logging

log = logging.getLogger("tsc.audit")

# zenoh's access-control module traces each decision; only refusals of what arrives here count.
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
_SUBJECT = re.compile(r"([0-9a-f]{16,32}) on (\S+) is (?:un)?authorized to ")
_REFUSED = re.compile(r"Using cached result: ([0-9a-f]{16,32}) is unauthorized to (.+?) \(ingress\) on (\S+)")
_HANDSHAKE = re.compile(r"zenoh_link_tls::unicast: (.+?)(?:\. Hint:.*)?$")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
AUDITED_MAX_HZ = 2.0   # keys at most this fast are watched: the trace costs a line per message
# ... and whatever its rate, the key a drive follows: a forged mirror stream must be seen where a person
# looks. At mirror mode's 200 Hz the trace costs the audit 4-6 % of a core (0.5 % idle; BENCHMARKS.md).
DRIVE_KEYS = (topics.TWIN_JOINTS,)


@dataclass
class Audit:
    """Refusals parsed from zenoh's log lines, by (identity, action, key, interface)."""
    subjects: dict[str, tuple[str, str]] = field(default_factory=dict)   # zid -> (identity, interface)
    denials: dict[tuple[str, str, str, str], tsc.Denial] = field(default_factory=dict)
    handshakes: int = 0
    last_handshake: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def line(self, text: str) -> str | None:
        """Take one log line; returns what to say when it is a new kind of refusal."""
        text = _ANSI.sub("", text).rstrip()
        if m := _SUBJECT.search(text):
            subject = m.group(2)
            cn = re.search(r"CertCommonName\(([^)]*)\)", subject)
            iface = re.search(r"Interface\(([^)]*)\)", subject)
            if cn or m.group(1) not in self.subjects:   # a face's certificate, where it has one, names it
                self.subjects[m.group(1)] = (cn.group(1) if cn else "(no certificate)", iface.group(1) if iface else "?")
            return None
        if m := _REFUSED.search(text):
            identity, via = self.subjects.get(m.group(1), (m.group(1), "?"))
            k = (identity, m.group(2), m.group(3), via)
            with self.lock:
                d = self.denials.get(k)
                new = d is None
                if new:
                    d = self.denials[k] = tsc.Denial(identity=identity, action=m.group(2), key=m.group(3), via=via)
                d.count += 1
                d.last_ns = clock.now_ns()
            return f"audit: refused {identity!r} {m.group(2)} on {m.group(3)} (via {via})" if new else None
        if " WARN " in text and (m := _HANDSHAKE.search(text)):
            with self.lock:
                self.handshakes += 1
                self.last_handshake = m.group(1)
            return f"audit: refused a TLS handshake: {m.group(1)}"
        return None

    def status(self, access_control: bool) -> tsc.SecurityAudit:
        with self.lock:
            return tsc.SecurityAudit(access_control=access_control, denied=sum(d.count for d in self.denials.values()),
                                     handshakes_refused=self.handshakes, last_handshake_error=self.last_handshake,
                                     denials=list(self.denials.values()))


def capture_stdout(on_line) -> None:
    """Route this process's fd 1 (where zenoh's Rust logger writes) through `on_line`. Lines that are
    not the access-control trace go on to the original stdout, so nothing else is lost."""
    sys.stdout.flush()
    echo_fd = os.dup(1)
    r, w = os.pipe()
    os.dup2(w, 1)
    os.close(w)

    def pump():
        with os.fdopen(r, "r", errors="replace") as f:
            for text in f:
                if ACL_TARGET not in text:
                    os.write(echo_fd, text.encode())
                on_line(text)

    threading.Thread(target=pump, name="zenoh-log", daemon=True).start()


def watched_keys() -> list[str]:
    return [t.key for t in topics.TOPICS if t.rate_hz is None or t.rate_hz <= AUDITED_MAX_HZ or t.key in DRIVE_KEYS]


def main(args: argparse.Namespace) -> int:
    setup_logging("audit", args.verbose)
    audit = Audit()
    access_control = bool(args.tls)
    if access_control:
        def on_line(text: str) -> None:
            said = audit.line(text)
            if said:
                log.warning(said)

        capture_stdout(on_line)
        busmod.ZENOH_LOG = f"{busmod.ZENOH_LOG},{ACL_TARGET}=trace"
        if os.environ.get("RUST_LOG"):   # the user's filter wins in zenoh: add ours to it
            os.environ["RUST_LOG"] += f",{ACL_TARGET}=trace"
    with Bus.open("audit", config_from_args(args)) as bus:
        stop = bus.install_signal_handlers()
        if access_control:
            for key in watched_keys():
                bus.subscribe_raw(key, lambda sample: None)   # to be sent what anyone sends there
            for s in topics.SERVICES:
                # Never answers: the rules refuse it as a server, and a query that reached this
                # handler at all would mean they were off.
                bus.session.declare_queryable(s.key, lambda query: None)
            print(f"audit: watching {len(watched_keys())} keys and {len(topics.SERVICES)} queryables for "
                  "refusals", flush=True)
        else:
            print("audit: plain TCP, no access control on this bus: nothing is refused, nothing to audit "
                  "(make up TLS=1, or --tls DIR)", flush=True)
        pub = bus.publisher(topics.AUDIT_STATUS)
        while not stop.wait(args.status_period):
            pub.put(audit.status(access_control))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.audit", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--status-period", type=float, default=1.0, help="seconds between statuses (default %(default)s)")
    p.add_argument("-v", "--verbose", action="store_true")
    add_bus_args(p)
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
