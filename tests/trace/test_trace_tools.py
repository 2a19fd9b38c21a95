"""hil trace info / plot / export / replay / compare and hil dbc, on the committed golden trace."""

from __future__ import annotations

import base64
import copy
import json
import os
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import can
import pytest

from hil.cli import main
from hil.protocol.busload import frame_bits
from hil.recording import read_trace
from hil.recording import schemas as sc
from hil.recording.from_run import write_simulation_trace
from hil.recording.layouts import layout_for_config
from hil.trace.compare import compare, format_compare
from hil.trace.export import FORMATS, export_frames
from hil.trace.info import format_info, info
from hil.trace.plot import plot_all
from hil.trace.replay import replay

# the golden run: 20 ticks of 1 ms, 2 joints (cia402), RPDOs 0.2 ms after SYNC
TICKS, DELAY_NS = 20, 200_000
EXPECTED_PER_ID = {"0x080": TICKS, "0x100": 2 * TICKS, "0x181": TICKS, "0x182": TICKS, "0x201": TICKS, "0x202": TICKS}


def _frames(trace) -> list[tuple]:
    return [(t, p["id"], p["is_extended"], p["is_fd"], p["is_rtr"], base64.b64decode(p["data"]))
            for t, p in trace.topic(sc.FRAMES)]  # fmt: skip


def test_golden_trace_is_what_the_simulation_gives_now(golden, fresh_trace):
    r = compare(read_trace(golden), read_trace(fresh_trace))
    assert r["same"], ("the golden trace is out of date; if the change is intended, regenerate it with "
                       "`.venv/bin/python tests/trace/make_golden.py`\n" + format_compare(r))  # fmt: skip


def test_info_reports_exactly_the_frames_the_run_sent(golden):
    trace = read_trace(golden)
    r = info(trace)
    f = r["frames"]
    assert f["total"] == sum(EXPECTED_PER_ID.values()) == 140
    assert {i["id"]: i["count"] for i in f["per_id"]} == EXPECTED_PER_ID
    assert {i["id"]: i["name"] for i in f["per_id"]} == {"0x080": "SYNC", "0x100": "TIME", "0x181": "TPDO1_1",
                                                        "0x182": "TPDO1_2", "0x201": "RPDO1_1", "0x202": "RPDO1_2"}
    for i in f["per_id"]:  # a lockstep schedule has no jitter at all
        assert i["jitter"] and all(j["period_us"] == 1000.0 and j["jitter_max"] == 0.0 for j in i["jitter"]), i
    sync = next(i for i in f["per_id"] if i["id"] == "0x080")
    assert sync["rate_hz"] == pytest.approx(1000.0)
    lat = f["latency"]
    assert lat["complete_cycles"] == lat["cycles"] == TICKS
    assert lat["sync_to_feedback_us"]["max"] == 0.0
    assert lat["sync_to_command_us"]["p50"] == lat["sync_to_command_us"]["max"] == DELAY_NS / 1e3
    # bus load: the worst-case frame lengths of one cycle (SYNC, TPDO x2, TIME + RPDO x2, next TIME) at 1 Mbit/s
    bits = sum(frame_bits(n).total for n in (1, 8, 8, 8, 4, 4, 8))
    assert f["bus_load"]["worst_cycle_percent"] == pytest.approx(bits / 1000 * 100)
    t = r["timing"]["firmware"]
    assert t["cycles"] == TICKS and t["overruns"] == 0 and t["latency_us"]["max"] == DELAY_NS / 1e3
    s = trace.summary()
    assert r["bound"]["bound_holds"] is True and r["bound"]["error_bound"] == s["error_bound"] == 0.065
    assert r["bound"]["trace_max_error_norm"] == pytest.approx(s["max_error_norm"])
    text = format_info(r)
    assert "frames: 140" in text and "SYNC -> RPDO  p50 200 / p99 200 / max 200 us" in text and "holds" in text


def test_info_on_a_truncated_trace_says_where_it_stops(golden, tmp_path, capsys):
    data = golden.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    trace = read_trace(cut)
    assert not trace.complete and trace.message_count > 0
    assert main(["trace", "info", str(cut)]) == 0
    out, err = capsys.readouterr()
    assert f"hil: note: {cut}: trace truncated at byte" in err
    assert "INCOMPLETE" in out


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_export_and_reimport_gives_the_same_frames(golden, tmp_path, fmt):
    trace = read_trace(golden)
    out = tmp_path / f"golden.{fmt}"
    assert export_frames(trace, fmt, out) == 140
    back = list(can.LogReader(out))
    want = trace.frames()
    assert len(back) == len(want)
    for a, b in zip(want, back):
        assert (a.arbitration_id, a.is_extended_id, a.is_fd, a.is_remote_frame, a.is_error_frame, bytes(a.data)) == \
               (b.arbitration_id, b.is_extended_id, b.is_fd, b.is_remote_frame, b.is_error_frame, bytes(b.data))  # fmt: skip
        # times relative to the first frame (asc reads relative times); every format keeps microseconds
        assert (b.timestamp - back[0].timestamp) == pytest.approx(a.timestamp - want[0].timestamp, abs=1e-6)


