"""The acquisition service: STM32 serial link -> calibrated, Kalman-filtered joint angles on the bus.

`ShelfService` holds the state the reader loop, the status timer and the take queryable share
(frames -> counters, angles, takes); `Acquisition` is the reader loop that owns the port (open
with backoff, SET_RATE + START, read, reconnect). `python -m services.shelf` wires them to a Bus.
"""
from __future__ import annotations

import logging
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import serial
import zenoh
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock
from services.bus import Bus
from services.shelf import protocol
from services.shelf.kalman import FilterConfig, JointFilter
from services.shelf.link import Backoff, SerialLink, why_not_a_shelf, why_port_refused
from twin.demo import DEMO_DIR, SUFFIX, Demo
from twin.shelf_model import CALIBRATION_DIR, Calibration, Converter, ShelfConfig

log = logging.getLogger("tsc.shelf")
TAKE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
# The device clock is a u32 of microseconds that wraps every ~71 min: a step "forward" of more than
# half the range is the clock starting again from 0, i.e. the board rebooted without the link
# dropping (seen as such within its first ~35 min of streaming; later it reads as a long silence).
CLOCK_WRAP_US = 1 << 32


@dataclass(frozen=True)
class ShelfServiceConfig:
    """How the service talks to one shelf."""
    port: str                          # serial device or a stable link to it (emulator --link)
    shelf: str = "default"             # shelf config id (twin/shelves/<id>.json) or path
    calibration_dir: str = str(CALIBRATION_DIR)  # <shelf id>.json lives here; nominal if missing
    rate_hz: int = protocol.DEFAULT_RATE_HZ      # sample rate requested from the board (<= 1000)
    baud: int = 921600                 # only a real UART bridge cares
    backoff_first_s: float = 0.05      # first retry delay when the port is missing or failed
    backoff_max_s: float = 2.0         # retry delay cap
    restart_after_s: float = 1.0       # no frames this long while connected: send SET_RATE + START again
    demo_dir: str = str(DEMO_DIR)      # where takes are saved
    status_period_s: float = 1.0       # tsc/shelf/status period (also sent on every change)
    max_take_s: float = 600.0          # a take this long is stopped and saved by itself
    refused_grace_s: float = 2.0       # before the first connection, a port busy or forbidden this long: exit 2
    not_shelf_after_s: float = 3.0     # bytes but not one intact frame this long: not a shelf (see Acquisition)


