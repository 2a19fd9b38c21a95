"""The recorder: a listener node plus the side channel, in a thread and as a process; SideChannel drops."""

from __future__ import annotations

import base64
import itertools
import json
import os
import signal
import socket
import threading
import time
from pathlib import Path

import can
import pytest

from hil.recording import SideChannel, read_trace
from hil.recording import schemas as sc
from hil.recording.from_run import frame_events, send_run_channels
from hil.recording.layouts import layout_for_config
from hil.recording.recorder import Recorder, RecorderProcess
from hil.recording.side import decode_datagram
from hil.trace.compare import compare, format_compare

_names = itertools.count()


def _channel() -> str:
    return f"rec{os.getpid()}-{next(_names)}"


def _run_in_thread(rec: Recorder) -> threading.Thread:
    rec.start()
    th = threading.Thread(target=rec.run, daemon=True)
    th.start()
    return th


def test_recorder_on_a_bus_gives_the_simulated_trace(sim, sim_trace, tmp_path):
    """Frames of the lockstep schedule sent on a bus + the run channels over the side channel = the
    simulated trace, message for message (the path a lockstep bus run takes)."""
    ch = _channel()
    side = str(tmp_path / "side.sock")
    listener = can.Bus(interface="virtual", channel=ch)
    rec = Recorder(tmp_path / "bus.mcap", bus=listener, side_path=side, cfg=sim.cfg, clock="virtual",
                   mode="lockstep")  # fmt: skip
    th = _run_in_thread(rec)
    try:
        with can.Bus(interface="virtual", channel=ch) as sender:
            for _t, _o, msg in frame_events(sim.cfg, sim.ts, layout_for_config(sim.cfg)):
                sender.send(msg)
            with SideChannel(side, "test", blocking=True) as s:
                send_run_channels(s, sim.cfg, sim.ts, sim.summary)
            # every frame reached the recorder before it is stopped (the virtual bus is a queue)
            deadline = time.monotonic() + 30
            while rec.frames.frames < 140 and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        rec.request_stop()
        th.join(timeout=30)
        listener.shutdown()
    a, b = read_trace(tmp_path / "bus.mcap"), read_trace(sim_trace)
    r = compare(a, b)
    assert r["same"], format_compare(r)
    assert a.complete and a.time_base == "virtual" and a.metadata["run"]["mode"] == "lockstep"
    assert a.metadata["recorder"]["frames"] == "140"
    # the recorder's own CPU by part: every part there; the two that did this run's work took some, and the
    # writing thread's parts are within its whole (other is what is left of it)
    cpu = json.loads(a.metadata["recorder"]["cpu_s"])
    assert set(cpu) == {"start", "frames", "side", "write", "other", "bus_reader", "side_reader"}
    assert all(v >= 0 for v in cpu.values()) and cpu["frames"] > 0 and cpu["side"] > 0 and cpu["write"] > 0
    assert cpu["bus_reader"] > 0 and cpu["side_reader"] > 0
    # and `hil trace info` says so, as numbers (--json) and in one line; a simulated trace has no recorder
    from hil.trace.info import format_info, info

    r = info(a)
    assert r["recorder"]["frames"] == 140 and r["recorder"]["bus_frames_dropped"] == 0 and r["recorder"]["cpu_s"] == cpu
    line = next(ln for ln in format_info(r).splitlines() if ln.startswith("recorder: "))
    assert line.startswith("recorder: 140 frames (0 undecoded)") and "its CPU" in line and "write" in line
    assert "recorder" not in info(b)
    assert set(a.attachments) == set(b.attachments) == {"config.resolved.yaml", "design.json", "summary.json"}
    assert a.attachments["design.json"].data == b.attachments["design.json"].data
    n_side = len(sim.ts["t_ns"]) + 2 * len(sim.ts["fw_t_ns"]) + 1  # truth, internals + timing, summary
    assert a.metadata["side_channel"]["test"] == f'{{"sent": {n_side}, "dropped": 0}}'
    assert not os.path.exists(side)


