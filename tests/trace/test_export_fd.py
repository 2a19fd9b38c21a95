"""hil trace export of CAN FD traces: formats that carry FD keep every flag and byte; trc refuses (or
--skip-fd writes the classic frames and says how many it left out); no python-can warning per frame.

The FD trace is examples/ch6_case_ii.yaml (layout fd, BRS at 5 Mbit/s) cut to 50 ms (fixture fd_trace).
"""

from __future__ import annotations

import logging

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.cli import main
from hil.recording import TraceWriter, read_trace
from hil.recording.frames import FrameRecorder
from hil.trace.export import (
    CARRIES_FD,
    FORMATS,
    FdCSVWriter,
    FdNotSupported,
    export_frames,
    export_trace,
    read_csv,
)


def _key(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.is_fd, m.bitrate_switch,
            m.error_state_indicator, len(m.data), bytes(m.data))  # fmt: skip


def _read_back(path, fmt) -> list[can.Message]:
    return read_csv(path) if fmt == "csv" else list(can.LogReader(path))


def _python_can_records(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name.startswith("can")]


def test_the_fd_trace_has_fd_and_classic_frames(fd_trace):
    frames = read_trace(fd_trace).frames()
    fd = [m for m in frames if m.is_fd]
    assert fd and len(fd) < len(frames)
    assert all(m.bitrate_switch for m in fd) and max(len(m.data) for m in fd) > 8


def test_every_format_is_classified_against_python_can():
    assert set(CARRIES_FD) == set(FORMATS)
    assert [f for f, ok in CARRIES_FD.items() if not ok] == ["trc"]


@pytest.mark.parametrize("fmt", [f for f, ok in CARRIES_FD.items() if ok])
def test_formats_that_carry_fd_keep_every_frame_whole(fd_trace, tmp_path, fmt, caplog):
    caplog.set_level(logging.DEBUG)
    trace = read_trace(fd_trace)
    out = tmp_path / f"fd.{fmt}"
    r = export_trace(trace, fmt, out)
    want = trace.frames()
    assert (r.written, r.left_out_fd, r.total) == (len(want), 0, len(want))
    back = _read_back(out, fmt)
    assert [_key(m) for m in back] == [_key(m) for m in want]
    assert [round(m.timestamp - back[0].timestamp, 6) for m in back] == \
           [round(m.timestamp - want[0].timestamp, 6) for m in want]  # fmt: skip
    assert not [r for r in _python_can_records(caplog) if r.levelno >= logging.WARNING]


def _edge_case_trace(path):
    """Frames at the edges of what the formats must carry: FD lengths 0..64, ESI, BRS off, extended ids."""
    frames = [
        can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(range(8))),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, is_fd=True, bitrate_switch=True, data=b""),
        can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, is_fd=True, bitrate_switch=False,
                    error_state_indicator=True, data=bytes(range(64))),  # fmt: skip
        can.Message(arbitration_id=0x181, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(range(100, 112))),
        can.Message(arbitration_id=0x1F, is_extended_id=True, is_fd=True, error_state_indicator=True,
                    data=bytes(range(3))),  # fmt: skip
        can.Message(arbitration_id=0x080, is_extended_id=False, data=b"\x01"),
    ]
    with TraceWriter(path) as w:
        rec = FrameRecorder(w, None, None, "can0")
        for i, m in enumerate(frames):
            rec.record(m, 1_000_000 * (i + 1), 1_000_000 * (i + 1))
    return frames


@pytest.mark.parametrize("fmt", [f for f, ok in CARRIES_FD.items() if ok])
def test_fd_edge_cases_round_trip(tmp_path, fmt):
    frames = _edge_case_trace(tmp_path / "edge.mcap")
    out = tmp_path / f"edge.{fmt}"
    assert export_frames(read_trace(tmp_path / "edge.mcap"), fmt, out) == len(frames)
    back = _read_back(out, fmt)
    if fmt == "asc":
        # python-can 4.6's ASCReader takes a data length of 0 for a remote frame, even on a CANFD line
        # (CAN FD has no remote frames); the line itself says FD, BRS and length 0 (flags 0x3000: EDL, BRS)
        assert back[1].is_remote_frame and back[1].is_fd and "CANFD   1 Rx        7FF " in out.read_text()
        back[1].is_remote_frame = False
    assert [_key(m) for m in back] == [_key(m) for m in frames]


