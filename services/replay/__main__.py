"""Replay: put a recording back on the bus with its original timing, like `ros2 bag play`.

    python -m services.replay recordings/run.mcap
    python -m services.replay run.mcap --rate 2 --loop --topics 'tsc/twin/**' --prefix replay
    python -m services.replay run.mcap --info          # channels, counts, duration, metadata

Messages keep their recorded stamps and sequence numbers. `--prefix replay` publishes
`tsc/x` as `replay/tsc/x`, so a replay can run beside the live system without colliding.
Several files play one after the other, on one clock. A recording cut off by a crash (no
summary section, half a chunk at the end) plays up to the last complete chunk, and the replay
says how much it read. Before the first message the replay declares a publisher per recorded
key and waits (at most `--delay` s) until each has met a subscriber, since a message put before
that is simply lost. The file layout is described in twin/recording.py.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import zenoh

from schemas import topics
from services.bus import Bus, TypedPublisher, add_bus_args, config_from_args, setup_logging
from twin.recording import NotMcapError, ReadStats, check_mcap, read_messages, recorded_keys, scan

log = logging.getLogger("tsc.replay")


class Pacer:
    """Holds each message until its recorded offset (divided by `rate`) has elapsed.

    Sleeps coarsely, then spins the last millisecond: time.sleep alone overshoots by the
    scheduler's granularity, which would blow the 2 ms timing budget at high rates.
    """

    SPIN_S = 0.001

    def __init__(self, rate: float):
        if rate <= 0:
            raise ValueError("--rate must be positive")
        self.rate = rate
        self.t0_wall: float | None = None
        self.t0_log = 0

    def restart(self) -> None:
        self.t0_wall = None

    def wait(self, log_time_ns: int) -> float:
        """Block until this message is due; return how late it is (s, >= 0)."""
        now = time.perf_counter()
        if self.t0_wall is None:
            self.t0_wall, self.t0_log = now, log_time_ns
            return 0.0
        due = self.t0_wall + (log_time_ns - self.t0_log) / 1e9 / self.rate
        while True:
            now = time.perf_counter()
            left = due - now
            if left <= 0:
                return -left
            if left > self.SPIN_S:
                time.sleep(left - self.SPIN_S)


def selected(key: str, include: list[zenoh.KeyExpr], exclude: list[zenoh.KeyExpr]) -> bool:
    k = zenoh.KeyExpr(key)
    if include and not any(p.includes(k) for p in include):
        return False
    return not any(p.includes(k) for p in exclude)


def window(msgs, start_s: float, duration_s: float | None):
    """Messages from `start_s` after the first one, for `duration_s` (None: to the end)."""
    t_first = None
    for m in msgs:
        if t_first is None:
            t_first = m.log_time
        offset = (m.log_time - t_first) / 1e9
        if offset < start_s:
            continue
        if duration_s is not None and offset > start_s + duration_s:
            return
        yield m


def print_info(paths: list[Path]) -> None:
    for path in paths:
        st = scan(path)
        dur = (st.last_log_time - st.first_log_time) / 1e9 if st.messages else 0.0
        print(st.describe())
        print(f"  duration {dur:.3f} s")
        for key, n in sorted(st.channels.items()):
            print(f"  {key:32s} {n:8d}")
        for name, md in st.metadata.items():
            print(f"  metadata {name}: {md}")


def out_key(key: str, prefix: str) -> str:
    return f"{prefix.rstrip('/')}/{key}" if prefix else key


def declare_publishers(bus: Bus, paths: list[Path], include, exclude, prefix: str) -> dict[str, TypedPublisher | None]:
    """One publisher per selected recorded key (None: not in the registry, skipped)."""
    publishers: dict[str, TypedPublisher | None] = {}
    for path in paths:
        for key in recorded_keys(path):
            if not selected(key, include, exclude) or out_key(key, prefix) in publishers:
                continue
            try:
                publishers[out_key(key, prefix)] = TypedPublisher(bus, out_key(key, prefix), topics.topic(key))
            except topics.UnknownTopic:
                log.warning("skipping %s: not in the topic registry", key)
                publishers[out_key(key, prefix)] = None
    return publishers


def wait_matched(publishers: dict[str, TypedPublisher | None], timeout: float, stop) -> list[str]:
    """Wait until every publisher has met a subscriber, at most `timeout` s; return the unmatched keys."""
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        unmatched = [k for k, p in publishers.items() if p is not None and not p.matched()]
        if not unmatched or time.monotonic() >= deadline:
            return unmatched
        time.sleep(0.005)
    return []


def prefix_refused(args: argparse.Namespace) -> str | None:
    """Why this replay would lose every message, or None. On a TLS bus the identity `replay` may put
    only under `replay/` (services/security.py): its puts of the live keys would all be refused where
    they arrive, so it says so before it starts. Another --identity plays by that identity's rules."""
    if not getattr(args, "tls", None) or (args.identity or "replay") != "replay":
        return None
    root = topics.REPLAY_ROOT
    if args.prefix.strip("/") == root or args.prefix.strip("/").startswith(root + "/"):
        return None
    given = f"--prefix {args.prefix!r}" if args.prefix else "no --prefix"
    return (f"on a TLS bus the identity 'replay' may put only under {root}/ ({given}): the live keys are "
            f"their producers' alone. Play with --prefix {root}, or as another identity (--identity NAME) "
            f"whose keys these are")


