"""The STM32 shelf wire protocol (documented in services/shelf/PROTOCOL.md).

One frame layout both ways, little-endian:

    AA 55 | ver u8 | type u8 | seq u16 | time_us u32 | n u8 | n x u16 values | crc16 (big-endian)

CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; the standard library's `binascii.crc_hqx`) over
ver..values. Device -> host: SAMPLES (values = 12-bit A/D counts, one per channel), ACK and
VERSION_INFO (the answer to GET_VERSION: protocol version, channels, highest rate, firmware text).
Host -> device: START, STOP, SET_RATE (values[0] = Hz), GET_VERSION.

`FrameParser` is the receiver: it finds frames in an arbitrary byte stream, rejects bad CRCs and
malformed headers, and resynchronises after garbage within one frame length (53 bytes at most)
of the next intact sync. Its accounting is exact, so a test can compare it with what an emulator
injected: bytes that belong to no candidate frame are `bytes_skipped`; a rejected candidate is one
`bad_crc` or `malformed`; a second failing candidate that starts inside a rejected one is the same
damaged frame, not another (`false_syncs`).
"""
from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass

from twin.shelf_model import COUNT_MAX, MAX_CHANNELS  # the board's A/D full scale and channel count

SYNC = b"\xaa\x55"
VERSION = 1
HEADER = struct.Struct("<2sBBHIB")  # sync, version, type, seq, time_us, n
HEADER_LEN = HEADER.size            # 11
CRC_LEN = 2
MAX_FRAME_LEN = HEADER_LEN + 2 * MAX_CHANNELS + CRC_LEN  # 53

# frame types
SAMPLES = 0x01
ACK = 0x02
VERSION_INFO = 0x03   # "VERSION" on the wire page; VERSION above is the header's protocol version
START = 0x81
STOP = 0x82
SET_RATE = 0x83
GET_VERSION = 0x84
TYPES = {SAMPLES: "SAMPLES", ACK: "ACK", VERSION_INFO: "VERSION", START: "START", STOP: "STOP",
         SET_RATE: "SET_RATE", GET_VERSION: "GET_VERSION"}

# VERSION's values: [protocol version, channels, highest rate in Hz, text...], the text (UTF-8,
# "<firmware name> <version>") packed two bytes per value, first byte low, a 0 byte padding an odd length.
VERSION_FIXED = 3
VERSION_QUERY_SINCE = "tsc-twin shelf firmware 1.1.0"  # the first to answer GET_VERSION (older: no answer)
VERSION_TEXT_MAX = 2 * (MAX_CHANNELS - VERSION_FIXED)  # 34 bytes

DEFAULT_RATE_HZ = 200
MAX_RATE_HZ = 1000


def frame_len(n: int) -> int:
    return HEADER_LEN + 2 * n + CRC_LEN


def crc16(data: bytes) -> int:
    return binascii.crc_hqx(data, 0xFFFF)


def encode(ftype: int, seq: int, time_us: int, values: list[int] | tuple[int, ...] = ()) -> bytes:
    n = len(values)
    if n > MAX_CHANNELS:
        raise ValueError(f"{n} values; a frame carries at most {MAX_CHANNELS}")
    body = HEADER.pack(SYNC, VERSION, ftype, seq & 0xFFFF, time_us & 0xFFFFFFFF, n)
    body += struct.pack(f"<{n}H", *values)
    return body + struct.pack(">H", crc16(body[2:]))


def samples(seq: int, time_us: int, counts) -> bytes:
    return encode(SAMPLES, seq, time_us, [int(c) for c in counts])


def command(ftype: int, arg: int | None = None) -> bytes:
    return encode(ftype, 0, 0, () if arg is None else (arg,))


@dataclass(frozen=True)
class Frame:
    type: int
    seq: int
    time_us: int
    values: tuple[int, ...]


@dataclass(frozen=True)
class VersionInfo:
    """What a VERSION frame says of the device."""
    firmware: str       # "<name> <version>", e.g. "tsc-twin shelf emulator 1.1.0"
    protocol: int
    channels: int
    max_rate_hz: int

    @property
    def name(self) -> str:
        return self.firmware.rpartition(" ")[0] or self.firmware

    @property
    def version(self) -> str:
        return self.firmware.rpartition(" ")[2] if " " in self.firmware else ""