def test_monotonic_clock_log_time_is_since_run_start(tmp_path):
    ch = _channel()
    listener = can.Bus(interface="virtual", channel=ch)
    t0 = time.monotonic_ns()
    rec = Recorder(tmp_path / "rt.mcap", bus=listener, clock="monotonic", t0_ns=t0)
    th = _run_in_thread(rec)
    sent_at = []
    try:
        with can.Bus(interface="virtual", channel=ch) as sender:
            for i in range(5):
                sent_at.append(time.monotonic_ns() - t0)
                sender.send(can.Message(arbitration_id=0x181, data=[i] * 8, is_extended_id=False))
                time.sleep(0.002)
            deadline = time.monotonic() + 30
            while rec.frames.frames < 5 and time.monotonic() < deadline:
                time.sleep(0.01)
    finally:
        rec.request_stop()
        th.join(timeout=30)
        listener.shutdown()
    trace = read_trace(tmp_path / "rt.mcap")
    assert trace.time_base == "monotonic" and trace.layout() is None
    got = [t for t, _p in trace.topic(sc.FRAMES)]
    assert len(got) == 5 and got == sorted(got)
    end = time.monotonic_ns() - t0
    for s, g in zip(sent_at, got):
        assert s - 50_000_000 <= g <= end  # stamped around when it was sent (virtual stamps at send), never later
    assert [p["data"] for _t, p in trace.topic(sc.FRAMES)] == [base64.b64encode(bytes([i] * 8)).decode()
                                                               for i in range(5)]


