"""Recordings on disk: where they live, the MCAP layout of a bus recording, its writer and its reader.

The recorder writes through `McapFile`; replay and the offline viewer read through
`read_messages`. Nothing else opens an MCAP of ours, so the layout below is described only here.

Layout of a bus recording (`services.recorder`, like `ros2 bag record -a`):

- one MCAP channel per bus key: `channel.topic` = the key (`tsc/shelf/joints`, `tsc/demo/take-1`),
  `message_encoding` "protobuf", channel metadata `rate_hz` and `reliable` from the registry;
- one schema per protobuf type: encoding "protobuf", data = a FileDescriptorSet, name = the full
  type name (`foxglove.JointStates`, `tsc.ShelfStatus`), so any MCAP tool decodes it;
- per message: `log_time` = receive time (ns, the recorder's wall clock), `publish_time` = the
  publisher's stamp (ns), `sequence` = the publisher's sequence number (u32);
- zstd chunks, flushed by the recorder at least every `--flush-interval` seconds, so a `kill -9`
  loses at most that much: every flushed chunk stays readable;
- metadata records: `tsc.recording` first, before any message (config, git revision, host,
  argv, file index: even a file cut off by `kill -9` says what produced it), and at a clean close
  `tsc.gaps` (missing sequence numbers per key) and `tsc.counts` (`messages_in_file`,
  `messages_total`, `rejected:<key>`, `unregistered:<key>`);
- the recorder writes from one thread in receive order, so file order is log-time order.

Reading: `read_messages` streams records in file order instead of trusting the summary section,
so a file whose recorder was killed (no summary, no footer, a half-written last chunk) still
yields every message of every complete chunk; `ReadStats` says how much was read and why it
stopped. A file that is not an MCAP at all (its first bytes are not MCAP's magic) is not a
truncated recording: `NotMcapError` (`check_mcap` asks before anything is opened). An empty file,
or one cut inside the magic, is a recording killed before its first flush: truncated, not foreign.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, NamedTuple

from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from schemas import topics
from twin.paths import RECORDINGS_DIR  # the one root; re-exported for the services

# ---- where recordings live ---------------------------------------------------------------

def stamped_path(stem_prefix: str = "", suffix: str = ".mcap", under: Path | None = None) -> Path:
    """recordings/<prefix><UTC stamp><suffix>: the default name of a recording or a viewer file."""
    return (under or RECORDINGS_DIR) / f"{stem_prefix}{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}{suffix}"


# ---- layout names --------------------------------------------------------------------------

META_RECORDING = "tsc.recording"   # written first: what produced the file
META_CA = "ca_pem"                 # in META_RECORDING: the deployment's CA certificate (with --tls)
META_GAPS = "tsc.gaps"             # key -> missing sequence numbers (at close)
META_COUNTS = "tsc.counts"         # messages_in_file, messages_total, rejected:<key>, unregistered:<key>
ENCODING = "protobuf"


def schema_data(msg_type) -> bytes:
    """A protobuf type's schema as our MCAP files and the live Foxglove bridge carry it (encoding
    "protobuf", named by the full type name): its FileDescriptorSet, the type's file and every file it
    imports, serialised."""
    return build_file_descriptor_set(msg_type).SerializeToString()


# ---- writing -----------------------------------------------------------------------------

class McapFile:
    """One MCAP file in the layout above; the caller decides what to write and when to flush."""

    def __init__(self, path: Path, chunk_size: int = 1 << 20, library: str = "tsc-twin recorder"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.path, "wb")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name, values)

    def _channel(self, key: str, topic: topics.Topic) -> int:
        ch = self._channels.get(key)
        if ch is None:
            name = topic.schema_name
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = self._writer.register_schema(name, ENCODING, schema_data(topic.msg))
            ch = self._channels[key] = self._writer.register_channel(
                key, ENCODING, sid, metadata={"rate_hz": str(topic.rate_hz or 0), "reliable": str(topic.reliable)})
        return ch

    def write(self, key: str, topic: topics.Topic, payload: bytes, log_time: int, publish_time: int,
              sequence: int) -> None:
        """One already-validated payload of `topic` received on `key`."""
        self._writer.add_message(self._channel(key, topic), log_time=log_time, data=payload,
                                 publish_time=publish_time, sequence=max(sequence, 0) & 0xFFFFFFFF)
        self.messages += 1

    def flush(self) -> None:
        """End the open chunk and push it to the OS: what is flushed survives a kill -9."""
        self._writer.flush()

    def size(self) -> int:
        return self._stream.tell()

    def close(self) -> None:
        self._writer.finish()
        self._stream.close()


# ---- reading -------------------------------------------------------------------------------

class RecordedMessage(NamedTuple):   # a tuple, not a dataclass: one is built for every message read
    key: str            # the channel topic = the bus key it was received on
    schema_name: str    # full protobuf name, e.g. "foxglove.JointStates"
    log_time: int       # ns, when the recorder received it
    publish_time: int   # ns, the publisher's stamp
    sequence: int       # the publisher's sequence number
    data: bytes         # the serialised protobuf payload


@dataclass
class ReadStats:
    path: str
    messages: int = 0
    bytes_read: int = 0
    file_bytes: int = 0
    complete: bool = False          # reached the footer (the recorder finished cleanly)
    error: str = ""                 # why reading stopped early ("" when it did not)
    channels: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    first_log_time: int = 0
    last_log_time: int = 0

    def describe(self) -> str:
        state = "complete" if self.complete else f"INCOMPLETE ({self.error or 'no footer'})"
        return (f"{self.path}: read {self.messages} messages on {len(self.channels)} channels, "
                f"{self.bytes_read}/{self.file_bytes} bytes, {state}")


MAGIC = b"\x89MCAP0\r\n"   # every MCAP file begins (and ends) with these 8 bytes
# what a file given for a recording often is instead: its first bytes, and the kind
OTHER_KINDS = ((b"RRF", "a Rerun recording (.rrd): `rerun FILE` opens it"), (b"#ROSBAG", "a ROS 1 bag"),
               (b"LOGG", "a BLF CAN log"), (b"PK\x03\x04", "a zip archive"), (b"\x89PNG", "a PNG image"),
               (b"SQLite format 3", "an SQLite database (a ROS 2 .db3 bag?)"))


class NotMcapError(ValueError):
    """A file that is not an MCAP at all: its text is one line, `FILE: not an MCAP file (...)`."""


def foreign(head: bytes) -> str:
    """Why a file beginning with `head` is no MCAP, or "" when it may be one (MCAP's magic, or a
    recording cut inside it: empty, or a prefix of the magic)."""
    if MAGIC.startswith(head[:len(MAGIC)]):
        return ""
    kind = next((what for start, what in OTHER_KINDS if head.startswith(start)), None)
    if kind is None:
        text = head[:16].decode("ascii", "replace")
        kind = (f"it begins with text, {text!r}" if text.isprintable() and len(text) >= 4
                else f"it begins with {head[:8].hex(' ')}")
    return f"{kind}; an MCAP file begins with {MAGIC.hex(' ')}"


def check_mcap(path: str | Path) -> None:
    """Raise NotMcapError when the regular file at `path` is not an MCAP (a pipe is not peeked at: it is
    read once, by read_messages, which checks the same)."""
    path = Path(path)
    if path.is_file():
        with open(path, "rb") as f:
            why = foreign(f.read(16))
        if why:
            raise NotMcapError(f"{path}: not an MCAP file ({why})")


class _Counted:
    """A file read front to back, counting bytes: tell() does not work on a pipe (a FIFO)."""

    def __init__(self, f):
        self._f, self.count = f, 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.count += len(data)
        return data


def read_messages(path: str | Path, stats: ReadStats | None = None) -> Iterator[RecordedMessage]:
    """Yield every readable protobuf message in file order; fill `stats` as it goes.

    A truncated or corrupt tail ends the iteration (CRCs are checked), it does not raise:
    `stats.error` says where and why. A file that is not an MCAP at all raises NotMcapError.
    """
    path = Path(path)
    stats = stats if stats is not None else ReadStats(str(path))
    stats.file_bytes = path.stat().st_size if path.is_file() else 0
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    channel_schema: dict[int, int] = {}
    with open(path, "rb") as raw:
        # A pipe cannot tell(): count what it gives instead (a wrapper costs a Python call per read,
        # so a regular file is read directly).
        f = raw if raw.seekable() else _Counted(raw)
        position = raw.tell if raw.seekable() else (lambda: f.count)
        head = f.read(len(MAGIC))
        if why := foreign(head):
            raise NotMcapError(f"{path}: not an MCAP file ({why})")
        if head != MAGIC:   # cut inside the magic: what the reader would have said about it
            stats.error, stats.bytes_read = f"the file ends at byte {len(head)}, inside MCAP's magic", len(head)
            return stats
        records = StreamReader(f, skip_magic=True, validate_crcs=True, record_size_limit=1 << 30).records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception as e:  # a torn or corrupt tail (any of mcap's or zstd's errors): keep what came before
                stats.error = f"{type(e).__name__} at byte {position()}: {e}"[:300]
                break
            if isinstance(rec, Message):
                key = channels.get(rec.channel_id)
                if key is None:
                    continue   # not a protobuf channel of ours
                stats.messages += 1
                stats.channels[key] = stats.channels.get(key, 0) + 1
                stats.first_log_time = stats.first_log_time or rec.log_time
                stats.last_log_time = rec.log_time
                yield RecordedMessage(key, schemas.get(channel_schema[rec.channel_id], ""),
                                      rec.log_time, rec.publish_time, rec.sequence, rec.data)
                continue
            # Every other record (a chunk's message index follows each chunk) marks how far we got.
            stats.bytes_read = position()
            if isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                if rec.message_encoding == ENCODING:
                    channels[rec.id] = rec.topic
                    channel_schema[rec.id] = rec.schema_id
            elif isinstance(rec, Metadata):
                stats.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                stats.complete = True
        stats.bytes_read = position()
    return stats


def scan(path: str | Path) -> ReadStats:
    """Read the whole file once and return its statistics (like `ros2 bag info`)."""
    stats = ReadStats(str(path))
    for _ in read_messages(path, stats):
        pass
    return stats


def recorded_keys(path: str | Path) -> list[str]:
    """The keys a recording holds: from its summary section when it has one (no decompression),
    else (a torn file, a crashed recorder) from reading it through."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.channels:
            return sorted({c.topic for c in summary.channels.values()})
    except (McapError, OSError, ValueError, EOFError):
        pass   # no usable summary: the tolerant reader below reads what there is
    return sorted(scan(path).channels)
