"""Shelf acquisition service: STM32 serial link -> calibrated, Kalman-filtered joint angles.

    python -m services.shelf --port /tmp/tsc-shelf-7447          # the service
    python -m services.shelf take start steer1                   # take control, over the bus
    python -m services.shelf take stop
    python -m services.shelf calibrate --port /tmp/tsc-shelf-7447 # zero pose: arms drooping, still

The service opens --port with pyserial (it may not exist yet, and may vanish and come back:
it retries with backoff), sends SET_RATE and START, and decodes frames (PROTOCOL.md). Each
intact frame is published as raw counts (tsc/shelf/raw) and, through the shelf config and the
calibration, as robot joint angles in radians, Kalman-filtered, with velocities
(tsc/shelf/joints, foxglove.JointStates; its timestamp equals the raw frame's host_time).
A reading of a worn track or outside the joint's range is rejected and counted; the filter
coasts over it. tsc/shelf/status reports the link at 1 Hz and on every change.

A take (queryable tsc/shelf/take, or --take for unattended capture) records the filtered
angles; at STOP it is saved as a twin.demo Demonstration (recordings/demos/<name>.demo.pb, with
the calibration and filter settings inside) and announced once on tsc/demo/<name>.

`calibrate` must own the port (stop the service first): it captures --duration seconds of the
zero pose, refuses if the arm moved, and writes recordings/calibration/<shelf id>.json.
"""
from __future__ import annotations

import argparse
import logging
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import serial
import zenoh
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, add_bus_args, config_from_args, setup_logging
from services.shelf import protocol
from services.shelf.calibration import (CALIBRATION_DIR, Calibration, Converter, NotStill, ShelfConfig,
                                        capture_zero)
from services.shelf.kalman import FilterConfig, JointFilter
from services.shelf.link import Backoff, SerialLink, capture
from twin.demo import DEMO_DIR, SUFFIX, Demo

log = logging.getLogger("tsc.shelf")
TAKE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class ShelfServiceConfig:
    """How the service talks to one shelf."""
    port: str                          # serial device or a stable link to it (emulator --link)
    shelf: str = "default"             # shelf config id (services/shelf/shelves/<id>.json) or path
    calibration_dir: str = str(CALIBRATION_DIR)  # <shelf id>.json lives here; nominal if missing
    rate_hz: int = protocol.DEFAULT_RATE_HZ      # sample rate requested from the board (<= 1000)
    baud: int = 921600                 # only a real UART bridge cares
    backoff_first_s: float = 0.05      # first retry delay when the port is missing or failed
    backoff_max_s: float = 2.0         # retry delay cap
    restart_after_s: float = 1.0       # no frames this long while connected: send START again
    demo_dir: str = str(DEMO_DIR)      # where takes are saved
    status_period_s: float = 1.0       # tsc/shelf/status period (also sent on every change)
    max_take_s: float = 600.0          # a take this long is stopped and saved by itself


