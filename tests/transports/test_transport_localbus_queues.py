"""The local bus as CAN behaves: per-receiver queues (a slow node loses its own frames only, counted),
delivery on close, who is on a channel, private channels.

Deterministic: every wait is for a frame whose arrival proves what the hub has done before it (the hub
handles each node's packets in order and hands each frame to every node before reading the next).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from transport_testlib import LineReader, counter_of, numbered_frame, recv_n

from hil.cli import build_parser
from hil.transports import TransportError, check_channel, socket_path, unique_channel
from hil.transports.localbus import HubProcess, LocalBus, NodeInfo, channel_nodes, run_hub, wire
from hil.transports.localbus.bus import _CREDIT_STEPS, _MAX_CREDIT_STEP


def _by_name(channel: str) -> dict[str, NodeInfo]:
    return {n.name: n for n in channel_nodes(channel)}


def test_receiver_that_never_reads_loses_exactly_the_overflow(hub, channel):
    n_sent, cap = 1000, 100
    with (LocalBus(channel, name="sender") as tx, LocalBus(channel, name="reader") as rx,
          LocalBus(channel, name="lazy", rx_queue=cap) as lazy):
        for i in range(n_sent):
            tx.send(numbered_frame(i))  # never waits for `lazy`
        got = recv_n(rx, n_sent)
        assert [counter_of(m) for m in got] == list(range(n_sent)) and rx.rx_dropped == 0
        seqs = [m.seq for m in got]
        assert seqs == list(range(seqs[0], seqs[0] + n_sent))
        # the other reader's frames reach the sender too
        for i in range(50):
            rx.send(numbered_frame(i, 0x201))
        assert [counter_of(m) for m in recv_n(tx, 50)] == list(range(50))
        recv_n(lazy, 0)
        info = _by_name(channel)
        assert info["lazy"].delivered == cap and info["lazy"].dropped == n_sent + 50 - cap
        assert info["lazy"].queued == cap and info["lazy"].rx_queue == cap
        assert info["reader"].dropped == 0 and info["reader"].delivered == n_sent
        assert info["sender"].dropped == 0 and info["sender"].delivered == 50
        assert info["sender"].sent == n_sent and info["reader"].sent == 50
        # lazy gets the first `cap` frames, then the next frame carries its drop count and a seq gap
        first = recv_n(lazy, cap)
        assert [m.seq for m in first] == seqs[:cap] and lazy.rx_dropped == 0 and lazy.recv(0) is None
        lazy.send(numbered_frame(0, 0x202))  # behind its read reports on its socket: once rx has it, the hub has them
        assert counter_of(rx.recv(30)) == 0
        tx.send(numbered_frame(n_sent))
        last = lazy.recv(30)
        assert counter_of(last) == n_sent and lazy.rx_dropped == n_sent + 50 - cap
        assert last.seq - first[-1].seq - 1 == n_sent + 50 - cap + 1  # the dropped ones and its own frame


def test_send_only_node_receives_nothing_and_drops_nothing(hub, channel):
    with LocalBus(channel, name="replay", rx_queue=0) as tx, LocalBus(channel, name="reader") as rx:
        rx.send(numbered_frame(1, 0x201))
        tx.send(numbered_frame(2))
        assert counter_of(rx.recv(30)) == 2
        info = _by_name(channel)
        assert (info["replay"].delivered, info["replay"].dropped) == (0, 0) and tx.recv(0) is None


@pytest.fixture(scope="module")
def shared_channel(bus_dir):
    """One hub for every example of the property test (fresh nodes per example)."""
    ch = unique_channel("prop")
    with HubProcess(ch):
        yield ch


@settings(max_examples=15, deadline=None)
@given(cap=st.integers(1, 40), phases=st.lists(st.tuples(st.integers(0, 60), st.integers(0, 60)), min_size=1,
                                               max_size=4))
def test_drops_match_a_model_of_the_queue(shared_channel, cap, phases):
    """Bursts to a receiver that reads some frames between them: drops as a model of the hub's queue says.

    Model: the hub accepts a frame for the receiver while (accepted - reported read) < cap, where the
    receiver reports its read count each time it has read `step` frames more than it last reported.
    """
    channel = shared_channel
    step = max(1, min(_MAX_CREDIT_STEP, cap // _CREDIT_STEPS))
    accepted = reported = read = dropped = 0
    with LocalBus(channel) as tx, LocalBus(channel) as rx, LocalBus(channel, rx_queue=cap) as slow:
        k = 0
        for burst, reads in phases:
            for _ in range(burst):
                tx.send(numbered_frame(k))
                k += 1
                if accepted - reported < cap:
                    accepted += 1
                else:
                    dropped += 1
            recv_n(rx, burst)  # the hub has handled the whole burst
            for _ in range(min(reads, accepted - read)):
                recv_n(slow, 1)
                read += 1
                if read - reported >= step:
                    reported = read
            slow.send(numbered_frame(0, 0x202))  # after its credits on its socket: the hub has seen them
            assert counter_of(rx.recv(30)) == 0 and counter_of(tx.recv(30)) == 0
        info = {n.number: n for n in channel_nodes(channel)}[slow.node_id]
        assert (info.delivered, info.dropped, info.queued) == (accepted, dropped, accepted - reported)
        recv_n(slow, accepted - read)
        assert slow.recv(0) is None


@contextlib.contextmanager
def _hub_stopped(hub):
    """The hub process stopped (SIGSTOP) inside the block: whatever nodes do meanwhile waits in their sockets."""
    os.kill(hub.pid, signal.SIGSTOP)
    os.waitid(os.P_PID, hub.pid, os.WSTOPPED)  # returns once it is stopped (it is our child)
    try:
        yield
    finally:
        os.kill(hub.pid, signal.SIGCONT)


def test_last_frame_reaches_every_reader_after_a_storm_on_graceful_close(hub, channel):
    """The firmware closes with unread frames in its queue while the hub has not read its last frames yet
    (the hub is stopped meanwhile): the kernel then reports a reset to the hub before those frames."""
    with (LocalBus(channel, name="plant") as plant, LocalBus(channel, name="obs") as obs,
          LocalBus(channel, name="lazy", rx_queue=10)):
        fw = LocalBus(channel, name="firmware")
        for i in range(1000):
            fw.send(numbered_frame(i, 0x080))  # the SYNC storm; lazy does not read
        storm = recv_n(obs, 1000)  # the hub has read them all (its socket from fw is empty again)
        for i in range(100):
            plant.send(numbered_frame(i, 0x181))  # firmware never reads these (fewer than its socket holds)
        recv_n(obs, 100)  # so they are in the firmware's socket (a waiting send would have read them)
        with _hub_stopped(hub):
            for i in range(1000, 1100):
                fw.send(numbered_frame(i, 0x080))
            fw.send(numbered_frame(7, 0x000))  # NMT stop, then close with unread frames in its queue
            fw.shutdown()
        got = recv_n(plant, 1101)
        assert [counter_of(m) for m in got[:-1]] == list(range(1100))
        assert (got[-1].arbitration_id, counter_of(got[-1])) == (0x000, 7)
        assert [(m.arbitration_id, counter_of(m)) for m in storm + recv_n(obs, 101)] == [
            (m.arbitration_id, counter_of(m)) for m in got]  # every reader, the same frames


def test_last_frame_reaches_every_reader_when_a_node_exits_without_closing(hub, channel, nodes):
    """A node that exits with unread frames (no BYE: the kernel closes its socket) while the hub has not
    read its last frames: the hub gets ECONNRESET before them and must still deliver them."""
    with LocalBus(channel, name="plant") as plant, LocalBus(channel, name="obs") as obs:
        nodes.start("--channel", channel, "--id", "0x000", "--count", "100", "--expect", "0", "--mode",
                    "send-first", "--abrupt")
        assert LineReader(nodes.procs[0].stdout).line(120).strip() == "READY"
        for i in range(100):
            plant.send(numbered_frame(i, 0x181))  # the node never reads these (fewer than its socket holds)
        recv_n(obs, 100)  # so they are in the node's socket
        with _hub_stopped(hub):
            nodes.procs[0].stdin.write("GO\n")
            nodes.procs[0].stdin.flush()
            assert nodes.procs[0].wait(120) == 0
        assert [counter_of(m) for m in recv_n(plant, 100)] == list(range(100))
        assert [counter_of(m) for m in recv_n(obs, 100)] == list(range(100))


def test_channel_nodes_show_names_pids_and_run_ids(hub, channel):
    with (LocalBus(channel, name="plant", run_id="run-A") as a,
          can.Bus(interface="hil_local", channel=channel, name="plant", run_id="run-B") as b,
          LocalBus(channel) as c):
        nodes = channel_nodes(channel)
        assert [(n.number, n.name, n.run_id, n.pid) for n in nodes] == [
            (a.node_id, "plant", "run-A", os.getpid()), (b.node_id, "plant", "run-B", os.getpid()),
            (c.node_id, c.name, "", os.getpid())]
        assert c.name and c.name == LocalBus.__init__.__globals__["program_name"]()
        assert {n.run_id for n in nodes if n.run_id} == {"run-A", "run-B"}  # two runs on one channel: visible
    assert channel_nodes(channel) == []


def test_channel_nodes_without_hub_is_one_line(channel):
    with pytest.raises(TransportError, match=f"no local bus hub on channel '{channel}'") as exc:
        channel_nodes(channel)
    assert "\n" not in str(exc.value)


def test_too_long_name_and_bad_queue_are_one_line_errors(hub, channel):
    with pytest.raises(TransportError, match="longer than 255 bytes"):
        LocalBus(channel, name="x" * 300)
    with pytest.raises(TransportError, match="rx_queue -1"):
        LocalBus(channel, rx_queue=-1)
    with LocalBus(channel, rx_queue="7", name="cfg") as b:  # python-can config files give strings
        assert b.rx_queue == 7 and _by_name(channel)["cfg"].rx_queue == 7


def test_old_wire_version_gets_a_version_answer(hub, channel):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    s.settimeout(30)
    s.connect(os.fspath(socket_path(channel)))
    s.send(wire.pack_hello(0, os.getpid(), 1, "old", "", version=1))
    version, status, _, _ = wire.unpack_ack(s.recv(64))
    assert (version, status) == (wire.VERSION, wire.ST_VERSION)
    s.close()
    assert channel_nodes(channel) == []


def test_unique_channel_is_fresh_and_usable(bus_dir):
    names = {unique_channel() for _ in range(50)}
    assert len(names) == 50 and all(check_channel(n) == n and n.startswith(f"run-{os.getpid()}-") for n in names)
    ch = unique_channel("rec")
    with HubProcess(ch), LocalBus(ch, name="n") as b:
        assert [n.name for n in channel_nodes(ch)] == ["n"] and b.channel == ch
    for bad in ("a/b", "", "x" * 41, 3):
        with pytest.raises(TransportError):
            unique_channel(bad)


def test_unique_channel_checks_the_socket_path_length(monkeypatch):
    monkeypatch.setenv("HIL_BUS_DIR", "/tmp/" + "d" * 80)
    with pytest.raises(TransportError, match="longer than 107 bytes"):
        unique_channel()


def test_verbose_hub_logs_each_node_with_its_counts(channel, capfd):
    r, w = os.pipe()
    sr, sw = os.pipe()
    t = threading.Thread(target=run_hub, args=(channel, w), kwargs={"stop_fd": sr, "verbose": True})
    t.start()
    try:
        assert LineReader(r).line(60).startswith("READY ")
        with LocalBus(channel, name="fw", run_id="r1") as a, LocalBus(channel, name="lazy", rx_queue=2):
            for i in range(5):
                a.send(numbered_frame(i))
            with LocalBus(channel, name="probe") as p:
                a.send(numbered_frame(5))
                p.recv(30)  # every earlier frame has been handled
    finally:
        os.write(sw, b"x")
        t.join(30)
        for fd in (r, sr, sw):
            os.close(fd)
    err = capfd.readouterr().err
    assert f"node 1 'fw' (pid {os.getpid()}, run r1) joined (rx_queue 65536)" in err
    # "left" if the hub read the node's BYE before its stop, else "still connected at stop": same counts
    assert re.search(r"'lazy' \(pid \d+\) (left|still connected at stop): sent 0, delivered 2, dropped 4 "
                     r"\(rx_queue 2\), unread 2", err), err
    assert re.search(r"'fw' \(pid \d+, run r1\) (left|still connected at stop): sent 6, delivered 0, dropped 0", err)


def test_hil_bus_cli_takes_verbose():
    args = build_parser().parse_args(["bus", "ch1", "-v"])
    assert (args.channel, args.verbose, args.ready_fd) == ("ch1", True, None)
    assert build_parser().parse_args(["bus"]).channel == "hil0"


def test_a_paused_can_logger_loses_only_its_own_frames(hub, channel):
    """Issue 8: a paused `python -m can.logger` used to stall the bus. Now it only loses its own frames,
    counted; its queue size and name come through python-can's --bus-kwargs."""
    proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "hil_local", "-c", channel, "--bus-kwargs",
                             "rx_queue=50", "name=paused-logger"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    out = LineReader(proc.stdout)
    try:
        lines: list[str] = []
        while not any("Connected to LocalBus" in ln for ln in lines):
            line = out.line(60)
            assert line, f"can.logger did not connect: {lines} {proc.stderr.read() if proc.poll() is not None else ''}"
            lines.append(line)
        os.kill(proc.pid, signal.SIGSTOP)
        os.waitid(os.P_PID, proc.pid, os.WSTOPPED)
        try:
            with LocalBus(channel, name="firmware") as tx, LocalBus(channel, name="plant") as rx:
                for i in range(500):
                    tx.send(numbered_frame(i))
                assert [counter_of(m) for m in recv_n(rx, 500)] == list(range(500))
                info = _by_name(channel)
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        logger = info["paused-logger"]
        assert (logger.rx_queue, logger.delivered, logger.dropped, logger.pid) == (50, 50, 450, proc.pid)
        assert info["plant"].dropped == 0 and info["firmware"].sent == 500
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
