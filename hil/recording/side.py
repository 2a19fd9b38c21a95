"""SideChannel: node-internal telemetry to the recorder process over an AF_UNIX SOCK_DGRAM socket.

    side = SideChannel(path, name="firmware")           # the recorder's --side PATH
    side.send("/firmware/internals", t_ns, {...})        # cheap (~1-2 us), never blocks
    side.send("/timing/firmware", t_ns, {...})
    side.send_columns("/plant/truth", times, ("q", "dq"), (qs, dqs))   # many rows at once, one record
    ...                                                 # a batch goes out by itself every batch_max messages
    side.flush()                                        # optional, e.g. every 10-20 ms, after actuation
    sent, dropped = side.close()                        # reports the counts to the recorder

`send` only serializes (marshal) into a batch; `flush` hands the batch to the kernel in one
non-blocking datagram (~10 us); a batch also goes out by itself once it holds `batch_max` messages or
`batch_bytes` bytes. Keep datagrams few (do not flush every 0.5 ms cycle): Linux queues only
net.unix.max_dgram_qlen datagrams per socket (10 by default). If the recorder's queue is full, the
datagram waits in a bounded backlog (`max_backlog` messages, default 8192) that later flushes retry;
what overflows it, or finds the recorder gone, is dropped and counted. Nothing ever waits: a control
loop must not wait for the recorder. `close` sends the backlog (waiting now) and reports the counts;
the recorder writes each sender's sent/dropped counts into the trace's ``side_channel`` metadata.

``SideChannel(path, blocking=True)`` waits instead of dropping (for bulk data after a run, e.g.
`hil.recording.from_run.send_run_channels`; never in a loop with a deadline).

Payloads must be plain data (dict / list / str / int / float / bool / None); numpy values are
converted. They are serialized at `send`, so the caller may reuse its dict afterwards.

Wire format (one datagram): a kind byte, then
    b"B"  messages: repeated (u32 length, marshal(record)), a record being (topic, log_time_ns, payload), or
          (topic, [log_time_ns, ...], (name, ...), (column, ...)) for rows sent as columns (`send_columns`:
          row i is {name: column[i] for each name}; a None member is left out of the row's JSON, as always)
    b"D"  metadata record: marshal((name, {str: str}))
    b"A"  attachment: marshal((name, media_type, data, log_time_ns))
    b"R"  report: marshal((sender name, sent, dropped))
    b"S"  stop: the recorder finalizes the trace and exits
"""

from __future__ import annotations

import errno
import json
import marshal
import socket
import struct
from collections import deque
from typing import Any

from ..errors import HilError

_LEN = struct.Struct("<I")
MARSHAL_VERSION = 4
COLUMN_ROWS = 256  # rows of one column record at most (a record must fit in a datagram)


class SideChannelError(HilError):
    """The recorder's side-channel socket is not there (start the recorder first)."""


def _plain(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_plain(v) for v in o]
    if hasattr(o, "tolist"):  # numpy arrays and scalars
        return o.tolist()
    return o