class ShelfService:
    """State shared by the reader loop, the status timer and the take queryable."""

    def __init__(self, bus: Bus, cfg: ShelfServiceConfig, fcfg: FilterConfig):
        self.bus, self.cfg, self.fcfg = bus, cfg, fcfg
        self.shelf = ShelfConfig.load(cfg.shelf)
        self.cal = Calibration.load_or_nominal(self.shelf, cfg.calibration_dir)
        self.conv = Converter(self.shelf, self.cal)
        self.lo, self.hi = self.conv.robot_limits_rad()
        self.names = self.shelf.joint_names
        self.filter = JointFilter(len(self.names), fcfg)
        self.pub_raw = bus.publisher("tsc/shelf/raw")
        self.pub_joints = bus.publisher("tsc/shelf/joints")
        self.pub_status = bus.publisher("tsc/shelf/status")
        self.lock = threading.Lock()
        self.st = tsc.ShelfStatus(shelf_id=self.shelf.shelf_id, port=cfg.port)
        self.disconnected_at: float | None = time.monotonic()
        self.outage_s = 0.0
        self.connects = 0
        self.connected_once = threading.Event()
        self.frame_errors = 0
        self._frame_error_logged = 0.0
        self.wrong_channel_frames = 0  # intact frames of another shelf's size: malformed for us
        self._rate_mark = (time.monotonic(), 0)
        # per connection
        self.last_seq: int | None = None
        self.last_time_us: int | None = None
        self.dev_epoch_us = 0       # unwrapped device clock of the current boot
        self.cont_us = 0            # continuous time over reconnects (takes, filter dt)
        self.last_frame_mono = 0.0
        # take
        self.take: dict | None = None

    # ---- link ----------------------------------------------------------------------
    def on_connect(self) -> None:
        with self.lock:
            if self.disconnected_at is not None:
                self.outage_s += time.monotonic() - self.disconnected_at
                self.disconnected_at = None
            if self.connects:
                self.st.reconnects += 1
            self.connects += 1
            self.st.connected = True
            self.connected_once.set()
            self.last_seq = None
            self.last_time_us = None
        self.publish_status()

    def on_disconnect(self, why: str) -> None:
        with self.lock:
            changed = self.st.connected or self.st.last_error != why
            if self.st.connected:
                self.disconnected_at = time.monotonic()
            self.st.connected = False
            self.st.last_error = why
        if changed:  # retries of a missing port are not news; the 1 Hz status still shows them
            self.publish_status()

    def on_frame(self, f: protocol.Frame, host_ns: int) -> None:
        if f.type != protocol.SAMPLES:
            if f.type == protocol.ACK and len(f.values) >= 2 and f.values[1] != 0:
                self.bus.log(logging.WARNING, f"board refused {protocol.TYPES.get(f.values[0], f.values[0])}")
            return
        if len(f.values) != self.shelf.n_channels:
            with self.lock:
                self.wrong_channel_frames += 1
                self.st.last_error = f"frame has {len(f.values)} channels, shelf {self.shelf.shelf_id} has " \
                                     f"{self.shelf.n_channels}"
            return
        st = self.st
        # gaps and time, from the device's own counters
        if self.last_seq is None:
            dt_us = int(1e6 / self.cfg.rate_hz) if self.last_frame_mono == 0 else \
                max(1, int((time.monotonic() - self.last_frame_mono) * 1e6))
            self.dev_epoch_us = f.time_us
        else:
            st.gaps += (f.seq - self.last_seq - 1) & 0xFFFF
            dt_us = (f.time_us - self.last_time_us) & 0xFFFFFFFF
            self.dev_epoch_us += dt_us
        self.last_seq, self.last_time_us = f.seq, f.time_us
        self.last_frame_mono = time.monotonic()
        self.cont_us += dt_us
        st.frames_good += 1

        raw = tsc.ShelfRaw(shelf_id=self.shelf.shelf_id, device_seq=f.seq, device_time_us=self.dev_epoch_us,
                           counts=f.values)
        raw.host_time.FromNanoseconds(host_ns)
        self.pub_raw.put(raw, host_ns)

        z, valid = self.conv.robot_rad(f.values)
        n_bad = int(len(valid) - valid.sum())
        if n_bad:
            st.rejected_samples += n_bad
        pos, vel = self.filter.step(dt_us / 1e6, z, valid)
        if not self.filter.started.all():
            return  # a joint has never had a valid reading: nothing honest to publish yet
        np.clip(pos, self.lo, self.hi, out=pos)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            st.rejected_samples += len(pos)
            self.filter.reset()
            return
        js = JointStates()
        js.timestamp.FromNanoseconds(host_ns)
        for name, p, v in zip(self.names, pos, vel):
            js.joints.add(name=name, position=float(p), velocity=float(v))
        self.pub_joints.put(js, host_ns)
        take = self.take
        if take is not None:
            with self.lock:
                if self.take is take:
                    take["t_us"].append(self.cont_us)
                    take["pos"].append(pos)
                    take["vel"].append(vel)
            if self.cont_us - take["t_us"][0] > self.cfg.max_take_s * 1e6 and not take.get("ending"):
                take["ending"] = True  # a forgotten take must not eat the memory: save it now
                self.bus.log(logging.WARNING, f"take {take['name']!r} reached {self.cfg.max_take_s:.0f} s; stopping it")
                threading.Thread(target=self.stop_take, args=(take["name"],), daemon=True).start()

    def frame_error(self, e: Exception) -> None:
        self.frame_errors += 1
        self.st.last_error = f"processing a frame: {type(e).__name__}: {e}"
        now = time.monotonic()
        if now - self._frame_error_logged >= 1.0:
            self._frame_error_logged = now
            log.exception("shelf: frame processing failed (%d so far); carrying on", self.frame_errors)

    # ---- status --------------------------------------------------------------------
    def publish_status(self) -> None:
        with self.lock:
            now = time.monotonic()
            t0, n0 = self._rate_mark
            if now - t0 >= 0.5:
                self.st.rate_hz = (self.st.frames_good - n0) / (now - t0)
                self._rate_mark = (now, self.st.frames_good)
            if not self.st.connected:
                self.st.rate_hz = 0.0
            out = self.outage_s + (now - self.disconnected_at if self.disconnected_at is not None else 0.0)
            self.st.outage_s = out
            self.st.take_active = self.take is not None
            self.st.take_name = self.take["name"] if self.take else ""
            msg = tsc.ShelfStatus()
            msg.CopyFrom(self.st)
        try:
            self.pub_status.put(msg)
        except zenoh.ZError:  # the session is closing under a take's STOP; status is not worth a take
            pass

    def sync_parser_counters(self, parser: protocol.FrameParser, base: dict) -> None:
        """Fold the current connection's parser counters into the status."""
        self.st.frames_bad_crc = base["crc"] + parser.bad_crc
        self.st.frames_malformed = base["malformed"] + parser.malformed + self.wrong_channel_frames
        self.st.bytes_skipped = base["skipped"] + parser.bytes_skipped

    # ---- takes ---------------------------------------------------------------------
    def handle_take(self, req: tsc.TakeRequest) -> tsc.TakeReply:
        if req.command == tsc.TakeRequest.START:
            return self.start_take(req.name)
        if req.command == tsc.TakeRequest.STOP:
            return self.stop_take(req.name)
        with self.lock:
            if self.take is None:
                return tsc.TakeReply(ok=True, message="no take running")
            return tsc.TakeReply(ok=True, message=f"take {self.take['name']!r} running",
                                 samples=len(self.take["t_us"]))

    def start_take(self, name: str) -> tsc.TakeReply:
        if not TAKE_NAME.match(name or ""):
            return tsc.TakeReply(ok=False, message=f"take name {name!r} must match {TAKE_NAME.pattern}")
        with self.lock:
            if self.take is not None:
                if self.take["name"] == name:  # a retried START (its reply was lost) is not an error
                    return tsc.TakeReply(ok=True, message=f"take {name!r} is running",
                                         samples=len(self.take["t_us"]))
                return tsc.TakeReply(ok=False, message=f"take {self.take['name']!r} is already running")
            self.take = {"name": name, "t_us": [], "pos": [], "vel": [], "started": time.time(),
                         "good0": self.st.frames_good, "gaps0": self.st.gaps,
                         "rejected0": self.st.rejected_samples, "outage0": self.outage_s}
        self.bus.log(logging.INFO, f"take {name!r} started")
        self.publish_status()
        return tsc.TakeReply(ok=True, message=f"take {name!r} started")

    def stop_take(self, name: str = "") -> tsc.TakeReply:
        with self.lock:
            take = self.take
            if take is None:
                return tsc.TakeReply(ok=False, message="no take running")
            if name and name != take["name"]:
                return tsc.TakeReply(ok=False, message=f"the running take is {take['name']!r}, not {name!r}")
            self.take = None
            st = self.st
            meta = {"shelf_id": self.shelf.shelf_id, "port": self.cfg.port, "rate_hz": str(self.cfg.rate_hz),
                    "frames": str(st.frames_good - take["good0"]), "gaps": str(st.gaps - take["gaps0"]),
                    "rejected_samples": str(st.rejected_samples - take["rejected0"]),
                    "outage_s": f"{self.outage_s - take['outage0']:.3f}",
                    "started_unix": f"{take['started']:.3f}", "stopped_unix": f"{time.time():.3f}",
                    "shelf_config": self.shelf.path, "zero_pose": "arms drooping naturally (shelf 0)"}
        self.publish_status()
        if not take["t_us"]:
            msg = f"take {take['name']!r} has no samples (is the shelf connected and streaming?)"
            self.bus.log(logging.WARNING, msg)
            return tsc.TakeReply(ok=False, message=msg)
        t_us = np.array(take["t_us"], dtype=np.int64)
        demo = Demo(take["name"], list(self.names), (t_us - t_us[0]) / 1e6, np.array(take["pos"]),
                    np.array(take["vel"]), source=f"shelf:{self.shelf.shelf_id}",
                    calibration=self.cal.to_dict() | {"shelf_config": self.shelf.to_dict()},
                    filter=self.fcfg.to_dict(), metadata=meta)
        path = demo.save(Path(self.cfg.demo_dir) / f"{demo.name}{SUFFIX}")
        saved = f"take {demo.name!r}: {len(t_us)} samples, {demo.duration_s:.2f} s -> {path}"
        try:
            self.bus.publish(f"tsc/demo/{demo.name}", demo.to_proto(path=str(path)))
            self.bus.log(logging.INFO, saved)
        except zenoh.ZError as e:  # a STOP that races our own shutdown: the file is safe, say so
            print(f"shelf: {saved} (not announced: {e})", flush=True)
            return tsc.TakeReply(ok=True, message=f"take {demo.name!r} saved, not announced ({e})",
                                 path=str(path), samples=len(t_us))
        return tsc.TakeReply(ok=True, message=f"take {demo.name!r} saved", path=str(path), samples=len(t_us))