def test_trc_refuses_an_fd_trace_in_one_line_and_writes_nothing(fd_trace, tmp_path, capsys, caplog):
    out = tmp_path / "fd.trc"
    trace = read_trace(fd_trace)
    n_fd = sum(m.is_fd for m in trace.frames())
    with pytest.raises(FdNotSupported):
        export_trace(trace, "trc", out)
    assert main(["trace", "export", str(fd_trace), "--format", "trc", "-o", str(out)]) == 2
    o, err = capsys.readouterr()
    assert o == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil: error: ") and f"{n_fd} of " in lines[0]
    assert "--skip-fd" in lines[0] and "CAN FD" in lines[0]
    assert not out.exists()
    assert not _python_can_records(caplog)


def test_trc_skip_fd_writes_the_classic_frames_and_says_how_many_it_left_out(fd_trace, tmp_path, capsys, caplog):
    caplog.set_level(logging.DEBUG)
    out = tmp_path / "fd.trc"
    trace = read_trace(fd_trace)
    want = [m for m in trace.frames() if not m.is_fd]
    n_fd = len(trace.frames()) - len(want)
    assert main(["trace", "export", str(fd_trace), "--format", "trc", "-o", str(out), "--skip-fd"]) == 0
    o, err = capsys.readouterr()
    assert o == ""
    assert err.splitlines() == [f"wrote {len(want)} frames to {out} (left out {n_fd} CAN FD frames of "
                                f"{len(want) + n_fd})"]  # fmt: skip
    back = list(can.LogReader(out))
    assert [_key(m) for m in back] == [_key(m) for m in want]
    assert not [r for r in _python_can_records(caplog) if r.levelno >= logging.WARNING]


def test_csv_of_an_fd_trace_keeps_fd_brs_esi_and_the_length(fd_trace, tmp_path):
    out = tmp_path / "fd.csv"
    trace = read_trace(fd_trace)
    export_frames(trace, "csv", out)
    lines = out.read_text().splitlines()
    assert lines[0] + "\n" == FdCSVWriter.HEADER
    fd_rows = [r.split(",") for r in lines[1:] if r.split(",")[7] == "1"]
    assert len(fd_rows) == sum(m.is_fd for m in trace.frames())
    assert all(r[8] == "1" and r[9] == "0" for r in fd_rows)  # BRS on, ESI off, as the layout sends them
    assert {int(r[5]) for r in fd_rows} == {len(m.data) for m in trace.frames() if m.is_fd}


def test_csv_of_a_classic_trace_is_python_cans_csv_byte_for_byte(golden, tmp_path):
    trace = read_trace(golden)
    out = tmp_path / "ours.csv"
    export_frames(trace, "csv", out)
    ref = tmp_path / "ref.csv"
    with can.CSVWriter(ref) as w:
        for m in trace.frames():
            w.on_message_received(m)
    assert out.read_bytes() == ref.read_bytes()
    assert [_key(m) for m in read_csv(out)] == [_key(m) for m in trace.frames()]


def test_csv_skip_fd_is_a_classic_csv_python_can_reads(fd_trace, tmp_path, capsys):
    out = tmp_path / "classic.csv"
    assert main(["trace", "export", str(fd_trace), "--format", "csv", "-o", str(out), "--skip-fd"]) == 0
    want = [m for m in read_trace(fd_trace).frames() if not m.is_fd]
    assert "left out" in capsys.readouterr().err
    assert [_key(m) for m in can.LogReader(out)] == [_key(m) for m in want]


_FD_LENGTHS = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64]


@st.composite
def _frames(draw):
    out = []
    for i in range(draw(st.integers(1, 12))):
        ext = draw(st.booleans())
        fd = draw(st.booleans())
        n = draw(st.sampled_from(_FD_LENGTHS if fd else _FD_LENGTHS[:9]))
        out.append(can.Message(
            timestamp=draw(st.floats(0, 1e6, allow_nan=False)) + i, arbitration_id=draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF)),
            is_extended_id=ext, is_fd=fd, bitrate_switch=fd and draw(st.booleans()),
            error_state_indicator=fd and draw(st.booleans()), data=draw(st.binary(min_size=n, max_size=n)),
        ))  # fmt: skip
    return out


@settings(max_examples=50, deadline=None)
@given(frames=_frames())
def test_csv_round_trips_any_frames(tmp_path_factory, frames):
    out = tmp_path_factory.mktemp("csv") / "x.csv"
    with FdCSVWriter(out) as w:
        for m in frames:
            w.on_message_received(m)
    back = read_csv(out)
    assert [(_key(m), m.timestamp) for m in back] == [(_key(m), m.timestamp) for m in frames]
