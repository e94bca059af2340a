"""The Rerun viewer of the synchronised twin: live from the bus, or offline from an MCAP recording.

    python -m services.viewer --save run.rrd                  # live: every tsc/** stream -> run.rrd
    python -m services.viewer --mcap run.mcap --save run.rrd  # offline (make view FILE=run.mcap)
    python -m services.viewer --serve                         # live, web viewer on localhost
    python -m services.viewer                                 # native viewer if there is a display, else --save

Draws the twin from the sim's SceneUpdate and FrameTransforms, the demonstrator's ghost and the
drives' commanded / actual arm poses (forward kinematics of the twin's MJCF, `--model`), time
series of every joint, the task, every reward term and episode returns, and status panels, all on
the `wall_time` timeline (the twin also on `sim_time`), with a blueprint laid out for this system.
Rejected payloads are counted and logged, never fatal.
"""
from __future__ import annotations

import argparse
import faulthandler
import gc
import logging
import os
import queue
import signal
import sys
import time
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path

import rerun as rr

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock
from services.bus import Bus, Meta, add_bus_args, config_from_args, setup_logging, unpack_attachment
from services.viewer.blueprint import make_blueprint
from services.viewer.geometry import Kinematics, load_models
from services.viewer.recording import TwinRecording
from twin.recording import NotMcapError, ReadStats, check_mcap, read_messages, stamped_path

log = logging.getLogger("tsc.viewer")


@dataclass
class ViewerConfig:
    """What `--help` sets; each field is the flag of the same name."""
    mcap: str | None = None           # offline source; None: listen to the bus
    prefix: str = ""                  # listen on <prefix>/tsc/** (a replay's --prefix)
    model: str = "auto"               # MJCF for ghost/drive poses: auto | bhr | planar | none | FILE.xml
    save: str | None = None           # .rrd output
    serve: bool = False               # web viewer on localhost instead
    spawn: bool = False               # native viewer instead
    web_port: int = 9090              # --serve: web viewer port
    grpc_port: int = 9876             # --serve: Rerun gRPC port the web viewer reads
    recording_id: str | None = None   # Rerun recording id (None: random)
    pose_hz: float = 30.0             # most 3D poses per second per robot copy; 0: all
    flush_s: float | None = None      # live: seconds between column flushes; None: 0.25 watched, 2 saved
    batch: int = 5000                 # offline: messages between column flushes
    max_batch: int = 20000            # live: most messages drawn between two flushes
    max_lag_s: float = 5.0            # live: a periodic sample this late when its turn comes is shed, counted
    keep_every_s: float = 1.0         # live, behind: each periodic stream still draws one sample this often
    max_backlog: int = 200000         # live: queue length past which the oldest are dropped, counted
    duration: float = 0.0             # live: stop after this many seconds; 0: until a signal
    stop_timeout_s: float = 4.0       # live: longest drain + flush + close after a signal
    exit_on_summary: bool = False     # live: stop once tsc/run/summary is drawn
    nice: int = 5                     # live: lower our CPU priority by this much (os.nice)
    verbose: bool = False             # debug logging

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ViewerConfig":
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls)})


