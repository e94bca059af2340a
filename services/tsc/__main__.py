"""tsc: a console for looking at the bus, like `ros2 topic`, `ros2 node list` and `ros2 bag info`.

    tsc topics [--live S]                    # the registry: key, type, rate, QoS, producer (+ measured rate)
    tsc echo KEY [-n N | --once] [--json] [--meta] [--duration S]
    tsc hz KEY [--window N] [-n N] [--duration S] [--recv-time]
    tsc nodes [--timeout S]                  # liveliness tokens (tsc/@alive/*), the peers behind them, their clocks
    tsc pub KEY JSON [--rate HZ] [--count N] [--wait S]
    tsc info FILE.mcap                       # duration, channels, counts, rates, gaps, metadata, truncation
    tsc verify FILE.mcap [--ca FILE]         # every played plan approved by the twin's signature, as played
    tsc skills [NAME] [--dir DIR] [--json]   # the skill library, read from its folder (no bus needed)
    tsc teach NAME --duration S              # a take at the shelf; the learner teaches a skill from it
    tsc perform NAME [NAME ...] [--wait S]   # the twin verifies the skill (several: one composed motion)
    tsc forget NAME                          # delete a skill from a running lab session's library

KEY is a registered key (`tsc/shelf/joints`) or a key expression (`tsc/demo/*`, `tsc/twin/**`);
each message is decoded with the registry's protobuf type for its key. `echo` prints protobuf text
(or one JSON object per line with `--json`); a payload that does not decode is said in one line on
stderr, counted, and echo goes on. `hz` measures over the last `--window` messages, from the
publishers' stamps (the bus attachment; `--recv-time`: arrival here). `pub` parses JSON into the key's
type and refuses (exit 2, nothing published) what does not fit; it waits for a subscriber, then
publishes with the bus's seq + stamp attachment.

Every subcommand takes the bus flags every service takes (--zenoh-port, --connect, --tls DIR, ...).
The console joins as `--identity NAME` (default `tsc`): its liveliness name and, with `--tls`, the
certificate it presents, so what it may publish is what the access control grants that identity.
Installed as `.venv/bin/tsc` ([project.scripts]); `python -m services.tsc` is the same program.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import queue
import statistics
import sys
import time
from collections import deque
from pathlib import Path

import zenoh
from google.protobuf import json_format, text_format
from google.protobuf.message import DecodeError

from schemas import topics
from services import clock, security
from services.tsc import verify
from services.tsc import doctor
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, GapCounter, add_bus_args, config_from_args, unpack_attachment
from twin.skills import FILES, SKILL_DIR, SkillError, SkillLibrary

PROG = "tsc"
POLL_S = 0.1     # the main thread wakes this often, so Ctrl-C and --duration act at once


# ---- shared ------------------------------------------------------------------------------

def say(text: str) -> None:
    """A diagnostic line, on stderr: stdout carries only what was asked for (messages, tables)."""
    print(f"{PROG} {text}", file=sys.stderr, flush=True)


def open_bus(args: argparse.Namespace) -> Bus:
    """The console's session, as the identity the user picked (its liveliness name and certificate)."""
    args.identity = args.identity or PROG
    if args.tls and args.identity not in security.identities():
        say(f"{args.command}: identity {args.identity!r} is not one the access control names "
            f"(services/security.py): every peer ignores its subscriptions, queries and puts; "
            f"pick one with --identity (e.g. {security.OPERATOR}, a person at a console)")
    return Bus.open(args.identity, config_from_args(args))


def is_pattern(key: str) -> bool:
    return "*" in key or "$" in key


def check_keyexpr(key: str) -> str | None:
    """Why `key` cannot be listened to ("" / None: fine)."""
    try:
        zenoh.KeyExpr(key)
    except zenoh.ZError as e:
        return f"{key!r} is not a key expression ({e})"
    if not is_pattern(key):
        try:
            topics.topic(key)
        except topics.UnknownTopic as e:
            return str(e.args[0])
    elif not list(topics.topics_matching(topics.strip_prefix(key))):
        return f"no registered topic matches {key!r} (schemas/topics.py)"
    return None


