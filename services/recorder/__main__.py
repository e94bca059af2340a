"""Recorder: every stream on the bus (`tsc/**`) into MCAP, like `ros2 bag record -a`.

    python -m services.recorder                       # -> recordings/<UTC stamp>.mcap
    python -m services.recorder --out run.mcap --split-size 512 --split-duration 600

The file layout (one channel per key, protobuf schemas, stamps, sequence numbers, metadata) is
described once, in twin/recording.py. A chunk is flushed at least every `--flush-interval`
seconds (default 0.5), so a `kill -9` loses at most that much. Gaps per channel (from sequence
numbers), rejected payloads, unregistered keys, the run's config and the git revision are
written as MCAP metadata.
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

# `make up`'s Ctrl-C reaches every process at once, maybe while this one is still importing or
# opening its session. Until the bus takes over, a signal only sets this flag (set before the
# heavy imports below), and main() still closes the file it has opened: a valid, short MCAP.
EARLY_STOP = threading.Event()
if __name__ == "__main__":
    for _sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(_sig, lambda *_: EARLY_STOP.set())

import zenoh

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock
from services.bus import Bus, GapCounter, add_bus_args, config_from_args, setup_logging, unpack_attachment
from twin.recording import META_CA, META_COUNTS, META_GAPS, META_RECORDING, McapFile, stamped_path

log = logging.getLogger("tsc.recorder")
ROOT = Path(__file__).resolve().parents[2]


@dataclass
class RecorderConfig:
    out: str = ""                  # output file; "" -> recordings/<UTC stamp>.mcap
    topics: tuple[str, ...] = (topics.ALL,)  # key expressions to record
    exclude: tuple[str, ...] = ()  # key expressions to leave out
    split_size_mb: float = 0.0     # start a new file past this size (0: never)
    split_duration_s: float = 0.0  # start a new file past this duration (0: never)
    flush_interval_s: float = 0.5  # longest time a received message stays only in memory
    chunk_size: int = 1 << 20      # bytes of uncompressed messages per chunk, at most
    queue_capacity: int = 65536    # per-subscription FIFO; when full, BLOCK publishers wait


def git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class McapSink:
    """Writes bus samples into (a sequence of split) MCAP files, counting gaps, rejects and strays."""

    def __init__(self, cfg: RecorderConfig, run_info: dict[str, str]):
        self.cfg = cfg
        self.run_info = run_info
        self.base = Path(cfg.out) if cfg.out else stamped_path()
        self.splitting = cfg.split_size_mb > 0 or cfg.split_duration_s > 0
        self.files: list[Path] = []
        self.gaps = GapCounter()
        self.rejected: Counter[str] = Counter()
        self.unregistered: Counter[str] = Counter()
        self.written = 0
        self._file: McapFile | None = None
        self._open()

    # files
    def _next_path(self) -> Path:
        if not self.splitting:
            return self.base
        return self.base.with_name(f"{self.base.stem}_{len(self.files):04d}.mcap")

    def _open(self) -> None:
        path = self._next_path()
        self._file = McapFile(path, chunk_size=self.cfg.chunk_size)
        self._opened_at = time.monotonic()
        self.files.append(path)
        # Written first so even a file cut off by kill -9 says what produced it.
        self._file.metadata(META_RECORDING, {**self.run_info, "file_index": str(len(self.files) - 1)})
        self._file.flush()
        log.info("recording to %s", path)

    def _close(self) -> None:
        f = self._file
        f.metadata(META_GAPS, {k: str(v) for k, v in sorted(self.gaps.gaps.items())})
        f.metadata(META_COUNTS, {
            "messages_in_file": str(f.messages), "messages_total": str(self.written),
            **{f"rejected:{k}": str(v) for k, v in sorted(self.rejected.items())},
            **{f"unregistered:{k}": str(v) for k, v in sorted(self.unregistered.items())},
        })
        f.close()

    # messages
    def write(self, key: str, payload: bytes, attachment, recv_ns: int) -> bool:
        try:
            topic = topics.topic(key)
        except topics.UnknownTopic:
            self.unregistered[key] += 1
            if self.unregistered[key] == 1:
                log.warning("not recording %s: key is not in the topic registry", key)
            return False
        try:
            topic.msg.FromString(payload)  # validate; a corrupt payload would poison readers
        except Exception as e:
            self.rejected[key] += 1
            if self.rejected[key] in (1, 10, 100, 1000) or self.rejected[key] % 10000 == 0:
                log.warning("rejected payload on %s (not a %s: %s); %d rejected on this key",
                            key, topic.schema_name, e, self.rejected[key])
            return False
        seq, stamp = unpack_attachment(attachment)
        missing = self.gaps.see(key, seq)
        if missing:
            log.warning("gap on %s: %d message(s) missing before seq %d", key, missing, seq)
        self._file.write(key, topic, payload, log_time=recv_ns, publish_time=stamp or recv_ns, sequence=seq)
        self.written += 1
        return True

    def flush(self) -> None:
        self._file.flush()

    def maybe_split(self) -> None:
        if not self.splitting or self._file.messages == 0:
            return
        too_big = self.cfg.split_size_mb > 0 and self._file.size() >= self.cfg.split_size_mb * 1e6
        too_long = self.cfg.split_duration_s > 0 and time.monotonic() - self._opened_at >= self.cfg.split_duration_s
        if too_big or too_long:
            self._close()
            self._open()

    def finish(self) -> None:
        self._close()


def config_from(args: argparse.Namespace) -> RecorderConfig:
    return RecorderConfig(args.out, tuple(args.topics), tuple(args.exclude), args.split_size, args.split_duration,
                          args.flush_interval, args.chunk_size)


def meta_pair(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--meta {text!r}: expected KEY=VALUE")
    return key, value


def main(args: argparse.Namespace) -> int:
    setup_logging("recorder", args.verbose)
    cfg, zconf = config_from(args), config_from_args(args)
    run_info = {"config": json.dumps(asdict(cfg)), "git_revision": git_revision(), "host": socket.gethostname(),
                "started_unix_ns": str(clock.now_ns()), "argv": " ".join(sys.argv)}
    run_info.update(args.meta)   # the launcher's facts about the run (e.g. plan_gate)
    if args.tls and (Path(args.tls) / "ca.pem").is_file():
        # The deployment's CA (public) travels with the recording: `tsc verify` checks the twin's
        # signatures against it where no --ca is given (and says that it did).
        run_info[META_CA] = (Path(args.tls) / "ca.pem").read_text()
    sink = McapSink(cfg, run_info)   # the file exists (header + run metadata) before the session does
    try:
        record(sink, cfg, zconf)
    finally:
        sink.finish()
    total_gaps = sum(sink.gaps.gaps.values())
    print(f"recorder: wrote {sink.written} messages on {len(sink.gaps.received)} channels to "
          f"{', '.join(map(str, sink.files))}; gaps {total_gaps}, rejected {sum(sink.rejected.values())}, "
          f"unregistered {sum(sink.unregistered.values())}", flush=True)
    for key, n in sorted(sink.gaps.received.items()):
        print(f"  {key}: {n} messages, {sink.gaps.gaps.get(key, 0)} gaps, {sink.rejected.get(key, 0)} rejected")
    for key, n in sorted(sink.unregistered.items()):
        print(f"  {key}: {n} messages not recorded (key not in the topic registry)")
    return 0


def record(sink: McapSink, cfg: RecorderConfig, zconf: zenoh.Config) -> None:
    """Bus -> sink until SIGINT/SIGTERM."""
    with Bus.open("recorder", zconf) as bus:
        stop = bus.install_signal_handlers()
        if EARLY_STOP.is_set():
            stop.set()
        drain = bus.raw_drain(cfg.topics, cfg.queue_capacity)
        excluded = [zenoh.KeyExpr(e) for e in cfg.exclude]

        summaries = [0]   # run summaries received: the conductor waits for this before everyone stops

        def write(key: str, payload: bytes, attachment, t_ns: int) -> None:
            if key == topics.RUN_SUMMARY:
                summaries[0] += 1
            if excluded and any(e.includes(zenoh.KeyExpr(key)) for e in excluded):
                return
            sink.write(key, payload, attachment, t_ns)

        status_pub = bus.publisher(topics.RECORDER_STATUS)
        last_flush = last_status = time.monotonic()
        said = 0          # run summaries the last status reported
        print(f"recorder: recording {', '.join(cfg.topics)} to {sink.files[-1]}", flush=True)
        while True:
            got = drain.take(write)
            now = time.monotonic()
            if now - last_flush >= cfg.flush_interval_s:
                sink.flush()
                sink.maybe_split()
                last_flush = now
            if now - last_status >= 1.0 or summaries[0] != said:   # a summary: say so at once
                last_status, said = now, summaries[0]
                st = tsc.ServiceStatus(service="recorder", state="recording", message=str(sink.files[-1]))
                st.counters.update({"written": sink.written, "gaps": sum(sink.gaps.gaps.values()),
                                    "rejected": sum(sink.rejected.values()), "files": len(sink.files),
                                    "unregistered": sum(sink.unregistered.values()),
                                    "channels": len(sink.gaps.received), "run_summaries": summaries[0]})
                status_pub.put(st)
            if stop.is_set():
                break
            if got == 0:
                time.sleep(0.002)
        drain.undeclare()


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.recorder", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", "-o", default="", help="output .mcap (default recordings/<UTC stamp>.mcap); "
                    "with splitting, files are <stem>_0000.mcap, <stem>_0001.mcap, ...")
    ap.add_argument("--topics", nargs="+", default=[topics.ALL], metavar="KEYEXPR",
                    help="key expressions to record (default %(default)s)")
    ap.add_argument("--exclude", nargs="+", default=[], metavar="KEYEXPR", help="key expressions to leave out")
    ap.add_argument("--split-size", type=float, default=0.0, metavar="MB", help="new file past this size")
    ap.add_argument("--split-duration", type=float, default=0.0, metavar="S", help="new file past this duration")
    ap.add_argument("--flush-interval", type=float, default=0.5, metavar="S",
                    help="flush a chunk at least this often (bounds what kill -9 loses)")
    ap.add_argument("--chunk-size", type=int, default=1 << 20, metavar="BYTES")
    ap.add_argument("--meta", type=meta_pair, action="append", default=[], metavar="KEY=VALUE",
                    help="also write KEY=VALUE into the recording's run metadata (repeatable), like "
                         "rosbag2's custom_data: e.g. plan_gate=off")
    ap.add_argument("-v", "--verbose", action="store_true")
    add_bus_args(ap)
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