def open_output(cfg: ViewerConfig) -> str:
    """Start the Rerun recording and its sink; returns where it goes, in words."""
    save = cfg.save
    if save is None and not cfg.serve and not cfg.spawn and not has_display():
        save = str(stamped_path("viewer-", ".rrd"))
    # Nobody watches a file being written: let Rerun's batcher gather 2 s per chunk (the default
    # 8 ms makes a live run's .rrd twice as big with chunk headers).
    batcher = rr.ChunkBatcherConfig(flush_tick=2.0) if save is not None else None
    rr.RecordingStream("tsc_twin", recording_id=cfg.recording_id, make_default=True, batcher_config=batcher)
    # Only our own timelines: live and replayed runs of one recording must line up and compare equal.
    rr.set_log_time_enabled(False)
    rr.set_log_tick_enabled(False)
    blueprint = make_blueprint()
    if cfg.serve:
        url = rr.serve_grpc(grpc_port=cfg.grpc_port, default_blueprint=blueprint)
        rr.serve_web_viewer(web_port=cfg.web_port, open_browser=False, connect_to=url)
        return f"web viewer on http://localhost:{cfg.web_port} (data at {url})"
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        rr.save(save, default_blueprint=blueprint)
        return save
    if not has_display():
        log.warning("viewer: --spawn without DISPLAY or WAYLAND_DISPLAY: the native viewer will not open; "
                    "use --save FILE.rrd or --serve")
    rr.spawn(executable_path=str(Path(sys.executable).with_name("rerun")), default_blueprint=blueprint)
    return "native viewer"


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def load_kinematics(cfg: ViewerConfig) -> list[Kinematics]:
    kins = load_models(cfg.model)
    if not kins:
        log.warning("viewer: no MJCF model (--model %s): ghost and drive poses off", cfg.model)
    for k in kins:
        log.info("viewer: forward kinematics for ghost and drive poses from %s", k.path)
    return kins


def run_offline(cfg: ViewerConfig, rec: TwinRecording) -> ReadStats:
    stats = ReadStats(cfg.mcap)
    t0 = time.perf_counter()
    for i, m in enumerate(read_messages(cfg.mcap, stats)):
        rec.ingest_recorded(m)
        if i % cfg.batch == cfg.batch - 1:
            rec.flush()
    rec.flush()
    elapsed = time.perf_counter() - t0
    extra = {"source": cfg.mcap, "messages read": stats.messages,
             "ingest rate": f"{stats.messages / max(elapsed, 1e-9):.0f} msg/s"}
    if not stats.complete:
        # A recorder killed mid-file: no footer, maybe half a chunk. Everything before it is drawn.
        why = stats.error or "no footer"
        extra["file"] = f"truncated, read up to the tear ({why})"
        log.warning("viewer: %s ends in a torn record (%s); drew the %d complete messages before it",
                    cfg.mcap, why, stats.messages)
    rec.draw_status(rec.last_wall_ns or clock.now_ns(), extra)
    rec.flush()
    return stats


@lru_cache(maxsize=4096)
def sheddable(key: str) -> bool:
    """A sample of a periodic stream (joints, frames, statuses): the next one supersedes it, so a
    viewer behind may shed it. Events (a demo, a plan, a verdict, an episode, an e-stop, a log line,
    the run summary) say something no later sample repeats: drawn however late."""
    try:
        return topics.topic(key).rate_hz is not None
    except topics.UnknownTopic:   # drawn, that is rejected and counted
        return False


def main(args: argparse.Namespace) -> int:
    """0 when done; 130 when an offline conversion was interrupted (what was drawn is saved)."""
    try:
        return run(args)
    except KeyboardInterrupt:  # Ctrl-C before the signal handlers are in: still close the .rrd cleanly
        rr.disconnect()
        return 130


