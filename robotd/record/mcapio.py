"""MCAP files: a writer that bounds what a crash can lose, and a reader that reads what survived.

``ChunkedWriter`` closes the open chunk at least every ``flush_interval``
seconds (and at ``chunk_size`` bytes), then flushes and fsyncs, so a
``kill -9`` or a power cut loses at most the last interval: every chunk before
it is complete on disk. Such a file has no summary or footer; ``read_messages``
walks its records in order (no seeking) and stops cleanly at the torn chunk.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from robotd.record import schemas

log = logging.getLogger("robotd.record")

PROFILE = ""  # not a ROS profile: JSON channels with jsonschema schemas


class ChunkedWriter:
    """Writes JSON messages to an MCAP file, one channel per topic, registered on first use."""

    def __init__(
        self,
        path: str | Path,
        flush_interval: float = 1.0,
        chunk_size: int = 1 << 20,
        compression: str = "zstd",
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        self._w.start(profile=PROFILE, library="robotd")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.flush_interval = flush_interval
        self.fsync = fsync
        self._last_flush = time.monotonic()
        self.counts: dict[str, int] = {}
        self.bytes_in = 0
        self.closed = False

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name = schemas.schema_name(topic)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._w.register_schema(name=name, encoding="jsonschema", data=schemas.schema_bytes(topic))
                self._schemas[name] = sid
            cid = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        return cid

    def write(self, topic: str, log_time_ns: int, payload: bytes, publish_time_ns: int | None = None) -> None:
        """``log_time``: when the recorder received it; ``publish_time``: the message's own stamp."""
        cid = self._channel(topic)
        t = max(0, int(log_time_ns))
        pt = t if publish_time_ns is None else max(0, int(publish_time_ns))
        self._w.add_message(channel_id=cid, log_time=t, data=payload, publish_time=pt, sequence=self.counts.get(topic, 0))
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.bytes_in += len(payload)
        self.maybe_flush()

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()

    def flush(self) -> None:
        self._w.flush()  # closes the chunk in progress and flushes the stream
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._w.finish()  # summary, index and footer: seekable and fast to open
        finally:
            self._fh.close()


@dataclass
class RecordedMessage:
    topic: str
    schema: str
    log_time: int  # ns, when the recorder received it
    publish_time: int  # ns, the message's own stamp
    data: bytes

    def json(self) -> Any:
        return json.loads(self.data)


@dataclass
class ReadReport:
    """What ``read_messages`` found: complete or torn, and how many messages it gave."""

    complete: bool = False  # the footer was reached
    truncated: bool = False  # the file ended inside a record (a crash while writing)
    messages: int = 0
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    error: str | None = None


def read_messages(path: str | Path, report: ReadReport | None = None, topics: set[str] | None = None) -> Iterator[RecordedMessage]:
    """Every message in file order, reading without the summary (so crashed files work).

    Stops at the first torn or unreadable record, noting it in ``report``;
    messages in complete chunks before it are all delivered.
    """
    rep = report if report is not None else ReadReport()
    schemas_by_id: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, validate_crcs=True)
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                rep.complete = True
                return
            except Exception as e:
                # EndOfFile (an McapError) is the torn last chunk; a record cut inside its
                # length fields surfaces as struct.error; anything else is damage.
                rep.truncated = True
                rep.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                log.info("%s: stopped reading at a damaged or unfinished record (%s)", path, rep.error)
                return
            if isinstance(rec, Schema):
                schemas_by_id[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                rep.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or (topics is not None and ch.topic not in topics):
                    continue
                sc = schemas_by_id.get(ch.schema_id)
                rep.messages += 1
                yield RecordedMessage(ch.topic, sc.name if sc else "", rec.log_time, rec.publish_time, rec.data)
