"""The shelf firmware (firmware/shelf/) against the Python side of the protocol, so the two cannot drift.

The firmware's protocol.c (encoder, CRC, receiver) and shelf.c (what the board does with commands,
its rate and sequence numbers) are built with the host's gcc into a small driver
(firmware/shelf/host/shelf_host.c) that speaks a line script; every frame it emits is parsed by
services/shelf/protocol.py and compared field by field, and every command it is fed is encoded by
protocol.py. Seconds, host gcc only; skipped where there is no gcc.

The last tests run the firmware itself, built for QEMU's netduino2 (STM32F205), with its USART on a
pty: first against protocol.py directly, then under `python -m services.shelf`. They skip where
qemu-system-arm or arm-none-eabi-gcc is missing (`make firmware-qemu` installs both).
"""
from __future__ import annotations

import binascii
import collections
import os
import random
import re
import select
import shutil
import signal
import statistics
import subprocess
import threading
import time
from pathlib import Path

import pytest
import serial

from services.shelf import protocol

ROOT = Path(__file__).resolve().parent.parent
FW = ROOT / "firmware" / "shelf"
CHANNELS = 20  # the default shelf (twin/shelves/default.json)


# ---- the host build: protocol.c and shelf.c behind a line script ----------------------------------

@pytest.fixture(scope="module")
def driver(tmp_path_factory):
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("no gcc on this machine: the firmware's protocol code cannot be built for the host")
    exe = tmp_path_factory.mktemp("fw") / "shelf_host"
    # The sources are named here rather than through firmware/shelf/Makefile so the test needs no make.
    subprocess.run([gcc, "-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", f"-I{FW}",
                    str(FW / "host" / "shelf_host.c"), str(FW / "shelf.c"), str(FW / "protocol.c"),
                    "-o", str(exe)], check=True, capture_output=True, text=True)
    return Driver(exe)


class Driver:
    """Runs one script through a fresh board (power-up state) and returns its reply lines."""

    def __init__(self, exe: Path):
        self.exe = exe

    def run(self, *lines: str) -> list[str]:
        p = subprocess.run([str(self.exe)], input="\n".join(lines) + "\n", capture_output=True, text=True,
                           timeout=30, check=True)
        return p.stdout.splitlines()

    def frames(self, *lines: str) -> list[bytes]:
        """The frames the board sent ("tx" lines), in order."""
        return [bytes.fromhex(ln.split()[1]) for ln in self.run(*lines) if ln.startswith("tx ")]


def rx(data: bytes, now_us: int = 0) -> str:
    return f"rx {now_us} {data.hex()}"


def parse_all(data: bytes) -> tuple[list[protocol.Frame], protocol.FrameParser]:
    p = protocol.FrameParser()
    return p.feed(data), p


KNOWN_SAMPLES = [  # (seq, time_us, counts): edges of every field
    (0, 0, [0]),
    (1, 5000, [4095, 0, 2048]),
    (65535, 0xFFFFFFFF, [4095] * CHANNELS),
    (0x1234, 0x89ABCDEF, list(range(0, 4096, 205))[:CHANNELS]),
    (0xAA55, 0x55AA55AA, [0xAA, 0x55, 0xAA5, 0x55A] * 5),  # sync bytes inside the fields
    (42, 123456789, [0x0A0D, 0x0D0A, 1, 2, 3][:4] + [0x0FFF] * 16),  # CR/LF bytes: no cooking
]


# ---- the checksum and the encoder ----------------------------------------------------------------

def test_crc_is_the_pythons(driver):
    rng = random.Random(0)
    blobs = [b"123456789", b"", b"\x00", b"\xff" * 51] + [rng.randbytes(rng.randrange(1, 60)) for _ in range(200)]
    out = driver.run(*(f"crc {b.hex()}" for b in blobs))
    assert out[0] == "crc 29b1"  # CRC-16/CCITT-FALSE's check value, as PROTOCOL.md gives it
    assert [int(ln.split()[1], 16) for ln in out] == [binascii.crc_hqx(b, 0xFFFF) for b in blobs]