class Inbox:
    """Samples of one subscription, as plain tuples stamped on arrival in zenoh's callback, for the
    main thread to take (where Ctrl-C and --duration reach it): (recv_ns, key, payload, seq, stamp_ns)."""

    def __init__(self, bus: Bus, keyexpr: str):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        put, now = self.q.put, time.time_ns

        def on_sample(s: zenoh.Sample) -> None:
            put((now(), str(s.key_expr), s.payload.to_bytes(), *unpack_attachment(s.attachment)))

        bus.subscribe_raw(keyexpr, on_sample)

    def take(self, stop, duration: float | None):
        """Yield samples until `stop` is set or `duration` s have passed; None each POLL_S while idle."""
        deadline = None if duration is None else time.monotonic() + duration
        while not stop.is_set():
            left = POLL_S if deadline is None else min(POLL_S, deadline - time.monotonic())
            if left <= 0:
                return
            try:
                yield self.q.get(timeout=left)
            except queue.Empty:
                yield None


def fmt_stamp(ns: int) -> str:
    return datetime.datetime.fromtimestamp(ns / 1e9, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f UTC")


def one_line(e: Exception) -> str:
    return " ".join(str(e).split())


def qos_text(t: topics.Topic) -> str:
    return "reliable, block" if t.reliable else "reliable, drop"


def table(rows: list[list[str]], indent: str = "") -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join(indent + "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


# ---- topics ------------------------------------------------------------------------------

def measure(args: argparse.Namespace) -> dict[str, list[int]]:
    """key -> [messages, first recv ns, last recv ns] of everything under tsc/** for --live s."""
    seen: dict[str, list[int]] = {}

    def on_sample(s: zenoh.Sample) -> None:
        now, key = clock.now_ns(), str(s.key_expr)
        entry = seen.get(key)
        if entry is None:
            seen[key] = [1, now, now]
        else:
            entry[0] += 1
            entry[2] = now

    with open_bus(args) as bus:
        bus.install_signal_handlers()
        bus.subscribe_raw(topics.ALL, on_sample)
        bus.wait_for_shutdown(args.live)
    return {k: list(v) for k, v in seen.items()}


def rate_text(entry: list[int] | None, window_s: float) -> str:
    if not entry:
        return "-"
    n, first, last = entry
    if n >= 3 and last > first:   # intervals between arrivals: no error from when the window opened
        return f"{(n - 1) / ((last - first) / 1e9):.4g} Hz ({n})"
    return f"{n / window_s:.3g} Hz ({n})"


def cmd_topics(args: argparse.Namespace) -> int:
    seen = measure(args) if args.live else None
    head = ["KEY", "TYPE", "RATE", "QOS", "PRODUCER"] + (["MEASURED"] if seen is not None else [])
    rows, unregistered = [head], []
    by_topic: dict[str, list[str]] = {}
    for key in sorted(seen or {}):
        try:
            by_topic.setdefault(topics.topic(key).key, []).append(key)
        except topics.UnknownTopic:
            unregistered.append(key)
    for t in topics.TOPICS:
        row = [t.key, t.schema_name, f"{t.rate_hz:g} Hz" if t.rate_hz else "event", qos_text(t), t.producer]
        if seen is not None:
            keys = by_topic.get(t.key, [])
            family = "*" in t.key
            row.append("" if family and keys else rate_text(seen.get(t.key), args.live))
            rows.append(row)
            if family:
                rows += [[f"  {k}", "", "", "", "", rate_text(seen[k], args.live)] for k in keys]
        else:
            rows.append(row)
    print(table(rows))
    print("\nqueryables:")
    print(table([["KEY", "REQUEST -> REPLY", "SERVER", "CLIENTS"]] +
                [[s.key, f"{s.request.DESCRIPTOR.full_name} -> {s.reply.DESCRIPTOR.full_name}", s.server,
                  ", ".join(s.clients)] for s in topics.SERVICES]))
    if seen is not None:
        total = sum(v[0] for v in seen.values())
        print(f"\nmeasured over {args.live:g} s: {total} messages on {len(seen)} keys")
        for key in unregistered:
            print(f"  not in the registry: {key} ({seen[key][0]} messages)")
    return 0


# ---- echo --------------------------------------------------------------------------------

def cmd_echo(args: argparse.Namespace) -> int:
    why = check_keyexpr(args.key)
    if why:
        say(f"echo: {why}")
        return 2
    limit = 1 if args.once else args.n
    shown = bad = 0
    with open_bus(args) as bus:
        stop = bus.install_signal_handlers()
        inbox = Inbox(bus, args.key)
        for item in inbox.take(stop, args.duration):
            if item is None:
                continue
            recv_ns, key, payload, seq, stamp = item
            try:
                t = topics.topic(key)
                msg = t.msg.FromString(payload)
            except (DecodeError, RuntimeError, topics.UnknownTopic) as e:
                bad += 1
                what = (f"not a {t.schema_name}: {one_line(e)}" if not isinstance(e, topics.UnknownTopic)
                        else "key not in the topic registry")
                say(f"echo: {key}: undecodable payload of {len(payload)} bytes ({what}); {bad} undecodable so far")
                continue
            shown += 1
            print_message(args, key, msg, seq, stamp, recv_ns)
            if limit and shown >= limit:
                break
    say(f"echo: {shown} message(s), {bad} undecodable")
    return 1 if limit and shown < limit and args.duration is not None else 0


def print_message(args: argparse.Namespace, key: str, msg, seq: int, stamp: int, recv_ns: int) -> None:
    if args.json:
        body = json_format.MessageToDict(msg, preserving_proto_field_name=True)
        if args.meta:
            body = {"key": key, "seq": seq, "stamp_ns": stamp, "recv_ns": recv_ns, "message": body}
        print(json.dumps(body), flush=True)
        return
    lines = []
    if args.meta:
        lag = f"  latency {(recv_ns - stamp) / 1e6:.3f} ms" if stamp else ""
        lines.append(f"# {key}  seq {seq}  stamp {fmt_stamp(stamp) if stamp else '-'}{lag}")
    elif is_pattern(args.key):
        lines.append(f"# {key}")
    lines.append(text_format.MessageToString(msg).rstrip("\n"))
    lines.append("---")
    print("\n".join(line for line in lines if line), flush=True)


# ---- hz ----------------------------------------------------------------------------------

class Rate:
    """The last `window` times (ns) of one key; rate and interval statistics like `ros2 topic hz`."""

    def __init__(self, window: int):
        self.times: deque[int] = deque(maxlen=max(window, 2))
        self.count = 0

    def add(self, t_ns: int) -> None:
        self.times.append(t_ns)
        self.count += 1

    def report(self) -> str | None:
        t = self.times
        if len(t) < 2 or t[-1] <= t[0]:
            return None
        dts = [(b - a) / 1e9 for a, b in zip(t, list(t)[1:])]
        rate = (len(t) - 1) / ((t[-1] - t[0]) / 1e9)
        std = statistics.pstdev(dts)
        return (f"average rate {rate:.3f} Hz  min {min(dts):.4f} s  max {max(dts):.4f} s  std dev {std:.5f} s  "
                f"window {len(t)}")


def cmd_hz(args: argparse.Namespace) -> int:
    try:
        zenoh.KeyExpr(args.key)
    except zenoh.ZError as e:
        say(f"hz: {args.key!r} is not a key expression ({e})")
        return 2
    rates: dict[str, Rate] = {}
    gaps = GapCounter()
    clock = "receive times" if args.recv_time else "publisher stamps"
    received = 0

    def report() -> None:
        for key, r in sorted(rates.items()):
            line = r.report()
            if line:
                print(f"{key}: {line}  lost {gaps.gaps[key]}  ({clock})", flush=True)

    with open_bus(args) as bus:
        stop = bus.install_signal_handlers()
        inbox = Inbox(bus, args.key)
        next_report = time.monotonic() + args.every
        for item in inbox.take(stop, args.duration):
            if item is not None:
                recv_ns, key, _payload, seq, stamp = item
                rate = rates.get(key) or rates.setdefault(key, Rate(args.window))
                rate.add(stamp if stamp and not args.recv_time else recv_ns)
                gaps.see(key, seq)
                received += 1
                if args.n and received >= args.n:
                    break
            if time.monotonic() >= next_report:
                report()
                next_report += args.every
        report()
    if not any(r.report() for r in rates.values()):
        say(f"hz: {received} message(s) on {args.key}: too few for a rate")
        return 1
    return 0


# ---- nodes -------------------------------------------------------------------------------

def settle(session: zenoh.Session, longest: float) -> None:
    """Let gossip mesh this session with the others (a token is found only through a direct peer):
    until the set of peers has not changed for 0.3 s, at most `longest` s."""
    deadline, last, since = time.monotonic() + longest, None, time.monotonic()
    while time.monotonic() < deadline:
        now = sorted(str(z) for z in session.info.peers_zid())
        if now != last:
            last, since = now, time.monotonic()
        elif now and time.monotonic() - since >= 0.3:
            return
        time.sleep(0.05)


class ClockStatuses:
    """Each node's clock as it publishes it (tsc/clock/offset/<name>, every clock.PERIOD_S), gathered
    while nodes settles. The console takes every stream here (topics.ALL, as `tsc topics --live`) and
    keeps the clocks' keys only: it is no listed consumer of them, so no launcher waits for it."""

    def __init__(self, bus: Bus):
        self.got: dict[str, tsc.ClockOffset] = {}
        self.undecodable = 0
        self.since = time.monotonic()
        prefix = topics.clock_key("")

        def on_sample(s: zenoh.Sample) -> None:
            key = str(s.key_expr)
            if not key.startswith(prefix):
                return
            try:
                self.got[key[len(prefix):]] = tsc.ClockOffset.FromString(s.payload.to_bytes())
            except DecodeError:
                self.undecodable += 1

        bus.subscribe_raw(topics.ALL, on_sample)

    def wait(self, names: set[str], across_hosts: bool) -> None:
        """Until every one of `names` has said, at most one period (and a burst's slack) from the start;
        only across hosts or once any clock has been heard: on one host nobody measures, and nodes stays quick."""
        deadline = self.since + clock.PERIOD_S + 0.5
        while (across_hosts or self.got) and not names <= set(self.got) and time.monotonic() < deadline:
            time.sleep(0.05)


def clock_text(status: tsc.ClockOffset | None) -> str:
    """A node's clock for the CLOCK column: its offset to the reference +- the uncertainty, in ms."""
    if status is None:
        return "-"
    if status.state in ("reference", "unmeasured"):
        return status.state + (f" ({status.host})" if status.host else "")
    text = f"{status.offset_ns / 1e6:+.3f} +- {status.uncertainty_ns / 1e6:.3f} ms"
    if abs(status.offset_ns) > clock.WARN_OFFSET_S * 1e9:
        text += f" (over {clock.WARN_OFFSET_S:g} s: sync the hosts)"
    return f"{text} ({status.host})" if status.host else text


def local_processes() -> dict[tuple[str, int], int]:
    """(ip, port) -> pid of this host's TCP sockets that we may see (psutil)."""
    import psutil
    try:
        return {(c.laddr.ip, c.laddr.port): c.pid for c in psutil.net_connections("tcp") if c.pid and c.laddr}
    except (psutil.AccessDenied, OSError):
        return {}


def locator_address(locator: str) -> tuple[str, int] | None:
    """`tcp/127.0.0.1:7447` or `tls/[::1]:7447` -> (ip, port)."""
    try:
        addr = locator.split("/", 1)[1].split("#")[0]
        host, port = addr.rsplit(":", 1)
        return host.strip("[]"), int(port)
    except (IndexError, ValueError):
        return None


def process_of(pid: int) -> tuple[str, str]:
    """(the service name its command line says, if any; a short command line) of a local pid."""
    import psutil
    try:
        argv = psutil.Process(pid).cmdline()
    except (psutil.Error, OSError):
        return "", ""
    name, console = "", len(argv) > 1 and Path(argv[1]).name == PROG
    for a, b in zip(argv, argv[1:]):
        if a == "-m" and b.startswith("services."):
            name = b.split(".")[1]
            console = name == PROG
    if console:   # a tsc console: its liveliness name is its --identity
        name = next((b for a, b in zip(argv, argv[1:]) if a == "--identity"), PROG)
    cmd = " ".join([Path(argv[0]).name, *argv[1:]]) if argv else ""
    return name, cmd if len(cmd) <= 70 else cmd[:67] + "..."


def cmd_nodes(args: argparse.Namespace) -> int:
    with open_bus(args) as bus:
        clocks = ClockStatuses(bus)
        settle(bus.session, args.timeout)
        names = sorted(bus.alive("*", timeout=args.timeout))
        clocks.wait(set(names) - {bus.service}, bus.across_hosts)
        if clock.CLOCK.across_hosts:   # this console's own clock, as it would publish it
            clocks.got[bus.service] = clock.CLOCK.status(bus.service)
        me = str(bus.session.info.zid())
        links = list(bus.session.info.links())
        kinds = {str(t.zid): str(t.whatami).rsplit(".", 1)[-1].lower() for t in bus.session.info.transports()}
        sockets = local_processes()   # while our links are up: a peer that dialled us holds them only as long
    by_zid: dict[str, list] = {}   # two peers that dialled each other at once share two links
    for link in links:
        addr = locator_address(str(link.dst))
        by_zid.setdefault(str(link.zid), []).append((str(link.dst), link, sockets.get(addr) if addr else None))
    peers = []    # (zid, addresses, interfaces, tls identity, pid, process name, command)
    for zid, found in by_zid.items():
        pid = next((pid for _, _, pid in found if pid), None)
        pname, cmd = process_of(pid) if pid else ("", "")
        ifs = sorted({i for _, link, _ in found for i in link.interfaces})
        ident = next((link.auth_identifier for _, link, _ in found if link.auth_identifier), "")
        peers.append((zid, " ".join(dst for dst, _, _ in found), ",".join(ifs), ident, pid, pname, cmd))
    # A token carries only its name. A peer is tied to a name by its TLS certificate, or on this host
    # by its process's command line; a name that neither places is listed without a place.
    rows = [["NODE", "WHERE", "KNOWN BY", "CLOCK"]]
    for name in names:
        where, how = "", ""
        if name == bus.service:
            where, how = f"this console (zid {me[:8]})", "itself"
        for zid, dst, _ifs, ident, pid, pname, _cmd in peers:
            if name in (ident, pname) and not how:
                where = f"{dst.split()[0]} zid {zid[:8]}" + (f" pid {pid}" if pid else "")
                how = "TLS certificate" if ident == name else "its command line"
        rows.append([name, where or "?", how, clock_text(clocks.got.get(name))])
    print(f"nodes: {len(names)} alive (liveliness tokens {topics.ALIVE}/*)")
    print(table(rows, "  "))
    heard = any(name in clocks.got for name in names)
    print(f"CLOCK: the offset a node adds to its wall clock for bus time (the reference's clock minus its own) "
          f"+- how far it may be off, from {topics.CLOCK}" + (
              "" if heard else f"; none heard: on one host nothing is measured ({clock.ENV_SYNC}=on forces it)") + (
              f"; {clocks.undecodable} undecodable" if clocks.undecodable else ""))
    late = [n for n in names if n in clocks.got and (clocks.got[n].state == "unmeasured"
                                                     or abs(clocks.got[n].offset_ns) > clock.WARN_OFFSET_S * 1e9)]
    if late:
        print(f"clock unmeasured or more than {clock.WARN_OFFSET_S:g} s off: {', '.join(late)} (the actuator refuses an "
              "unmeasured clock's stamps; synchronise the hosts: docs/deploy.md#time-across-hosts)")
    print(f"\npeers linked to this console (zid {me}): {len(peers)}")
    for zid, dst, ifs, ident, pid, _pname, cmd in peers:
        print(f"  {zid} {kinds.get(zid, 'peer')} at {dst}" + (f" via {ifs}" if ifs else "") +
              (f", TLS identity {ident}" if ident else "") + (f", pid {pid}: {cmd}" if pid else ""))
    return 0


# ---- pub ---------------------------------------------------------------------------------

def cmd_pub(args: argparse.Namespace) -> int:
    if is_pattern(args.key):
        say(f"pub: {args.key!r} is a key expression; pub needs one key")
        return 2
    try:
        t = topics.topic(args.key)
    except topics.UnknownTopic as e:
        say(f"pub: {e.args[0]}")
        return 2
    text = sys.stdin.read() if args.json == "-" else args.json
    try:
        msg = json_format.Parse(text, t.msg())
    except json_format.ParseError as e:
        say(f"pub: {args.key}: not a {t.schema_name}: {one_line(e)}")
        return 2
    if args.rate <= 0 or args.count < 0:
        say("pub: --rate must be positive and --count at least 0")
        return 2
    writers = ([topics.strip_prefix(args.key).rsplit("/", 1)[-1]] if t.key == topics.LOG
               else security.identities() if t.producer == security.EVERYONE else [t.producer])
    if args.tls and (args.identity or PROG) not in writers:
        say(f"pub: under the access control only {', '.join(writers)} may put {args.key}: every peer will drop "
            f"what {(args.identity or PROG)!r} sends")
    with open_bus(args) as bus:
        stop = bus.install_signal_handlers()
        pub = bus.publisher(args.key)
        deadline = time.monotonic() + args.wait
        while not pub.matched():
            if time.monotonic() > deadline or stop.wait(0.005):
                say(f"pub: nobody subscribes to {args.key} within {args.wait:g} s; nothing published")
                return 1
        t0, sent = time.monotonic(), 0
        while not stop.is_set() and (args.count == 0 or sent < args.count):
            if sent and stop.wait(max(0.0, t0 + sent / args.rate - time.monotonic())):
                break
            pub.put(msg)
            sent += 1
    say(f"pub: published {sent} message(s) on {args.key} ({t.schema_name})")
    return 0


# ---- skills ------------------------------------------------------------------------------

def skill_rows(infos) -> str:
    rows = [["skill", "target", "verdict", "plan", "time to skill", "origin"]]
    for i in infos:
        verdict = "approved" if i.approved else (i.verdict or "-")
        ttl = f"{i.time_to_skill_s:.1f} s" if i.time_to_skill_s else "-"
        rows.append([i.name, f"{i.wheel_target_deg:+.1f} deg", verdict[:60], f"{i.plan_duration_s:.1f} s", ttl, i.origin])
    return table(rows)


def cmd_skills(args: argparse.Namespace) -> int:
    """Offline: the library's folder, read as it is (another lab's copy reads the same)."""
    library = SkillLibrary(args.dir)
    if args.name:
        try:
            skill = library.get(args.name)
        except SkillError as e:
            say(f"skills: {e}")
            return 1
        rec = skill.record()
        if args.json:
            print(json.dumps(rec, indent=1))
            return 0
        for k in ("name", "origin", "wheel_target_deg", "template", "approved", "verdict", "plan_sha256",
                  "plan_duration_s", "time_to_skill_s"):
            print(f"{k:18s} {rec[k]}")
        for k, v in rec["training"].items():
            print(f"training.{k:9s} {v}")
        prov = rec["provenance"]
        print(f"{'commit':18s} {prov.get('commit', '-')}")
        print(f"{'seeds':18s} {prov.get('seeds', '-')}")
        print(f"{'folder':18s} {skill.folder}")
        for what, fname in FILES.items():
            p = skill.folder / fname
            print(f"  {fname:16s} {'%d bytes' % p.stat().st_size if p.exists() else 'missing'}")
        return 0
    skills, bad = library.skills()
    for line in bad:
        say(f"skills: {line}")
    if args.json:
        print(json.dumps([s.record() for s in skills], indent=1))
    elif skills:
        print(skill_rows(s.info() for s in skills))
    else:
        say(f"skills: no skills in {library.root}")
    return 0


def as_operator(args: argparse.Namespace) -> argparse.Namespace:
    """Teaching and performing are a person's acts: the console joins as the operator unless told
    otherwise (the access control gives the operator those rights, schemas/topics.py)."""
    args.identity = args.identity or security.OPERATOR
    return args


def skill_call(args: argparse.Namespace, req: tsc.SkillRequest, timeout: float) -> tsc.SkillReply | None:
    with open_bus(as_operator(args)) as bus:
        try:
            return bus.call_until(topics.SKILL_REQUEST, req, timeout)
        except TimeoutError:
            say(f"{args.command}: no learner answered on {topics.SKILL_REQUEST} within {timeout:g} s "
                "(is a lab session up? make lab)")
        except RuntimeError as e:
            say(f"{args.command}: the learner failed: {one_line(e)}")
    return None


def cmd_perform(args: argparse.Namespace) -> int:
    """0: approved, the drives play it; 1: refused (the reason printed); 2: nobody answered."""
    t0 = time.perf_counter()
    reply = skill_call(args, tsc.SkillRequest(command=tsc.SkillRequest.PERFORM, names=args.names, wait_s=args.wait),
                       args.wait + 10.0)
    if reply is None:
        return 2
    print(f"{'performing' if reply.ok else 'refused'}: {reply.message} "
          f"[{(time.perf_counter() - t0) * 1000:.0f} ms]", flush=True)
    return 0 if reply.ok else 1


def cmd_forget(args: argparse.Namespace) -> int:
    reply = skill_call(args, tsc.SkillRequest(command=tsc.SkillRequest.DELETE, names=[args.name]), 10.0)
    if reply is None:
        return 2
    print(reply.message)
    return 0 if reply.ok else 1


def cmd_teach(args: argparse.Namespace) -> int:
    """A take of --duration seconds at the shelf (START, wait, STOP over tsc/shelf/take); the learner
    that hears it on tsc/demo/NAME teaches the skill, and `tsc skills` shows it once kept."""
    with open_bus(as_operator(args)) as bus:
        stop = bus.install_signal_handlers()
        try:
            reply = bus.call_until(topics.SHELF_TAKE, tsc.TakeRequest(command=tsc.TakeRequest.START, name=args.name), 10.0)
            if not reply.ok:
                say(f"teach: the shelf refused the take: {reply.message}")
                return 1
            say(f"teach: take {args.name!r} recording for {args.duration:g} s: demonstrate now")
            stop.wait(args.duration)
            reply = bus.call_until(topics.SHELF_TAKE, tsc.TakeRequest(command=tsc.TakeRequest.STOP, name=args.name), 10.0)
        except TimeoutError:
            say(f"teach: no shelf answered on {topics.SHELF_TAKE} (is a lab session up? make lab)")
            return 2
        except RuntimeError as e:
            say(f"teach: the shelf failed: {one_line(e)}")
            return 2
    if not reply.ok:
        say(f"teach: the shelf could not save the take: {reply.message}")
        return 1
    print(f"take {args.name} saved: {reply.path} ({reply.samples} samples); the learner teaches from it")
    return 0


# ---- info --------------------------------------------------------------------------------

def cmd_info(args: argparse.Namespace) -> int:
    from twin.recording import NotMcapError, ReadStats, check_mcap, read_messages

    path = Path(args.file)
    if not path.is_file():
        say(f"info: {path} is not a file")
        return 2
    try:
        check_mcap(path)   # a file that is not a recording at all is not a truncated one
    except NotMcapError as e:
        say(f"info: {e}")
        return 2
    stats = ReadStats(str(path))
    chans: dict[str, list] = {}   # key -> [schema, count, first, last, gaps, last seq]
    for m in read_messages(path, stats):
        c = chans.get(m.key)
        if c is None:
            chans[m.key] = [m.schema_name, 1, m.log_time, m.log_time, 0, m.sequence]
            continue
        c[1] += 1
        c[3] = m.log_time
        if m.sequence > c[5] + 1:
            c[4] += m.sequence - c[5] - 1
        c[5] = m.sequence
    if stats.bytes_read == 0 and stats.error:
        say(f"info: {path}: not a readable MCAP file ({stats.error})")
        return 2
    size = stats.file_bytes
    print(f"File:       {path}")
    print(f"Size:       {size / 2**20:.2f} MiB ({size} bytes)")
    if stats.complete:
        print("State:      complete")
    else:
        short = f", read {stats.bytes_read} of {size} bytes" if stats.bytes_read < size else ""
        print(f"State:      TRUNCATED ({stats.error.rstrip(': ') or 'no footer'}{short}): the recorder did not finish; "
              f"below is every message before the cut")
    dur = (stats.last_log_time - stats.first_log_time) / 1e9 if stats.messages else 0.0
    print(f"Duration:   {dur:.3f} s")
    if stats.messages:
        for what, ns in (("Start", stats.first_log_time), ("End", stats.last_log_time)):
            print(f"{what + ':':11s} {fmt_stamp(ns)} ({ns // 10**9}.{ns % 10**9:09d})")
    print(f"Messages:   {stats.messages}")
    print(f"Channels:   {len(chans)}")
    if chans:
        rows = [["KEY", "TYPE", "COUNT", "RATE", "NOMINAL", "GAPS"]]
        for key, (schema, n, first, last, gaps, _seq) in sorted(chans.items()):
            try:
                nominal = topics.topic(key).rate_hz
                nominal_text = f"{nominal:g} Hz" if nominal else "event"
            except topics.UnknownTopic:
                nominal_text = "not registered"
            rate = f"{(n - 1) / ((last - first) / 1e9):.4g} Hz" if n > 1 and last > first else "-"
            rows.append([key, schema, str(n), rate, nominal_text, str(gaps)])
        print(table(rows, "  "))
    print(f"Metadata:   {len(stats.metadata)} record(s)")
    for name, values in stats.metadata.items():
        print(f"  {name}:")
        for k, v in values.items():
            v = " ".join(v.split())
            print(f"    {k} = {v if len(v) <= 80 else v[:77] + '...'}")
    return 0


# ---- command line ------------------------------------------------------------------------

def main(args: argparse.Namespace) -> int:
    os.environ.setdefault("NO_COLOR", "1")
    return args.func(args)


def build_parser() -> argparse.ArgumentParser:
    bus_flags = argparse.ArgumentParser(add_help=False)
    add_bus_args(bus_flags)
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, func, help: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, parents=[bus_flags], help=help, description=help)
        p.set_defaults(func=func)
        return p

    p = command("topics", cmd_topics, "every registered key: type, nominal rate, QoS, producer; queryables")
    p.add_argument("--live", type=float, default=0.0, metavar="S",
                   help="also listen to everything for S seconds and show the measured rate per key")

    p = command("echo", cmd_echo, "print the messages on KEY, decoded with the registry's type")
    p.add_argument("key", metavar="KEY", help="a registered key or a key expression (tsc/demo/*)")
    p.add_argument("-n", type=int, default=0, metavar="N", help="stop after N messages (default: Ctrl-C)")
    p.add_argument("--once", action="store_true", help="stop after one message (-n 1)")
    p.add_argument("--json", action="store_true", help="one JSON object per message and line (protobuf JSON)")
    p.add_argument("--meta", action="store_true", help="show key, seq, stamp and latency of each message")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (exit 1 if -n/--once was not reached by then)")

    p = command("hz", cmd_hz, "rate of KEY and the spread of its intervals (like ros2 topic hz)")
    p.add_argument("key", metavar="KEY", help="a key or a key expression (one line per key)")
    p.add_argument("--window", type=int, default=1000, metavar="N",
                   help="measure over the last N messages (default %(default)s)")
    p.add_argument("-n", type=int, default=0, metavar="N", help="stop after N messages")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--every", type=float, default=1.0, metavar="S", help="print every S seconds (default 1)")
    p.add_argument("--recv-time", action="store_true",
                   help="time arrivals here instead of the publishers' stamps (a replay keeps recorded stamps)")

    p = command("nodes", cmd_nodes, "who is up (liveliness tokens), where as far as this console can tell, their clocks")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S",
                   help="wait at most S s for the peers to mesh and the tokens to answer (default 1)")

    p = command("pub", cmd_pub, "publish JSON as KEY's registered type (refused if it does not fit)")
    p.add_argument("key", metavar="KEY", help="a registered key")
    p.add_argument("json", metavar="JSON", help="the message as protobuf JSON ('-': read it from stdin)")
    p.add_argument("--rate", type=float, default=1.0, metavar="HZ", help="messages per second (default 1)")
    p.add_argument("--count", type=int, default=1, metavar="N", help="how many (default 1; 0: until Ctrl-C)")
    p.add_argument("--wait", type=float, default=10.0, metavar="S",
                   help="wait at most S s for a subscriber before the first message (default 10)")

    p = command("info", cmd_info, "what a recording holds (like ros2 bag info)")
    p.add_argument("file", metavar="FILE.mcap")

    verify.add_parser(sub, [bus_flags])
    doctor.add_parser(sub, [bus_flags])

    p = command("skills", cmd_skills, "the skill library, read from its folder: list, or show one (no bus needed)")
    p.add_argument("name", nargs="?", metavar="NAME", help="show this skill in full")
    p.add_argument("--dir", default=str(SKILL_DIR), help="the library's folder (default %(default)s)")
    p.add_argument("--json", action="store_true", help="the skill records as JSON")

    p = command("teach", cmd_teach, "take a demonstration at the shelf; the learner teaches a skill from it")
    p.add_argument("name", metavar="NAME", help="the take's name (the skill's name comes from what it did)")
    p.add_argument("--duration", type=float, default=8.0, metavar="S", help="seconds of take (default %(default)s)")

    p = command("perform", cmd_perform,
                "perform skills on a running lab session: the twin verifies them again, then the drives play "
                "(several names: one composed motion; back:NAME is NAME played backwards)")
    p.add_argument("names", nargs="+", metavar="NAME")
    p.add_argument("--wait", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the twin's verdict (default %(default)s)")

    p = command("forget", cmd_forget, "delete a skill from a running lab session's library")
    p.add_argument("name", metavar="NAME")
    return ap


def entry() -> None:
    """The console script `tsc` (pyproject.toml [project.scripts])."""
    try:
        code = main(build_parser().parse_args())
        sys.stdout.flush()
    except BrokenPipeError:   # `tsc echo ... | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        code = 0
    sys.exit(code)


if __name__ == "__main__":
    entry()
