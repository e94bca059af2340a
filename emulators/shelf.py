"""STM32 shelf emulator: a demonstrator on the 20-DOF shelf, behind a pseudo-terminal.

    python -m emulators.shelf --link /tmp/tsc-shelf-7447 --seed 0
    python -m emulators.shelf --trajectory twin/demos/exp1_arc.csv --shelf planar

It behaves like the firmware (services/shelf/PROTOCOL.md): idle until the host sends START,
then SAMPLES frames at the set rate (default 200 Hz, up to 1 kHz); GET_VERSION is answered with
"tsc-twin shelf emulator <version>", the board's channel count and 1000 Hz. What it plays is a joint
trajectory in robot convention (CSV `t_s,<joint>...` in degrees; default: the steering-wheel
turn, 30 deg left), optionally preceded by the shelf's zero pose (arms drooping, still) so a
calibration can be captured. On top it adds what the paper blames for measurement error
(sensor noise, frame vibration, a calibration offset, worn potentiometer tracks that read the
rail) and link faults (corrupted bytes, malformed headers, line garbage, dropped frames, the
device vanishing and coming back). Everything is seeded. `--truth` writes the demonstrator's
true angles per frame, `--manifest` the exact number of each fault injected, so tests can
score the acquisition service against them. The counts come from the emulator's own model of
the built boards (`BOARDS` below), not from the service's shelf configs or calibration code, so
a sign, offset or gain error there shows up against `--truth` instead of cancelling out.

A vanish models a bus-powered board being unplugged: the pty (and `--link`) disappears, and
the board that comes back has rebooted (sequence and clock from 0, idle until START).
`--reboot-after` resets the MCU with the link up (a UART bridge stays enumerated), and
`--stall-after` stops the frames for a while with the device clock running on.
"""
from __future__ import annotations

import argparse
import csv
import fcntl
import json
import logging
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import serial
from scipy.interpolate import make_interp_spline

from services.bus import setup_logging
from services.shelf import protocol
from twin.demo import load_csv
from twin.robot import PLANAR_JOINTS
from twin.trajectory import minimum_jerk as min_jerk

log = logging.getLogger("tsc.shelf.emulator")

ROOT = Path(__file__).resolve().parents[1]
# What it answers to GET_VERSION: "<name> <version>" (PROTOCOL.md); the firmware's is SHELF_FW_VERSION.
FIRMWARE_NAME = "tsc-twin shelf emulator"
FIRMWARE_VERSION = "1.1.0"
DEMOS = {"steer-left": ROOT / "twin" / "demos" / "steer_left_30.csv",
         "exp1-arc": ROOT / "twin" / "demos" / "exp1_arc.csv"}


@dataclass
class EmulatorConfig:
    """What the emulated demonstrator does and what goes wrong on the way (all seeded)."""
    seed: int = 0
    rate_hz: float = protocol.DEFAULT_RATE_HZ  # power-up sample rate; the host may change it
    hold_zero_s: float = 0.0          # still zero pose (arms drooping) before the movement
    ramp_s: float = 1.0               # smooth move from the zero pose to the start (and back, looping)
    at_end: str = "loop"              # "loop": replay after rest_s; "hold": keep the last pose
    lead_in_s: float = 0.0            # hold the trajectory's first pose this long before playing it
    rest_s: float = 1.0               # pause on the first pose between loops
    return_s: float = 0.0             # looping: time to move back to the first pose (0: as long as the take)
    noise_deg: float = 0.5            # white sensor noise, std, per sample and channel
    vibration_deg: float = 0.3        # amplitude of the frame's mechanical vibration
    vibration_hz: tuple[float, float] = (8.0, 14.0)  # its frequency range (one per channel)
    zero_offset_counts: float = 40.0  # max |true zero - nominal zero|: uncalibrated error
    gain_error: float = 0.0           # max relative error of the true gain against the nominal
    dead_spots: int = 0               # worn spots per mapped channel, inside the played range
    dead_spot_width_deg: float = 0.5  # angular width of each worn spot (reads the rail)
    corrupt_rate: float = 0.0         # P(frame has one byte flipped after the sync)
    malformed_rate: float = 0.0       # P(frame header damaged: version or channel count)
    garbage_rate: float = 0.0         # P(a burst of line noise precedes the frame)
    garbage_max: int = 24             # longest noise burst, bytes
    drop_rate: float = 0.0            # P(frame silently lost)
    vanish_every_s: float = 0.0       # unplug the board this often (0: never)
    vanish_for_s: float = 0.5         # how long it stays away
    vanish_count: int = 0             # unplug after every vanish_frames frames, this many times
    vanish_frames: int = 1000
    drain_settle_s: float = 0.0       # burst unplugs: the host's queue must read empty this long first
    stall_after_s: float = 0.0        # streaming this long, the firmware stalls once (0: never) ...
    stall_for_s: float = 0.8          # ... sending nothing for this long; clock and sequence run on
    reboot_after_s: float = 0.0       # streaming this long, the MCU resets in place once (0: never):
                                      # link up, seq and clock from 0, power-up rate, idle until START
    autostart: bool = False           # stream without waiting for START (not what firmware does)
    burst: bool = False               # no pacing: frames as fast as the link takes them
    frames: int = 0                   # stop after this many generated frames (0: run forever)


