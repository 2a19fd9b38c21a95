"""`hil trace export`: the trace's frames in the standard CAN log formats, through python-can's writers.

    log   candump / can-utils log (python-can CanutilsLogWriter): replays with `canplayer` and python-can
    asc   Vector ASCII (ASCWriter)          blf   Vector binary logging format (BLFWriter)
    csv   python-can CSV (CSVWriter)        trc   PEAK trace (TRCWriter)

CAN FD (checked against python-can 4.6's writers and readers, one by one; a test round-trips each):
- log, asc, blf carry FD frames whole: FD, BRS and ESI flags, data lengths up to 64 bytes;
- trc: python-can's TRCWriter writes only classic frames (it logs "Logging CAN FD is not implemented"
  for every FD frame and drops it), so an FD trace is refused (`FdNotSupported`, one line) unless
  `skip_fd` is given, which writes the classic frames and reports how many FD frames it left out;
- csv: python-can's CSV has no FD columns (its writer drops the flags, its reader reads exactly seven
  columns). A trace with FD frames is written with three more columns after python-can's seven:
  ``fd,brs,esi`` (1 / 0), the ``dlc`` column holding the data length in bytes as python-can's does.
  `read_csv` reads both forms; python-can's CSVReader reads only the seven-column one, which is what a
  trace without FD frames (or `skip_fd`) gives, byte for byte python-can's CSVWriter output.

No frame is ever handed to a writer that cannot carry it, so python-can never logs a warning per frame.

Timestamps are the frames' log_time in seconds (`time="log"`: virtual time from 0 for simulate and
lockstep traces, seconds since the run start for real-time ones) or the bus receive stamps
(`time="stamp"`, header.stamp). The channel written is the trace's (header.frame_id) unless `channel`
is given (e.g. "vcan0" for `canplayer` without an interface mapping).
"""

from __future__ import annotations

from base64 import b64decode, b64encode
from dataclasses import dataclass
from pathlib import Path

import can
from can.io.generic import TextIOMessageWriter

from ..errors import HilError
from ..recording.reader import Trace
from .common import cannot_write


class FdCSVWriter(TextIOMessageWriter):
    """python-can's CSV plus ``fd,brs,esi`` columns (written only when the trace has FD frames)."""

    HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data,fd,brs,esi\n"

    def __init__(self, file, append: bool = False, **kwargs) -> None:
        super().__init__(file, mode="a" if append else "w")
        if not append:
            self.file.write(self.HEADER)

    def on_message_received(self, msg: can.Message) -> None:
        b = lambda v: "1" if v else "0"  # noqa: E731
        row = [repr(msg.timestamp), hex(msg.arbitration_id), b(msg.is_extended_id), b(msg.is_remote_frame),
               b(msg.is_error_frame), str(len(msg.data)), b64encode(bytes(msg.data)).decode("ascii"),
               b(msg.is_fd), b(msg.bitrate_switch), b(msg.error_state_indicator)]  # fmt: skip
        self.file.write(",".join(row) + "\n")


FORMATS = {"log": can.CanutilsLogWriter, "asc": can.ASCWriter, "blf": can.BLFWriter, "csv": can.CSVWriter,
           "trc": can.TRCWriter}  # fmt: skip

#: can the format carry CAN FD frames (flags and up to 64 data bytes)? csv: with hil's three extra columns
CARRIES_FD = {"log": True, "asc": True, "blf": True, "csv": True, "trc": False}


class FdNotSupported(HilError):
    """An FD trace exported to a format that cannot carry FD frames (exit status 2: choose another)."""

    exit_status = 2


@dataclass(frozen=True)
class ExportResult:
    path: Path
    written: int  # frames written
    left_out_fd: int  # FD frames left out (skip_fd)
    total: int  # frames in the trace


def export_trace(trace: Trace, fmt: str, out: str | Path, *, time: str = "log", channel: str | None = None,
                 skip_fd: bool = False) -> ExportResult:  # fmt: skip
    """Write the frames of `trace` to `out` in format `fmt`.

    An FD frame in a format that cannot carry it raises `FdNotSupported` (nothing is written) unless
    `skip_fd`; `skip_fd` leaves out every FD frame in any format (a classic-only file)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r} (choose one of {', '.join(FORMATS)})")
    if time not in ("log", "stamp"):
        raise ValueError(f"time must be 'log' or 'stamp', got {time!r}")
    msgs = trace.frames(time=time)
    n_fd = sum(1 for m in msgs if m.is_fd)
    if n_fd and not skip_fd and not CARRIES_FD[fmt]:
        fd_ok = ", ".join(f for f, ok in CARRIES_FD.items() if ok)
        raise FdNotSupported(
            f"{trace.path}: {n_fd} of {len(msgs)} frames are CAN FD, which the {fmt} format (python-can "
            f"{FORMATS[fmt].__name__}) cannot carry; export as {fd_ok}, or add --skip-fd to write only the "
            f"{len(msgs) - n_fd} classic frames")  # fmt: skip
    if skip_fd:
        msgs = [m for m in msgs if not m.is_fd]
    writer_cls = FdCSVWriter if fmt == "csv" and any(m.is_fd for m in msgs) else FORMATS[fmt]
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with writer_cls(out) as w:
            for m in msgs:
                if fmt in ("asc", "blf", "trc"):
                    m.channel = None  # these formats number channels; the writer's default (1) applies
                elif channel is not None:
                    m.channel = channel
                w.on_message_received(m)
    except OSError as e:
        raise cannot_write(out, e) from None
    return ExportResult(out, len(msgs), n_fd if skip_fd else 0, len(msgs) + (n_fd if skip_fd else 0))


def export_frames(trace: Trace, fmt: str, out: str | Path, *, time: str = "log", channel: str | None = None,
                  skip_fd: bool = False) -> int:  # fmt: skip
    """`export_trace`, returning the number of frames written."""
    return export_trace(trace, fmt, out, time=time, channel=channel, skip_fd=skip_fd).written


def read_csv(path: str | Path) -> list[can.Message]:
    """The frames of a CSV written by `export_trace`: python-can's seven columns, or those plus fd,brs,esi."""
    with open(path, encoding="ascii") as f:
        header = f.readline().strip().split(",")
        fd = header == FdCSVWriter.HEADER.strip().split(",")
        out = []
        for line in f:
            cols = line.strip().split(",")
            ts, cid, ext, rtr, err, dlc, data = cols[:7]
            flags = cols[7:10] if fd else ["0", "0", "0"]
            payload = b64decode(data)
            out.append(can.Message(timestamp=float(ts), arbitration_id=int(cid, 16), is_extended_id=ext == "1",
                                   is_remote_frame=rtr == "1", is_error_frame=err == "1", dlc=int(dlc),
                                   data=payload, is_fd=flags[0] == "1", bitrate_switch=flags[1] == "1",
                                   error_state_indicator=flags[2] == "1", check=False))  # fmt: skip
    return out
