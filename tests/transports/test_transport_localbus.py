"""The local bus: hub + nodes in separate processes, one total order, lossless back-pressure, python-can glue."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import can
import pytest
from transport_testlib import LineReader

from hil.protocol import Layout
from hil.transports import TransportError, hub_running, list_channels, runtime_dir, socket_path
from hil.transports.localbus import HubProcess, LocalBus, LocalMessage, channel_nodes
from hil.transports.localbus.hub import main as hub_main


def test_hub_start_stop_cleans_up(channel):
    hub = HubProcess(channel).start()
    path = socket_path(channel)
    assert path.exists() and hub_running(channel) and channel in list_channels()
    assert hub.stop() == 0
    assert not path.exists() and not hub_running(channel)


def test_two_nodes_exchange_codec_frames(hub, channel):
    lo = Layout.build(3, "cia402")
    with LocalBus(channel) as plant, LocalBus(channel) as firmware:
        for m in [lo.encode_sync(1), *lo.encode_command([10, -20, 30])]:
            firmware.send(m)
        assert lo.decode(plant.recv(5)).values == {"counter": 1}
        assert lo.decode_command([plant.recv(5) for _ in range(3)]) == (10, -20, 30)
        for m in lo.encode_feedback([1, 2, 3], [-1, -2, -3]):
            plant.send(m)
        assert lo.decode_feedback([firmware.recv(5) for _ in range(3)]) == ((1, 2, 3), (-1, -2, -3))
        # the sender does not get its own frames
        assert plant.recv(0) is None and firmware.recv(0) is None


def test_fd_extended_error_and_remote_frames_are_carried(hub, channel):
    lo = Layout.build(3, "fd")
    with LocalBus(channel) as a, LocalBus(channel) as b:
        sent = [*lo.encode_feedback([1, 2, 3], [4, 5, 6]),
                can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02"),
                can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=6),
                can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, is_fd=True, bitrate_switch=False,
                            error_state_indicator=True, data=bytes(range(64))),
                can.Message(arbitration_id=0x20000004, is_extended_id=True, is_error_frame=True, dlc=8, data=bytes(8))]
        sent[-1].arbitration_id = 0x004
        for m in sent:
            a.send(m)
        for m in sent:
            r = b.recv(5)
            assert isinstance(r, LocalMessage) and r.is_rx and r.channel == channel
            for attr in ("arbitration_id", "is_extended_id", "is_fd", "bitrate_switch", "error_state_indicator",
                         "is_error_frame", "is_remote_frame", "dlc"):
                assert getattr(r, attr) == getattr(m, attr), attr
            assert bytes(r.data) == bytes(m.data)
        assert lo.decode_feedback([sent[0]]) == ((1, 2, 3), (4, 5, 6))


def test_timestamps_are_kernel_realtime_stamps(hub, channel):
    with LocalBus(channel) as a, LocalBus(channel) as b:
        before = time.time_ns()
        a.send(can.Message(arbitration_id=1, is_extended_id=False, data=b"x"))
        r = b.recv(5)
        after = time.time_ns()
        assert isinstance(r.timestamp_ns, int) and before <= r.timestamp_ns <= after
        assert r.timestamp == pytest.approx(r.timestamp_ns / 1e9, abs=1e-6)


def test_receive_own_messages(hub, channel):
    with LocalBus(channel, receive_own_messages=True) as a, LocalBus(channel) as b:
        a.send(can.Message(arbitration_id=5, is_extended_id=False, data=b"1"))
        echo, other = a.recv(5), b.recv(5)
        assert echo.is_rx is False and other.is_rx is True and echo.seq == other.seq


def test_fd_frames_skip_classic_only_nodes(hub, channel):
    with LocalBus(channel) as a, LocalBus(channel, fd=False) as classic:
        a.send(can.Message(arbitration_id=7, is_extended_id=False, is_fd=True, data=bytes(12)))
        a.send(can.Message(arbitration_id=8, is_extended_id=False, data=b"c"))
        r = classic.recv(5)
        assert r.arbitration_id == 8 and classic.recv(0) is None
        with pytest.raises(can.CanOperationError, match="fd=False"):
            classic.send(can.Message(arbitration_id=9, is_fd=True, data=bytes(12)))


def test_software_filters(hub, channel):
    with LocalBus(channel) as a, LocalBus(channel, can_filters=[{"can_id": 0x180, "can_mask": 0x780}]) as b:
        for arb in (0x080, 0x181, 0x201, 0x182):
            a.send(can.Message(arbitration_id=arb, is_extended_id=False, data=b""))
        assert [b.recv(5).arbitration_id, b.recv(5).arbitration_id] == [0x181, 0x182]
        assert b.recv(0) is None


def test_invalid_frames_are_refused(hub, channel):
    with LocalBus(channel) as a:
        with pytest.raises(ValueError, match="invalid frame"):
            a.send(can.Message(arbitration_id=0x800, is_extended_id=False, data=b""))
        with pytest.raises(ValueError, match="invalid frame"):
            a.send(can.Message(arbitration_id=1, is_extended_id=False, data=bytes(9)))


def test_total_order_across_processes(hub, channel, nodes):
    """Three talkers and a listener: every frame has one seq, identical in every receiver, no gaps, no own frames."""
    n = 3000
    talkers = [nodes.start("--channel", channel, "--id", hex(0x100 + k), "--count", str(n), "--expect", str(2 * n))
               for k in range(3)]
    assert len(talkers) == 3
    nodes.start("--channel", channel, "--count", "0", "--expect", str(3 * n))
    results = nodes.go()
    listener = results[-1]["got"]
    assert [s for s, _, _ in listener] == list(range(listener[0][0], listener[0][0] + 3 * n))  # no gaps
    order = {(arb, c): s for s, arb, c in listener}
    assert len(order) == 3 * n
    for k, res in enumerate(results[:3]):
        got = res["got"]
        assert len(got) == 2 * n
        assert all(arb != 0x100 + k for _, arb, _ in got)  # never its own frames
        seqs = [s for s, _, _ in got]
        assert seqs == sorted(seqs)
        assert all(order[(arb, c)] == s for s, arb, c in got)  # the same total order as the listener
    for arb in (0x100, 0x101, 0x102):  # each sender's frames in send order
        assert [c for _, a, c in listener if a == arb] == list(range(n))


def test_burst_with_slow_receiver_is_lossless_within_its_queue(hub, channel, nodes):
    """A slow receiver whose queue (the default) holds the whole burst loses nothing."""
    n = 20000
    nodes.start("--channel", channel, "--count", "0", "--expect", str(n), "--slow-every", "200")
    nodes.start("--channel", channel, "--id", "0x181", "--count", str(n), "--expect", "0")
    rx, _tx = nodes.go()
    assert [c for _, _, c in rx["got"]] == list(range(n))
    assert rx["rx_dropped"] == 0


def test_two_senders_that_read_only_after_sending_do_not_deadlock(hub, channel, nodes):
    n = 20000
    nodes.start("--channel", channel, "--id", "0x181", "--count", str(n), "--expect", str(n), "--mode", "send-first")
    nodes.start("--channel", channel, "--id", "0x201", "--count", str(n), "--expect", str(n), "--mode", "send-first",
                "--fd")
    a, b = nodes.go()
    assert [c for _, arb, c in a["got"]] == list(range(n)) and {arb for _, arb, _ in a["got"]} == {0x201}
    assert [c for _, arb, c in b["got"]] == list(range(n)) and {arb for _, arb, _ in b["got"]} == {0x181}


def test_send_timeout_when_the_hub_stays_blocked(hub, channel):
    """Only a hub that does not read makes a send wait (a receiver that does not read never does)."""
    with LocalBus(channel) as a, LocalBus(channel) as b, LocalBus(channel, rx_queue=1) as _never_reads:
        msg = can.Message(arbitration_id=1, is_extended_id=False, data=bytes(8))
        os.kill(hub.pid, signal.SIGSTOP)
        os.waitid(os.P_PID, hub.pid, os.WSTOPPED)
        try:
            sent = 0
            with pytest.raises(can.CanOperationError, match="send timed out after 0.2 s"):
                for sent in range(100000):  # noqa: B007
                    msg.data = bytearray(sent.to_bytes(8, "little"))
                    a.send(msg, timeout=0.2)
        finally:
            os.kill(hub.pid, signal.SIGCONT)
        assert sent > 0
        got = [int.from_bytes(b.recv(10).data, "little") for _ in range(sent)]
        assert got == list(range(sent)) and b.recv(0) is None  # the frame that timed out was not sent


def test_python_can_bus_through_entry_point(hub, channel):
    assert "hil_local" in can.interfaces.VALID_INTERFACES, (
        "the hil_local entry point is not installed: run `.venv/bin/pip install -e . --no-deps`")
    with can.Bus(interface="hil_local", channel=channel) as a, can.Bus(interface="hil_local", channel=channel) as b:
        assert isinstance(a, LocalBus)
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"hi"))
        assert bytes(b.recv(5).data) == b"hi"
    configs = LocalBus._detect_available_configs()
    assert {"interface": "hil_local", "channel": channel} in configs


def test_python_can_logger_receives_frames(hub, channel):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "hil_local", "-c", channel, "--fd"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    out = LineReader(proc.stdout)
    try:
        lines = []
        while not any("Connected to LocalBus" in ln for ln in lines):
            line = out.line(60)
            assert line, f"can.logger did not connect: {lines} {proc.stderr.read() if proc.poll() is not None else ''}"
            lines.append(line)
        assert [(n.name, n.pid) for n in channel_nodes(channel)] == [("can.logger", proc.pid)]  # default name
        lo = Layout.build(2, "fd")
        with LocalBus(channel) as bus:
            for m in [lo.encode_sync(9), *lo.encode_feedback([1, 2], [3, 4]),
                      can.Message(arbitration_id=0x18FF1234, is_extended_id=True, data=b"\xaa")]:
                bus.send(m)
            seen = ""
            while not all(k in seen for k in ("ID:      080", "ID:      181", "ID: 18ff1234")):
                line = out.line(60)
                assert line, f"can.logger output so far: {seen!r}"
                seen += line
        assert " F " in seen or "F BS" in seen  # the FD frame is shown as FD
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_no_hub_is_a_one_line_error(channel):
    with pytest.raises(TransportError) as exc:
        LocalBus(channel)
    text = str(exc.value)
    assert "\n" not in text and f"`hil bus {channel}`" in text and "`hil run`" in text
    with pytest.raises(TransportError, match="no local bus hub"):
        can.Bus(interface="hil_local", channel=channel)


def test_stale_socket_file_is_replaced_and_second_hub_refused(channel):
    runtime_dir(create=True)
    socket_path(channel).write_text("stale")
    with HubProcess(channel):
        with LocalBus(channel):
            pass
        with pytest.raises(TransportError, match=f"already running on channel '{channel}'"):
            HubProcess(channel).start()
        assert hub_main([channel]) == 1
    assert not socket_path(channel).exists()


def test_hub_stop_is_reported_to_nodes(channel):
    hub = HubProcess(channel).start()
    bus = LocalBus(channel)
    hub.stop()
    with pytest.raises(can.CanOperationError, match="hub closed the connection"):
        bus.recv(5)
    bus.shutdown()


def test_hub_main_sigint_cleans_up(channel):
    r, w = os.pipe()
    proc = subprocess.Popen([sys.executable, "-m", "hil.transports.localbus", channel, "--ready-fd", str(w)], pass_fds=(w,),
                            stderr=subprocess.PIPE, text=True)
    os.close(w)
    assert LineReader(r).line(60).startswith("READY ")
    os.close(r)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(30) == 0 and proc.stderr.read() == ""
    assert not socket_path(channel).exists()


def test_in_thread_hub_with_stop_fd(channel):
    import threading

    from hil.transports.localbus import run_hub

    r, w = os.pipe()
    sr, sw = os.pipe()
    t = threading.Thread(target=run_hub, args=(channel, w), kwargs={"stop_fd": sr})
    t.start()
    assert LineReader(r).line(60).startswith("READY ")
    os.close(r)
    with LocalBus(channel) as a, LocalBus(channel) as b:
        a.send(can.Message(arbitration_id=3, is_extended_id=False, data=b"t"))
        assert b.recv(5).arbitration_id == 3
    os.write(sw, b"x")
    t.join(30)
    assert not t.is_alive() and not socket_path(channel).exists()
    os.close(sr)
    os.close(sw)


@pytest.mark.parametrize("bad", ["", "a/b", "../x", "x" * 65, "-x", None, 3])
def test_bad_channel_names(bad):
    with pytest.raises(TransportError, match="plain name"):
        socket_path(bad)
    if bad is not None:
        with pytest.raises(TransportError, match="plain name"):
            LocalBus(bad)


def test_socket_path_rules(monkeypatch, tmp_path):
    monkeypatch.setenv("HIL_BUS_DIR", str(tmp_path))
    assert socket_path("hil0") == tmp_path / "hil0.sock"
    monkeypatch.delenv("HIL_BUS_DIR")
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert str(socket_path("hil0")) == "/run/user/1000/hil-bus/hil0.sock"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert str(socket_path("hil0")) == f"/tmp/hil-bus-{os.getuid()}/hil0.sock"
    monkeypatch.setenv("HIL_BUS_DIR", "/tmp/" + "d" * 100)
    with pytest.raises(TransportError, match="longer than 107 bytes"):
        socket_path("hil0")
