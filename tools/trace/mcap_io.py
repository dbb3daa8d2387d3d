"""MCAP reading and writing for the trace tools.

Writing: :class:`TraceWriter` wraps ``mcap.writer.Writer`` with *small* chunks that are flushed to
the OS as soon as they are complete (or after ``flush_interval_s`` on a quiet bus), so a recorder
killed with SIGKILL loses at most the chunk in progress; :meth:`TraceWriter.close` writes the
summary and the indexes.

Reading: :class:`TraceReader` walks the file front to back, record by record (streaming, never
seeking into the summary), built on ``mcap.records``. Every record is read in full before it is
parsed and every chunk's CRC is checked, so a file cut short (a killed recorder, a full disk) is
read up to its last complete chunk and then reported as truncated -- never yields half a chunk.
Files that do not exist or are not MCAP raise :class:`TraceError` naming the file.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
#: Bytes one Message record adds to a chunk besides its payload (opcode, length, fields).
MESSAGE_OVERHEAD = 9 + 2 + 4 + 8 + 8
DEFAULT_CHUNK_SIZE = 48 * 1024
#: A record larger than this is corruption, not data (our chunks are ~48 KiB).
MAX_RECORD = 1 << 30

COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class TraceError(Exception):
    """A trace file cannot be read (missing, not MCAP, corrupt header). ``str`` names the file."""

    def __init__(self, path: str | os.PathLike[str], message: str) -> None:
        self.path = str(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")


# ---------------------------------------------------------------------------------- progress


class Progress:
    """Throttled one-line progress on stderr (bytes read of total), for large files.

    Enabled when stderr is a TTY or when forced (``--progress``); silent otherwise so logs
    and pipes stay clean.
    """

    def __init__(
        self, label: str, total: int, enabled: bool | None = None, stream: IO[str] | None = None
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled
        self.label = label
        self.total = max(total, 1)
        self._last = 0.0
        self._shown = False

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.2:
            return
        self._last = now
        self._shown = True
        pct = 100.0 * done / self.total
        self.stream.write(
            f"\r{self.label}: {pct:5.1f}% ({done / 1e6:.1f} of {self.total / 1e6:.1f} MB)"
        )
        self.stream.flush()

    def done(self) -> None:
        if self.enabled and self._shown:
            self.stream.write(f"\r{self.label}: 100.0%{' ' * 30}\n")
            self.stream.flush()


# ---------------------------------------------------------------------------------- writing


class TraceWriter:
    """An MCAP file with JSON channels and jsonschema schemas, written in small durable chunks.

    Not thread-safe: it belongs to the recorder's single writer thread.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval_s: float = 1.0,
        profile: str = "",
        library: str = "otsm-trace",
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
        if chunk_size < 1024:
            raise ValueError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
        self.path = Path(path)
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise TraceError(path, f"cannot create: {exc.strerror or exc}") from exc
        # The mcap writer's own threshold is a backstop only; we finalise chunks ourselves at
        # chunk_size so that every complete chunk reaches the OS immediately.
        self._writer = Writer(
            self._file, chunk_size=chunk_size * 4, compression=COMPRESSIONS[compression]
        )
        try:
            self._writer.start(profile=profile, library=library)
            self._file.flush()
        except OSError as exc:
            with contextlib.suppress(OSError):
                self._file.close()
            raise TraceError(path, f"cannot write: {exc.strerror or exc}") from exc
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self._pending = 0
        self._last_flush = time.monotonic()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.chunks_flushed = 0
        self.closed = False
        #: (channel id, topic, schema name, schema, metadata) of every channel, for a tap
        self.channel_list: list[tuple[int, str, str, dict[str, Any], dict[str, str]]] = []
        self._tap: Any = None

    def attach_tap(self, tap: Any) -> None:
        """Also hand every channel (``tap.add_channel``) and message (``tap.publish``, which must
        not block) to ``tap`` -- the live view; channels registered so far are handed at once."""
        for ch in self.channel_list:
            tap.add_channel(*ch)
        self._tap = tap

    def schema(self, name: str, schema: dict[str, Any]) -> int:
        """Register a jsonschema (once per name) and return its id."""
        sid = self._schemas.get(name)
        if sid is None:
            data = json.dumps(schema, separators=(",", ":")).encode()
            sid = self._writer.register_schema(name, SchemaEncoding.JSONSchema, data)
            self._schemas[name] = sid
        return sid

    def channel(
        self,
        topic: str,
        schema_name: str,
        schema: dict[str, Any],
        metadata: dict[str, str] | None = None,
    ) -> int:
        """Register a JSON channel (once per topic) and return its id."""
        cid = self._channels.get(topic)
        if cid is None:
            sid = self.schema(schema_name, schema)
            cid = self._writer.register_channel(
                topic, MessageEncoding.JSON, sid, dict(metadata or {})
            )
            self._channels[topic] = cid
            entry = (cid, topic, schema_name, schema, dict(metadata or {}))
            self.channel_list.append(entry)
            if self._tap is not None:
                self._tap.add_channel(*entry)
        return cid

    def write(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        """Add one message; a full chunk goes to the OS right away."""
        self._writer.add_message(channel_id, log_time_ns, data, log_time_ns, self.messages)
        self.messages += 1
        if self._tap is not None:
            self._tap.publish(channel_id, log_time_ns, data)
        self._pending += len(data) + MESSAGE_OVERHEAD
        if self._pending >= self.chunk_size:
            self.flush()

    def maybe_flush(self) -> None:
        """Flush a partial chunk on a quiet bus, so data never sits in memory for long."""
        if self._pending and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Finalise the chunk in progress and hand every byte to the OS."""
        if self._pending:
            self.chunks_flushed += 1
        self._writer.flush()
        self._pending = 0
        self._last_flush = time.monotonic()

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (written outside chunks, flushed at once)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
        self._file.flush()

    def abort(self) -> None:
        """Close the file without a summary (after a write error); what is on disk stays."""
        self.closed = True
        with contextlib.suppress(OSError):
            self._file.close()

    def close(self) -> None:
        """Write the last chunk, the summary and the indexes; close the file. Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()


# ---------------------------------------------------------------------------------- reading


@dataclass(slots=True)
class TraceMessage:
    """One message as stored: topic, receive time (ns since the epoch) and raw JSON bytes."""

    topic: str
    log_time: int
    data: bytes
    schema_name: str
    channel_id: int = -1
    publish_time: int = 0

    def json(self) -> Any:
        return json.loads(self.data)


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema: bytes
    metadata: dict[str, str]
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    schema_encoding: str = ""


@dataclass
class ReadStatus:
    """What the last pass over the file found about its integrity."""

    complete: bool = False  # DataEnd seen: every chunk there is
    footer: bool = False
    truncated: bool = False
    detail: str = ""
    good_bytes: int = 0  # offset just past the last good record
    file_bytes: int = 0
    chunks: int = 0
    profile: str = ""
    library: str = ""


class TraceReader:
    """Streaming, truncation-tolerant reader of one MCAP file.

    Every pass (:meth:`messages`, :meth:`scan`) starts at the front of the file. After a pass,
    :attr:`status` says whether the file was complete; :attr:`channels` and :attr:`metadata`
    hold what the pass saw.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        progress: bool | None = None,
        warn: Callable[[str], None] | None = None,
    ) -> None:
        self.path = Path(path)
        self.progress = progress
        self.warn = warn if warn is not None else _warn_stderr
        self.status = ReadStatus()
        self.channels: dict[int, ChannelInfo] = {}
        self.schemas: dict[int, Schema] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self._check()

    def _check(self) -> None:
        if not self.path.exists():
            raise TraceError(self.path, "no such file")
        if self.path.is_dir():
            raise TraceError(self.path, "is a directory, not an MCAP file")
        try:
            with open(self.path, "rb") as f:
                head = f.read(len(MCAP_MAGIC))
        except OSError as exc:
            raise TraceError(self.path, f"cannot read: {exc.strerror or exc}") from exc
        if len(head) < len(MCAP_MAGIC):
            raise TraceError(
                self.path, f"not an MCAP file (only {len(head)} bytes, no MCAP magic)"
            )
        if head != MCAP_MAGIC:
            raise TraceError(self.path, f"not an MCAP file (bad magic {head[:8]!r})")

    # -- the one streaming pass ------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[TraceMessage]:
        """Yield messages in file order (= receive order for our recorder).

        ``topics`` restricts the yield (the whole file is still parsed). Metadata and channels
        are collected on the way. A truncated file ends the iteration after its last complete
        chunk with a warning (and ``status.truncated``).
        """
        wanted = set(topics) if topics is not None else None
        self.status = ReadStatus()
        self.channels = {}
        self.schemas = {}
        self.metadata = {}
        st = self.status
        size = self.path.stat().st_size
        st.file_bytes = size
        prog = Progress(f"reading {self.path.name}", size, self.progress)
        with open(self.path, "rb", buffering=1 << 20) as f:
            f.read(len(MCAP_MAGIC))
            st.good_bytes = f.tell()
            while True:
                offset = f.tell()
                head = f.read(_RECORD_HEAD.size)
                if not head:
                    self._truncated(offset, "the file ends without a DataEnd record")
                    break
                if len(head) < _RECORD_HEAD.size:
                    self._truncated(offset, "the file ends inside a record header")
                    break
                opcode, length = _RECORD_HEAD.unpack(head)
                if length > MAX_RECORD or offset + 9 + length > size:
                    if offset + 9 + length > size:
                        self._truncated(
                            offset,
                            f"record (opcode 0x{opcode:02x}) at byte {offset} needs "
                            f"{length} bytes, the file ends after {size - offset - 9}",
                        )
                    else:
                        self._truncated(offset, f"corrupt record length {length} at byte {offset}")
                    break
                if opcode in _SKIP_OPCODES:
                    f.seek(length, io.SEEK_CUR)
                    st.good_bytes = f.tell()
                    continue
                payload = f.read(length)
                try:
                    records = self._parse(opcode, payload)
                except Exception as exc:  # noqa: BLE001 - any parse failure means corruption
                    self._truncated(
                        offset, f"corrupt record (opcode 0x{opcode:02x}) at byte {offset}: {exc}"
                    )
                    break
                st.good_bytes = f.tell()
                prog.update(st.good_bytes)
                if records is _END:
                    st.complete = True
                    break
                for rec in records:
                    if isinstance(rec, Message):
                        ch = self.channels.get(rec.channel_id)
                        if ch is None:
                            continue  # a message before its channel: cannot be interpreted
                        ch.count += 1
                        if ch.first_ns is None:
                            ch.first_ns = rec.log_time
                        ch.last_ns = rec.log_time
                        if wanted is None or ch.topic in wanted:
                            yield TraceMessage(ch.topic, rec.log_time, rec.data, ch.schema_name,
                                               rec.channel_id, rec.publish_time)
            if st.complete:
                st.footer = self._has_footer(f, size)
        prog.done()

    def scan(self) -> ReadStatus:
        """One pass without yielding: fills channels (with counts), metadata and status."""
        for _ in self.messages(topics=()):
            pass
        return self.status

    def json_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """``(topic, log_time_ns, decoded JSON)`` in file order."""
        for m in self.messages(topics):
            yield m.topic, m.log_time, json.loads(m.data)

    # -- helpers ---------------------------------------------------------------------------

    def _parse(self, opcode: int, payload: bytes) -> list[Any] | object:
        stream = ReadDataStream(io.BytesIO(payload))
        if opcode == Opcode.CHUNK:
            chunk = Chunk.read(stream)
            records = breakup_chunk(chunk, validate_crc=True)
            self.status.chunks += 1
        elif opcode == Opcode.MESSAGE:
            records = [Message.read(stream, len(payload))]
        elif opcode == Opcode.SCHEMA:
            records = [Schema.read(stream)]
        elif opcode == Opcode.CHANNEL:
            records = [Channel.read(stream)]
        elif opcode == Opcode.METADATA:
            md = Metadata.read(stream)
            self.metadata[md.name] = dict(md.metadata)
            return []
        elif opcode == Opcode.HEADER:
            h = Header.read(stream)
            self.status.profile, self.status.library = h.profile, h.library
            return []
        elif opcode == Opcode.DATA_END:
            DataEnd.read(stream)
            return _END
        elif opcode == Opcode.FOOTER:
            return _END
        else:
            return []
        out = []
        for rec in records:
            if isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                if rec.id not in self.channels:
                    sch = self.schemas.get(rec.schema_id)
                    self.channels[rec.id] = ChannelInfo(
                        rec.id,
                        rec.topic,
                        rec.message_encoding,
                        sch.name if sch else "",
                        sch.data if sch else b"",
                        dict(rec.metadata),
                        schema_encoding=sch.encoding if sch else "",
                    )
            elif isinstance(rec, Message):
                out.append(rec)
        return out

    def _truncated(self, offset: int, detail: str) -> None:
        st = self.status
        st.truncated = True
        st.detail = detail
        if offset <= len(MCAP_MAGIC):
            # nothing at all after the magic: still a clear statement, not a traceback
            self.warn(f"{self.path}: truncated MCAP file ({detail}); it holds no records")
            return
        self.warn(
            f"{self.path}: truncated MCAP file ({detail}); read {st.good_bytes} of "
            f"{st.file_bytes} bytes, up to the last complete chunk"
        )

    @staticmethod
    def _has_footer(f: IO[bytes], size: int) -> bool:
        if size < 8 + 9 + 20 + 8:
            return False
        f.seek(size - len(MCAP_MAGIC) - 9 - 20)
        tail = f.read()
        return tail[0] == Opcode.FOOTER and tail.endswith(MCAP_MAGIC)


_END = object()
_SKIP_OPCODES = frozenset(
    {
        Opcode.MESSAGE_INDEX,
        Opcode.CHUNK_INDEX,
        Opcode.ATTACHMENT,
        Opcode.ATTACHMENT_INDEX,
        Opcode.STATISTICS,
        Opcode.METADATA_INDEX,
        Opcode.SUMMARY_OFFSET,
    }
)


# ---------------------------------------------------------------------------------- recovery


@dataclass
class RecoverResult:
    """What ``recover`` kept: messages and channels written, and the source's integrity."""

    source: str
    out: str
    messages: int
    channels: int
    status: ReadStatus


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
            compression: str = "zstd", progress: bool | None = None,
            warn: Callable[[str], None] | None = None) -> RecoverResult:
    """Rewrite the readable part of ``src`` (every message up to its last complete chunk) as a
    complete, indexed MCAP at ``dst`` that any MCAP reader opens, seeking ones included.

    Why: a recorder killed with SIGKILL leaves chunks but no DataEnd, summary or indexes; the
    ``mcap`` library's default reader then fails on the cut. Schemas, channels (with their
    metadata), messages (log and publish times, file order) and metadata records are copied as
    they are; a ``recovered`` metadata record says from what and how much. A complete ``src``
    is copied too (the result is equivalent).
    """
    if os.path.abspath(src) == os.path.abspath(dst):
        raise TraceError(dst, "recover writes a new file: OUT must not be IN")
    reader = TraceReader(src, progress=progress, warn=warn)
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}")
    tmp = Path(f"{dst}.part")
    try:
        f = open(tmp, "wb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise TraceError(dst, f"cannot create: {exc.strerror or exc}") from exc
    n = 0
    try:
        with f:
            w = Writer(f, compression=COMPRESSIONS[compression])
            w.start(profile="", library="otsm-trace recover")
            sids: dict[tuple[str, str, bytes], int] = {}
            cids: dict[int, int] = {}
            seq = 0
            for m in reader.messages():
                cid = cids.get(m.channel_id)
                if cid is None:
                    ch = reader.channels[m.channel_id]
                    key = (ch.schema_name, ch.schema_encoding, ch.schema)
                    sid = sids.get(key)
                    if sid is None:
                        sid = sids[key] = w.register_schema(ch.schema_name, ch.schema_encoding,
                                                            ch.schema)
                    cid = cids[m.channel_id] = w.register_channel(
                        ch.topic, ch.message_encoding, sid, dict(ch.metadata))
                w.add_message(cid, m.log_time, m.data, m.publish_time or m.log_time, seq)
                seq += 1
                n += 1
            st = reader.status
            for name, rec in reader.metadata.items():
                w.add_metadata(name, rec)
            w.add_metadata("recovered", {
                "from": str(src), "bytes_read": str(st.good_bytes), "bytes": str(st.file_bytes),
                "chunks": str(st.chunks), "complete": str(st.complete).lower(),
                "detail": st.detail, "messages": str(n),
            })
            w.finish()
        os.replace(tmp, dst)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise TraceError(dst, f"cannot write: {exc.strerror or exc}") from exc
    return RecoverResult(str(src), str(dst), n, len(cids), reader.status)


def _warn_stderr(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "ChannelInfo",
    "Progress",
    "ReadStatus",
    "RecoverResult",
    "TraceError",
    "TraceMessage",
    "TraceReader",
    "TraceWriter",
    "recover",
]