def version_info(seq: int, time_us: int, firmware: str, channels: int, max_rate_hz: int,
                 protocol_version: int = VERSION) -> bytes:
    """The VERSION frame a device sends in answer to GET_VERSION (seq and clock as they stand, as in an ACK)."""
    text = firmware.encode("utf-8")
    if not text or len(text) > VERSION_TEXT_MAX or 0 in text:
        raise ValueError(f"firmware text {firmware!r}: 1..{VERSION_TEXT_MAX} UTF-8 bytes, no NUL")
    if not 1 <= channels <= MAX_CHANNELS or not 1 <= max_rate_hz <= 0xFFFF:
        raise ValueError(f"channels {channels} (1..{MAX_CHANNELS}), max rate {max_rate_hz} Hz (1..65535)")
    if len(text) % 2:
        text += b"\0"
    words = struct.unpack(f"<{len(text) // 2}H", text)
    return encode(VERSION_INFO, seq, time_us, (protocol_version, channels, max_rate_hz, *words))


def decode_version(values: tuple[int, ...] | list[int]) -> VersionInfo:
    """A VERSION frame's values -> VersionInfo; ValueError for values no device should send."""
    if len(values) <= VERSION_FIXED:
        raise ValueError(f"VERSION with {len(values)} values: at least {VERSION_FIXED + 1} (the text is not empty)")
    proto, channels, max_rate = values[:VERSION_FIXED]
    if not 1 <= channels <= MAX_CHANNELS or max_rate == 0:
        raise ValueError(f"VERSION says {channels} channels (1..{MAX_CHANNELS}), max rate {max_rate} Hz")
    text = struct.pack(f"<{len(values) - VERSION_FIXED}H", *values[VERSION_FIXED:])
    if text.endswith(b"\0"):
        text = text[:-1]     # an odd length's padding
    if not text or 0 in text:
        raise ValueError("VERSION text is empty or has a NUL inside")
    return VersionInfo(text.decode("utf-8"), proto, channels, max_rate)  # UnicodeDecodeError is a ValueError


class FrameParser:
    """Incremental receiver: feed() bytes, get intact frames; counters say what was rejected."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.good = 0
        self.bad_crc = 0
        self.malformed = 0
        self.bytes_skipped = 0
        self.false_syncs = 0
        # Stream offset up to which bytes belong to an already rejected candidate: they are not
        # "skipped garbage", and a failing candidate starting there is not a second bad frame.
        self._bad_until = 0
        self._offset = 0  # stream offset of buf[0]

    def reset(self) -> None:
        """Forget a partial frame (the port was closed and reopened)."""
        self._discard(len(self.buf))
        self._bad_until = self._offset

    def _discard(self, n: int) -> None:
        # Count as skipped only the discarded bytes that lie beyond a rejected candidate's span.
        start, end = self._offset, self._offset + n
        self.bytes_skipped += max(0, end - max(start, self._bad_until))
        del self.buf[:n]
        self._offset = end

    def _reject(self, span: int, kind: str) -> None:
        if self._offset < self._bad_until:
            self.false_syncs += 1
        elif kind == "crc":
            self.bad_crc += 1
        else:
            self.malformed += 1
        self._bad_until = max(self._bad_until, self._offset + span)
        # Drop only the first sync byte: an intact frame may start inside a truncated one.
        self._consume(1)

    def _consume(self, n: int) -> None:
        del self.buf[:n]
        self._offset += n

    def feed(self, data: bytes) -> list[Frame]:
        self.buf += data
        out: list[Frame] = []
        buf = self.buf
        while True:
            i = buf.find(SYNC)
            if i < 0:
                # Keep a trailing first sync byte: its partner may be in the next chunk.
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                self._discard(len(buf) - keep)
                return out
            if i:
                self._discard(i)
            if len(buf) < HEADER_LEN:
                return out
            _, ver, ftype, seq, time_us, n = HEADER.unpack_from(buf)
            if n > MAX_CHANNELS:
                # The length cannot be trusted: the candidate is only its header.
                self._reject(HEADER_LEN, "malformed")
                continue
            if ver != VERSION or ftype not in TYPES:
                self._reject(frame_len(n), "malformed")
                continue
            flen = frame_len(n)
            if len(buf) < flen:
                return out
            (crc,) = struct.unpack_from(">H", buf, flen - CRC_LEN)
            if crc != crc16(bytes(buf[2:flen - CRC_LEN])):
                self._reject(flen, "crc")
                continue
            values = struct.unpack_from(f"<{n}H", buf, HEADER_LEN)
            if ftype == SAMPLES and (n == 0 or max(values) > COUNT_MAX):
                # Intact but impossible: a firmware bug, not line noise.
                self._reject(flen, "malformed")
                continue
            if ftype == VERSION_INFO and not _version_ok(values):
                self._reject(flen, "malformed")
                continue
            self.good += 1
            self._consume(flen)
            self._bad_until = self._offset  # whatever was damaged before ends here
            out.append(Frame(ftype, seq, time_us, values))


def _version_ok(values: tuple[int, ...]) -> bool:
    try:
        decode_version(values)
    except ValueError:
        return False
    return True
