"""The one path from a CAN frame to trace messages: /can/frames plus /can/decoded/<kind>.

Used by the recorder process (frames read off the bus) and by `write_simulation_trace` (the frames a
lockstep run sends, synthesized), so the two traces are comparable message by message.
"""

from __future__ import annotations

import base64
import json
from typing import Any

import can
import numpy as np

from ..protocol import CodecError, Layout, Record, Scaling
from ..transports.localbus import wire
from ..transports.localbus.bus import raw_message
from . import schemas as sc
from .writer import NUMPY_JSON as _NUMPY_JSON
from .writer import encode_json, json_rows


def split_ns(t_ns: int) -> dict[str, int]:
    """Foxglove time {sec, nsec} of a non-negative ns count (negative clamps to 0)."""
    t = max(0, int(t_ns))
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


def frame_payload(msg: can.Message, stamp_ns: int, frame_id: str) -> dict[str, Any]:
    """/can/frames payload (schema hil.can.Frame, modelled on ROS can_msgs/Frame)."""
    return {
        "header": {"stamp": split_ns(stamp_ns), "frame_id": frame_id},
        "id": msg.arbitration_id,
        "is_rtr": bool(msg.is_remote_frame),
        "is_extended": bool(msg.is_extended_id),
        "is_error": bool(msg.is_error_frame),
        "is_fd": bool(msg.is_fd),
        "bitrate_switch": bool(msg.bitrate_switch),
        "error_state_indicator": bool(msg.error_state_indicator),
        "dlc": len(msg.data),
        "data": base64.b64encode(bytes(msg.data)).decode(),
    }


_FRAME_JSON = (
    '{"header":{"stamp":{"sec":%d,"nsec":%d},"frame_id":%s},"id":%d,"is_rtr":%s,"is_extended":%s,'
    '"is_error":%s,"is_fd":%s,"bitrate_switch":%s,"error_state_indicator":%s,"dlc":%d,"data":"%s"}'
)
_BOOL = ("false", "true")


def message_from_payload(p: dict[str, Any], timestamp: float, channel: str | None = None) -> can.Message:
    """The can.Message of a /can/frames payload (for export and replay)."""
    data = base64.b64decode(p["data"])
    return can.Message(
        timestamp=timestamp,
        arbitration_id=p["id"],
        is_extended_id=p["is_extended"],
        is_remote_frame=p["is_rtr"],
        is_error_frame=p["is_error"],
        is_fd=p["is_fd"],
        bitrate_switch=p["bitrate_switch"],
        error_state_indicator=p["error_state_indicator"],
        dlc=p["dlc"],
        data=data,
        channel=channel if channel is not None else p["header"]["frame_id"],
        is_rx=True,
        check=False,
    )


def decoded_payload(rec: Record, scaling: Scaling | None) -> dict[str, Any]:
    """/can/decoded/<kind> payload: SI values at the top level (raw counts if there is no scaling), raw under "raw"."""
    spec = rec.spec
    values = scaling.to_si(rec) if scaling is not None else dict(rec.values)
    return {"frame": spec.name, "cob_id": spec.cob_id, "node": spec.node, **values, "raw": dict(rec.values)}


