"""read_trace(path): every message, channel, metadata record and attachment of a trace, tolerant of truncation.

mcap's own readers need the summary section (or raise at the first short record), so a run that crashed
or was killed would leave an unreadable trace. This reader walks the records sequentially and stops at
the first incomplete one (or a chunk whose CRC does not match: a partly written tail), keeping
everything before it; `Trace.note` then says "trace truncated at byte N of M (after K messages, last
log_time ...)". A file that is not MCAP at all raises `TraceError` (one line naming the file).

Messages with JSON encoding are decoded to dicts; messages of other encodings keep their raw bytes.
"""

from __future__ import annotations

import json
import mmap
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.records import Attachment, Channel, Metadata, Schema

from ..errors import HilError

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x09, 0x0C, 0x0F

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")


class TraceError(HilError):
    """A file that is not a readable trace (message names the file)."""

    exit_status = 2


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: dict[str, Any] | None
    metadata: dict[str, str]


@dataclass
class AttachmentInfo:
    name: str
    media_type: str
    log_time: int
    data: bytes


@dataclass
class Trace:
    path: Path
    size: int
    channels: dict[str, ChannelInfo] = field(default_factory=dict)
    #: per topic, (log_time_ns, payload) in file order; payload is a dict for JSON channels
    messages: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, AttachmentInfo] = field(default_factory=dict)
    library: str = ""
    profile: str = ""
    complete: bool = False
    truncated_at: int | None = None
    note: str | None = None
    message_count: int = 0
    bad_messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    # --- convenience ---------------------------------------------------------------------------------

    def topic(self, topic: str) -> list[tuple[int, Any]]:
        return self.messages.get(topic, [])

    def topics(self, prefix: str = "") -> list[str]:
        return [t for t in self.channels if t.startswith(prefix)]

    @property
    def duration_ns(self) -> int:
        if self.first_ns is None or self.last_ns is None:
            return 0
        return self.last_ns - self.first_ns

    @property
    def time_base(self) -> str:
        return self.metadata.get("run", {}).get("time_base", "unknown")

    def layout(self):
        """The frame layout recorded in metadata ``protocol`` (None if the trace has none)."""
        from .layouts import layout_from_metadata  # noqa: PLC0415

        meta = self.metadata.get("protocol")
        return layout_from_metadata(meta) if meta else None

    def scaling(self):
        from .layouts import scaling_from_metadata  # noqa: PLC0415

        meta = self.metadata.get("protocol")
        return scaling_from_metadata(meta) if meta else None

    def summary(self) -> dict[str, Any] | None:
        """The run summary: the last /run/summary message, else the summary.json attachment."""
        msgs = self.topic("/run/summary")
        if msgs:
            return msgs[-1][1]
        att = self.attachments.get("summary.json")
        if att is not None:
            try:
                return json.loads(att.data)
            except ValueError:
                return None
        return None

    def frames(self, time: str = "log") -> list:
        """The /can/frames messages as can.Message, timestamp = log_time (time="log") or header.stamp ("stamp"), s."""
        from .frames import message_from_payload  # noqa: PLC0415

        out = []
        for t, p in self.topic("/can/frames"):
            if time == "stamp":
                st = p["header"]["stamp"]
                ts = st["sec"] + st["nsec"] * 1e-9
            else:
                ts = t * 1e-9
            out.append(message_from_payload(p, ts))
        return out


def read_trace(path: str | Path, topics: set[str] | None = None) -> Trace:
    """Read a trace (only the given topics' messages if `topics`); truncation is reported in `Trace.note`."""
    p = Path(path)
    try:
        f = open(p, "rb")  # noqa: SIM115
    except FileNotFoundError:
        raise TraceError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise TraceError(f"{path}: is a directory, not a trace file") from None
    except OSError as e:
        raise TraceError(f"{path}: cannot read: {e.strerror}") from None
    with f:
        size = p.stat().st_size
        if size < len(MAGIC):
            raise TraceError(f"{path}: not an MCAP file ({'empty' if size == 0 else f'only {size} bytes'})")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            if buf[: len(MAGIC)] != MAGIC:
                raise TraceError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
            trace = Trace(path=p, size=size)
            _Parser(trace, topics).run(buf)
    return trace


class _Truncated(Exception):
    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset = offset
        self.why = why