def main(args: argparse.Namespace) -> int:
    setup_logging("shelf", args.verbose)
    cfg = ShelfServiceConfig(port=args.port, shelf=args.shelf, calibration_dir=args.calibration_dir,
                             rate_hz=args.rate, baud=args.baud, demo_dir=args.demo_dir, max_take_s=args.max_take)
    fcfg = FilterConfig(accel_std_deg_s2=args.accel_std, meas_std_deg=args.meas_std)
    if not 1 <= cfg.rate_hz <= protocol.MAX_RATE_HZ:
        raise SystemExit(f"--rate must be 1..{protocol.MAX_RATE_HZ} Hz")
    with Bus.open("shelf", config_from_args(args)) as bus:
        shutdown = bus.install_signal_handlers()
        svc = ShelfService(bus, cfg, fcfg)
        print(f"shelf: shelf {svc.shelf.shelf_id} ({len(svc.names)} joints from {svc.shelf.n_channels} channels), "
              f"calibration: {svc.cal.method}", flush=True)
        bus.serve("tsc/shelf/take", svc.handle_take)

        def status_loop() -> None:
            while not shutdown.wait(cfg.status_period_s):
                svc.publish_status()

        threading.Thread(target=status_loop, name="shelf-status", daemon=True).start()
        if args.take:
            def unattended() -> None:
                while not svc.connected_once.wait(0.1):
                    if shutdown.is_set():
                        return
                if shutdown.wait(args.take_after):
                    return
                print(f"shelf: {svc.start_take(args.take).message}", flush=True)
                if not shutdown.wait(args.take_duration):
                    print(f"shelf: {svc.stop_take(args.take).message}", flush=True)
            threading.Thread(target=unattended, name="shelf-take", daemon=True).start()

        backoff = Backoff(cfg.backoff_first_s, cfg.backoff_max_s)
        base = {"crc": 0, "malformed": 0, "skipped": 0}  # counters of the connections before this one
        link = SerialLink(cfg.port, cfg.baud)
        waiting_logged = False
        while not shutdown.is_set():
            try:
                link.open()
            except (serial.SerialException, OSError) as e:
                if not waiting_logged:
                    print(f"shelf: waiting for {cfg.port} ({e})", flush=True)
                    waiting_logged = True
                svc.on_disconnect(f"open: {e}")
                shutdown.wait(backoff.next())
                continue
            waiting_logged = False
            try:
                link.send(protocol.SET_RATE, cfg.rate_hz)
                link.send(protocol.START)
                svc.on_connect()
                print(f"shelf: connected to {cfg.port}", flush=True)
                last_data = time.monotonic()
                while not shutdown.is_set():
                    frames = link.read_frames()
                    for f in frames:
                        # Per frame, not per read: the stamp is also what joins raw and joints.
                        try:
                            svc.on_frame(f, time.time_ns())
                        except Exception as e:  # a bug on one frame must not end the acquisition
                            svc.frame_error(e)
                    svc.sync_parser_counters(link.parser, base)
                    if frames:
                        last_data = time.monotonic()
                        backoff.reset()
                    elif time.monotonic() - last_data > cfg.restart_after_s:
                        link.send(protocol.START)  # the board rebooted or lost our START
                        last_data = time.monotonic()
            except (serial.SerialException, OSError) as e:
                print(f"shelf: lost {cfg.port} ({e}); reconnecting", flush=True)
                svc.on_disconnect(f"read: {e}")
            finally:
                p = link.parser
                base["crc"] += p.bad_crc
                base["malformed"] += p.malformed
                base["skipped"] += p.bytes_skipped
                link.close()
                link.parser = protocol.FrameParser()
            if not shutdown.is_set():
                shutdown.wait(backoff.next())
        if svc.take is not None:
            print(f"shelf: {svc.stop_take().message}", flush=True)
        svc.publish_status()
    print("shelf: stopped", flush=True)
    return 0


