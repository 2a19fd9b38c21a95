"""TraceWriter: one MCAP file per run, JSON messages with a JSON Schema per channel (see `schemas`).

    with TraceWriter(path, layout=layout, scaling=scaling) as w:
        w.metadata("run", {"time_base": "virtual", ...})
        w.write("/plant/truth", t_ns, {"theta": [...], "dtheta": [...], "tau": [...]})
        w.attach("config.resolved.yaml", "application/yaml", text.encode())
    # leaving the block (also on an exception) finalizes the file with its summary and indexes

Schemas and channels are registered once: the standard topics up front, any other topic on its first
message (``/timing/<loop>``: the cycle schema; unknown topics: a generic object schema).

Incremental and crash tolerant: messages go into chunks of `chunk_size` bytes (256 KiB by default, so a
crash loses at most that); every finished chunk is written to the file at once, and with
`flush_interval_s` the chunk in progress is also closed and handed to the OS at least that often (the
recorder uses 0.5 s), so a killed process leaves a file that `read_trace` reads up to that point.
Chunks are zstd-compressed (mcap's own dependency zstandard).

Not for a control loop: `write` costs ~5-10 us and every chunk flush blocks for milliseconds. Nodes
send telemetry to the recorder process over `SideChannel` instead.

Per-message path: the mcap package's `Writer.add_message` builds a record object and packs five fields
one `struct.pack` at a time (~10 us a message here). `write_encoded` appends the same Message record to
the writer's chunk in one pack and keeps the chunk's and the file's statistics and message index as
`add_message` does, so the file is byte-for-byte the one `add_message` writes (tested); with an mcap
whose writer internals differ it falls back to `add_message`.
"""

from __future__ import annotations

import json
import math
import operator
import struct
import time
from pathlib import Path
from typing import Any

try:  # optional: ~10x faster than json on the per-message path; the same values either way
    import orjson
except ImportError:  # pragma: no cover - depends on the environment
    orjson = None
import mcap.writer as _mcap_writer
import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import ChunkIndex, MessageIndex
from mcap.writer import CompressionType, Writer

from .. import __version__
from ..protocol import Layout
from . import schemas as sc

LIBRARY = f"hil-emulator {__version__}"
ZSTD_LEVEL = 1


class _ChunkZstd:
    """What mcap.writer calls to compress a chunk (``zstandard.compress(chunk_data)``, level 3 there): level 1,
    half the time (0.048 -> 0.027 s for a 17.7 MB ch6_case_ii trace) and here no larger (3.40 -> 2.91 MB).
    Any zstd level reads back the same; set on mcap.writer's module once, at import."""

    @staticmethod
    def compress(data: bytes) -> bytes:
        return zstandard.compress(data, ZSTD_LEVEL)


if getattr(_mcap_writer, "zstandard", None) is zstandard:
    _mcap_writer.zstandard = _ChunkZstd
DEFAULT_CHUNK_SIZE = 256 * 1024


