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
Chunks are not compressed (MCAP's zstd / lz4 need packages this project does not depend on).

Not for a control loop: `write` costs ~10-20 us and every chunk flush blocks for milliseconds. Nodes
send telemetry to the recorder process over `SideChannel` instead.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from .. import __version__
from ..protocol import Layout
from . import schemas as sc

LIBRARY = f"hil-emulator {__version__}"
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


def encode_json(payload: Any) -> bytes:
    """Compact UTF-8 JSON of a payload: numpy values become plain numbers; non-finite numbers become
    None, and None members of objects are left out (Foxglove's schemas have no null type)."""
    try:
        data = json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_default).encode()
    except ValueError:
        data = b"null"  # has non-finite numbers: take the slow path below
    if b"null" in data:
        data = json.dumps(_drop_none(_finite(payload)), separators=(",", ":"), allow_nan=False,
                          default=_default).encode()  # fmt: skip
    return data


class TraceWriter:
    """An MCAP trace being written. `path` is created (parents too) and overwritten."""

    def __init__(self, path: str | Path, *, layout: Layout | None = None, timing_loops: tuple[str, ...] = ("firmware",),
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_interval_s: float | None = None) -> None:  # fmt: skip
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.layout = layout
        self._stream = open(self.path, "wb")  # noqa: SIM115  (closed in finish)
        # zstd (mcap's own dependency): a 6 s run's trace is ~10x smaller than uncompressed
        self._mcap = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library=LIBRARY)
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.finished = False
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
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
        self._mcap.add_message(cid, t, data, t, seq)
        self.counts[topic] += 1
        if self._flush_interval is not None:
            now = time.monotonic()
            if now - self._last_flush >= self._flush_interval:
                self.flush()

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
        self._last_flush = time.monotonic()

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