def take_cli(args: argparse.Namespace) -> int:
    """`take start NAME` / `take stop [NAME]` / `take status` against the running service."""
    setup_logging("shelf-take", args.verbose)
    command = {"start": tsc.TakeRequest.START, "stop": tsc.TakeRequest.STOP,
               "status": tsc.TakeRequest.STATUS}[args.action]
    if args.action == "start" and not args.name:
        raise SystemExit("take start needs a NAME")
    req = tsc.TakeRequest(command=command, name=args.name or "")
    with Bus.open("shelf-take-cli", config_from_args(args)) as bus:
        deadline = time.monotonic() + args.timeout
        while True:
            try:
                # Short tries: right after opening, the session may not have met the service yet.
                reply = bus.call("tsc/shelf/take", req, timeout=min(1.0, args.timeout))
                break
            except TimeoutError:
                if time.monotonic() > deadline:
                    print(f"take {args.action}: no shelf service answered on tsc/shelf/take "
                          f"within {args.timeout} s", file=sys.stderr)
                    return 2
                time.sleep(0.1)  # an unanswered get returns at once when nobody serves the key
    print(f"take {args.action}: {'ok' if reply.ok else 'refused'}: {reply.message}"
          + (f" ({reply.samples} samples, {reply.path})" if reply.path else ""))
    return 0 if reply.ok else 1