def test_samples_frames_round_trip(driver):
    out = driver.run(*(f"frame 1 {s} {t} {' '.join(map(str, v))}" for s, t, v in KNOWN_SAMPLES))
    stream = b""
    for line, (seq, t, counts) in zip(out, KNOWN_SAMPLES, strict=True):
        raw = bytes.fromhex(line.split()[1])
        assert raw == protocol.samples(seq, t, counts), "the C encoder and protocol.encode disagree"
        assert len(raw) == protocol.frame_len(len(counts))
        (f,), p = parse_all(raw)
        assert (f.type, f.seq, f.time_us, list(f.values)) == (protocol.SAMPLES, seq, t, counts)
        assert raw[2] == protocol.VERSION
        assert int.from_bytes(raw[-2:], "big") == protocol.crc16(raw[2:-2])  # big-endian, over version..values
        stream += raw
    got, p = parse_all(stream)  # back to back, as on the wire
    assert [(f.seq, f.time_us, list(f.values)) for f in got] == [(s, t, v) for s, t, v in KNOWN_SAMPLES]
    assert (p.good, p.bad_crc, p.malformed, p.bytes_skipped) == (len(KNOWN_SAMPLES), 0, 0, 0)


def test_encoder_refuses_more_than_20_values(driver):
    (line,) = driver.run("frame 1 0 0 " + " ".join(["7"] * 21))
    assert line.split()[1:] == [], "a frame carries at most 20 values: shelf_encode must write nothing"


def test_every_damaged_byte_is_rejected_and_the_next_frame_kept(driver):
    """One C frame, each byte in turn flipped three ways: the Python receiver must never accept it, and
    must still find the intact C frame right behind it."""
    (a,) = driver.run(f"frame 1 7 70000 {' '.join(str(100 + 3 * i) for i in range(CHANNELS))}")
    (b,) = driver.run("frame 1 8 75000 " + " ".join(["4000"] * CHANNELS))
    damaged_src, intact = bytes.fromhex(a.split()[1]), bytes.fromhex(b.split()[1])
    for pos in range(len(damaged_src)):
        for mask in (0x01, 0x80, 0xFF):
            damaged = bytearray(damaged_src)
            damaged[pos] ^= mask
            got, p = parse_all(bytes(damaged) + intact)
            assert [f.seq for f in got] == [8], f"byte {pos} ^ {mask:#04x}: got {got}"
            if pos >= 2:  # past the sync: a candidate that must be refused, and counted once
                assert p.bad_crc + p.malformed == 1, (pos, mask, vars(p))


# ---- the board: commands and their answers, the rate, the sequence ---------------------------------

def acks(frames: list[bytes]) -> list[tuple[int, ...]]:
    got, p = parse_all(b"".join(frames))
    assert (p.bad_crc, p.malformed, p.bytes_skipped) == (0, 0, 0)
    assert all(f.type == protocol.ACK and len(f.values) == 2 for f in got), got
    return [tuple(f.values) for f in got]


def state(driver_out: list[str]) -> list[tuple[int, ...]]:
    return [tuple(int(x) for x in ln.split()[1:]) for ln in driver_out if ln.startswith("state ")]


def test_power_up_idle_at_200_hz(driver):
    assert state(driver.run("state")) == [(0, 200, 5000, 0, 0)]  # not streaming, 200 Hz, seq 0
    assert driver.run("due 0 2000000") == ["due 0 0 0"], "it must stay idle until START"


def test_commands_are_answered_as_the_emulator_does(driver):
    cmd = protocol.command
    out = driver.run(
        rx(cmd(protocol.SET_RATE, 1000)), "state",
        rx(cmd(protocol.START)), "state",
        rx(cmd(protocol.SET_RATE, 0)), rx(cmd(protocol.SET_RATE, 1001)), "state",
        rx(protocol.encode(protocol.SET_RATE, 0, 0, ())), "state",   # SET_RATE without its value
        rx(cmd(protocol.START)), "state",                             # again while streaming
        rx(cmd(protocol.STOP)), "state",
        rx(cmd(protocol.SET_RATE, 1)), "state")
    frames = [bytes.fromhex(ln.split()[1]) for ln in out if ln.startswith("tx ")]
    assert acks(frames) == [(0x83, 0), (0x81, 0), (0x83, 1), (0x83, 1), (0x83, 1), (0x81, 0), (0x82, 0), (0x83, 0)]
    assert all(f[2] == protocol.VERSION for f in frames)  # every answer names the protocol version, 1
    assert [s[:3] for s in state(out)] == [(0, 1000, 1000), (1, 1000, 1000), (1, 1000, 1000), (1, 1000, 1000),
                                           (1, 1000, 1000), (0, 1000, 1000), (0, 1, 1000000)]


