"""`hil trace export`: the trace's frames in the standard CAN log formats, through python-can's writers.

    log   candump / can-utils log (python-can CanutilsLogWriter): replays with `canplayer` and python-can
    asc   Vector ASCII (ASCWriter)          blf   Vector binary logging format (BLFWriter)
    csv   python-can CSV (CSVWriter)        trc   PEAK trace (TRCWriter)

Timestamps are the frames' log_time in seconds (`time="log"`: virtual time from 0 for simulate and
lockstep traces, seconds since the run start for real-time ones) or the bus receive stamps
(`time="stamp"`, header.stamp). The channel written is the trace's (header.frame_id) unless `channel`
is given (e.g. "vcan0" for `canplayer` without an interface mapping).
"""

from __future__ import annotations

from pathlib import Path

import can

from ..recording.reader import Trace

FORMATS = {"log": can.CanutilsLogWriter, "asc": can.ASCWriter, "blf": can.BLFWriter, "csv": can.CSVWriter,
           "trc": can.TRCWriter}  # fmt: skip


def export_frames(trace: Trace, fmt: str, out: str | Path, *, time: str = "log", channel: str | None = None) -> int:
    """Write the frames of `trace` to `out` in format `fmt`; returns the number of frames."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r} (choose one of {', '.join(FORMATS)})")
    if time not in ("log", "stamp"):
        raise ValueError(f"time must be 'log' or 'stamp', got {time!r}")
    msgs = trace.frames(time=time)
    writer_cls = FORMATS[fmt]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with writer_cls(out) as w:
        for m in msgs:
            if fmt in ("asc", "blf", "trc"):
                m.channel = None  # these formats number channels; the writer's default (1) applies
            elif channel is not None:
                m.channel = channel
            w.on_message_received(m)
    return len(msgs)