def calibrate_cli(args: argparse.Namespace) -> int:
    """Capture the zero pose from the port and write the calibration."""
    setup_logging("shelf-calibrate", args.verbose)
    shelf = ShelfConfig.load(args.shelf)
    base = Calibration.load_or_nominal(shelf, args.calibration_dir)
    counts, t = [], []
    try:
        for f in capture(args.port, args.duration, args.rate, args.baud):
            if len(f.values) == shelf.n_channels:
                counts.append(f.values)
                t.append(f.time_us / 1e6)
    except (serial.SerialException, OSError) as e:
        print(f"calibrate: cannot read {args.port}: {e}", file=sys.stderr)
        return 2
    if not counts:
        print(f"calibrate: no frames from {args.port} in {args.duration} s", file=sys.stderr)
        return 2
    t_arr = np.unwrap(np.array(t), period=2**32 / 1e6)
    try:
        cal = capture_zero(shelf, base, np.array(counts), t_arr, max_motion_deg=args.max_motion_deg)
    except (NotStill, ValueError) as e:
        print(f"calibrate: refused: {e}", file=sys.stderr)
        return 1
    path = cal.save(args.calibration_dir)
    for c in shelf.mapped:
        d = (cal.zero_count[c.channel] - base.zero_count[c.channel]) * abs(base.gain_deg_per_count[c.channel])
        print(f"  {c.name:22s} -> {c.joint:18s} zero {cal.zero_count[c.channel]:8.1f} counts "
              f"({d:+.2f} deg from before, still within {cal.still_spread_deg[c.channel]:.2f} deg)")
    print(f"calibrate: {len(counts)} frames over {t_arr[-1] - t_arr[0]:.2f} s; wrote {path}")
    return 0