class SideChannel:
    def __init__(self, path: str, name: str = "node", *, batch_max: int = 64, batch_bytes: int = 32 * 1024,
                 blocking: bool = False, max_backlog: int = 8192) -> None:  # fmt: skip
        self.path = str(path)
        self.blocking = blocking
        self.max_backlog = max_backlog
        self._backlog: deque[tuple[bytes, int]] = deque()
        self._backlog_n = 0
        self.name = name
        self.batch_max = batch_max
        self.batch_bytes = batch_bytes
        self.sent = 0
        self.dropped = 0
        self._buf: list[bytes] = []
        self._bytes = 0
        self._n = 0  # messages (rows) in the batch
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self._sock.connect(self.path)
        except OSError as e:
            self._sock.close()
            raise SideChannelError(f"side channel {self.path}: cannot connect ({e.strerror}); is the recorder running?") from None
        self._sock.setblocking(False)
        self.closed = False

    # --- hot path ----------------------------------------------------------------------------------

    def send(self, topic: str, log_time_ns: int, payload: dict[str, Any]) -> None:
        """Queue one message (serialized now); goes out with the next flush. Never blocks."""
        try:
            rec = marshal.dumps((topic, int(log_time_ns), payload), MARSHAL_VERSION)
        except ValueError:  # numpy or other non-marshal values
            rec = marshal.dumps((topic, int(log_time_ns), _plain(payload)), MARSHAL_VERSION)
        self._add(rec, 1)

    def send_columns(self, topic: str, log_times_ns: list[int], names, columns) -> None:
        """Queue len(log_times_ns) messages on `topic` given as columns: row i is {names[j]: columns[j][i]}
        at log_times_ns[i] (plain lists; None values are left out of the trace's JSON, as with `send`).
        The same trace messages as `send` row by row, serialized in one call per COLUMN_ROWS rows."""
        n = len(log_times_ns)
        names = tuple(names)
        for a in range(0, n, COLUMN_ROWS):
            b = min(n, a + COLUMN_ROWS)
            block = (topic, list(log_times_ns[a:b]), names, tuple(c[a:b] for c in columns))
            try:
                rec = marshal.dumps(block, MARSHAL_VERSION)
            except ValueError:
                rec = marshal.dumps(_plain(block), MARSHAL_VERSION)
            self._add(rec, b - a)

    def _add(self, rec: bytes, n: int) -> None:
        self._buf.append(_LEN.pack(len(rec)))
        self._buf.append(rec)
        self._bytes += len(rec) + 4
        self._n += n
        if len(self._buf) >= 2 * self.batch_max or self._bytes >= self.batch_bytes:
            self.flush()

    def flush(self) -> None:
        """Send the queued messages as one datagram, non-blocking. If the recorder's queue is full, the
        datagram waits in a bounded backlog and goes out with a later flush; only what overflows the
        backlog (`max_backlog` messages) is dropped, and counted."""
        if self._buf:
            n = self._n
            self._backlog.append((b"B" + b"".join(self._buf), n))
            self._backlog_n += n
            self._buf.clear()
            self._bytes = 0
            self._n = 0
        backlog = self._backlog
        if self.blocking:
            while backlog:
                data, n = backlog.popleft()
                self._backlog_n -= n
                if self._send_blocking(data, 10.0):
                    self.sent += n
                else:
                    self.dropped += n
            return
        send = self._sock.send
        while backlog:
            data, n = backlog[0]
            try:
                send(data)
            except BlockingIOError:  # queue full: keep it for the next flush
                break
            except OSError:  # ECONNREFUSED / ENOENT (recorder gone), ENOBUFS, EMSGSIZE: lost
                backlog.popleft()
                self._backlog_n -= n
                self.dropped += n
                continue
            backlog.popleft()
            self._backlog_n -= n
            self.sent += n
        while self._backlog_n > self.max_backlog:
            _data, n = backlog.popleft()
            self._backlog_n -= n
            self.dropped += n

    @property
    def pending(self) -> int:
        """Messages not yet handed to the kernel (batch + backlog)."""
        return self._n + self._backlog_n

    # --- not for control loops (these may block briefly) -------------------------------------------

    def _send_blocking(self, data: bytes, timeout: float = 2.0) -> bool:
        self._sock.settimeout(timeout)
        try:
            self._sock.send(data)
            return True
        except OSError as e:
            if e.errno == errno.EMSGSIZE:
                raise ValueError(f"side channel: {len(data)} bytes do not fit in one datagram") from None
            return False
        finally:
            self._sock.setblocking(False)

    def metadata(self, name: str, values: dict[str, Any]) -> bool:
        vals = {str(k): v if isinstance(v, str) else json.dumps(_plain(v)) for k, v in values.items()}
        return self._send_blocking(b"D" + marshal.dumps((name, vals), MARSHAL_VERSION))

    def attach(self, name: str, media_type: str, data: bytes | str, log_time_ns: int = 0) -> bool:
        if isinstance(data, str):
            data = data.encode()
        return self._send_blocking(b"A" + marshal.dumps((name, media_type, bytes(data), int(log_time_ns)),
                                                         MARSHAL_VERSION))

    def close(self) -> tuple[int, int]:
        """Flush, report (sent, dropped) to the recorder, close. Returns (sent, dropped)."""
        if not self.closed:
            self.flush()
            self.blocking = True  # the backlog may wait now: closing is not inside a control loop
            self.flush()
            self._send_blocking(b"R" + marshal.dumps((self.name, self.sent, self.dropped), MARSHAL_VERSION))
            self._sock.close()
            self.closed = True
        return self.sent, self.dropped

    def __enter__(self) -> SideChannel:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def column_rows(times: list[int], names, columns) -> list[dict[str, Any]]:
    """The row dicts of a column record (`send_columns`): row i = {names[j]: columns[j][i]}; ValueError if
    the lengths disagree."""
    if not names:
        return [{} for _ in times]
    rows = [dict(zip(names, r, strict=True)) for r in zip(*columns, strict=True)]
    if len(rows) != len(times):
        raise ValueError(f"column record of {len(times)} times and {len(rows)} rows")
    return rows


def send_columns(side, topic: str, log_times_ns: list[int], names, columns) -> None:
    """`side.send_columns(...)`, or row by row with `side.send` on a sink without it (the same messages)."""
    f = getattr(side, "send_columns", None)
    if f is not None:
        f(topic, log_times_ns, names, columns)
        return
    for t, row in zip(log_times_ns, column_rows(log_times_ns, tuple(names), columns)):
        side.send(topic, t, row)


def decode_datagram(data: bytes) -> tuple[str, Any]:
    """(kind, content) of one datagram: ("B", [record, ...]) (records as `send` / `send_columns` made them:
    (topic, t, payload) or (topic, times, names, columns)), ("D", (name, values)), ..."""
    kind = chr(data[0]) if data else "?"
    if kind == "B":
        out = []
        off, n = 1, len(data)
        while off + 4 <= n:
            (length,) = _LEN.unpack_from(data, off)
            out.append(marshal.loads(data[off + 4 : off + 4 + length]))
            off += 4 + length
        return kind, out
    if kind in ("D", "A", "R"):
        return kind, marshal.loads(data[1:])
    if kind == "S":
        return kind, None
    raise ValueError(f"unknown side-channel datagram kind {data[:1]!r}")