def _default(o: Any) -> Any:
    import numpy as np  # noqa: PLC0415  (only for numpy values that slipped through)

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, bytes | bytearray):
        import base64  # noqa: PLC0415

        return base64.b64encode(o).decode()
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def _finite(o: Any) -> Any:
    """The value with every non-finite float replaced by None (JSON has no NaN / Infinity)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    try:
        return _finite(_default(o))
    except TypeError:
        return o


def _drop_none(o: Any) -> Any:
    """The value with None-valued object members removed (list items stay, as null)."""
    if isinstance(o, dict):
        return {k: _drop_none(v) for k, v in o.items() if v is not None}
    if isinstance(o, list):
        return [_drop_none(v) for v in o]
    return o


# one encoder for every message: json.dumps with arguments builds a new JSONEncoder per call
_ENCODE = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_default).encode


def _dumps_json(o: Any) -> bytes:
    """Compact JSON with the standard library; ValueError on a non-finite number."""
    return _ENCODE(o).encode()


if orjson is not None:
    _ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS

    def _dumps(o: Any) -> bytes:
        """orjson (non-finite numbers come out as null, which encode_json treats like json's ValueError);
        the standard library for what orjson refuses (integers beyond 64 bits)."""
        try:
            return orjson.dumps(o, default=_default, option=_ORJSON_OPTIONS)
        except TypeError:
            return _dumps_json(o)
else:  # pragma: no cover - depends on the environment
    _dumps = _dumps_json


# a numpy array's JSON in one call (the same spelling of each number as `encode_json`, tested); None
# without orjson: callers then encode row by row
NUMPY_JSON = (lambda a: orjson.dumps(a, option=orjson.OPT_SERIALIZE_NUMPY)) if orjson is not None else None


def json_rows(col) -> list[bytes]:
    """Each row's JSON of a non-empty (n,) or (n, m) numeric numpy array, from one NUMPY_JSON call (numbers
    have no commas): the value of an (n,) row, the comma-separated values without brackets of an (n, m)
    row. Callers check NUMPY_JSON is not None, finiteness and the shape."""
    text = NUMPY_JSON(np.ascontiguousarray(col))
    return text[1:-1].split(b",") if col.ndim == 1 else text[2:-2].split(b"],[")


def encode_json(payload: Any) -> bytes:
    """Compact UTF-8 JSON of a payload: numpy values become plain numbers; non-finite numbers become
    None, and None members of objects are left out (Foxglove's schemas have no null type).
    With orjson installed its float spelling may differ from json's (1e-05 vs 0.00001): same values."""
    try:
        data = _dumps(payload)
    except ValueError:
        data = b"null"  # has non-finite numbers: take the slow path below
    if b"null" not in data:
        return data
    if type(payload) is dict:
        # None members at the top level (e.g. no velocity bound) are the common case: without them and
        # with no null left, this is what the slow path below gives
        try:
            data = _dumps({k: v for k, v in payload.items() if v is not None})
        except ValueError:
            data = b"null"
        if b"null" not in data:
            return data
    return _dumps(_drop_none(_finite(payload)))


def encode_json_rows(rows: list[dict[str, Any]]) -> list[bytes]:
    """`encode_json` of each of `rows` (plain dicts, e.g. a side channel's column record), the same bytes,
    from one orjson call for all of them: their JSON array split between the rows (a row holding a
    nested object or a string with `},{` in it, or a null, goes the row's own way)."""
    if orjson is None or not rows:
        return [encode_json(r) for r in rows]
    try:  # orjson itself: where it refuses a row (a 65-bit integer), the standard library spells others differently
        blob = orjson.dumps(rows, default=_default, option=_ORJSON_OPTIONS)
    except (TypeError, ValueError):
        return [encode_json(r) for r in rows]
    parts = blob[2:-2].split(b"},{")
    if len(parts) != len(rows):
        return [encode_json(r) for r in rows]
    out = [b"{%s}" % p for p in parts]
    if b"null" in blob:
        out = [encode_json(r) if b"null" in j else j for r, j in zip(rows, out)]
    return out


_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_OPCODE = int(Opcode.MESSAGE)


class _MessageIndex(MessageIndex):
    """mcap's MessageIndex, written with one pack for all its entries (the same bytes). `packed`: entries
    already packed as little-endian (log time, offset) pairs by `add_many`; they come before `records`
    (add_many packs any pending records first)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.packed: list[bytes] = []
        self.n_packed = 0

    def pack_records(self) -> None:
        recs = self.records
        if recs:
            self.packed.append(struct.pack(f"<{2 * len(recs)}Q", *[x for r in recs for x in r]))
            self.n_packed += len(recs)
            recs.clear()

    def write(self, stream) -> None:
        self.pack_records()
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(self.n_packed * 16)
        if self.packed:
            stream.write(b"".join(self.packed))
        stream.finish_record()


_TOPIC = operator.itemgetter(0)
_BATCH_MIN = 96  # messages: a smaller batch is written one by one (numpy's fixed cost per batch is larger: measured)
# an MCAP Message record's header, as numpy packs it for many messages at once (the layout of _MESSAGE_HEADER)
_HEADER_DTYPE = np.dtype([("op", "u1"), ("len", "<u8"), ("cid", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")])
_INDEX_DTYPE = np.dtype([("t", "<u8"), ("pos", "<u8")])


class _ChunkAppender:
    """Appends Message records to an mcap Writer's open chunk as `Writer.add_message` does, minus its
    per-message object and packing overhead. Built only when the Writer has the internals it relies on."""

    __slots__ = ("_writer", "_cb", "_stats", "_counts", "_chunk_size", "_finalize")

    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        self._cb = writer._Writer__chunk_builder  # noqa: SLF001
        self._stats = writer._Writer__statistics  # noqa: SLF001
        self._counts = self._stats.channel_message_counts
        self._chunk_size = writer._Writer__chunk_size  # noqa: SLF001
        self._finalize = writer._Writer__finalize_chunk  # noqa: SLF001
        # the attributes add_message and its chunk builder use: refuse anything else up front
        for obj, names in ((self._cb, ("record_writer", "message_indices", "num_messages", "message_start_time",
                                       "message_end_time")),
                           (self._stats, ("message_count", "message_start_time", "message_end_time"))):  # fmt: skip
            for name in names:
                getattr(obj, name)
        self._cb.record_writer._buffer  # noqa: B018, SLF001

    def add(self, cid: int, t: int, data: bytes, seq: int) -> None:
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = t
        elif t < st.message_start_time:
            st.message_start_time = t
        if t > st.message_end_time:
            st.message_end_time = t
        self._counts[cid] += 1
        st.message_count += 1
        cb = self._cb
        if cb.num_messages == 0:
            cb.message_start_time = t
        elif t < cb.message_start_time:
            cb.message_start_time = t
        if t > cb.message_end_time:
            cb.message_end_time = t
        buf = cb.record_writer._buffer  # noqa: SLF001  (replaced each time a chunk ends)
        pos = buf.tell()
        idx = cb.message_indices.get(cid)
        if not idx:
            idx = cb.message_indices[cid] = _MessageIndex(channel_id=cid, records=[])
        idx.records.append((t, pos))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEADER.pack(_MESSAGE_OPCODE, 22 + len(data), cid, seq, t, t))
        buf.write(data)
        if pos + 31 + len(data) > self._chunk_size:
            self._finalize()

    def add_many(self, items, channels: dict[str, int], register, sequence: dict[int, int],
                 topic_counts: dict[str, int]) -> None:  # fmt: skip
        """`add` for each (topic, t, data) of `items` in turn, with the bookkeeping of `TraceWriter.write_encoded`
        (`channels`: topic -> id, `register(topic)` for a new one, per-channel `sequence`, `topic_counts`): the
        same bytes (tested against mcap's public path), but the per-message work done a batch at a time with
        numpy: record headers, sequence numbers, chunk boundaries, message indexes and statistics. A new
        topic's Channel record goes into the chunk where its first message is, as with `add`."""
        items = items if isinstance(items, list) else list(items)
        if not items:
            return
        if set(map(_TOPIC, items)) <= channels.keys():  # the common case: one segment
            self._add_segment(items, channels, sequence, topic_counts)
            return
        start = 0
        n = len(items)
        while start < n:
            end = start
            while end < n and items[end][0] in channels:
                end += 1
            if end == start:  # its Channel record goes into the open chunk before its first message
                register(items[start][0])
                continue
            self._add_segment(items[start:end], channels, sequence, topic_counts)
            start = end

    def _add_segment(self, items: list, channels: dict[str, int], sequence: dict[int, int],
                     topic_counts: dict[str, int]) -> None:  # fmt: skip
        topics, times, datas = zip(*items)
        self.add_columns(topics, np.fromiter(times, dtype=np.int64, count=len(items)), datas, channels, sequence,
                         topic_counts)  # fmt: skip

    def add_columns(self, topics, times: np.ndarray, datas, channels: dict[str, int], sequence: dict[int, int],
                    topic_counts: dict[str, int]) -> None:  # fmt: skip
        """`add_many` of registered topics given as columns: topics (a sequence of str), log times (an int64
        array, changed in place: negative ones become 0) and datas (a sequence of bytes)."""
        n = len(datas)
        if not n:
            return
        cids = np.fromiter(map(channels.__getitem__, topics), dtype=np.int64, count=n)
        t = times
        np.maximum(t, 0, out=t)
        sizes = np.fromiter(map(len, datas), dtype=np.int64, count=n)
        seq = np.empty(n, dtype=np.int64)
        by_channel = []
        uniq, first = np.unique(cids, return_index=True)
        for cid in uniq[np.argsort(first)].tolist():  # in order of first use: the statistics' counts keep it
            where = np.flatnonzero(cids == cid)
            seq[where] = np.arange(sequence[cid] + 1, sequence[cid] + 1 + len(where))
            sequence[cid] += len(where)
            self._counts[cid] += len(where)
            by_channel.append((cid, where))
        topic_of = {cid: topic for topic, cid in channels.items()}
        for cid, where in by_channel:
            topic_counts[topic_of[cid]] += len(where)
        head = np.empty(n, dtype=_HEADER_DTYPE)
        head["op"] = _MESSAGE_OPCODE
        head["len"] = sizes + 22
        head["cid"] = cids
        head["seq"] = seq
        head["log"] = t
        head["pub"] = t
        hb = head.tobytes()
        heads = [hb[i:i + 31] for i in range(0, 31 * n, 31)]
        records = sizes + 31
        cum = np.cumsum(records)  # end of message i, counted from the segment's first record
        st = self._stats
        lo, hi = int(t.min()), int(t.max())
        if st.message_count == 0 or lo < st.message_start_time:
            st.message_start_time = lo
        if hi > st.message_end_time:
            st.message_end_time = hi
        st.message_count += n
        a = 0
        while a < n:
            cb = self._cb
            rw = cb.record_writer
            p0 = rw._buffer.tell()  # noqa: SLF001
            base = int(cum[a - 1]) if a else 0
            # the chunk ends after the first message that takes it past chunk_size (as `add` decides)
            b = int(np.searchsorted(cum, base + self._chunk_size - p0, side="right")) + 1
            b = min(max(b, a + 1), n)
            parts = [None] * (2 * (b - a))
            parts[0::2] = heads[a:b]
            parts[1::2] = datas[a:b]
            rw._buffer.write(b"".join(parts))  # noqa: SLF001
            pos = p0 + (cum[a:b] - records[a:b] - base)
            tc = t[a:b]
            c_lo, c_hi = int(tc.min()), int(tc.max())
            if cb.num_messages == 0 or c_lo < cb.message_start_time:
                cb.message_start_time = c_lo
            if c_hi > cb.message_end_time:
                cb.message_end_time = c_hi
            cb.num_messages += b - a
            indices = cb.message_indices
            in_chunk = [(cid, where[(where >= a) & (where < b)]) for cid, where in by_channel]
            # in order of first use in this chunk: the chunk's message indexes are written in that order
            for cid, w in sorted((e for e in in_chunk if len(e[1])), key=lambda e: int(e[1][0])):
                idx = indices.get(cid)
                if not idx:
                    idx = indices[cid] = _MessageIndex(channel_id=cid, records=[])
                entries = np.empty(len(w), dtype=_INDEX_DTYPE)
                entries["t"] = t[w]
                entries["pos"] = pos[w - a]
                idx.pack_records()
                idx.packed.append(entries.tobytes())
                idx.n_packed += len(w)
            if p0 + int(cum[b - 1]) - base > self._chunk_size:
                self._finalize()
            a = b


class _PackedRecord:
    """An MCAP record kept as its bytes: `write` (what the Writer's finish calls) writes them as is."""

    __slots__ = ("data",)

    def __init__(self, record) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self.data = builder.end()

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


class TraceWriter:
    """An MCAP trace being written. `path` is created (parents too) and overwritten."""

    def __init__(self, path: str | Path, *, layout: Layout | None = None, timing_loops: tuple[str, ...] = ("firmware",),
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_interval_s: float | None = None,
                 fast_path: bool = True) -> None:  # fmt: skip
        """fast_path=False: every message through mcap's public Writer.add_message (the reference the
        fast path is tested against)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.layout = layout
        self._stream = open(self.path, "wb")  # noqa: SIM115  (closed in finish)
        # zstd (mcap's own dependency): a 6 s run's trace is ~10x smaller than uncompressed
        self._mcap = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library=LIBRARY)
        self._append = self._appender = None
        if fast_path:
            try:
                self._appender = _ChunkAppender(self._mcap)
                self._append = self._appender.add
            except AttributeError:  # another mcap version's internals: the public path
                self._append = self._appender = None
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.finished = False
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self._packed_indexes = 0
        for topic in sc.standard_topics(timing_loops):
            self.channel(topic)

    # --- registration ------------------------------------------------------------------------------

    def channel(self, topic: str, metadata: dict[str, str] | None = None) -> int:
        """The channel id of `topic`, registering its schema and channel on first use."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        schema = sc.schema_for(topic, self.layout)
        name = schema["title"]
        sid = self._schema_ids.get(name)
        if sid is None:
            sid = self._mcap.register_schema(name, sc.SCHEMA_ENCODING, json.dumps(schema, separators=(",", ":")).encode())
            self._schema_ids[name] = sid
        cid = self._mcap.register_channel(topic, sc.MESSAGE_ENCODING, sid, metadata or {})
        self._channels[topic] = cid
        self._sequence[cid] = 0
        self.counts[topic] = 0
        return cid

    # --- data ----------------------------------------------------------------------------------------

    def write(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        """One message: `payload` as JSON on `topic` at `log_time_ns` (when the event happened)."""
        self.write_encoded(topic, log_time_ns, encode_json(payload))

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """One message whose JSON is already encoded (the recorder passes side-channel payloads through)."""
        cid = self._channels.get(topic)
        if cid is None:
            cid = self.channel(topic)
        seq = self._sequence[cid] + 1
        self._sequence[cid] = seq
        t = int(log_time_ns)
        if t < 0:
            t = 0
        if self._append is not None:
            self._append(cid, t, data, seq)
        else:
            self._mcap.add_message(cid, t, data, t, seq)
        self.counts[topic] += 1
        if self._flush_interval is not None:
            now = time.monotonic()
            if now - self._last_flush >= self._flush_interval:
                self.flush()

    def write_columns(self, topics, log_times_ns: np.ndarray, datas) -> None:
        """`write_encoded` of each (topics[i], log_times_ns[i], datas[i]) in order, the batch given as columns
        (the trace of a simulated run: no per-message tuples). Topics not seen before are registered first,
        in order of first use (their Channel records then come before the batch's messages)."""
        for topic in dict.fromkeys(topics):
            if topic not in self._channels:
                self.channel(topic)
        t = np.array(log_times_ns, dtype=np.int64)
        if self._append is None or self._flush_interval is not None:
            for topic, tt, data in zip(topics, t.tolist(), datas, strict=True):
                self.write_encoded(topic, tt, data)
            return
        self._appender.add_columns(topics, t, datas, self._channels, self._sequence, self.counts)

    def write_many(self, items) -> None:
        """`write_encoded(topic, log_time_ns, data)` for each (topic, log_time_ns, data) of `items`, in order
        (the same messages), with the per-message work of a long run's trace batched. With a flush interval
        (the recorder) the flush is due after the batch, not inside it."""
        if self._append is None or (len(items) < _BATCH_MIN if isinstance(items, list) else False):
            for topic, t, data in items:
                self.write_encoded(topic, t, data)
            return
        self._appender.add_many(items, self._channels, self.channel, self._sequence, self.counts)
        self.maybe_flush()

    def metadata(self, name: str, values: dict[str, Any]) -> None:
        """An MCAP metadata record; non-string values are stored as JSON text."""
        self._mcap.add_metadata(name, {str(k): v if isinstance(v, str) else encode_json(v).decode()
                                       for k, v in values.items()})

    def attach(self, name: str, media_type: str, data: bytes | str, log_time_ns: int = 0) -> None:
        if isinstance(data, str):
            data = data.encode()
        self._mcap.add_attachment(create_time=time.time_ns(), log_time=max(0, int(log_time_ns)), name=name,
                                  media_type=media_type, data=bytes(data))

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (survives a crash of this process)."""
        if not self.finished:
            self._mcap.flush()
            self._stream.flush()
            self._pack_chunk_indexes()
        self._last_flush = time.monotonic()

    def _pack_chunk_indexes(self) -> None:
        # the summary needs one ChunkIndex per chunk, which mcap keeps as objects until finish: ~1 KiB each
        # (a dict of channel offsets), i.e. a recorder flushing every 0.5 s grows by ~0.1 MiB a minute for
        # nothing but the summary. Kept as their record bytes instead (976 -> 242 bytes measured; finish writes them as is)
        indexes = getattr(self._mcap, "_Writer__chunk_indices", None)
        if indexes is None:  # another mcap version's internals: leave them
            return
        for i in range(self._packed_indexes, len(indexes)):
            if isinstance(indexes[i], ChunkIndex):
                indexes[i] = _PackedRecord(indexes[i])
        self._packed_indexes = len(indexes)

    def maybe_flush(self) -> None:
        """Flush if the flush interval has passed since the last flush (for idle periods)."""
        if self._flush_interval is not None and time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()

    def finish(self) -> None:
        """Write the summary section and indexes, close the file. Idempotent."""
        if self.finished:
            return
        self.finished = True
        try:
            self._mcap.finish()
        finally:
            self._stream.close()

    close = finish

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.finish()