def test_damaged_or_foreign_frames_get_no_answer(driver):
    start = protocol.command(protocol.START)
    for pos in range(2, len(start)):
        bad = bytearray(start)
        bad[pos] ^= 0x10
        out = driver.run(rx(bytes(bad)), "state")
        assert not any(ln.startswith("tx ") for ln in out) and state(out)[0][0] == 0, f"byte {pos} damaged"
    out = driver.run(rx(protocol.encode(0x85, 0, 0, ())),              # no such command
                     rx(protocol.samples(0, 0, [1, 2, 3])),            # a board's frame echoed back
                     rx(protocol.encode(protocol.ACK, 0, 0, (0x81, 0))),
                     rx(protocol.version_info(0, 0, "a host's echo 1", 20, 1000)), "state")
    assert not any(ln.startswith("tx ") for ln in out) and state(out)[0][0] == 0


def version_answers(frames: list[bytes]) -> list[tuple[protocol.Frame, protocol.VersionInfo]]:
    got, p = parse_all(b"".join(frames))
    assert (p.bad_crc, p.malformed, p.bytes_skipped) == (0, 0, 0), "protocol.py must not count VERSION as malformed"
    return [(f, protocol.decode_version(f.values)) for f in got if f.type == protocol.VERSION_INFO]


def fw_define(name: str) -> str:
    m = re.search(rf'^#define {name} "([^"]*)"', (FW / "shelf.h").read_text(), re.M)
    assert m, f"firmware/shelf/shelf.h defines no {name}"
    return m.group(1)


def test_get_version_is_answered_with_the_firmwares_version(driver):
    """A Python-encoded GET_VERSION into the C board: one VERSION frame (no ACK), which protocol.py decodes
    to SHELF_FW_NAME SHELF_FW_VERSION, protocol 1, 20 channels, 1000 Hz; idle or streaming, nothing changes."""
    get = protocol.command(protocol.GET_VERSION)
    out = driver.run(rx(get, 1234), "state", rx(protocol.command(protocol.START), 2000), "sample 2000 1 2 3",
                     rx(get, 3000), "state")
    frames = [bytes.fromhex(ln.split()[1]) for ln in out if ln.startswith("tx ")]
    answers = version_answers(frames)
    assert [(f.seq, f.time_us) for f, _ in answers] == [(0, 1234), (1, 3000)]  # seq of the next SAMPLES, clock now
    expected = f"{fw_define('SHELF_FW_NAME')} {fw_define('SHELF_FW_VERSION')}"
    assert protocol.VERSION_QUERY_SINCE.rpartition(" ")[0] == fw_define("SHELF_FW_NAME")  # doctor's words for older
    for f, v in answers:
        assert (v.firmware, v.protocol, v.channels, v.max_rate_hz) == (expected, protocol.VERSION, CHANNELS,
                                                                        protocol.MAX_RATE_HZ), v
        assert f.values[:3] == (1, CHANNELS, 1000)
    assert [frames[0], frames[-1]] == [protocol.version_info(0, 1234, expected, CHANNELS, 1000),
                                       protocol.version_info(1, 3000, expected, CHANNELS, 1000)]  # byte for byte
    assert [s[:2] for s in state(out)] == [(0, 200), (1, 200)], "GET_VERSION must change nothing"
    got, _ = parse_all(b"".join(frames))
    assert [f.type for f in got] == [protocol.VERSION_INFO, protocol.ACK, protocol.SAMPLES, protocol.VERSION_INFO]