def main(args: argparse.Namespace) -> int:
    setup_logging("replay", args.verbose)
    paths = [Path(p) for p in args.files]
    for p in paths:
        if not p.exists():
            print(f"replay: {p} does not exist", file=sys.stderr)
            return 2
        try:
            check_mcap(p)   # not a recording at all, rather than one cut off: said before anything plays
        except NotMcapError as e:
            print(f"replay: {e}", file=sys.stderr)
            return 2
    if args.info:
        print_info(paths)
        return 0
    if why := prefix_refused(args):
        print(f"replay: {why}", file=sys.stderr)
        return 2
    include = [zenoh.KeyExpr(t) for t in args.topics]
    exclude = [zenoh.KeyExpr(t) for t in args.exclude]
    with Bus.open("replay", config_from_args(args)) as bus:
        stop = bus.install_signal_handlers()
        publishers = declare_publishers(bus, paths, include, exclude, args.prefix)
        unmatched = wait_matched(publishers, args.delay, stop)
        if unmatched:
            log.info("replay: no subscriber yet for %s after %.1f s; playing anyway", ", ".join(unmatched), args.delay)
        pacer = Pacer(args.rate)
        lateness: list[float] = []
        sent = 0
        passes = 0
        while not stop.is_set():
            pacer.restart()
            all_stats: list[ReadStats] = []

            def recorded():
                for path in paths:
                    all_stats.append(ReadStats(str(path)))
                    yield from read_messages(path, all_stats[-1])

            # --start/--duration count from the recording's first message, whatever is selected.
            for m in window(recorded(), args.start, args.duration):
                if stop.is_set():
                    break
                pub = publishers.get(out_key(m.key, args.prefix))
                if pub is None:   # not selected, or not in the registry
                    continue
                lateness.append(pacer.wait(m.log_time))
                pub.put_bytes(m.data, stamp_ns=m.publish_time, seq=m.sequence)
                sent += 1
            for stats in all_stats:
                print(f"replay: {stats.describe()}", flush=True)
            passes += 1
            if not args.loop:
                break
        lateness.sort()
        med = lateness[len(lateness) // 2] * 1e3 if lateness else 0.0
        print(f"replay: published {sent} messages in {passes} pass(es); median lateness {med:.3f} ms", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.replay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", metavar="FILE.mcap", help="recording(s), played in the order given")
    ap.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    ap.add_argument("--loop", action="store_true", help="play again from the start until Ctrl-C")
    ap.add_argument("--topics", nargs="+", default=[], metavar="KEYEXPR", help="only keys matching these")
    ap.add_argument("--exclude", nargs="+", default=[], metavar="KEYEXPR", help="leave out keys matching these")
    ap.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="play only S seconds")
    ap.add_argument("--prefix", default="", help="publish under PREFIX/<key> instead of <key>")
    ap.add_argument("--delay", type=float, default=1.0, metavar="S",
                    help="before the first message, wait at most this long for every key's publisher to meet a "
                         "subscriber (default %(default)s)")
    ap.add_argument("--info", action="store_true", help="print channels, counts, metadata and exit")
    ap.add_argument("-v", "--verbose", action="store_true")
    add_bus_args(ap)
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
