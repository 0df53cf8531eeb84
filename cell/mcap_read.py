"""Read a run's MCAP file back, complete or truncated (a run killed half-way).

The reader walks the file's records in order and never trusts a length it cannot satisfy: a record whose
header or body runs past the end of the file, or a chunk whose CRC does not match, ends the walk, and
everything before it is returned with ``truncated=True``. It never seeks to the summary section, so a file
with no footer (a killed run) reads the same way as a finished one.

Decoding uses only what the file stores: protobuf channels are decoded with message classes built from the
FileDescriptorSet in the file's schema record (via ``mcap_protobuf``'s decoder factory, not the installed
Foxglove package), JSON channels with ``json``. A message that cannot be decoded keeps its raw bytes as
``data`` and is named in ``LogContents.detail``.

A :class:`~cell.errors.CellError` is raised only when the path is missing/unreadable or is not MCAP at all
(wrong magic). An empty file or a file holding only part of the 8-byte magic (a recorder killed before its
first write) is a truncated MCAP with no messages.
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap_protobuf.decoder import DecoderFactory

from cell.errors import CellError

__all__ = ["LogContents", "LoggedMessage", "read_log", "read_messages", "topic_counts"]

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_RECORD_HEADER = struct.Struct("<BQ")


@dataclass(frozen=True)
class LoggedMessage:
    """One decoded message. ``data`` is a protobuf message object (protobuf channels), a JSON value (json
    channels) or the raw bytes (other encodings, or a message that failed to decode)."""

    topic: str
    schema_name: str
    encoding: str
    log_time_ns: int
    data: Any


@dataclass(frozen=True)
class LogContents:
    """``truncated``: the file ended (or became unreadable) before its footer and trailing magic.
    ``summary_present``: the MCAP summary section (indexes, statistics) and footer are there, so seekable
    readers work. ``metadata``: MCAP metadata records by name. ``detail``: why reading stopped early and any
    per-message decode problems; empty for a clean, complete file."""

    messages: list[LoggedMessage]
    truncated: bool
    summary_present: bool
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    detail: str = ""


def topic_counts(messages: Iterable[LoggedMessage]) -> dict[str, int]:
    """Messages per topic, in order of each topic's first message."""
    return dict(Counter(m.topic for m in messages))


def read_messages(path: Path | str, topics: Sequence[str] | None = None) -> list[LoggedMessage]:
    """All readable messages in file order (see :func:`read_log` for truncation and summary flags)."""
    return read_log(path, topics).messages


class _Decoders:
    def __init__(self) -> None:
        self._protobuf = DecoderFactory()
        self._cache: dict[tuple[int, str], Callable[[bytes], Any] | None] = {}

    def decode(self, schema: Schema | None, channel: Channel, data: bytes) -> Any:
        enc = channel.message_encoding
        if enc == "json":
            return json.loads(data)
        key = (channel.schema_id, enc)
        if key not in self._cache:
            self._cache[key] = self._protobuf.decoder_for(enc, schema) if enc == "protobuf" else None
        decoder = self._cache[key]
        if decoder is None:
            return bytes(data)
        return decoder(data)


def read_log(path: Path | str, topics: Sequence[str] | None = None) -> LogContents:
    """Read every complete record of ``path`` in order; ``topics`` limits which messages are decoded."""
    path = Path(path)
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as e:
        raise CellError(
            f"cannot open MCAP file {path}: {e.strerror or e}. Fix: check the path and its permissions"
        ) from e
    with f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(len(MAGIC))
        if head != MAGIC:
            if MAGIC.startswith(head):  # empty or torn inside the magic: a recorder killed at once
                return LogContents([], True, False, detail="file ends inside the MCAP magic")
            raise CellError(
                f"{path} is not an MCAP file (its first bytes are {head[:8]!r}, not the MCAP magic). Fix: pass a "
                f".mcap file written by cell.recorder"
            )
        return _walk(f, size, path, set(topics) if topics is not None else None)


def _walk(f: io.BufferedReader, size: int, path: Path, topics: set[str] | None) -> LogContents:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    messages: list[LoggedMessage] = []
    problems: list[str] = []
    decoders = _Decoders()
    footer: Footer | None = None
    stop = ""
    pos = len(MAGIC)

    def on_message(msg: Message) -> None:
        channel = channels.get(msg.channel_id)
        if channel is None:
            problems.append(f"message on unknown channel {msg.channel_id} at log time {msg.log_time}")
            return
        if topics is not None and channel.topic not in topics:
            return
        schema = schemas.get(channel.schema_id)
        schema_name = schema.name if schema is not None else ""
        try:
            data = decoders.decode(schema, channel, msg.data)
        except Exception as e:  # noqa: BLE001 - a bad message must not hide the rest of the run
            problems.append(f"{channel.topic} message at {msg.log_time} did not decode ({type(e).__name__}: {e})")
            data = bytes(msg.data)
        messages.append(LoggedMessage(channel.topic, schema_name, channel.message_encoding, msg.log_time, data))

    def on_record(rec: Any) -> None:
        if isinstance(rec, Schema):
            schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            channels.setdefault(rec.id, rec)
        elif isinstance(rec, Message):
            on_message(rec)

    while True:
        header = f.read(_RECORD_HEADER.size)
        if len(header) < _RECORD_HEADER.size:
            stop = f"torn record header at byte {pos}" if header else f"file ends at byte {pos} without a footer"
            break
        opcode, length = _RECORD_HEADER.unpack(header)
        if length > size - pos - _RECORD_HEADER.size:
            stop = f"record (opcode 0x{opcode:02x}) at byte {pos} runs past the end of the file"
            break
        body = f.read(length)
        if len(body) != length:
            stop = f"record at byte {pos} is short"
            break
        try:
            stream = ReadDataStream(io.BytesIO(body))
            if opcode == Opcode.CHUNK:
                for rec in breakup_chunk(Chunk.read(stream), validate_crc=True):
                    on_record(rec)
            elif opcode == Opcode.MESSAGE:
                on_message(Message.read(stream, length))
            elif opcode == Opcode.SCHEMA:
                on_record(Schema.read(stream))
            elif opcode == Opcode.CHANNEL:
                on_record(Channel.read(stream))
            elif opcode == Opcode.METADATA:
                meta = Metadata.read(stream)
                metadata[meta.name] = dict(meta.metadata)
            elif opcode == Opcode.FOOTER:
                footer = Footer.read(stream)
            elif opcode == 0:
                raise ValueError("opcode 0 is not a valid MCAP record")
            # headers, indexes, statistics, attachments, data end: nothing to return
        except Exception as e:  # noqa: BLE001 - corrupt record: stop, return what was read
            stop = f"unreadable record (opcode 0x{opcode:02x}) at byte {pos}: {type(e).__name__}: {e}"
            break
        pos += _RECORD_HEADER.size + length
        if footer is not None:
            break

    truncated = True
    summary_present = False
    if footer is not None:
        tail = f.read(len(MAGIC))
        if tail == MAGIC:
            truncated = False
            summary_present = footer.summary_start != 0
        else:
            stop = "footer is not followed by the closing MCAP magic"
    detail = "; ".join(x for x in [stop, *problems[:20]] if x)
    if len(problems) > 20:
        detail += f"; ... {len(problems) - 20} more decode problems"
    return LogContents(messages, truncated, summary_present, metadata, detail)