class ShelfDoorError(Exception):
    """The port cannot give us a shelf at start-up (busy, forbidden, another device): one line, exit 2."""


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
        self.pub_raw = bus.publisher(topics.SHELF_RAW)
        self.pub_joints = bus.publisher(topics.SHELF_JOINTS)
        self.pub_status = bus.publisher(topics.SHELF_STATUS)
        self.lock = threading.Lock()
        self.st = tsc.ShelfStatus(shelf_id=self.shelf.shelf_id, port=cfg.port)
        self.disconnected_at: float | None = time.monotonic()
        self.outage_s = 0.0
        self.connects = 0
        self.connected_once = threading.Event()
        self.frame_errors = 0
        self._frame_error_logged = 0.0
        self.wrong_channel_frames = 0  # intact frames of another shelf's size: malformed for us
        self.board_reboots = 0         # device clock restarted while the link stayed up
        self._rate_mark = (time.monotonic(), 0)
        # per connection (and per boot of the board)
        self.last_seq: int | None = None
        self.last_time_us: int | None = None
        self.dev_epoch_us = 0       # unwrapped device clock of the current boot
        self.cont_us = 0            # continuous time over reconnects (takes, filter dt)
        self.last_frame_mono = 0.0
        # takes: one STOP saves at a time; the last saved reply answers a repeated STOP of that take
        self.take: dict | None = None
        self._stop_lock = threading.Lock()
        self._saved: tuple[str, tsc.TakeReply] | None = None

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
        if self.last_seq is not None and (f.time_us - self.last_time_us) % CLOCK_WRAP_US >= CLOCK_WRAP_US // 2:
            # The board rebooted in place (watchdog, brown-out) and got our START again: a new
            # sequence, like a reconnection; what it lost meanwhile is not visible in seq numbers.
            self.board_reboots += 1
            self.last_seq = None
            self.bus.log(logging.WARNING, "the board's clock restarted: it rebooted; new frame sequence")
        # gaps and time, from the device's own counters
        if self.last_seq is None:
            dt_us = int(1e6 / self.cfg.rate_hz) if self.last_frame_mono == 0 else \
                max(1, int((time.monotonic() - self.last_frame_mono) * 1e6))
            self.dev_epoch_us = f.time_us
        else:
            st.gaps += (f.seq - self.last_seq - 1) & 0xFFFF
            dt_us = (f.time_us - self.last_time_us) % CLOCK_WRAP_US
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
        pos, vel = self.filter.step(dt_us / 1e6, z, valid)  # restarts by itself after a silence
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
        """Save the running take. Idempotent for the take just saved, as START is for a running one:
        a STOP that arrives while or after the service saves it by itself (Ctrl-C, --max-take) or
        a STOP retried after a lost reply gets the same reply, not "no take running"."""
        with self._stop_lock:  # a second STOP waits here until the first has saved
            with self.lock:
                take = self.take
                if take is None:
                    if name and self._saved is not None and self._saved[0] == name:
                        return self._saved[1]
                    return tsc.TakeReply(ok=False, message="no take running")
                if name and name != take["name"]:
                    return tsc.TakeReply(ok=False, message=f"the running take is {take['name']!r}, not {name!r}")
                self.take = None
                meta = self._take_metadata(take)
            self.publish_status()
            reply = self._save(take, meta)
            self._saved = (take["name"], reply)
            return reply

    def _take_metadata(self, take: dict) -> dict[str, str]:
        st = self.st
        return {"shelf_id": self.shelf.shelf_id, "port": self.cfg.port, "rate_hz": str(self.cfg.rate_hz),
                "frames": str(st.frames_good - take["good0"]), "gaps": str(st.gaps - take["gaps0"]),
                "rejected_samples": str(st.rejected_samples - take["rejected0"]),
                "outage_s": f"{self.outage_s - take['outage0']:.3f}",
                "started_unix": f"{take['started']:.3f}", "stopped_unix": f"{time.time():.3f}",
                "shelf_config": self.shelf.path, "zero_pose": "arms drooping naturally (shelf 0)"}

    def _save(self, take: dict, meta: dict[str, str]) -> tsc.TakeReply:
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
            self.bus.publish(topics.demo_key(demo.name), demo.to_proto(path=str(path)))
        except zenoh.ZError as e:  # a STOP that races our own shutdown: the file is safe, say so
            print(f"shelf: {saved} (not announced: {e})", flush=True)
            return tsc.TakeReply(ok=True, message=f"take {demo.name!r} saved, not announced ({e})",
                                 path=str(path), samples=len(t_us))
        try:
            self.bus.log(logging.INFO, saved)
        except zenoh.ZError:  # announced; only the log line's publication met the closing session
            print(f"shelf: {saved}", flush=True)
        return tsc.TakeReply(ok=True, message=f"take {demo.name!r} saved", path=str(path), samples=len(t_us))