@dataclass
class Manifest:
    """Exactly what was injected; a correct receiver's counters must equal these."""
    frames_generated: int = 0
    frames_intact: int = 0            # written undamaged: the receiver must accept each
    frames_corrupted: int = 0         # one byte flipped after the sync: CRC must fail
    frames_malformed: int = 0         # header damaged
    frames_dropped: int = 0           # never written
    frames_unsent: int = 0            # link not writable (nobody reading), not a fault
    garbage_bursts: int = 0
    garbage_bytes: int = 0
    expected_bytes_skipped: int = 0   # garbage + tails of frames whose channel count was damaged
    dead_spot_samples: int = 0        # rail readings of mapped channels in intact frames
    vanishes: int = 0
    stalls: int = 0
    resets: int = 0                   # in-place reboots (the link stayed up)
    commands: dict = field(default_factory=dict)

    expected_gaps: int = 0            # lost frames between two intact ones of the same boot
    undetectable_losses: int = 0      # lost before a boot's first / after its last intact frame


# ---- the boards as built ----------------------------------------------------------------
# The emulator's own model of the hardware, written from its description (paper, section 3.2;
# Table 3 for the robot's conventions) and deliberately NOT from twin/shelves/*.json or
# twin.shelf_model: those are what the service converts with, and the tests score the service's
# angles against this model's truth. A sign, offset, gain or wiring error in the configs or the
# calibration code therefore shows as a wrong angle instead of cancelling out.

POT_TRAVEL_DEG = 300.0               # single-turn potentiometers: 300 deg of electrical travel
ADC_STEPS = 4096                     # over the 12-bit A/D's full scale
GAIN_DEG_PER_COUNT = POT_TRAVEL_DEG / ADC_STEPS  # 0.07324 deg per count


@dataclass(frozen=True)
class Pot:
    """One potentiometer as mounted on the frame."""
    joint: str                       # anatomical joint it measures (0 at the shelf's zero pose)
    zero_count: int                  # A/D reading at the zero pose, as mounted (before wear and drift)
    rising: bool                     # counts rise as the anatomical angle grows (False: mounted mirrored)
    robot: tuple[str, float, float] | None = None  # (robot joint, robot deg at shelf 0, robot deg per shelf deg)


# Table 3: pitch is positive downwards and the robot's 0 pose has the upper arms lifted 30 deg
# forwards and the forearms raised 70 deg, so arms drooping (shelf 0) is pitch +30 / +70 and a
# flexion of x deg lowers the pitch by x; Joint 2 (roll) is positive away from the trunk on both
# arms, as abduction is.
_SHOULDER_PITCH_AT_ZERO, _ELBOW_PITCH_AT_ZERO = 30.0, 70.0
BOARDS: dict[str, tuple[Pot, ...]] = {
    "default": (  # the paper's 20-DOF frame; the right side's pots are mostly mounted mirrored
        Pot("l_shoulder_flexion", 1000, True, ("l_shoulder_pitch", _SHOULDER_PITCH_AT_ZERO, -1.0)),
        Pot("l_shoulder_abduction", 2000, False, ("l_shoulder_roll", 0.0, 1.0)),
        Pot("l_shoulder_rotation", 2048, True),
        Pot("l_elbow_flexion", 700, True, ("l_elbow_pitch", _ELBOW_PITCH_AT_ZERO, -1.0)),
        Pot("l_forearm_rotation", 2048, True),
        Pot("l_wrist_flexion", 2048, True),
        Pot("r_shoulder_flexion", 3100, False, ("r_shoulder_pitch", _SHOULDER_PITCH_AT_ZERO, -1.0)),
        Pot("r_shoulder_abduction", 1200, True, ("r_shoulder_roll", 0.0, 1.0)),
        Pot("r_shoulder_rotation", 2048, False),
        Pot("r_elbow_flexion", 3400, False, ("r_elbow_pitch", _ELBOW_PITCH_AT_ZERO, -1.0)),
        Pot("r_forearm_rotation", 2048, False),
        Pot("r_wrist_flexion", 2048, False),
        Pot("torso_yaw", 2048, True),
        Pot("neck_yaw", 2048, True),
        Pot("l_hip_flexion", 1500, True),
        Pot("l_knee_flexion", 1000, True),
        Pot("l_ankle_flexion", 2048, True),
        Pot("r_hip_flexion", 2600, False),
        Pot("r_knee_flexion", 3100, False),
        Pot("r_ankle_flexion", 2048, False),
    ),
    # exp1's planar arm: one pot per joint, mid-scale at 0, the joint angle itself
    "planar": tuple(Pot(f"{j[-1]}_flexion", 2048, True, (j, 0.0, 1.0)) for j in PLANAR_JOINTS),
}