_B64 = np.frombuffer(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/", dtype=np.uint8)


def b64_rows(data: bytes, width: int, n: int) -> list[bytes]:
    """base64.b64encode of each `width`-byte row of `data` (n rows), all rows at once: the same bytes."""
    if n == 0:
        return []
    if width == 0:
        return [b""] * n
    groups = -(-width // 3)
    rows = np.zeros((n, 3 * groups), dtype=np.uint8)
    rows[:, :width] = np.frombuffer(data, dtype=np.uint8).reshape(n, width)
    g = rows.reshape(n, groups, 3).astype(np.uint32)
    bits = (g[:, :, 0] << 16) | (g[:, :, 1] << 8) | g[:, :, 2]
    chars = _B64[np.stack([(bits >> s) & 63 for s in (18, 12, 6, 0)], axis=2).reshape(n, 4 * groups)]
    pad = 3 * groups - width  # the last group's missing bytes are spelled "="
    if pad:
        chars[:, 4 * groups - pad :] = ord("=")
    out = chars.tobytes()
    w = 4 * groups
    return [out[i : i + w] for i in range(0, n * w, w)]


ENCODERS = 4096  # compiled frame kinds kept at most
_WIRE_KIND = wire.F_EXT | wire.F_FD | wire.F_BRS | wire.F_ESI | wire.F_ERR | wire.F_RTR  # the flags of a frame kind
_SPLIT = b","


class _FrameEncoder:
    """The trace messages of one kind of frame (one id, set of flags and length), compiled once: the
    /can/frames JSON with everything but the stamp and the data filled in, and, if the layout decodes it,
    the /can/decoded/<kind> topic and JSON template (raw values by %d, SI values as orjson/json spells them)."""

    __slots__ = ("frame", "topic", "spec", "scaling", "unpack", "si", "decoded")

    def __init__(self, msg: can.Message, frame_id_json: str, layout: Layout | None, scaling: Scaling | None) -> None:
        data = bytes(msg.data)
        head = _FRAME_JSON % (0, 0, frame_id_json, msg.arbitration_id, *(
            _BOOL[bool(x)] for x in (msg.is_remote_frame, msg.is_extended_id, msg.is_error_frame, msg.is_fd,
                                     msg.bitrate_switch, msg.error_state_indicator)), len(data), "")  # fmt: skip
        # the stamp and the data are the only per-frame parts; % needs the other percent signs doubled
        head = head.replace("%", "%%")
        head = head.replace('{"sec":0,"nsec":0}', '{"sec":%d,"nsec":%d}', 1)
        self.frame = (head[:-2] + '%s"}').encode()
        self.topic = self.spec = self.scaling = self.unpack = self.si = self.decoded = None
        if layout is None:
            return
        try:
            rec = layout.try_decode(msg)
        except CodecError:
            return
        if rec is None:
            return
        spec = self.spec = rec.spec
        self.scaling = scaling
        self.topic = sc.DECODED_PREFIX + rec.kind
        self.unpack = spec.packer.unpack
        self.si = scaling.si_of(spec) if scaling is not None else None
        names = [json.dumps(n) for n in spec.names]
        template = (json.dumps({"frame": spec.name, "cob_id": spec.cob_id, "node": spec.node}, separators=(",", ":"))[:-1]
                    + "".join(f",{n}:%s" for n in names) + ',"raw":{' + ",".join(f"{n}:%d" for n in names) + "}}")  # fmt: skip
        self.decoded = template.encode()

    def decoded_json_many(self, datas: list[bytes]) -> list[bytes] | None:
        """decoded_json of each of `datas` (frames of this kind), a column at a time: the raw values as one
        integer array, SI by `Scaling.si_columns`, one orjson call per column; None without orjson."""
        if _NUMPY_JSON is None or not datas:
            return None if _NUMPY_JSON is None else []
        try:
            raw = np.array([self.unpack(d) for d in datas], dtype=np.int64)
        except OverflowError:  # an unsigned 64-bit field beyond int64: frame by frame
            return None
        return self.decoded_json_raw(raw)

    def decoded_json_raw(self, raw: np.ndarray) -> list[bytes] | None:
        """decoded_json of frames of this kind given their raw values (an (n, fields) int64 array, as
        `unpack` gives them); None without orjson."""
        if _NUMPY_JSON is None:
            return None
        if raw.ndim != 2 or raw.shape[1] == 0:
            return [self.decoded] * len(raw) if raw.ndim == 2 else None
        raw_cols = [raw[:, i] for i in range(raw.shape[1])]
        cols = self.scaling.si_columns(self.spec, raw) if self.scaling is not None else raw_cols
        parts = [json_rows(c) for c in (*cols, *raw_cols)]
        tmpl = self.decoded.replace(b"%d", b"%s")
        return [tmpl % row for row in zip(*parts)]

    def decoded_json(self, data: bytes) -> bytes:
        raw = self.unpack(data)
        if not raw:
            return self.decoded
        si = self.si(raw) if self.si is not None else raw
        # one orjson/json call for all the values: numbers have no commas
        return self.decoded % (*encode_json(list(si))[1:-1].split(_SPLIT), *raw)


class FrameRecorder:
    """Writes each frame to /can/frames and, if the layout knows it, its decoded values to /can/decoded/<kind>.

    Frames the layout does not know (foreign ids, error frames, wrong lengths) are recorded raw only
    and counted in `undecoded`.

    Per frame the JSON comes from a `_FrameEncoder` compiled for its id, flags and length (the same bytes
    as `encode_json(frame_payload(...))` and `encode_json(decoded_payload(...))`, tested), about a third
    of the cost of building and encoding the payload dicts.
    """

    def __init__(self, writer, layout: Layout | None, scaling: Scaling | None, frame_id: str = "can0") -> None:
        self.writer = writer
        self.layout = layout
        self.scaling = scaling
        self.frame_id = frame_id
        self.frames = 0
        self.undecoded = 0
        self._frame_id_json = json.dumps(frame_id)
        self._write_encoded = getattr(writer, "write_encoded", None)
        self._encoders: dict[tuple, _FrameEncoder] = {}
        self._wire_encoders: dict[tuple, _FrameEncoder] = {}  # by (id, wire flags, length): encoded_wire

    def record(self, msg: can.Message, log_time_ns: int, stamp_ns: int | None = None) -> None:
        """Record one frame at `log_time_ns`; `stamp_ns` (default: the message's timestamp) goes to header.stamp."""
        if stamp_ns is None:
            stamp_ns = round((msg.timestamp or 0.0) * 1e9)
        w = self.writer
        if self._write_encoded is not None and type(msg.arbitration_id) is int:
            for topic, data in self.encoded(msg, stamp_ns):
                self._write_encoded(topic, log_time_ns, data)
            return
        w.write(sc.FRAMES, log_time_ns, frame_payload(msg, stamp_ns, self.frame_id))
        self.frames += 1
        if self.layout is None:
            return
        try:
            rec = self.layout.try_decode(msg)
        except CodecError:
            rec = None
        if rec is None:
            self.undecoded += 1
            return
        w.write(sc.DECODED_PREFIX + rec.kind, log_time_ns, decoded_payload(rec, self.scaling))

    def _raw_frame(self, msg: can.Message, stamp_ns: int) -> tuple[_FrameEncoder, bytes, tuple[str, bytes]]:
        """The frame kind's encoder, the data and the /can/frames message of one frame."""
        data = bytes(msg.data)
        enc = self._encoder(msg)
        t = int(stamp_ns)
        if t < 0:
            t = 0
        return enc, data, (sc.FRAMES, enc.frame % (t // 1_000_000_000, t % 1_000_000_000, base64.b64encode(data)))

    def encoded_many(self, frames: list[tuple[can.Message, int]]) -> list[tuple[tuple[str, bytes], ...]]:
        """`encoded(msg, stamp_ns)` of each (msg, stamp_ns) of `frames` (int arbitration ids), in order, the
        decoded JSON of each frame kind built a column at a time (`_FrameEncoder.decoded_json_many`): a
        simulated run's trace, whose frames are all known at once."""
        raw_frame = self._raw_frame
        return self._encode_all([raw_frame(msg, stamp_ns) for msg, stamp_ns in frames])

    def encoded_wire(self, frames: list[tuple[int, int, bytes, int]]) -> list[tuple[tuple[str, bytes], ...]]:
        """`encoded_many` of frames in the local bus's raw form, (arbitration id, wire flags, data, stamp ns)
        (`LocalBus.recv_raw`): the same messages as for the can.Message of each, without building one."""
        encoders = self._wire_encoders
        out = []
        for arb, flags, data, stamp_ns in frames:
            key = (arb, flags & _WIRE_KIND, len(data))
            enc = encoders.get(key)
            if enc is None:
                enc = self._wire_encoder(key, arb, flags, data)
            t = stamp_ns if stamp_ns > 0 else 0
            out.append((enc, data, (sc.FRAMES, enc.frame % (t // 1_000_000_000, t % 1_000_000_000, base64.b64encode(data)))))
        return self._encode_all(out)

    def _wire_encoder(self, key: tuple, arb: int, flags: int, data: bytes) -> _FrameEncoder:
        """The encoder of a raw frame kind: the one its can.Message would get."""
        enc = self._encoder(raw_message(arb, flags, data))
        if len(self._wire_encoders) >= ENCODERS:
            self._wire_encoders.clear()
        self._wire_encoders[key] = enc
        return enc

    def _encode_all(self, frames: list[tuple[_FrameEncoder, bytes, tuple[str, bytes]]]) -> list[tuple[tuple[str, bytes], ...]]:
        """The messages of each (encoder, data, /can/frames message), the decoded ones a kind at a time."""
        out: list = []
        groups: dict[int, tuple[_FrameEncoder, list[int], list[bytes]]] = {}
        for enc, data, frame in frames:
            if enc.topic is None:
                out.append((frame,))
                continue
            g = groups.get(id(enc))
            if g is None:
                g = groups[id(enc)] = (enc, [], [])
            g[1].append(len(out))
            g[2].append(data)
            out.append(frame)
        self.frames += len(frames)
        if self.layout is not None:
            self.undecoded += len(frames) - sum(len(g[1]) for g in groups.values())
        for enc, where, datas in groups.values():
            js = enc.decoded_json_many(datas)
            if js is None:
                js = [enc.decoded_json(d) for d in datas]
            for i, j in zip(where, js, strict=True):
                out[i] = (out[i], (enc.topic, j))
        return out

    def encoded_columns(self, msg: can.Message, data: bytes, raw: np.ndarray, stamps_ns: np.ndarray,
                        ) -> tuple[list[bytes], str | None, list[bytes] | None]:  # fmt: skip
        """`encoded` of n frames of one kind at once, without a can.Message each: `msg` one of them (its id
        and flags), `data` the n payloads concatenated (`FrameSpec.packer.pack_many(raw)`), `raw` their
        values ((n, fields) int64), `stamps_ns` their header stamps. Returns the /can/frames JSON of each,
        and the /can/decoded topic and JSON of each (None, None if the layout does not decode the kind)."""
        enc = self._encoder(msg)
        n = len(stamps_ns)
        width = len(msg.data)
        if len(data) != n * width:
            raise ValueError(f"encoded_columns: {len(data)} bytes for {n} frames of {width}")
        t = np.maximum(np.asarray(stamps_ns, dtype=np.int64), 0)
        b64 = b64_rows(data, width, n)
        frames = [enc.frame % row for row in zip((t // 1_000_000_000).tolist(), (t % 1_000_000_000).tolist(), b64)]
        self.frames += n
        if enc.topic is None:
            if self.layout is not None:
                self.undecoded += n
            return frames, None, None
        decoded = enc.decoded_json_raw(raw) if n else []
        if decoded is None:
            decoded = [enc.decoded_json(data[i : i + width]) for i in range(0, n * width, width)] if width else \
                [enc.decoded_json(b"") for _ in range(n)]  # fmt: skip
        return frames, enc.topic, decoded

    def _encoder(self, msg: can.Message) -> _FrameEncoder:
        """The compiled encoder of the frame's kind (its id, flags and length), made on first sight."""
        key = (msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, msg.is_remote_frame, msg.is_fd,
               msg.bitrate_switch, msg.error_state_indicator, len(msg.data))  # fmt: skip
        enc = self._encoders.get(key)
        if enc is None:
            if len(self._encoders) >= ENCODERS:  # foreign ids on a busy bus: keep it bounded
                self._encoders.clear()
            enc = self._encoders[key] = _FrameEncoder(msg, self._frame_id_json, self.layout, self.scaling)
        return enc

    def encoded(self, msg: can.Message, stamp_ns: int) -> tuple[tuple[str, bytes], ...]:
        """The (topic, JSON) messages `record` writes for one frame (an int arbitration id): /can/frames and,
        if the layout decodes it, /can/decoded/<kind>."""
        self.frames += 1
        enc, data, frame = self._raw_frame(msg, stamp_ns)
        if enc.topic is None:
            if self.layout is not None:
                self.undecoded += 1
            return (frame,)
        return frame, (enc.topic, enc.decoded_json(data))
