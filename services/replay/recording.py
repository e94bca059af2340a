"""Reading recordings back: MCAP files written by the recorder, whole or cut off.

The reader streams records in file order instead of trusting the summary section, so a file
whose recorder was killed (no summary, a half-written last chunk) still yields every complete
chunk; `ReadStats` says how much was read and why it stopped. The recorder writes from one
thread, so file order is log-time order.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader


@dataclass(frozen=True)
class RecordedMessage:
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
    error: str = ""                 # why reading stopped early
    channels: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    first_log_time: int = 0
    last_log_time: int = 0

    def describe(self) -> str:
        state = "complete" if self.complete else f"INCOMPLETE ({self.error or 'no footer'})"
        return (f"{self.path}: read {self.messages} messages on {len(self.channels)} channels, "
                f"{self.bytes_read}/{self.file_bytes} bytes, {state}")


def read_messages(path: str | Path, stats: ReadStats | None = None) -> Iterator[RecordedMessage]:
    """Yield every readable message in file order; fill `stats` as it goes."""
    path = Path(path)
    stats = stats if stats is not None else ReadStats(str(path))
    stats.file_bytes = path.stat().st_size
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    channel_schema: dict[int, int] = {}
    with open(path, "rb") as f:
        reader = StreamReader(f, record_size_limit=1 << 30)
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                break
            except Exception as e:  # truncated or corrupt tail: keep what came before
                stats.error = f"{type(e).__name__} at byte {f.tell()}: {e}"[:300]
                break
            stats.bytes_read = f.tell()
            if isinstance(rec, Message):
                key = channels.get(rec.channel_id)
                if key is None:
                    continue
                stats.messages += 1
                stats.channels[key] = stats.channels.get(key, 0) + 1
                stats.first_log_time = stats.first_log_time or rec.log_time
                stats.last_log_time = rec.log_time
                yield RecordedMessage(key, schemas.get(channel_schema.get(rec.channel_id, 0), ""),
                                      rec.log_time, rec.publish_time, rec.sequence, rec.data)
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec.name
            elif isinstance(rec, Channel):
                channels[rec.id] = rec.topic
                channel_schema[rec.id] = rec.schema_id
            elif isinstance(rec, Metadata):
                stats.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                stats.complete = True
            elif isinstance(rec, DataEnd):
                pass
    return stats


def scan(path: str | Path) -> ReadStats:
    """Read the whole file once and return its statistics (like `ros2 bag info`)."""
    stats = ReadStats(str(path))
    for _ in read_messages(path, stats):
        pass
    return stats
