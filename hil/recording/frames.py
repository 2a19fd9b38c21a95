"""The one path from a CAN frame to trace messages: /can/frames plus /can/decoded/<kind>.

Used by the recorder process (frames read off the bus) and by `write_simulation_trace` (the frames a
lockstep run sends, synthesized), so the two traces are comparable message by message.
"""

from __future__ import annotations

import base64
import json
from typing import Any

import can

from ..protocol import CodecError, Layout, Record, Scaling
from . import schemas as sc
from .writer import encode_json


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


def frame_json(msg: can.Message, stamp_ns: int, frame_id_json: str) -> bytes:
    """The /can/frames message as `encode_json(frame_payload(msg, stamp_ns, frame_id))` encodes it, byte for
    byte (tested), without building the payload dict: the recorder's per-frame path. `frame_id_json` is
    `json.dumps(frame_id)`, encoded once by the caller."""
    t = int(stamp_ns)
    if t < 0:
        t = 0
    data = bytes(msg.data)
    return (_FRAME_JSON % (
        t // 1_000_000_000, t % 1_000_000_000, frame_id_json, msg.arbitration_id,
        _BOOL[bool(msg.is_remote_frame)], _BOOL[bool(msg.is_extended_id)], _BOOL[bool(msg.is_error_frame)],
        _BOOL[bool(msg.is_fd)], _BOOL[bool(msg.bitrate_switch)], _BOOL[bool(msg.error_state_indicator)],
        len(data), base64.b64encode(data).decode(),
    )).encode()  # fmt: skip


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


DECODED_CACHE = 4096
_MISSING = object()


class FrameRecorder:
    """Writes each frame to /can/frames and, if the layout knows it, its decoded values to /can/decoded/<kind>.

    Frames the layout does not know (foreign ids, error frames, wrong lengths) are recorded raw only
    and counted in `undecoded`.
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
        self._decoded: dict[tuple, tuple[str, bytes] | None] = {}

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

    def encoded(self, msg: can.Message, stamp_ns: int) -> tuple[tuple[str, bytes], ...]:
        """The (topic, JSON) messages `record` writes for one frame (an int arbitration id): /can/frames and,
        if the layout decodes it, /can/decoded/<kind>, whose JSON depends on the frame's id, flags and data
        only and is kept for the last DECODED_CACHE distinct frames (SYNC counters, repeated commands)."""
        self.frames += 1
        frame = (sc.FRAMES, frame_json(msg, stamp_ns, self._frame_id_json))
        if self.layout is None:
            return (frame,)
        key = (msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, msg.is_remote_frame, bytes(msg.data))
        dec = self._decoded.get(key, _MISSING)
        if dec is _MISSING:
            try:
                rec = self.layout.try_decode(msg)
            except CodecError:
                rec = None
            # a copy of the JSON: orjson's bytes keep a ~4 KiB buffer each (tracemalloc), 17 MB in a full cache
            dec = None if rec is None else (sc.DECODED_PREFIX + rec.kind,
                                            bytes(memoryview(encode_json(decoded_payload(rec, self.scaling)))))  # fmt: skip
            if len(self._decoded) >= DECODED_CACHE:
                self._decoded.clear()
            self._decoded[key] = dec
        if dec is None:
            self.undecoded += 1
            return (frame,)
        return frame, dec