class _Parser:
    def __init__(self, trace: Trace, topics: set[str] | None) -> None:
        self.t = trace
        self.topics = topics
        self.schemas: dict[int, Schema] = {}
        self.by_id: dict[int, ChannelInfo] = {}
        self.wanted: dict[int, bool] = {}

    def run(self, buf) -> None:
        t = self.t
        size = len(buf)
        off = len(MAGIC)
        try:
            while True:
                if off + 9 > size:
                    raise _Truncated(off, "incomplete record header" if off < size else "end of file")
                op, length = _REC.unpack_from(buf, off)
                end = off + 9 + length
                if end > size:
                    raise _Truncated(off, f"record (opcode 0x{op:02X}) of {length} bytes runs past the end")
                body = buf[off + 9 : end]
                if op == OP_CHUNK:
                    self.chunk(body, off)
                elif op == OP_MESSAGE:
                    self.message(body)
                elif op in (OP_SCHEMA, OP_CHANNEL):
                    self.definition(op, body)
                elif op == OP_METADATA:
                    m = Metadata.read(ReadDataStream(BytesIO(body)))
                    t.metadata[m.name] = dict(m.metadata)
                elif op == OP_ATTACHMENT:
                    a = Attachment.read(ReadDataStream(BytesIO(body)))
                    t.attachments[a.name] = AttachmentInfo(a.name, a.media_type, a.log_time, bytes(a.data))
                elif op == OP_HEADER:
                    s = ReadDataStream(BytesIO(body))
                    t.profile = s.read_prefixed_string()
                    t.library = s.read_prefixed_string()
                elif op in (OP_DATA_END, OP_FOOTER):
                    # the summary section after DataEnd only repeats what was read (indexes, statistics)
                    t.complete = op == OP_FOOTER or _has_footer(buf, end)
                    if not t.complete:
                        t.truncated_at = end
                        t.note = (f"{t.path}: all data read ({t.message_count} messages), but the summary "
                                  f"section after byte {end} is incomplete (stopped while finalizing)")
                    return
                off = end
        except _Truncated as e:
            t.complete = False
            t.truncated_at = e.offset
            last = f"last log_time {t.last_ns} ns = {t.last_ns * 1e-9:.9g} s" if t.last_ns is not None else "no log_time"
            t.note = (f"{t.path}: trace truncated at byte {e.offset} of {size} ({e.why}; after {t.message_count} "
                      f"messages, {last}); read up to there")

    def definition(self, op: int, body: bytes) -> None:
        s = ReadDataStream(BytesIO(body))
        if op == OP_SCHEMA:
            sch = Schema.read(s)
            self.schemas[sch.id] = sch
            return
        ch = Channel.read(s)
        if ch.id in self.by_id:
            return
        sch = self.schemas.get(ch.schema_id)
        parsed = None
        if sch is not None and sch.encoding == "jsonschema":
            try:
                parsed = json.loads(sch.data)
            except ValueError:
                parsed = None
        info = ChannelInfo(ch.id, ch.topic, ch.message_encoding, sch.name if sch else "",
                           sch.encoding if sch else "", parsed, dict(ch.metadata))
        self.by_id[ch.id] = info
        self.t.channels.setdefault(ch.topic, info)
        self.t.messages.setdefault(ch.topic, [])
        self.wanted[ch.id] = self.topics is None or ch.topic in self.topics

    def message(self, body: bytes) -> None:
        cid, _seq, log_time, _pub = _MSG.unpack_from(body, 0)
        t = self.t
        t.message_count += 1
        if t.first_ns is None or log_time < t.first_ns:
            t.first_ns = log_time
        if t.last_ns is None or log_time > t.last_ns:
            t.last_ns = log_time
        info = self.by_id.get(cid)
        if info is None:
            t.bad_messages += 1
            return
        if not self.wanted[cid]:
            return
        data = body[_MSG.size:]
        if info.message_encoding == "json":
            try:
                payload = json.loads(data)
            except ValueError:
                t.bad_messages += 1
                return
        else:
            payload = bytes(data)
        t.messages[info.topic].append((log_time, payload))

    def chunk(self, body: bytes, off: int) -> None:
        _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
        pos = _CHUNK_HEAD.size
        (clen,) = struct.unpack_from("<I", body, pos)
        compression = bytes(body[pos + 4 : pos + 4 + clen]).decode()
        pos += 4 + clen
        (dlen,) = struct.unpack_from("<Q", body, pos)
        data = body[pos + 8 : pos + 8 + dlen]
        if compression:
            data = _decompress(compression, data, usize, self.t.path)
        if crc and zlib.crc32(data) != crc:
            raise _Truncated(off, "chunk CRC mismatch (partly written)")
        for op, rec in _records(data):
            if op == OP_MESSAGE:
                self.message(rec)
            elif op in (OP_SCHEMA, OP_CHANNEL):
                self.definition(op, rec)


def _has_footer(buf, after: int) -> bool:
    """True if the file ends with a Footer record (29 bytes) and the closing magic, after `after`."""
    n = len(buf)
    at = n - len(MAGIC) - 29
    return at >= after and buf[n - len(MAGIC):] == MAGIC and buf[at] == OP_FOOTER


def _records(data: bytes) -> Iterator[tuple[int, bytes]]:
    off, size = 0, len(data)
    while off + 9 <= size:
        op, length = _REC.unpack_from(data, off)
        yield op, data[off + 9 : off + 9 + length]
        off += 9 + length


def _decompress(compression: str, data: bytes, usize: int, path: Path) -> bytes:
    try:
        if compression == "zstd":
            import zstandard  # noqa: PLC0415

            return zstandard.decompress(data, usize)
        if compression == "lz4":
            import lz4.frame  # noqa: PLC0415

            return lz4.frame.decompress(data)
    except ImportError:
        raise TraceError(f"{path}: chunks are {compression}-compressed and the {compression} package is not "
                         f"installed") from None
    raise TraceError(f"{path}: unknown chunk compression {compression!r}")