def test_side_channel_never_blocks_keeps_a_backlog_and_counts_drops(tmp_path):
    path = str(tmp_path / "full.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)  # nobody reads for now: the kernel queue fills up
    server.setblocking(False)

    def drain() -> int:
        got = 0
        while True:
            try:
                kind, content = decode_datagram(server.recv(1 << 16))
            except BlockingIOError:
                return got
            assert kind == "B"
            got += len(content)

    try:
        side = SideChannel(path, "fw", batch_max=1, max_backlog=16)
        t = time.monotonic()
        for k in range(500):
            side.send("/timing/firmware", k, {"k": k, "lateness_ns": 0, "compute_ns": 1, "overrun": False})
        assert time.monotonic() - t < 5.0, "send must not wait for the reader"
        assert side.dropped > 0 and side.pending == 16  # the backlog is bounded, the overflow counted
        assert side.sent + side.dropped + side.pending == 500
        received = drain()
        assert received == side.sent
        while side.pending:  # the backlog goes out with later flushes once there is room
            side.flush()
            received += drain()
        assert received == side.sent == 500 - side.dropped
        sent, dropped = side.close()
        server.setblocking(True)
        server.settimeout(5)
        kind, content = decode_datagram(server.recv(1 << 16))
        assert (kind, tuple(content)) == ("R", ("fw", sent, dropped))
    finally:
        server.close()


def test_side_channel_without_recorder_is_a_one_line_error(tmp_path):
    from hil.recording.side import SideChannelError

    with pytest.raises(SideChannelError, match="is the recorder running"):
        SideChannel(str(tmp_path / "none.sock"))


@pytest.mark.parametrize("fork", [True, False], ids=["forked", "spawned"])
def test_recorder_process_handshake_sigterm_and_kill(tmp_path, fork):
    side = str(tmp_path / "p.sock")
    out = tmp_path / "proc.mcap"
    rec = RecorderProcess.start(out, side_path=side, clock="monotonic", mode="realtime", fork=fork)
    s = SideChannel(side, "node", batch_max=8)  # connects: the socket exists once start() returned (handshake)
    for k in range(100):
        s.send("/timing/firmware", k * 1000, {"k": k, "lateness_ns": k, "compute_ns": 5, "overrun": k == 7})
    sent, dropped = s.close()
    assert rec.stop() == 0
    trace = read_trace(out)
    assert trace.complete
    msgs = trace.topic("/timing/firmware")
    assert sent + dropped == 100 and len(msgs) == sent > 0  # what was counted as sent is in the trace
    assert [p["k"] for _t, p in msgs] == sorted(p["k"] for _t, p in msgs)
    assert trace.metadata["side_channel"]["node"] == f'{{"sent": {sent}, "dropped": {dropped}}}'

    # killed: the file is still readable up to the recorder's last flush
    out2 = tmp_path / "killed.mcap"
    rec = RecorderProcess.start(out2, side_path=side, clock="monotonic", fork=fork)
    with SideChannel(side, "node", blocking=True) as s:
        for k in range(50):
            s.send("/timing/firmware", k, {"k": k, "lateness_ns": 0, "compute_ns": 5, "overrun": False})
    deadline = time.monotonic() + 30  # the recorder flushes every 0.5 s; wait until the file shows the messages
    while time.monotonic() < deadline and len(read_trace(out2).topic("/timing/firmware")) < 50:
        time.sleep(0.1)
    rec.proc.send_signal(signal.SIGKILL)
    rec.proc.wait()
    t = read_trace(out2)
    assert not t.complete and "truncated" in t.note
    assert len(t.topic("/timing/firmware")) == 50


@pytest.mark.parametrize("fork", [True, False], ids=["forked", "spawned"])
def test_recorder_process_reports_a_bad_bus_in_one_line(tmp_path, fork):
    from hil.errors import HilError

    with pytest.raises(HilError, match="recorder did not start: hil: error: .*transport") as e:
        RecorderProcess.start(tmp_path / "x.mcap", transport="no_such_interface", channel="x", timeout=60, fork=fork)
    assert "Traceback" not in str(e.value) and "\n" not in str(e.value)


def test_a_forked_recorder_holds_none_of_its_parents_descriptors(tmp_path, capfd):
    """A forked recorder closes what it inherited (a pipe end kept open in it would hide the EOF its parent
    waits for), writes nothing to the parent's stdout, and names itself for ps / top."""
    from hil.recording.recorder import can_fork

    if not can_fork():
        pytest.skip("this process cannot fork the recorder (not Linux, or other threads running)")
    r, w = os.pipe()
    rec = RecorderProcess.start(tmp_path / "f.mcap", side_path=str(tmp_path / "f.sock"), clock="monotonic", fork=True)
    try:
        os.close(w)
        assert os.read(r, 1) == b""  # EOF at once: the recorder has no copy of w
        assert Path(f"/proc/{rec.proc.pid}/comm").read_text().strip() == "hil-recorder"
    finally:
        os.close(r)
        assert rec.stop() == 0
    assert capfd.readouterr().out == ""
    assert read_trace(tmp_path / "f.mcap").complete


def test_a_forked_recorder_takes_its_parents_loaded_config(tmp_path):
    """With `loaded_config`, a forked recorder uses the parent's RunConfig (no second read and check of the
    file): the trace's config facts name the user's file, not the copy the recorder was pointed at, and its
    config.resolved.yaml is the text the parent gave. The file given is a decoy to prove it is not read;
    spawned, the recorder reads it (and names it)."""
    from hil import config
    from hil.recording.recorder import can_fork

    if not can_fork():
        pytest.skip("this process cannot fork the recorder (not Linux, or other threads running)")
    cfg = config.load("ch5_fig5_4")
    text = config.dump(cfg)
    decoy = tmp_path / "copy.yaml"
    decoy.write_text(config.dump(config.load("ch6_case_ii")))
    for fork in (True, False):
        out = tmp_path / f"cfg-{fork}.mcap"
        rec = RecorderProcess.start(out, side_path=str(tmp_path / "c.sock"), config=str(decoy), clock="monotonic",
                                    fork=fork, loaded_config=cfg, config_text=text)  # fmt: skip
        assert rec.stop() == 0
        t = read_trace(out)
        facts = t.metadata["config"]
        if fork:
            assert facts["name"] == "ch5_fig5_4" and facts["path"] == str(cfg.path) and facts["n_joints"] == "2"
            assert t.attachments["config.resolved.yaml"].data.decode() == text
        else:  # a fresh interpreter has only the file
            assert facts["name"] == "ch6_case_ii" and facts["path"] == str(decoy) and facts["n_joints"] == "3"


@pytest.mark.slow
def test_lockstep_bus_run_trace_equals_simulate_and_info_counts_its_frames(sim, sim_trace, bus_dir, tmp_path):
    """The real two-process lockstep runtime over the local bus, recorded by the recorder process."""

    import yaml

    from hil import config
    from hil.trace.info import info

    try:
        from hil.runtime import launcher
        from hil.transports.localbus import HubProcess
    except ImportError as e:  # pragma: no cover
        pytest.skip(f"runtime not available: {e}")
    ch = _channel()
    doc = yaml.safe_load(open(sim.cfg.path))
    doc["bus"] = {"transport": "local", "channel": ch}
    p = tmp_path / "golden_bus.yaml"
    p.write_text(yaml.safe_dump(doc))
    cfg = config.load(p)
    hub = HubProcess(ch).start()
    try:
        # the launcher records itself: recorder after the hub and before the nodes, channels after collect
        summary = launcher.run(cfg, "lockstep", "local", tmp_path / "run")
    finally:
        hub.stop()
    path = tmp_path / "run" / "trace.mcap"
    bus_trace = read_trace(path)
    r = compare(bus_trace, read_trace(sim_trace))
    assert r["same"], format_compare(r)
    # start-up (the master's bring-up: SDO, NMT, heartbeats both ways) and the NMT stop
    assert r["timeline"]["other_frames_a"].keys() == {"0x701 HB_1", "0x702 HB_2", "0x000 NMT", "0x601 SDORX_1",
                                                      "0x602 SDORX_2", "0x581 SDOTX_1", "0x582 SDOTX_2", "0x77F HB_127"}
    assert {"config.resolved.yaml", "design.json", "summary.json"} <= set(bus_trace.attachments)
    assert bus_trace.metadata["run"]["mode"] == "lockstep" and bus_trace.complete
    # the channels came live from the nodes (hil.recording.live); the launcher sent only the summary
    side = {k: json.loads(v) for k, v in bus_trace.metadata["side_channel"].items()}
    assert side == {"plant": {"sent": len(sim.ts["t_ns"]), "dropped": 0},
                    "firmware": {"sent": 2 * len(sim.ts["fw_t_ns"]), "dropped": 0},
                    "launcher": {"sent": 1, "dropped": 0}}  # fmt: skip
    # trace info reports exactly the frames the run sent (the launcher's own listener counted them)
    counted = summary["bus"]["frames_per_id"]
    per_id = {i["id"]: i["count"] for i in info(bus_trace)["frames"]["per_id"]}
    assert per_id == counted


def _recorded(tmp_path, name: str, send) -> tuple[dict, dict]:
    """The messages per topic (log time, JSON bytes, in file order) a Recorder (side channel only) wrote for
    what `send(side)` sent, and the trace's side_channel metadata."""
    from mcap.reader import make_reader

    side = str(tmp_path / f"{name}.sock")
    rec = Recorder(tmp_path / f"{name}.mcap", side_path=side, clock="monotonic", t0_ns=0)
    th = _run_in_thread(rec)
    try:
        with SideChannel(side, "node", blocking=True) as s:
            send(s)
    finally:
        rec.request_stop()
        th.join(timeout=30)
    got: dict = {}
    with open(tmp_path / f"{name}.mcap", "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            got.setdefault(channel.topic, []).append((message.log_time, message.data))
    return got, read_trace(tmp_path / f"{name}.mcap").metadata["side_channel"]


def test_rows_sent_as_columns_are_recorded_as_the_rows_sent_one_by_one(tmp_path):
    """SideChannel.send_columns (the nodes' live streams) against send row by row: the same messages, bytes
    and order on each topic (None members left out, nested lists, non-finite numbers, more rows than one
    column record holds), counted in rows; a real-time /timing/firmware block goes through the latency join."""
    from hil.recording.live import APPLY_TOPIC, SYNC_TX_KEY
    from hil.recording.side import COLUMN_ROWS

    m = COLUMN_ROWS + 17
    times = [1000 * i for i in range(m)]
    truth = (("theta", "error_norm", "flag"),
             ([[0.1 * i, -0.5 * i] for i in range(m)], [float("nan") if i % 50 == 3 else i / 7 for i in range(m)],
              [None if i % 3 else True for i in range(m)]))  # fmt: skip
    k = list(range(40))
    timing = (("k", "lateness_ns", "overrun", "missed_feedback", "compute_ns", SYNC_TX_KEY),
              (k, [3 * i for i in k], [0] * 40, [i % 9 == 4 for i in k], [None if i % 9 == 4 else 100 + i for i in k],
               [10_000 + 1000 * i for i in k]))  # fmt: skip
    apply = {"i": k[:30], "apply_mono": [10_500 + 1000 * i for i in k[:30]], "final_below": 30}

    def rows(names, cols):
        return [dict(zip(names, r)) for r in zip(*cols)]

    def by_rows(s):
        for t, row in zip(times, rows(*truth)):
            s.send(sc.TRUTH, t, row)
        for i, row in zip(k, rows(*timing)):
            s.send("/timing/firmware", 500 * i, row)
        s.send(APPLY_TOPIC, 0, apply)

    def by_columns(s):
        s.send_columns(sc.TRUTH, times, *truth)
        s.send_columns("/timing/firmware", [500 * i for i in k], *timing)
        s.send(APPLY_TOPIC, 0, apply)

    a, meta_a = _recorded(tmp_path, "rows", by_rows)
    b, meta_b = _recorded(tmp_path, "cols", by_columns)
    assert a == b and len(a[sc.TRUTH]) == m and len(a["/timing/firmware"]) == 40
    assert meta_a == meta_b == {"node": f'{{"sent": {m + 41}, "dropped": 0}}'}
    lat = [json.loads(d).get("latency_ns") for _t, d in b["/timing/firmware"]]
    assert lat == [500] * 30 + [None] * 10  # joined with the plant's stamps where there are any
    assert all(b"null" not in d and b"NaN" not in d for _t, d in b[sc.TRUTH])


def test_the_launchers_messages_sent_as_columns_are_the_messages_sent_one_by_one(tmp_path):
    """BusRunRecording.finish's `messages` (a real-time run's /plant/instants): runs of one topic and one set
    of keys go as column records; the trace has the messages `send` one by one gives, offset applied."""
    from hil.recording.bus_run import _send_as_columns

    msgs = [("/plant/instants", 100 * i, {"k": i, "sample_ns": 7 * i, **({"latency_ns": i} if i % 5 else {})})
            for i in range(600)]  # fmt: skip
    msgs[300:300] = [(sc.EVENT, 5, {"level": "info", "source": "x", "text": "between"})]

    a, meta_a = _recorded(tmp_path, "one", lambda s: [s.send(t, tt + 1000, p) for t, tt, p in msgs])
    b, meta_b = _recorded(tmp_path, "cols", lambda s: _send_as_columns(s, msgs, 1000))
    assert a == b and len(b["/plant/instants"]) == 600 and meta_a == meta_b
    assert [json.loads(d) for _t, d in b["/plant/instants"]][:6] == [p for _, _, p in msgs[:6]]


def test_datagrams_of_every_size_are_recorded_whole_after_larger_ones(tmp_path):
    """The recorder receives side datagrams into one reused buffer: a short datagram after a long one must
    come out as itself (no bytes of the one before), each message once, in order."""
    sizes = [30_000, 10, 2_000, 0, 31_000, 5, 1]  # bytes of text per message, one datagram each (flushed)

    def send(s):
        for i, n in enumerate(sizes):
            s.send(sc.EVENT, i, {"level": "info", "source": "node", "text": chr(97 + i) * n})
            s.flush()

    got, meta = _recorded(tmp_path, "sizes", send)
    assert [(t, json.loads(d)["text"]) for t, d in got[sc.EVENT]] == [(i, chr(97 + i) * n) for i, n in enumerate(sizes)]
    assert meta == {"node": f'{{"sent": {len(sizes)}, "dropped": 0}}'}