class Acquisition:
    """The reader loop: owns the port, reconnects with backoff, feeds frames to the service.

    Doors: a port that is not there is waited for (it may be plugged in later, or vanish and come
    back). One that is there but busy (another process holds it) or forbidden (no rw for this user)
    stops the service with ShelfDoorError if it stays so for `refused_grace_s` before the first
    connection (udev sets a new device's group a moment after it appears); after one, it is said once
    and retried, as a vanished port is. A device that sends bytes but not one intact frame for
    `not_shelf_after_s` is not a shelf: ShelfDoorError if no intact frame ever came (a wrong --port
    or --baud); later (a shelf that was there) it is said once, in the log and the status's
    last_error, and the service reads on, counting what it rejects.
    """

    NOT_SHELF_BYTES = 2 * protocol.MAX_FRAME_LEN   # fewer, without a frame, is a glitch, not a device

    def __init__(self, svc: ShelfService, shutdown: threading.Event):
        self.svc, self.cfg, self.shutdown = svc, svc.cfg, shutdown
        self.backoff = Backoff(self.cfg.backoff_first_s, self.cfg.backoff_max_s)
        self.base = {"crc": 0, "malformed": 0, "skipped": 0}  # counters of the connections before this one
        self.link = SerialLink(self.cfg.port, self.cfg.baud)
        self._said: str | None = None           # what the last failed open printed (said once)
        self._refused_since: float | None = None
        self.spoken = False                     # an intact frame has come since the service started

    def run(self) -> None:
        """Until shutdown: connect, stream, and on any port failure wait and connect again.
        Raises ShelfDoorError for a port that cannot give us a shelf at start-up (see the class)."""
        while not self.shutdown.is_set():
            if self._open():
                self._stream()
            if not self.shutdown.is_set():
                self.shutdown.wait(self.backoff.next())

    def _open(self) -> bool:
        try:
            self.link.open()
        except (serial.SerialException, OSError) as e:
            refused = why_port_refused(self.cfg.port, e)
            self.svc.on_disconnect(f"open: {refused or e}")
            if refused is None:
                self._refused_since = None
                if self._said != "waiting":
                    print(f"shelf: waiting for {self.cfg.port} ({e})", flush=True)
                    self._said = "waiting"
                return False
            now = time.monotonic()
            self._refused_since = self._refused_since or now
            if not self.svc.connected_once.is_set():
                if now - self._refused_since >= self.cfg.refused_grace_s:
                    raise ShelfDoorError(refused) from e
            elif self._said != refused:
                print(f"shelf: {refused}; retrying", flush=True)
                self._said = refused
            return False
        self._said, self._refused_since = None, None
        return True

    def _start_board(self) -> None:
        # SET_RATE too, not only START: a board that rebooted is back at its power-up rate.
        self.link.send(protocol.SET_RATE, self.cfg.rate_hz)
        self.link.send(protocol.START)

    def _stream(self) -> None:
        svc, link = self.svc, self.link
        try:
            self._start_board()
            svc.on_connect()
            print(f"shelf: connected to {self.cfg.port}", flush=True)
            last_data = time.monotonic()
            restarts = 0  # START re-sent in the current silence; logged once per silence
            # the last intact frame (or the connection) and the bytes read by then: noise since is counted
            intact_at, intact_bytes, said_noise = last_data, 0, False
            while not self.shutdown.is_set():
                frames = link.read_frames()
                for f in frames:
                    # Per frame, not per read: the stamp is also what joins raw and joints.
                    try:
                        svc.on_frame(f, clock.now_ns())
                    except Exception as e:  # a bug on one frame must not end the acquisition
                        svc.frame_error(e)
                svc.sync_parser_counters(link.parser, self.base)
                if frames:
                    last_data = intact_at = time.monotonic()
                    intact_bytes, said_noise, self.spoken = link.bytes_in, False, True
                    self.backoff.reset()
                    restarts = 0
                    continue
                now = time.monotonic()
                if (not said_noise and now - intact_at >= self.cfg.not_shelf_after_s
                        and link.bytes_in - intact_bytes >= self.NOT_SHELF_BYTES):
                    why = why_not_a_shelf(link, now - intact_at, link.bytes_in - intact_bytes)
                    if not self.spoken:
                        svc.on_disconnect(why)
                        raise ShelfDoorError(why)
                    said_noise = True   # a shelf was here: said, counted, read on
                    with svc.lock:
                        svc.st.last_error = why
                    svc.bus.log(logging.WARNING, why)
                    svc.publish_status()
                if now - last_data > self.cfg.restart_after_s:
                    self._start_board()  # the board rebooted or lost our START
                    restarts += 1
                    if restarts == 1 and link.bytes_in == intact_bytes:   # silence (noise is said above)
                        svc.bus.log(logging.WARNING, f"no frames for {self.cfg.restart_after_s:g} s on a "
                                                     f"connected port; sent SET_RATE and START again")
                    last_data = time.monotonic()
        except (serial.SerialException, OSError) as e:
            print(f"shelf: lost {self.cfg.port} ({e}); reconnecting", flush=True)
            svc.on_disconnect(f"read: {e}")
        finally:
            p = link.parser
            self.base["crc"] += p.bad_crc
            self.base["malformed"] += p.malformed
            self.base["skipped"] += p.bytes_skipped
            link.close()
            link.parser = protocol.FrameParser()