def run(args: argparse.Namespace) -> int:
    cfg = ViewerConfig.from_args(args)
    setup_logging("viewer", cfg.verbose)
    if cfg.mcap:   # before any output is opened: no .rrd of a file that is not a recording
        if not Path(cfg.mcap).exists():
            print(f"viewer: {cfg.mcap} does not exist", file=sys.stderr, flush=True)
            return 2
        try:
            check_mcap(cfg.mcap)
        except NotMcapError as e:
            print(f"viewer: {e}", file=sys.stderr, flush=True)
            return 2
    where = open_output(cfg)
    if cfg.flush_s is None:
        cfg.flush_s = 0.25 if (cfg.serve or where == "native viewer") else 2.0
    rec = TwinRecording(load_kinematics(cfg), pose_hz=cfg.pose_hz,
                        draw_model=cfg.model not in ("auto", "none"))
    rec.draw_key()
    if cfg.mcap:
        # Explicitly, as the live services do: a parent (a shell's background job) may have ignored them.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.default_int_handler)
        interrupted = False
        try:
            run_offline(cfg, rec)
        except KeyboardInterrupt:  # keep what was drawn: a readable .rrd with a footer
            interrupted = True
            log.warning("viewer: interrupted; saving what was drawn so far")
            rec.flush()
        c = rec.counters()
        print(f"viewer: drew {c['received']} messages from {cfg.mcap} ({c['rejected']} rejected, "
              f"{c['undrawable']} undrawable, {c['gaps']} gaps{', interrupted' if interrupted else ''}) -> {where}",
              flush=True)
        rr.disconnect()
        return 130 if interrupted else 0

    inbox: queue.SimpleQueue = queue.SimpleQueue()
    keyexpr = f"{cfg.prefix.rstrip('/')}/{topics.ALL}" if cfg.prefix else topics.ALL

    def on_sample(sample) -> None:
        # Zenoh's thread only copies bytes; decoding and drawing happen in the main loop.
        seq, stamp = unpack_attachment(sample.attachment)
        inbox.put((str(sample.key_expr), sample.payload.to_bytes(), seq, stamp, clock.now_ns()))

    if cfg.nice:
        # On 2 cores the drives' 4 ms loop and the learner matter more than how fresh the picture is.
        os.nice(cfg.nice)
    with Bus.open("viewer", config_from_args(args)) as bus:
        shutdown = bus.install_signal_handlers()
        bus.subscribe_raw(keyexpr, on_sample)
        status_pub = bus.publisher(topics.VIEWER_STATUS)
        print(f"viewer: listening on {keyexpr} -> {where}", flush=True)
        # What start-up built (Rerun, MuJoCo, the models: ~150k objects) lives as long as we do:
        # out of the collector's sight, a full collection scans only what came since. Scanned, each
        # one held the GIL for 100-370 ms under load, and zenoh's threads waited for it to hand in
        # samples; the exit's final collections over them ran into the 4-s stop limit.
        gc.freeze()
        started = time.monotonic()
        next_status, next_flush = started, started + cfg.flush_s
        lag_ms, backlog, summaries_said = 0.0, 0, 0
        max_lag_ns, dropped_said, next_warning = int(cfg.max_lag_s * 1e9), 0, started
        keep_ns, kept_at = int(cfg.keep_every_s * 1e9), {}   # stream -> receive time of its last late sample drawn

        def draw_late(key: str, payload: bytes, recv: int) -> bool:
            """Behind: is this sample drawn anyway? An event always. A periodic stream's sample once per
            --keep-every-s of its arrivals (and its first): each stream stays on screen, thinned,
            instead of a 250-Hz one crowding a rare one (the twin's plan check, one agent) out."""
            if not sheddable(key):
                return True
            if not keep_ns:
                return False
            stream = rec.stream_of(key, payload)
            last = kept_at.get(stream)
            if last is not None and recv - last < keep_ns:
                return False
            kept_at[stream] = recv
            return True

        while not shutdown.is_set():
            # Wake at least every 0.1 s, so a signal, a flush or a heartbeat is never late.
            until = min(next_flush, next_status, time.monotonic() + 0.1)
            handled = 0
            while handled < cfg.max_batch:
                wait = until - time.monotonic()
                if wait <= 0:
                    break
                try:
                    key, payload, seq, stamp, recv = inbox.get(timeout=wait)
                except queue.Empty:
                    break
                late_ns = clock.now_ns() - recv
                if max_lag_ns and late_ns > max_lag_ns and not draw_late(key, payload, recv):
                    # Starved (niced on a busy host): a live view seconds old misleads, and drawing
                    # every stale sample keeps it so for good. Shedding costs no drawing, so the
                    # viewer catches up to the last --max-lag-s; the MCAP keeps everything.
                    rec.drop(key, seq)
                    continue
                rec.ingest(key, payload, Meta(key, seq, stamp, recv))
                lag_ms = late_ns / 1e6
                handled += 1
            backlog = inbox.qsize()
            if backlog > cfg.max_backlog:
                # Memory's bound, for a viewer that gets no time at all: the oldest go, events drawn.
                for _ in range(backlog - cfg.max_backlog):
                    key, payload, seq, stamp, recv = inbox.get_nowait()
                    if draw_late(key, payload, recv):
                        rec.ingest(key, payload, Meta(key, seq, stamp, recv))
                    else:
                        rec.drop(key, seq)
            now = time.monotonic()
            dropped = sum(rec.dropped.values())
            if dropped != dropped_said and now >= next_warning:
                log.warning("viewer: fell behind, dropped %d queued messages so far (periodic samples over "
                            "%.1f s late or past a backlog of %d; events are all drawn)",
                            dropped, cfg.max_lag_s, cfg.max_backlog)
                dropped_said, next_warning = dropped, now + 5.0
            if now >= next_flush:
                next_flush = now + cfg.flush_s
                rec.flush()
            if rec.received[topics.RUN_SUMMARY] != summaries_said:
                # The conductor waits for this before everyone is stopped: the summary is drawn
                # into the .rrd once flushed, which the stop does.
                summaries_said, next_status = rec.received[topics.RUN_SUMMARY], now
            if now >= next_status:
                next_status = now + 1.0
                extra = {"listening on": keyexpr, "output": where, "backlog": backlog, "lag ms": f"{lag_ms:.1f}"}
                rec.draw_status(clock.now_ns(), extra)
                counters = {k: int(v) for k, v in rec.counters().items()} | {
                    "backlog": backlog, "run_summaries": rec.received[topics.RUN_SUMMARY]}
                status_pub.put(tsc.ServiceStatus(service="viewer", state="live", counters=counters,
                                                 message=f"-> {where}; lag {lag_ms:.1f} ms"))
            if cfg.duration and now - started >= cfg.duration:
                break
            if cfg.exit_on_summary and rec.received[topics.RUN_SUMMARY]:
                break
        # Stopping must take seconds, not minutes (make up's Ctrl-C budget is 5 s): should the drain,
        # the final flush or the session close ever hang, dump every thread's stack and exit.
        faulthandler.dump_traceback_later(cfg.stop_timeout_s, exit=True)
        stop_by = time.monotonic() + cfg.stop_timeout_s / 2
        while time.monotonic() < stop_by:  # draw what already arrived before stopping
            try:
                key, payload, seq, stamp, recv = inbox.get_nowait()
            except queue.Empty:
                break
            rec.ingest(key, payload, Meta(key, seq, stamp, recv))
        rec.draw_status(clock.now_ns(), {"listening on": keyexpr, "output": where})
        rec.flush()
    c = rec.counters()
    print(f"viewer: drew {c['received']} messages ({c['rejected']} rejected, {c['undrawable']} undrawable, "
          f"{c['gaps']} gaps, {c['dropped']} dropped) -> {where}", flush=True)
    rr.disconnect()
    gc.freeze()   # and what came since: the interpreter's exit need not collect what dies with it
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.viewer", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    src = parser.add_argument_group("input")
    src.add_argument("--mcap", metavar="FILE.mcap",
                     help="draw this recording offline instead of listening to the bus (a crashed, "
                          "summary-less recording is read up to its last complete message)")
    src.add_argument("--prefix", default="",
                     help="listen under this root, e.g. `replay` for `make replay ARGS=--prefix replay` "
                          "(keys replay/tsc/...); default: the live tsc/**")
    src.add_argument("--model", default=ViewerConfig.model, metavar="auto|bhr|planar|none|MJCF.xml",
                     help="the twin's model, for the ghost and the drive poses (forward kinematics): `auto` loads "
                          "the BHR and planar models of twin/ and poses each copy with the one that knows its "
                          "joints; an explicit model is also drawn as the twin until the sim's scene arrives "
                          "(default %(default)s)")
    out = parser.add_argument_group("output (default: --spawn where a display exists, else --save recordings/viewer-<time>.rrd)")
    out_mode = out.add_mutually_exclusive_group()
    out_mode.add_argument("--save", metavar="FILE.rrd", help="write a Rerun recording (with the blueprint) to this file")
    out_mode.add_argument("--serve", action="store_true",
                          help="serve the web viewer on localhost (--web-port) fed by a gRPC server (--grpc-port)")
    out_mode.add_argument("--spawn", action="store_true", help="spawn the native Rerun viewer (needs a display)")
    out.add_argument("--web-port", type=int, default=ViewerConfig.web_port, help="web viewer port for --serve (default %(default)s)")
    out.add_argument("--grpc-port", type=int, default=ViewerConfig.grpc_port, help="Rerun gRPC port for --serve (default %(default)s)")
    out.add_argument("--recording-id", default=None,
                     help="Rerun recording id (default: random); give the same id to overlay two runs")
    tune = parser.add_argument_group("tuning")
    tune.add_argument("--pose-hz", type=float, default=ViewerConfig.pose_hz,
                      help="most 3D poses per second per robot copy (twin, ghost, command, actual); the last pose "
                           "is always drawn; 0: every message (default %(default)s)")
    tune.add_argument("--flush-s", type=float, default=ViewerConfig.flush_s,
                      help="live: seconds between column flushes to Rerun: the picture's latency, traded for CPU "
                           "and file size (every flush starts new chunks); default 0.25 when watched (--serve, "
                           "--spawn), 2 when only saved")
    tune.add_argument("--batch", type=int, default=ViewerConfig.batch,
                      help="offline: messages between column flushes (default %(default)s)")
    tune.add_argument("--max-batch", type=int, default=ViewerConfig.max_batch,
                      help="live: most messages drawn between two flushes (default %(default)s)")
    tune.add_argument("--max-lag-s", type=float, default=ViewerConfig.max_lag_s,
                      help="live: a sample of a periodic stream (joints, CAN frames, statuses) that waited longer "
                           "than this for its turn is shed unread and counted as dropped, so a starved viewer "
                           "stays this close to now; events (demos, plans, episodes, e-stops, logs, the run "
                           "summary) are always drawn; the recorder's MCAP has everything (0: never shed; "
                           "default %(default)s)")
    tune.add_argument("--keep-every-s", type=float, default=ViewerConfig.keep_every_s,
                      help="live, behind: each periodic stream (each key; each twin mode and each agent of "
                           "the twin's task and the learner's steps) still draws its first late sample and one "
                           "every this many seconds of its arrivals, so no stream vanishes from the view "
                           "(0: shed them all; default %(default)s)")
    tune.add_argument("--max-backlog", type=int, default=ViewerConfig.max_backlog,
                      help="live: queued messages beyond which the oldest periodic samples are dropped and "
                           "counted (default %(default)s)")
    tune.add_argument("--duration", type=float, default=ViewerConfig.duration,
                      help="live: stop after this many seconds (default 0: until Ctrl-C / SIGTERM)")
    tune.add_argument("--stop-timeout-s", type=float, default=ViewerConfig.stop_timeout_s,
                      help="live: after Ctrl-C / SIGTERM, the longest the viewer may take to drain, flush and close "
                           "before it dumps its threads' stacks and exits (default %(default)s)")
    tune.add_argument("--exit-on-summary", action="store_true",
                      help="live: stop once tsc/run/summary has been drawn (the end of `make up`)")
    tune.add_argument("--nice", type=int, default=ViewerConfig.nice,
                      help="live: lower the viewer's CPU priority by this much, so on a busy machine the drives' "
                           "4 ms loop and the learner come first (0: unchanged; default %(default)s)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_bus_args(parser)
    return parser


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
