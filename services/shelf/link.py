"""The host end of the shelf's serial link: open with backoff, read frames, send commands."""
from __future__ import annotations

import errno
import logging
import os
import select
import threading
import time
from typing import Iterator

import serial

from services.shelf import protocol

log = logging.getLogger("tsc.shelf.link")


class Backoff:
    """Exponential retry delay, reset by a success."""

    def __init__(self, first_s: float, max_s: float):
        self.first, self.max, self.delay = first_s, max_s, first_s

    def next(self) -> float:
        d = self.delay
        self.delay = min(self.max, self.delay * 2)
        return d

    def reset(self) -> None:
        self.delay = self.first


class SerialLink:
    """pyserial port of the STM32 board. `frames()` yields decoded frames until the port fails."""

    def __init__(self, port: str, baud: int = 921600):
        self.port, self.baud = port, baud
        self.ser: serial.Serial | None = None
        self.parser = protocol.FrameParser()
        self.bytes_in = 0            # bytes read on this connection
        self.noise = b""             # the first bytes read since the last intact frame (or the connection)

    def open(self) -> None:
        # A pty or USB CDC ignores the baud rate; a real UART bridge needs the firmware's. Exclusive
        # (flock): a second reader would take half the bytes of each frame from us.
        self.ser = serial.Serial(self.port, self.baud, timeout=0.1, write_timeout=1.0, exclusive=True)
        self.ser.reset_input_buffer()  # stale frames from before we came are not news
        self.parser.reset()
        self.bytes_in, self.noise = 0, b""

    def close(self) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            except (OSError, serial.SerialException):
                pass
            self.ser = None

    def send(self, ftype: int, arg: int | None = None) -> None:
        self.ser.write(protocol.command(ftype, arg))

    def read_frames(self) -> list[protocol.Frame]:
        """Whatever frames have arrived (waits up to the port timeout for the first byte).

        Raises serial.SerialException / OSError when the port went away.
        """
        # pyserial opened and configured the port (non-blocking fd); reading it directly is one
        # select + one read per wake-up instead of pyserial's ioctl + select + read per call,
        # which is most of the per-frame syscall cost at 1 kHz.
        fd = self.ser.fd
        ready, _, _ = select.select([fd], [], [], self.ser.timeout)
        if not ready:
            return []
        data = os.read(fd, 4096)  # OSError (EIO) when the device went away
        if not data:
            raise serial.SerialException("device reports readiness to read but returned no data "
                                         "(device disconnected?)")
        self.bytes_in += len(data)
        frames = self.parser.feed(data)
        if frames:
            self.noise = b""
        elif len(self.noise) < 48:   # what a device that is not a shelf sends, for the line that says so
            self.noise += data[:48 - len(self.noise)]
        return frames


def why_port_refused(port: str, e: OSError) -> str | None:
    """One line, the cause and (in brackets) the fix, for a port that exists and will not open (busy,
    forbidden); None for one that is not there (yet: it is waited for) or failed otherwise."""
    code = e.errno
    if code in (errno.EACCES, errno.EPERM):
        return (f"no permission to open {port} ({e}) (this user needs read and write on it: serial ports "
                f"belong to the group dialout, `sudo usermod -aG dialout $USER`, then log in again; "
                f"`ls -l {port}` shows its owner, group and mode)")
    if code in (errno.EBUSY, errno.EAGAIN):   # EBUSY: opened with TIOCEXCL; EAGAIN: another's flock
        return (f"{port} is busy: another process holds it ({e}) (`fuser -v {port}` names it: another shelf "
                f"service, `services.shelf calibrate`, a terminal program or ModemManager; stop it)")
    return None


def why_not_a_shelf(link: SerialLink, seconds: float, nbytes: int) -> str:
    """One line for a device that has sent `nbytes` in `seconds` but not one intact frame."""
    p, head = link.parser, link.noise
    text = head.decode("ascii", "replace")
    sample = (f"text like {text[:40]!r}" if sum(c.isprintable() or c in "\r\n" for c in text) >= 0.9 * len(text)
              else f"bytes like {head[:16].hex(' ')}")
    return (f"the device on {link.port} does not speak the shelf protocol ({nbytes} bytes in {seconds:.0f} s, "
            f"not one intact frame ({p.bad_crc} bad CRC, {p.malformed} malformed, {p.bytes_skipped} bytes skipped "
            f"on this connection); it "
            f"sends {sample}) (is --port the shelf's board? `ls -l /dev/serial/by-id/` names each device; a UART "
            f"bridge needs the firmware's --baud, {link.baud} now)")


def capture(port: str, duration_s: float, rate_hz: int, baud: int = 921600,
            stop: threading.Event | None = None, max_wall_s: float | None = None) -> Iterator[protocol.Frame]:
    """Open the port, start streaming, yield SAMPLES frames spanning duration_s of the board's own
    clock (not ours: a busy host reads late, not less), then stop streaming.

    Gives up after max_wall_s (default: 5 x duration_s, at least 10 s) of wall time, whatever came.
    """
    link = SerialLink(port, baud)
    link.open()
    try:
        link.send(protocol.SET_RATE, rate_hz)
        link.send(protocol.START)
        give_up = time.monotonic() + (max_wall_s if max_wall_s is not None else max(10.0, 5 * duration_s))
        first_us = span_us = None
        while time.monotonic() < give_up and not (stop and stop.is_set()):
            for f in link.read_frames():
                if f.type != protocol.SAMPLES:
                    continue
                if first_us is None:
                    first_us = f.time_us
                span_us = (f.time_us - first_us) % (1 << 32)
                yield f
            if span_us is not None and span_us >= duration_s * 1e6:
                break
        link.send(protocol.STOP)
    finally:
        link.close()