class BoardModel:
    """robot-convention degrees <-> true shelf degrees <-> ideal counts, for one built board."""

    def __init__(self, shelf_id: str):
        if shelf_id not in BOARDS:
            raise ValueError(f"no emulated board {shelf_id!r} (built: {sorted(BOARDS)})")
        self.shelf_id, self.pots = shelf_id, BOARDS[shelf_id]
        self.n_channels = len(self.pots)
        self.by_robot = {p.robot[0]: (ch, p.robot[1], p.robot[2]) for ch, p in enumerate(self.pots) if p.robot}
        self.mapped = np.array(sorted(ch for ch, _, _ in self.by_robot.values()), dtype=int)
        self.zero_count = np.array([p.zero_count for p in self.pots], dtype=float)
        self.direction = np.array([1.0 if p.rising else -1.0 for p in self.pots])

    @property
    def joint_names(self) -> list[str]:
        return list(self.by_robot)

    def robot_at_zero_pose(self, joint: str) -> float:
        return self.by_robot[joint][1] if joint in self.by_robot else 0.0

    def shelf_deg(self, joints: list[str], robot_deg: np.ndarray) -> np.ndarray:
        """(T, len(joints)) robot degrees -> (T, channels) shelf degrees; others stay at the zero pose."""
        robot_deg = np.atleast_2d(np.asarray(robot_deg, dtype=float))
        shelf = np.zeros((len(robot_deg), self.n_channels))
        for i, j in enumerate(joints):
            ch, at_zero, per_deg = self.by_robot[j]
            shelf[:, ch] = (robot_deg[:, i] - at_zero) / per_deg
        return shelf


# ---- the demonstrator ------------------------------------------------------------------