def test_get_version_says_the_builds_channel_count(tmp_path):
    """CHANNELS=3 (the planar shelf's build): its VERSION says 3 channels."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("no gcc on this machine")
    exe = tmp_path / "shelf_host_3ch"
    subprocess.run([gcc, "-std=c11", "-O2", "-Wall", "-Wextra", "-Werror", "-DSHELF_CHANNELS=3", f"-I{FW}",
                    str(FW / "host" / "shelf_host.c"), str(FW / "shelf.c"), str(FW / "protocol.c"),
                    "-o", str(exe)], check=True, capture_output=True, text=True)
    ((_, v),) = version_answers(Driver(exe).frames(rx(protocol.command(protocol.GET_VERSION))))
    assert v.channels == 3 and v.max_rate_hz == 1000


def test_commands_found_after_garbage_and_across_reads(driver):
    start, rate = protocol.command(protocol.START), protocol.command(protocol.SET_RATE, 500)
    truncated = protocol.command(protocol.SET_RATE, 999)[:9]           # a host that died mid-write
    stream = b"\x00\xaa\x13\xaa" + truncated + rate + b"\xaa" + start
    lines = [rx(stream[i:i + 1], i) for i in range(len(stream))] + ["state"]  # one byte per read
    out = driver.run(*lines)
    frames = [bytes.fromhex(ln.split()[1]) for ln in out if ln.startswith("tx ")]
    assert acks(frames) == [(0x83, 0), (0x81, 0)]
    assert state(out)[0][:2] == (1, 500)


@pytest.mark.parametrize("hz", [1, 7, 200, 333, 1000])
def test_rate_over_one_second(driver, hz):
    t0 = 3_000_000
    period = round(1e6 / hz)
    (due,) = [ln for ln in driver.run(rx(protocol.command(protocol.SET_RATE, hz)), rx(protocol.command(protocol.START), t0),
                                      f"due {t0} {t0 + 999_999}") if ln.startswith("due ")]
    count, first, last = map(int, due.split()[1:])
    assert count == -(-1_000_000 // period) and first == t0 and last == t0 + (count - 1) * period


def test_rate_across_the_clock_wrap(driver):
    t0 = (1 << 32) - 400_000  # the u32 device clock wraps 0.4 s into the second
    (due,) = [ln for ln in driver.run(rx(protocol.command(protocol.SET_RATE, 1000)),
                                      rx(protocol.command(protocol.START), t0), f"due {t0} {t0 + 999_999}")
              if ln.startswith("due ")]
    assert due.split()[1] == "1000"


def test_board_samples_frames_parse_in_sequence(driver):
    counts = [[(17 * k + 5 * i) % 4096 for i in range(CHANNELS)] for k in range(5)]
    lines = [rx(protocol.command(protocol.START))]
    lines += [f"sample {1000 + 5000 * k} {' '.join(map(str, c))}" for k, c in enumerate(counts)]
    got, p = parse_all(b"".join(driver.frames(*lines)))
    samples = [f for f in got if f.type == protocol.SAMPLES]
    assert [(f.seq, f.time_us, list(f.values)) for f in samples] == \
        [(k, 1000 + 5000 * k, c) for k, c in enumerate(counts)]
    assert (p.bad_crc, p.malformed, p.bytes_skipped) == (0, 0, 0)


# ---- the firmware itself, in QEMU -----------------------------------------------------------------

QEMU = shutil.which("qemu-system-arm")
ARM_GCC = shutil.which("arm-none-eabi-gcc")
needs_qemu = pytest.mark.skipif(QEMU is None or ARM_GCC is None or shutil.which("make") is None,
                                reason="needs qemu-system-arm, arm-none-eabi-gcc and make (make firmware-qemu)")
PTY = re.compile(r"char device redirected to (/dev/pts/\d+) \(label serial2\)")


@pytest.fixture(scope="module")
def qemu_elf(tmp_path_factory):
    build = tmp_path_factory.mktemp("fw-qemu")
    subprocess.run(["make", "-s", "-C", str(FW), "qemu", f"BUILD={build}"], check=True, capture_output=True,
                   text=True, timeout=120)
    return build / "netduino2-qemu" / "shelf.elf"


@pytest.fixture
def board(qemu_elf, tmp_path):
    """A freshly powered-up netduino2 running the firmware; its USART3 on a pty (the path)."""
    log = open(tmp_path / "qemu.log", "w+")
    # USART1 and USART2 go nowhere; the third -serial is USART3, the Nucleo's ST-LINK port.
    proc = subprocess.Popen([QEMU, "-M", "netduino2", "-nographic", "-monitor", "none",
                             "-serial", "null", "-serial", "null", "-serial", "pty", "-kernel", str(qemu_elf)],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            log.seek(0)
            m = PTY.search(log.read())
            if m:
                break
            assert proc.poll() is None and time.monotonic() < deadline, f"QEMU gave no pty:\n{log.read()}"
            time.sleep(0.05)
        yield m.group(1)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)
        log.close()


def most_common(xs):
    return collections.Counter(xs).most_common(1)[0][0]


class Port:
    """The host end of the board's pty: send commands, collect what it says."""

    def __init__(self, path: str):
        self.ser = serial.Serial(path, 921600, timeout=0)
        self.parser = protocol.FrameParser()
        self.frames: list[tuple[float, protocol.Frame]] = []

    def read_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if select.select([self.ser.fd], [], [], left)[0]:
                now = time.monotonic()
                self.frames += [(now, f) for f in self.parser.feed(os.read(self.ser.fd, 65536))]

    def wait_ack(self, command: int, timeout: float = 10.0) -> tuple[int, ...]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for _, f in self.frames:
                if f.type == protocol.ACK and f.values[0] == command:
                    self.frames.remove((_, f))
                    return tuple(f.values)
            self.read_for(0.05)
        raise AssertionError(f"no ACK of {command:#x} in {timeout} s; got {self.frames[-5:]}")

    def wait_version(self, timeout: float = 10.0) -> protocol.VersionInfo:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for item in self.frames:
                if item[1].type == protocol.VERSION_INFO:
                    self.frames.remove(item)
                    return protocol.decode_version(item[1].values)
            self.read_for(0.05)
        raise AssertionError(f"no VERSION in {timeout} s; got {self.frames[-5:]}")

    def samples(self) -> list[protocol.Frame]:
        return [f for _, f in self.frames if f.type == protocol.SAMPLES]

    def send(self, ftype: int, arg: int | None = None) -> None:
        self.ser.write(protocol.command(ftype, arg))