def common_args(p: argparse.ArgumentParser, port_required: bool) -> None:
    g = p.add_argument_group("shelf")
    g.add_argument("--port", required=port_required, metavar="PATH",
                   help="serial device of the STM32 board, or the emulator's --link path")
    g.add_argument("--shelf", default="default",
                   help="shelf config id (services/shelf/shelves/<id>.json) or a JSON path (default %(default)s)")
    g.add_argument("--calibration-dir", default=str(CALIBRATION_DIR),
                   help="where <shelf id>.json calibrations live (default %(default)s); nominal if missing")
    g.add_argument("--rate", type=int, default=protocol.DEFAULT_RATE_HZ,
                   help="sample rate to request, Hz, 1..1000 (default %(default)s)")
    g.add_argument("--baud", type=int, default=921600, help="baud rate of a real UART bridge (default %(default)s)")
    g.add_argument("-v", "--verbose", action="store_true", help="debug logging")


if __name__ == "__main__":
    argv = sys.argv[1:]
    if argv[:1] == ["take"]:
        ap = argparse.ArgumentParser(prog="python -m services.shelf take",
                                     description="Start, stop or query a demonstration take of the running service.")
        ap.add_argument("action", choices=["start", "stop", "status"], help="what to do")
        ap.add_argument("name", nargs="?", help="take name (needed for start; stop checks it if given)")
        ap.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the service (default %(default)s)")
        ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
        add_bus_args(ap)
        sys.exit(take_cli(ap.parse_args(argv[1:])))
    if argv[:1] == ["calibrate"]:
        ap = argparse.ArgumentParser(prog="python -m services.shelf calibrate",
                                     description="Capture the zero pose (standing, arms drooping naturally, still) "
                                                 "and write the shelf's calibration. Stop the service first: this "
                                                 "opens the port itself.")
        common_args(ap, port_required=True)
        ap.add_argument("--duration", type=float, default=2.0, help="seconds of still pose to average (default %(default)s)")
        ap.add_argument("--max-motion-deg", type=float, default=1.0,
                        help="refuse if a joint's 0.25 s means spread more than this (default %(default)s)")
        add_bus_args(ap)  # accepted for symmetry with the service; calibrate does not use the bus
        sys.exit(calibrate_cli(ap.parse_args(argv[1:])))
    ap = argparse.ArgumentParser(prog="python -m services.shelf", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="subcommands: `take start NAME | take stop [NAME] | take status`, "
                                        "`calibrate --port PATH` (each has --help)")
    common_args(ap, port_required=True)
    g = ap.add_argument_group("Kalman filter (constant velocity per joint)")
    g.add_argument("--accel-std", type=float, default=FilterConfig.accel_std_deg_s2,
                   help="process noise: joint acceleration std, deg/s^2 (default %(default)s)")
    g.add_argument("--meas-std", type=float, default=FilterConfig.meas_std_deg,
                   help="measurement noise std, deg (default %(default)s)")
    g = ap.add_argument_group("takes")
    g.add_argument("--demo-dir", default=str(DEMO_DIR), help="where takes are saved (default %(default)s)")
    g.add_argument("--max-take", type=float, default=600.0, metavar="S",
                   help="stop and save any take that reaches S seconds (default %(default)s)")
    g.add_argument("--take", metavar="NAME", help="unattended capture: record a take of this name")
    g.add_argument("--take-after", type=float, default=1.0, metavar="S",
                   help="start it S seconds after the shelf first connects (default %(default)s)")
    g.add_argument("--take-duration", type=float, default=5.0, metavar="S",
                   help="stop and save it after S seconds (default %(default)s)")
    add_bus_args(ap)
    sys.exit(main(ap.parse_args(argv)))