def read_trajectory(path: Path | str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """A demo CSV (twin.demo's one reader) -> (joint names, t from 0 (T,), robot degrees (T, n))."""
    demo = load_csv(path)
    return list(demo.joint_names), demo.t_s - demo.t_s[0], np.degrees(demo.positions_rad)


class Demonstrator:
    """True shelf angles (degrees, per channel) at any time since the board started streaming."""

    def __init__(self, board: BoardModel, joints: list[str], t: np.ndarray, robot_deg: np.ndarray,
                 cfg: EmulatorConfig):
        self.board, self.cfg, self.joints = board, cfg, joints
        self.duration = float(t[-1])
        k = min(3, len(t) - 1)
        self.spline = make_interp_spline(t, robot_deg, k=k)  # scipy B-spline through the samples
        self.start = robot_deg[0]
        self.last = robot_deg[-1]
        # shelf 0 (arms drooping) in robot convention
        self.zero_robot = np.array([board.robot_at_zero_pose(j) for j in joints])

    def robot_deg(self, t: np.ndarray) -> np.ndarray:
        """(T, joints) robot-convention degrees at times t (s) of the timeline."""
        cfg = self.cfg
        t = np.atleast_1d(np.asarray(t, dtype=float))
        out = np.empty((len(t), len(self.joints)))
        hold = t < cfg.hold_zero_s
        ramp = ~hold & (t < cfg.hold_zero_s + cfg.ramp_s) if cfg.hold_zero_s > 0 else np.zeros_like(hold)
        play = ~hold & ~ramp
        out[hold] = self.zero_robot
        if ramp.any():
            a = min_jerk((t[ramp] - cfg.hold_zero_s) / cfg.ramp_s)[:, None]
            out[ramp] = (1 - a) * self.zero_robot + a * self.start
        tp = t[play] - (cfg.hold_zero_s + cfg.ramp_s if cfg.hold_zero_s > 0 else 0.0)
        # A demonstrator stands still at the start pose before moving, so a take begun in that
        # window captures the whole movement (make up starts its take a second or two after START).
        tp = np.maximum(tp - cfg.lead_in_s, 0.0)
        if cfg.at_end == "loop":
            # play, move back to the first pose as smoothly as the ramp, rest there, again
            back = cfg.return_s if cfg.return_s > 0 else self.duration
            period = self.duration + back + cfg.rest_s
            tp = np.mod(tp, period)
            vals = self.spline(np.minimum(tp, self.duration))
            returning = tp > self.duration
            a = min_jerk((tp[returning] - self.duration) / back)[:, None]
            vals[returning] = (1 - a) * self.last + a * self.start
        else:
            vals = self.spline(np.minimum(tp, self.duration))
        out[play] = vals
        return out

    def shelf_deg(self, t) -> np.ndarray:
        return self.board.shelf_deg(self.joints, self.robot_deg(t))

    def played_range_shelf(self) -> tuple[np.ndarray, np.ndarray]:
        grid = self.shelf_deg(np.linspace(0, self.cfg.hold_zero_s + self.cfg.ramp_s + self.duration, 2000))
        return grid.min(axis=0), grid.max(axis=0)


class Sensor:
    """The potentiometers and the A/D: true angles -> 12-bit counts with the paper's errors."""

    def __init__(self, board: BoardModel, cfg: EmulatorConfig, rng: np.random.Generator,
                 played: tuple[np.ndarray, np.ndarray]):
        self.board, self.cfg, self.rng = board, cfg, rng
        n = board.n_channels
        # The board's true zero differs from where the pot was mounted: what `calibrate` must find.
        self.zero = board.zero_count + rng.uniform(-cfg.zero_offset_counts, cfg.zero_offset_counts, n)
        # A gain error is what a zero-pose calibration cannot fix (the paper's worn resistor discs and
        # shelf/arm length mismatch); drawn after the zeros so --gain-error leaves them as they were.
        self.gain = GAIN_DEG_PER_COUNT * (1 + rng.uniform(-cfg.gain_error, cfg.gain_error, n))
        # counts = zero + direction * shelf_deg / gain  (the pot's wiper is linear over its travel)
        self.counts_per_deg = board.direction / self.gain
        self.true_calibration = {"shelf_id": board.shelf_id, "zero_count": self.zero.tolist(),
                                 "gain_deg_per_count": self.gain.tolist(),
                                 "direction": board.direction.astype(int).tolist(), "method": "emulator truth"}
        self.vib_hz = rng.uniform(*cfg.vibration_hz, n)
        self.vib_phase = rng.uniform(0, 2 * np.pi, n)
        self.spots: list[tuple[int, float, float]] = []  # (channel, lo_deg, hi_deg)
        lo, hi = played
        for ch in board.mapped:
            for _ in range(cfg.dead_spots):
                # Worn where the joint works: inside the played range, clear of the zero pose so a
                # still calibration capture is not on a worn spot.
                a, b = lo[ch], hi[ch]
                if b - a < 4 * cfg.dead_spot_width_deg:
                    continue
                centre = rng.uniform(a + (b - a) * 0.2, b - (b - a) * 0.2)
                self.spots.append((int(ch), centre - cfg.dead_spot_width_deg / 2,
                                   centre + cfg.dead_spot_width_deg / 2))

    def counts(self, t_s: float, shelf_deg: np.ndarray) -> tuple[np.ndarray, int]:
        """(counts per channel, how many mapped channels read the rail)."""
        cfg = self.cfg
        measured = (shelf_deg + self.rng.normal(0.0, cfg.noise_deg, len(shelf_deg))
                    + cfg.vibration_deg * np.sin(2 * np.pi * self.vib_hz * t_s + self.vib_phase))
        c = np.clip(np.rint(self.zero + measured * self.counts_per_deg), 0, protocol.COUNT_MAX)
        on_rail = set()
        for ch, lo, hi in self.spots:
            if lo <= shelf_deg[ch] <= hi:
                c[ch] = protocol.COUNT_MAX  # the wiper lifts off the worn track: open, pulled up
                on_rail.add(ch)  # spots may overlap: one reading is one reading
        return c.astype(int), len(on_rail)


# ---- the link --------------------------------------------------------------------------

TTY_QUEUE_BYTES = 4095  # n_tty's input queue (N_TTY_BUF_SIZE - 1): what FIONREAD can count


class PtyLink:
    """A pseudo-terminal whose slave the host opens; `link` is a stable symlink to it."""

    def __init__(self, link: str | None):
        self.link = link
        self.master = self.slave = -1
        self.path = ""
        self._since_empty = 0   # bytes written since the host's queue was last seen empty

    def open(self) -> str:
        self.master, self.slave = os.openpty()
        self._since_empty = 0
        # Raw at once: a cooked pty would echo the host's commands back and mangle 0x0A/0x0D.
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self._poll = select.poll()
        self._poll.register(self.slave, select.POLLIN)
        self.path = os.ttyname(self.slave)
        if self.link:
            tmp = f"{self.link}.tmp{os.getpid()}"
            if os.path.lexists(tmp):
                os.unlink(tmp)
            os.symlink(self.path, tmp)
            os.replace(tmp, self.link)  # atomic: the host never sees a half-made link
        return self.path

    def unread(self) -> int:
        """Bytes written that the host has not read yet, exactly.

        A write to the master lands in the slave's flip buffer, and a kernel worker moves it to the
        input queue that FIONREAD counts later (measured: p99 40 ms, max 0.1 s at load 12 on 2
        cores), so FIONREAD alone can read 0 with a frame still in flight. Polling the slave first
        makes n_tty flush that work synchronously (tty_buffer_flush_work), without reading anything,
        but only when it finds the queue empty. The poll and the FIONREAD are two calls, and the host
        can empty the queue between them: the poll saw bytes (so it did not flush) and FIONREAD
        reads 0 with more still in the flip buffer. That cost the 1,000-unplug soak two frames once
        in ~3,000 connections (caught by counting the bytes on both ends). So 0 counts only after
        a poll that found nothing readable, and with it the flip buffer flushed.
        """
        while True:
            readable = any(ev & select.POLLIN for _, ev in self._poll.poll(0))
            buf = fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0")
            n = int.from_bytes(buf, sys.byteorder)
            if n or not readable:
                break
        if n == 0:
            self._since_empty = 0
        return n

    def write(self, data: bytes, block: bool, give_up_s: float = 5.0) -> bool:
        if block and not self._room_for(len(data), give_up_s):
            return False
        view = memoryview(data)
        deadline = time.monotonic() + give_up_s
        while view:
            try:
                n = os.write(self.master, view)
                self._since_empty += n
                view = view[n:]
            except BlockingIOError:
                if (not block and len(view) == len(data)) or time.monotonic() > deadline:
                    return False  # nothing (more) went out: nobody is reading
                select.select([], [self.master], [], 0.05)  # never leave half a frame behind
        return True

    def _room_for(self, n: int, give_up_s: float) -> bool:
        """Block until n more bytes cannot overfill the host's input queue (False: it stopped reading).

        Burst mode never has more in flight than that queue holds. The poll in unread() flushes
        only while the queue is empty, so with bytes queued FIONREAD does not count those still in
        the flip buffer: what is in flight is known exactly only as "at most what was written since
        the queue was last seen empty". Past that budget we wait for empty. Were the queue ever
        full, n_tty would park the rest in the flip buffer, and the host's read restarts that work
        a moment after the queue reads empty: a drain at that moment would close the pty on them.
        """
        if self._since_empty + n <= TTY_QUEUE_BYTES:
            return True
        deadline = time.monotonic() + give_up_s
        last = -1
        while (queued := self.unread()) > 0:
            if queued != last:
                last, deadline = queued, time.monotonic() + give_up_s  # the host is reading
            elif time.monotonic() > deadline:
                return False
            time.sleep(0.0005)
        return True

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def fileno(self) -> int:
        return self.master

    def close(self) -> None:
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.path:
            os.unlink(self.link)
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1


class SerialPortLink:
    """A real serial port (e.g. one end of a USB-serial loopback) instead of a pty."""

    def __init__(self, port: str, baud: int):
        self.port, self.baud, self.ser = port, baud, None

    def open(self) -> str:
        self.ser = serial.Serial(self.port, self.baud, timeout=0, write_timeout=1.0)
        return self.port

    def unread(self) -> int:
        return self.ser.out_waiting

    def write(self, data: bytes, block: bool) -> bool:
        try:
            self.ser.write(data)
            return True
        except serial.SerialTimeoutException:
            return False

    def read(self) -> bytes:
        return self.ser.read(self.ser.in_waiting or 1)

    def fileno(self) -> int:
        return self.ser.fileno()

    def close(self) -> None:
        if self.ser:
            self.ser.close()


# ---- the board -------------------------------------------------------------------------

class Board:
    """Firmware state machine + fault injection, writing frames into a link."""

    def __init__(self, demo: Demonstrator, sensor: Sensor, cfg: EmulatorConfig,
                 rng: np.random.Generator, link, truth_path: str | None):
        self.demo, self.sensor, self.cfg, self.rng, self.link = demo, sensor, cfg, rng, link
        self.m = Manifest()
        self.rate_hz = float(cfg.rate_hz)
        self.streaming = cfg.autostart
        self.parser = protocol.FrameParser()
        self.boot = 0
        self.seq = 0
        self.clock_us = 0
        self.timeline_s = 0.0  # demonstrator time: runs while streaming, across reboots
        self._lost_since_intact = 0
        self._intact_this_boot = False
        self.truth = open(truth_path, "w", newline="") if truth_path else None
        if self.truth:
            self.truth_csv = csv.writer(self.truth)
            self.truth_csv.writerow(["boot", "seq", "device_time_us", "timeline_s", "fate", *demo.joints])

    # host -> device
    def poll_commands(self) -> None:
        data = self.link.read()
        if not data:
            return
        for f in self.parser.feed(data):
            name = protocol.TYPES.get(f.type, hex(f.type))
            self.m.commands[name] = self.m.commands.get(name, 0) + 1
            result = 0
            if f.type == protocol.GET_VERSION:
                # The answer is the VERSION frame itself (no ACK); seq and clock as they stand.
                self.link.write(protocol.version_info(self.seq, self.clock_us, f"{FIRMWARE_NAME} {FIRMWARE_VERSION}",
                                                      self.demo.board.n_channels, protocol.MAX_RATE_HZ), block=True)
                log.info("command GET_VERSION -> %s %s", FIRMWARE_NAME, FIRMWARE_VERSION)
                continue
            if f.type == protocol.START:
                self.streaming = True
            elif f.type == protocol.STOP:
                self.streaming = False
            elif f.type == protocol.SET_RATE:
                hz = f.values[0] if f.values else 0
                if 1 <= hz <= protocol.MAX_RATE_HZ:
                    self.rate_hz = float(hz)
                else:
                    result = 1  # refused: out of range
            else:
                continue
            self.link.write(protocol.encode(protocol.ACK, self.seq, self.clock_us, (f.type, result)), block=True)
            log.info("command %s%s -> %s", name, f" {f.values[0]}" if f.values else "",
                     "ok" if result == 0 else "refused")

    @staticmethod
    def _body_bytes(flen: int) -> np.ndarray:
        return np.r_[4:10, protocol.HEADER_LEN:flen]

    # device -> host
    def emit(self) -> None:
        cfg, rng, m = self.cfg, self.rng, self.m
        t = self.timeline_s
        robot = self.demo.robot_deg(t)
        true_shelf = self.demo.board.shelf_deg(self.demo.joints, robot)[0]
        counts, rail = self.sensor.counts(t, true_shelf)
        frame = bytearray(protocol.samples(self.seq, self.clock_us, counts))
        m.frames_generated += 1
        u = rng.random(4)
        fate = "intact"
        if u[0] < cfg.drop_rate:
            fate = "dropped"
        elif u[1] < cfg.corrupt_rate:
            fate = "corrupted"
            # Anywhere in seq, time, counts or CRC: the CRC must catch it. (Version and channel
            # count damage is the "malformed" kind below.)
            i = int(rng.choice(self._body_bytes(len(frame))))
            frame[i] ^= int(rng.integers(1, 256))
        elif u[2] < cfg.malformed_rate:
            fate = "malformed"
            if rng.random() < 0.5:
                frame[2] = protocol.VERSION + int(rng.integers(1, 200))  # unknown version
            else:
                frame[10] = int(rng.integers(protocol.MAX_CHANNELS + 1, 256))  # impossible count
                m.expected_bytes_skipped += len(frame) - protocol.HEADER_LEN
        out = bytes(frame) if fate != "dropped" else b""
        if u[3] < cfg.garbage_rate:
            # Line noise without the sync's first byte: noise that happens to contain a sync and a
            # plausible header is indistinguishable from a damaged frame and would blur the counts.
            g = rng.integers(0, 255, int(rng.integers(1, cfg.garbage_max + 1)))
            g[g >= protocol.SYNC[0]] += 1
            out = g.astype(np.uint8).tobytes() + out
            m.garbage_bursts += 1
            m.garbage_bytes += len(g)
            m.expected_bytes_skipped += len(g)
        if out and not self.link.write(out, block=cfg.burst):
            fate = "unsent"
        if fate == "intact":
            m.frames_intact += 1
            m.dead_spot_samples += rail
            # What a receiver can tell from sequence numbers: the losses since the last intact frame.
            m.expected_gaps += self._lost_since_intact
            self._lost_since_intact = 0
            self._intact_this_boot = True
        else:
            setattr(m, f"frames_{fate}", getattr(m, f"frames_{fate}") + 1)
            if self._intact_this_boot:
                self._lost_since_intact += 1
            else:
                m.undetectable_losses += 1
        if self.truth:
            self.truth_csv.writerow([self.boot, self.seq, self.clock_us, f"{t:.6f}", fate,
                                     *(f"{x:.5f}" for x in robot[0])])
        period_us = int(round(1e6 / self.rate_hz))
        self.seq = (self.seq + 1) & 0xFFFF
        self.clock_us += period_us
        self.timeline_s += period_us / 1e6

    def skip(self, seconds: float) -> None:
        """A stall: no samples taken, the device clock (and the demonstrator) run on."""
        self.clock_us += int(round(seconds * 1e6))
        self.timeline_s += seconds

    def reboot(self) -> None:
        self.m.undetectable_losses += self._lost_since_intact
        self._lost_since_intact = 0
        self._intact_this_boot = False
        self.boot += 1
        self.seq = 0
        self.clock_us = 0
        self.streaming = self.cfg.autostart
        self.rate_hz = float(self.cfg.rate_hz)
        self.parser = protocol.FrameParser()

    def flush(self) -> None:
        if self.truth:
            self.truth.flush()

    def close(self) -> None:
        if self.truth:
            self.truth.close()


def drain(link, timeout: float = 10.0, settle_s: float = 0.0) -> None:
    """Wait until the host has read everything (so an unplug loses nothing already counted).

    A pty's `unread()` is exact (see PtyLink.unread), so no settling is needed there; `settle_s`
    (--drain-settle) keeps the queue empty that long first, for a real port whose USB bridge
    buffers beyond what the driver reports. A slow host is waited for as long as it keeps
    reading: only `timeout` s without any change in the queue gives up (and says so).
    """
    deadline = time.monotonic() + timeout
    empty_since = None
    last = link.unread()
    while time.monotonic() < deadline:
        n = link.unread()
        if n != last:
            last = n
            deadline = time.monotonic() + timeout  # the host is reading: keep waiting
        if n > 0:
            empty_since = None
        else:
            if empty_since is None:
                empty_since = time.monotonic()
            if time.monotonic() - empty_since >= settle_s:
                return
        time.sleep(0.002)
    log.warning("host read nothing for %.0f s; %d bytes left unread", timeout, link.unread())


def main(args: argparse.Namespace) -> int:
    setup_logging("shelf-emulator", args.verbose)
    cfg = EmulatorConfig(
        seed=args.seed, rate_hz=args.rate, hold_zero_s=args.hold_zero, ramp_s=args.ramp, at_end=args.at_end,
        lead_in_s=args.lead_in,
        rest_s=args.rest, return_s=args.return_s, noise_deg=args.noise_deg, vibration_deg=args.vibration_deg,
        zero_offset_counts=args.zero_offset_counts, gain_error=args.gain_error, dead_spots=args.dead_spots,
        dead_spot_width_deg=args.dead_spot_width_deg, corrupt_rate=args.corrupt_rate,
        malformed_rate=args.malformed_rate, garbage_rate=args.garbage_rate, drop_rate=args.drop_rate,
        vanish_every_s=args.vanish_every, vanish_for_s=args.vanish_for, vanish_count=args.vanish_count,
        vanish_frames=args.vanish_frames, drain_settle_s=args.drain_settle, stall_after_s=args.stall_after,
        stall_for_s=args.stall_for, reboot_after_s=args.reboot_after, autostart=args.autostart, burst=args.burst,
        frames=args.frames)
    if not 1 <= cfg.rate_hz <= protocol.MAX_RATE_HZ:
        raise SystemExit(f"--rate must be 1..{protocol.MAX_RATE_HZ} Hz")
    board = BoardModel(args.shelf)
    if args.trajectory:
        joints, t, robot_deg = read_trajectory(args.trajectory)
    elif DEMOS[args.demo].exists():
        joints, t, robot_deg = read_trajectory(DEMOS[args.demo])
    else:   # a stand-in motion here would be taught as if the demonstrator had made it
        raise SystemExit(f"--demo {args.demo}: {DEMOS[args.demo]} does not exist")
    if not set(joints) <= set(board.joint_names) and args.shelf == "default":
        # e.g. the exp1 arc (theta_o, theta_a, theta_b): the shelf built for those joints
        for shelf_id in sorted(BOARDS):
            other = BoardModel(shelf_id)
            if set(joints) <= set(other.joint_names):
                log.warning("trajectory joints %s: playing them on shelf %r (start the service with --shelf %s)",
                            joints, shelf_id, shelf_id)
                print(f"shelf emulator: shelf {shelf_id} (service needs --shelf {shelf_id})", flush=True)
                board = other
                break
    unknown = [j for j in joints if j not in board.joint_names]
    if unknown:
        raise SystemExit(f"trajectory joints {unknown} are not driven by shelf {board.shelf_id!r} "
                         f"({board.joint_names}); pick another --shelf")
    rng = np.random.default_rng(cfg.seed)
    demo = Demonstrator(board, joints, t, robot_deg, cfg)
    sensor = Sensor(board, cfg, rng, demo.played_range_shelf())
    link = SerialPortLink(args.port, args.baud) if args.port else PtyLink(args.link)
    board = Board(demo, sensor, cfg, rng, link, args.truth)

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def announce(path: str) -> None:
        where = f"{path} (link {args.link})" if args.link else path
        print(f"shelf emulator: serving on {where}", flush=True)

    def write_manifest() -> None:
        board.flush()
        if args.manifest:
            d = asdict(board.m) | {"true_calibration": sensor.true_calibration,
                                   "dead_spots": sensor.spots, "config": asdict(cfg)}
            tmp = args.manifest + ".tmp"
            Path(tmp).write_text(json.dumps(d, indent=1))
            os.replace(tmp, args.manifest)

    write_manifest()  # at once: the true calibration is known before the first frame
    announce(link.open())
    next_t = time.monotonic()
    next_vanish = time.monotonic() + cfg.vanish_every_s if cfg.vanish_every_s > 0 else float("inf")
    since_vanish = 0
    try:
        while not stop.is_set():
            board.poll_commands()
            if cfg.frames and board.m.frames_generated >= cfg.frames:
                drain(link, settle_s=cfg.drain_settle_s)
                break
            if (cfg.stall_after_s and not board.m.stalls and board.streaming
                    and board.timeline_s >= cfg.stall_after_s):
                board.m.stalls += 1
                print(f"shelf emulator: stalled for {cfg.stall_for_s:g} s", flush=True)
                if stop.wait(cfg.stall_for_s):
                    break
                board.skip(cfg.stall_for_s)
                next_t = time.monotonic()
                continue
            if (cfg.reboot_after_s and not board.m.resets and board.streaming
                    and board.timeline_s >= cfg.reboot_after_s):
                board.m.resets += 1
                board.reboot()  # idle until the host sends START again
                print("shelf emulator: rebooted in place (link up, idle until START)", flush=True)
                write_manifest()
                continue
            vanish_now = (time.monotonic() >= next_vanish or
                          (cfg.vanish_count and board.m.vanishes < cfg.vanish_count
                           and since_vanish >= cfg.vanish_frames))
            if vanish_now:
                if cfg.burst:
                    drain(link, settle_s=cfg.drain_settle_s)
                link.close()
                board.m.vanishes += 1
                since_vanish = 0
                print(f"shelf emulator: unplugged ({board.m.vanishes})", flush=True)
                write_manifest()
                if stop.wait(cfg.vanish_for_s):
                    break
                board.reboot()
                announce(link.open())
                next_vanish = time.monotonic() + cfg.vanish_every_s if cfg.vanish_every_s > 0 else float("inf")
                next_t = time.monotonic()
                continue
            if not board.streaming:
                select.select([link.fileno()], [], [], 0.02)
                next_t = time.monotonic()
                continue
            if cfg.burst:
                board.emit()
                since_vanish += 1
                continue
            now = time.monotonic()
            if now < next_t:
                # Sleep until the frame is due, waking early for a command.
                select.select([link.fileno()], [], [], next_t - now)
                continue
            board.emit()
            since_vanish += 1
            next_t += 1.0 / board.rate_hz
            if time.monotonic() - next_t > 0.5:
                next_t = time.monotonic()  # suspended for a while: don't fire a burst to catch up
            if board.m.frames_generated % 200 == 0:
                write_manifest()
    finally:
        write_manifest()
        board.close()
        link.close()
    print(f"shelf emulator: stopped after {board.m.frames_generated} frames "
          f"({board.m.frames_intact} intact)", flush=True)
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m emulators.shelf",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_argument_group("link")
    g.add_argument("--link", metavar="PATH",
                   help="keep a symlink at PATH pointing at the current pty (replaced atomically, removed on exit "
                        "and while unplugged); give the service --port PATH")
    g.add_argument("--port", metavar="DEVICE",
                   help="write to this real serial port instead of opening a pty")
    g.add_argument("--baud", type=int, default=921600, help="baud rate with --port (default %(default)s)")
    g.add_argument("--rate", type=float, default=protocol.DEFAULT_RATE_HZ,
                   help="power-up sample rate, Hz (1..1000; the host can SET_RATE; default %(default)s)")
    g.add_argument("--autostart", action="store_true", help="stream at once instead of waiting for START")
    g.add_argument("--burst", action="store_true",
                   help="no pacing: write frames as fast as the host reads (fault tests); device time still "
                        "advances 1/rate per frame")
    g.add_argument("--frames", type=int, default=0, help="exit after this many frames (0: run until SIGINT)")
    g = ap.add_argument_group("demonstrator")
    g.add_argument("--shelf", default="default", choices=sorted(BOARDS),
                   help="which built board to emulate (the emulator's own model of it, not the service's "
                        "config; default %(default)s)")
    g.add_argument("--demo", default="steer-left", choices=sorted(DEMOS),
                   help="built-in demonstration to play (default %(default)s: twin/demos/steer_left_30.csv)")
    g.add_argument("--trajectory", metavar="CSV",
                   help="play this trajectory instead: header t_s,<robot joint names>, degrees, robot convention")
    g.add_argument("--hold-zero", type=float, default=0.0, metavar="S",
                   help="first hold the shelf's zero pose (arms drooping) still for S seconds, e.g. to calibrate")
    g.add_argument("--ramp", type=float, default=1.0, metavar="S",
                   help="after --hold-zero, move smoothly to the trajectory's start in S seconds")
    g.add_argument("--at-end", choices=["loop", "hold"], default="loop",
                   help="when the trajectory ends: replay it after --rest, or hold the last pose (default %(default)s)")
    g.add_argument("--rest", type=float, default=1.0, metavar="S", help="pause between loops (default %(default)s)")
    g.add_argument("--lead-in", type=float, default=0.0, metavar="S",
                   help="stand still at the trajectory's first pose for S seconds before playing it")
    g.add_argument("--return-s", type=float, default=0.0, metavar="S",
                   help="looping: seconds to move back to the first pose (default 0: as long as the trajectory)")
    g = ap.add_argument_group("measurement errors (paper, section 3.2)")
    g.add_argument("--noise-deg", type=float, default=0.5, help="sensor noise std, degrees (default %(default)s)")
    g.add_argument("--vibration-deg", type=float, default=0.3,
                   help="mechanical vibration amplitude, degrees, 8-14 Hz (default %(default)s)")
    g.add_argument("--zero-offset-counts", type=float, default=40.0,
                   help="max calibration offset of the true zero against the nominal, counts (default %(default)s)")
    g.add_argument("--gain-error", type=float, default=0.0,
                   help="max relative gain error per potentiometer, e.g. 0.02 (not fixed by calibrate; default 0)")
    g.add_argument("--dead-spots", type=int, default=0,
                   help="worn spots per mapped potentiometer, in the played range; they read the rail")
    g.add_argument("--dead-spot-width-deg", type=float, default=0.5, help="width of each worn spot (default %(default)s)")
    g = ap.add_argument_group("link faults (probabilities per frame)")
    g.add_argument("--corrupt-rate", type=float, default=0.0, help="one byte flipped after the sync")
    g.add_argument("--malformed-rate", type=float, default=0.0, help="header damaged (version or channel count)")
    g.add_argument("--garbage-rate", type=float, default=0.0, help="burst of line noise before the frame")
    g.add_argument("--drop-rate", type=float, default=0.0, help="frame lost")
    g.add_argument("--vanish-every", type=float, default=0.0, metavar="S",
                   help="unplug the board every S seconds (0: never); it reboots when it comes back")
    g.add_argument("--vanish-for", type=float, default=0.5, metavar="S", help="how long it stays unplugged")
    g.add_argument("--vanish-count", type=int, default=0,
                   help="unplug this many times, every --vanish-frames frames (for --burst runs)")
    g.add_argument("--vanish-frames", type=int, default=1000, help="frames between unplugs with --vanish-count")
    g.add_argument("--drain-settle", type=float, default=0.0, metavar="S",
                   help="--burst unplugs wait until the host has read everything (exact on a pty); with --port, "
                        "also until the queue has read empty for S s (default %(default)s)")
    g.add_argument("--stall-after", type=float, default=0.0, metavar="S",
                   help="after S s of streaming the firmware stalls once for --stall-for s (clock runs on)")
    g.add_argument("--stall-for", type=float, default=0.8, metavar="S", help="length of that stall (default %(default)s)")
    g.add_argument("--reboot-after", type=float, default=0.0, metavar="S",
                   help="after S s of streaming the MCU resets in place once: link up, idle until START")
    g = ap.add_argument_group("scoring")
    g.add_argument("--seed", type=int, default=0, help="seed of every random choice (default %(default)s)")
    g.add_argument("--truth", metavar="CSV", help="write the true robot-convention angles (deg) of every frame here")
    g.add_argument("--manifest", metavar="JSON", help="write the exact injected fault counts here (and at exit)")
    g.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sys.exit(main(ap.parse_args()))