@needs_qemu
def test_qemu_firmware_speaks_the_protocol(board):
    port = Port(board)
    try:
        port.read_for(0.5)
        assert port.frames == [], "the board must be idle after power-up"
        port.send(protocol.GET_VERSION)   # the running image's own answer
        v = port.wait_version()
        assert (v.name, v.protocol, v.channels, v.max_rate_hz) == ("tsc-twin shelf firmware", 1, CHANNELS, 1000), v
        assert v.version == fw_define("SHELF_FW_VERSION")
        port.send(protocol.SET_RATE, 1001)
        assert port.wait_ack(protocol.SET_RATE) == (0x83, 1)   # out of range: refused
        port.send(protocol.SET_RATE, 1000)
        assert port.wait_ack(protocol.SET_RATE) == (0x83, 0)
        port.send(protocol.START)
        assert port.wait_ack(protocol.START) == (0x81, 0)
        port.read_for(2.0)
        port.send(protocol.STOP)
        assert port.wait_ack(protocol.STOP) == (0x82, 0)
        n_stopped = len(port.samples())
        port.read_for(0.5)
        s = port.samples()
        assert len(s) == n_stopped, "frames after STOP's ACK"
        assert (port.parser.bad_crc, port.parser.malformed, port.parser.bytes_skipped) == (0, 0, 0)
        assert len(s) > 200, f"{len(s)} frames in ~2 s at 1 kHz"
        assert all(len(f.values) == CHANNELS and max(f.values) <= 4095 for f in s)
        assert [f.seq for f in s] == list(range(len(s))), "seq from 0 at power-up, +1 per frame, no gaps"
        # A frame is stamped when its scan starts. On the board that is within microseconds of the
        # schedule; in QEMU the spinning vCPU is stalled by a busy host now and then for milliseconds
        # (the firmware stamps the late start as late, and restarts its schedule after a stall longer
        # than a period). So here: the usual step is exactly 1 ms, and never faster on average.
        dt = [(b.time_us - a.time_us) % (1 << 32) for a, b in zip(s, s[1:])]
        assert most_common(dt) == 1000 and statistics.mean(dt) > 999 and all(0 < d < 1_000_000 for d in dt), dt[:50]
        # QEMU's A/D answers each conversion with its previous result + 7 (mod 4096). Channels 0-14 are
        # ADC1's, 15-19 ADC3's: each A/D's values, frame after frame, must step by exactly 7, i.e.
        # every conversion landed once, in sequence order, in its channel's place.
        for chans in (slice(0, 15), slice(15, 20)):
            seen = [v for f in s for v in f.values[chans]]
            assert seen[0] == 7 and all((b - a) % 4096 == 7 for a, b in zip(seen, seen[1:]))
    finally:
        port.ser.close()


@needs_qemu
def test_qemu_firmware_feeds_the_shelf_service(board, tmp_path, start_service, bus):
    status, raw = [], []
    lock = threading.Lock()

    def keep(into):
        def add(msg, _):
            with lock:
                into.append(msg)
        return add

    bus.subscribe("tsc/shelf/status", keep(status))
    bus.subscribe("tsc/shelf/raw", keep(raw))
    svc = start_service("services.shelf", "--port", board, "--rate", "500", "--calibration-dir", str(tmp_path / "cal"),
                        "--demo-dir", str(tmp_path / "demos"))
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        with lock:
            if status and status[-1].frames_good >= 1000:
                break
        assert svc.proc.poll() is None, svc.output()[-3000:]
        time.sleep(0.1)
    with lock:
        st, frames = status[-1], list(raw)
    assert st.frames_good >= 1000, f"last status {st}\n{svc.output()[-2000:]}"
    assert (st.frames_bad_crc, st.frames_malformed, st.bytes_skipped, st.gaps) == (0, 0, 0, 0), st
    assert st.connected and st.shelf_id == "default"
    dt = [b.device_time_us - a.device_time_us for a, b in zip(frames, frames[1:])]
    assert most_common(dt) == 2000, "the service's SET_RATE 500 reached the board"
