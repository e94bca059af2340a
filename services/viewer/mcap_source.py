"""Messages of an MCAP recording in the recorder's layout, for the offline viewer.

Layout (services/recorder): one channel per key (channel.topic = the key, message_encoding
"protobuf", schema = FileDescriptorSet named by full type name), log_time = receive ns,
publish_time = the publisher's stamp ns, sequence = the publisher's seq.

The file is read linearly (mcap's NonSeekingReader), so a recording cut short by a crash, with no
summary section and a torn last record, still yields every complete message; `truncated` then says
what stopped the read.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader

from services.bus import Meta


@dataclass
class McapSource:
    path: Path
    messages: int = 0
    truncated: str = ""   # empty: the file ended cleanly

    def __iter__(self) -> Iterator[tuple[str, str | None, bytes, Meta]]:
        """(key, schema name, payload, meta) in file order (the recorder writes in receive order)."""
        with open(self.path, "rb") as f:
            reader = NonSeekingReader(f, validate_crcs=True)
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    if channel.message_encoding != "protobuf":
                        continue
                    self.messages += 1
                    yield (channel.topic, schema.name if schema is not None else None, message.data,
                           Meta(channel.topic, message.sequence, message.publish_time, message.log_time))
            except (McapError, EOFError, ValueError, OSError) as e:
                # A torn tail: keep what was read; the caller reports it.
                self.truncated = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