def _log_lines(path: Path) -> list[tuple[float, str, int, bytes]]:
    out = []
    for line in path.read_text().splitlines():
        m = re.match(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)", line)
        assert m, line
        out.append((float(m[1]), m[2], int(m[3], 16), bytes.fromhex(m[4])))
    return out


def test_candump_log_is_canutils_format_and_replays_with_python_can(golden, tmp_path):
    out = tmp_path / "golden.log"
    assert main(["trace", "export", str(golden), "--format", "log", "-o", str(out), "--channel", "vcan0"]) == 0
    lines = _log_lines(out)
    frames = _frames(read_trace(golden))
    assert [(round(t * 1e6), cid, data) for t, _ch, cid, data in lines] == \
           [(t // 1000, cid, data) for t, cid, *_f, data in frames]  # fmt: skip
    assert {ch for _t, ch, _c, _d in lines} == {"vcan0"}
    # python-can's player reads it back
    player = list(can.MessageSync(can.LogReader(out), timestamps=False, gap=0))
    assert [(m.arbitration_id, bytes(m.data)) for m in player] == [(cid, data) for _t, cid, *_f, data in frames]


def test_candump_log_parses_with_can_utils(golden, tmp_path):
    """can-utils' log2asc uses the same log parser as canplayer (lib.c), so it needs no CAN socket."""
    if shutil.which("log2asc") is None:
        pytest.skip("can-utils is not installed (apt-get install can-utils)")
    log = tmp_path / "golden.log"
    export_frames(read_trace(golden), "log", log)
    asc = tmp_path / "golden.asc"
    subprocess.run(["log2asc", "-I", str(log), "-O", str(asc), "virtual"], check=True, timeout=60)
    got = []
    for line in asc.read_text().splitlines():
        m = re.match(r"^\s*(\d+\.\d+) \d+\s+([0-9A-F]+)\s+Rx\s+d (\d+)((?: [0-9A-F]{2})*)\s*$", line)
        if m:
            got.append((int(m[2], 16), bytes.fromhex(m[4].replace(" ", ""))))
    assert got == [(cid, data) for _t, cid, *_f, data in _frames(read_trace(golden))]


def _vcan0_usable() -> str | None:
    import socket

    if shutil.which("canplayer") is None:
        return "can-utils is not installed (apt-get install can-utils)"
    try:
        s = socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as e:
        return f"no SocketCAN in this kernel ({e.strerror}); run inside ../shared/tools/vcan-vm"
    try:
        s.bind(("vcan0",))
    except OSError as e:
        return f"vcan0 is not usable ({e.strerror})"
    finally:
        s.close()
    return None


@pytest.mark.vcan
def test_candump_log_replays_with_canplayer_on_vcan0(golden, tmp_path):
    why = _vcan0_usable()
    if why:
        pytest.skip(why)
    log = tmp_path / "golden.log"
    export_frames(read_trace(golden), "log", log, channel="vcan0")
    with can.Bus(interface="socketcan", channel="vcan0", fd=True) as rx:
        subprocess.run(["canplayer", "-I", str(log)], check=True, timeout=60)
        got = []
        while (m := rx.recv(1.0)) is not None:
            got.append((m.arbitration_id, bytes(m.data)))
    assert got == [(cid, data) for _t, cid, *_f, data in _frames(read_trace(golden))]


@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_replay_puts_the_frames_back_at_their_timing(golden, speed):
    trace = read_trace(golden)
    ch = f"replay{os.getpid()}-{speed}"
    got: list[can.Message] = []
    with can.Bus(interface="virtual", channel=ch) as rx, can.Bus(interface="virtual", channel=ch) as tx:
        done = threading.Event()

        def listen():
            while len(got) < 140:
                m = rx.recv(5.0)
                if m is None:
                    break
                got.append(m)
            done.set()

        th = threading.Thread(target=listen, daemon=True)
        th.start()
        t0 = time.monotonic()
        assert replay(trace, tx, speed=speed) == 140
        elapsed = time.monotonic() - t0
        done.wait(30)
    want = trace.frames()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in want]
    span = (want[-1].timestamp - want[0].timestamp) / speed
    assert elapsed >= span * 0.99  # frames are never sent ahead of their recorded time (no upper bound here)


def test_compare_finds_no_divergence_between_equal_runs_and_pinpoints_a_change(golden, sim, tmp_path):
    a = read_trace(golden)
    r = compare(a, a)
    assert r["same"] and r["timeline"]["same"] and not any(s["diverges"] for s in r["signals"])

    ts = copy.deepcopy(sim.ts)
    ts["q"][5, 0] += 1e-6  # truth: one sample of joint 1
    ts["pos_counts"][3, 1] += 1  # bus: the position of joint 2 in tick 3
    p = tmp_path / "changed.mcap"
    write_simulation_trace(p, sim.cfg, ts, sim.summary, layout_for_config(sim.cfg))
    r = compare(a, read_trace(p))
    assert not r["same"]
    tl = r["timeline"]
    assert not tl["same"] and tl["frames_differing"] == 1 and tl["times_differing"] == 0
    assert tl["first_difference"]["index"] == 3 * 7 + 3  # TIME, SYNC, TPDO1_1, [TPDO1_2] of tick 3
    div = {s["signal"]: s for s in r["signals"] if s["diverges"]}
    assert set(div) == {"/plant/truth.theta[0]", "/can/decoded/feedback{TPDO1_2}.raw.pos_2",
                        "/can/decoded/feedback{TPDO1_2}.pos_2"}  # fmt: skip
    assert div["/plant/truth.theta[0]"]["max_abs"] == pytest.approx(1e-6, rel=1e-6)
    assert div["/plant/truth.theta[0]"]["at_s"] == pytest.approx(ts["t_ns"][5] * 1e-9)
    assert div["/can/decoded/feedback{TPDO1_2}.raw.pos_2"]["max_abs"] == 1.0
    assert compare(a, read_trace(p), tol=1.0)["timeline"]["same"] is False  # the timeline is exact
    text = format_compare(r)
    assert "first difference at frame 24" in text and "verdict: the runs DIFFER" in text


def test_compare_a_truncated_run_with_the_full_one(golden, tmp_path):
    data = golden.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    r = compare(read_trace(golden), read_trace(cut))
    assert not r["same"] and r["timeline"]["frames_differing"] == 0 and r["timeline"]["first_difference"] is None
    assert r["timeline"]["frames_b"] < r["timeline"]["frames_a"]
    assert r["notes"] and "truncated" in r["notes"][0]
    assert "prefix" in format_compare(r)


def test_plots_render_to_non_empty_pngs(golden, tmp_path):
    written = plot_all(read_trace(golden), tmp_path / "plots")
    assert [p.name for p in written] == ["error_norm.png", "torques.png", "switching_gain.png", "timing.png"]
    for p in written:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, p


def test_cli_trace_commands(golden, tmp_path, capsys):
    assert main(["trace", "info", str(golden), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["frames"]["total"] == 140 and r["complete"]
    assert main(["trace", "plot", str(golden), "--out", str(tmp_path / "p")]) == 0
    assert len(list((tmp_path / "p").glob("*.png"))) == 4
    copy_ = tmp_path / "g.mcap"
    shutil.copyfile(golden, copy_)
    assert main(["trace", "export", str(copy_), "--format", "blf"]) == 0
    assert (tmp_path / "g.blf").exists() and len(list(can.LogReader(tmp_path / "g.blf"))) == 140
    capsys.readouterr()
    assert main(["trace", "compare", str(golden), str(copy_)]) == 0
    assert "verdict: same timeline, no divergence" in capsys.readouterr().out
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(golden.read_bytes()[:40000])
    assert main(["trace", "compare", str(golden), str(cut)]) == 1


def test_cli_trace_replay_on_python_can_virtual(golden, capsys):
    assert main(["trace", "replay", str(golden), "--transport", "virtual", "--channel", f"cli{os.getpid()}",
                 "--speed", "10"]) == 0  # fmt: skip
    assert "replayed 140 frames" in capsys.readouterr().err  # a status message: stderr
    assert main(["trace", "replay", str(golden), "--transport", "virtual", "--speed", "0"]) == 2


def test_dbc_default_is_the_shipped_file(capsys):
    from hil.protocol.dbc import DBC_PATH

    assert main(["dbc"]) == 0
    assert capsys.readouterr().out == DBC_PATH.read_text()


def test_dbc_of_a_config_decodes_its_trace(golden, tmp_path):
    import cantools

    out = tmp_path / "golden.dbc"
    assert main(["dbc", "--config", str(golden.with_name("golden.yaml")), "-o", str(out)]) == 0
    db = cantools.database.load_file(out)
    trace = read_trace(golden)
    decoded = {k: trace.topic(sc.decoded_topic(k)) for k in ("sync", "time", "feedback", "command")}
    seen = {k: 0 for k in decoded}
    lay = trace.layout()
    for _t, p in trace.topic(sc.FRAMES):
        kind = lay.by_id[p["id"]].kind
        _t2, want = decoded[kind][seen[kind]]
        seen[kind] += 1
        assert db.decode_message(p["id"], base64.b64decode(p["data"])) == want["raw"]


def test_dbc_errors_are_one_line(tmp_path, capsys):
    assert main(["dbc", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert capsys.readouterr().err.startswith("hil: error: ")
