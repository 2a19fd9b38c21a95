"""The local bus's direct mode (`LocalBus(direct=True)`): the sender hands each frame to every direct peer
itself; the hub keeps the membership and forwards only to the nodes the sender does not reach (here a
plain node standing in for the recorder).

Deterministic: no sleeps. A frame that has been sent is in its receiver's socket when `send` returns
(AF_UNIX), and the hub is paused with SIGSTOP where a test needs the hub path to be slower than the
direct one.
"""

from __future__ import annotations

import contextlib
import copy
import os
import signal
from pathlib import Path

import can
import pytest
import yaml
from transport_testlib import counter_of, numbered_frame, recv_n

from hil import config
from hil.runtime import launcher
from hil.simulate import simulate
from hil.transports.localbus import LocalBus, channel_nodes

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"




def _link(bus: LocalBus, peers: int) -> None:
    """Let an existing node accept the connections of nodes that joined after it (two service passes
    per peer at most: accept, then read its LINK; both are in the socket already)."""
    for _ in range(2 * peers + 2):
        if len(bus.direct_peers) >= peers:
            return
        assert bus.recv(0) is None
    assert len(bus.direct_peers) >= peers, bus.direct_peers


@contextlib.contextmanager
def _hub_paused(hub):
    os.kill(hub.pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(hub.pid, signal.SIGCONT)


def test_direct_peers_get_frames_once_the_hub_forwards_only_to_the_others(hub, channel):
    with (LocalBus(channel, name="rec") as rec, LocalBus(channel, name="a", direct=True) as a,
          LocalBus(channel, name="b", direct=True) as b):
        assert b.direct_peers == [a.node_id] and a.direct_peers == []
        _link(a, 1)
        assert a.direct_peers == [b.node_id]
        for i in range(50):
            a.send(numbered_frame(i, 0x181))
            b.send(numbered_frame(i, 0x201))
        got_b, got_a = recv_n(b, 50), recv_n(a, 50)
        assert [(counter_of(m), m.arbitration_id, m.seq) for m in got_b] == [(i, 0x181, 0) for i in range(50)]
        assert [(counter_of(m), m.arbitration_id, m.seq) for m in got_a] == [(i, 0x201, 0) for i in range(50)]
        assert a.recv(0) is None and b.recv(0) is None  # nothing twice (the hub did not forward to them)
        got_rec = recv_n(rec, 100)
        assert rec.recv(0) is None
        seqs = [m.seq for m in got_rec]
        assert seqs == sorted(seqs) and len(set(seqs)) == 100  # the hub's total order, for the others
        for arb in (0x181, 0x201):
            assert [counter_of(m) for m in got_rec if m.arbitration_id == arb] == list(range(50))
        info = {n.name: n for n in channel_nodes(channel)}
        assert info["a"].delivered == info["b"].delivered == 0 and info["rec"].delivered == 100


def test_a_node_joining_late_gets_each_senders_frames_in_order_across_the_switch(hub, channel):
    """a's frames to b go through the hub until a has accepted b's connection, directly after it; with
    the hub paused the direct ones arrive first and must be held until the hub path has caught up."""
    with LocalBus(channel, name="a", direct=True) as a, LocalBus(channel, name="rec") as rec:
        for i in range(100):
            a.send(numbered_frame(i))  # nobody direct to receive them
        with LocalBus(channel, name="b", direct=True) as b:
            with _hub_paused(hub):
                for i in range(100, 200):
                    a.send(numbered_frame(i))  # to b through the (paused) hub: a has not accepted b yet
                _link(a, 1)  # a tells the hub (LINK, queued behind the frames above) and switches
                for i in range(200, 300):
                    a.send(numbered_frame(i))  # to b directly
                assert b.recv(0.05) is None  # held: the hub has not handed b the frames before the switch
            got = recv_n(b, 200)
            assert [counter_of(m) for m in got] == list(range(100, 300))
            assert [m.seq > 0 for m in got] == [True] * 100 + [False] * 100
            assert b.recv(0) is None
        assert [counter_of(m) for m in recv_n(rec, 300)] == list(range(300))


def test_a_receiver_that_never_reads_loses_only_its_own_frames_counted(hub, channel):
    n = 5000
    with (LocalBus(channel, name="lazy", direct=True, rx_queue=16) as lazy,
          LocalBus(channel, name="reader", direct=True) as reader, LocalBus(channel, name="rec") as rec):
        with LocalBus(channel, name="tx", direct=True) as tx:
            assert tx.direct_peers == sorted([lazy.node_id, reader.node_id])
            for i in range(n):
                tx.send(numbered_frame(i))  # never waits for `lazy`
            got = recv_n(reader, n)
            assert [counter_of(m) for m in got] == list(range(n)) and reader.rx_dropped == 0
            assert len(recv_n(rec, n)) == n and rec.rx_dropped == 0
            dropped_by_tx = tx.direct_drops[lazy.node_id]
            assert 0 < dropped_by_tx < n
            kept = []
            while (m := lazy.recv(0)) is not None:
                kept.append(counter_of(m))
            assert kept == sorted(kept) and len(kept) == n - dropped_by_tx
            tx.send(numbered_frame(n))  # room again: the last frame carries the count of what came before it
            last = lazy.recv(30)
            assert last is not None and counter_of(last) == n
            assert lazy.rx_dropped == dropped_by_tx == n - len(kept)
            assert counter_of(reader.recv(30)) == n and reader.rx_dropped == 0


def test_delivery_on_close_every_frame_sent_before_shutdown_arrives(hub, channel):
    with LocalBus(channel, name="rx", direct=True) as rx, LocalBus(channel, name="rec") as rec:
        tx = LocalBus(channel, name="tx", direct=True)
        assert tx.direct_peers == [rx.node_id]
        for i in range(2000):
            tx.send(numbered_frame(i))
        tx.shutdown()  # before anybody read anything
        assert [counter_of(m) for m in recv_n(rx, 2000)] == list(range(2000))
        assert rx.recv(0.05) is None
        assert [counter_of(m) for m in recv_n(rec, 2000)] == list(range(2000))


def test_a_peer_that_leaves_is_dropped_and_the_others_still_get_everything(hub, channel):
    with LocalBus(channel, name="stay", direct=True) as stay:
        gone = LocalBus(channel, name="gone", direct=True)
        with LocalBus(channel, name="tx", direct=True) as tx:
            assert tx.direct_peers == sorted([stay.node_id, gone.node_id])
            tx.send(numbered_frame(0))
            gone.shutdown()  # with a frame unread
            for i in range(1, 100):
                tx.send(numbered_frame(i))
            assert tx.direct_peers == [stay.node_id]
            assert [counter_of(m) for m in recv_n(stay, 100)] == list(range(100))


def test_fd_frames_skip_classic_only_direct_peers(hub, channel):
    with LocalBus(channel, name="classic", direct=True, fd=False) as classic, LocalBus(channel, name="fd", direct=True) as fdn:
        with LocalBus(channel, name="tx", direct=True) as tx:
            tx.send(can.Message(arbitration_id=0x10, is_extended_id=False, is_fd=True, data=bytes(range(12))))
            tx.send(numbered_frame(7, 0x11))
            m = fdn.recv(30)
            assert m.is_fd and bytes(m.data) == bytes(range(12))
            assert fdn.recv(30).arbitration_id == 0x11
            m = classic.recv(30)
            assert m.arbitration_id == 0x11 and not m.is_fd
            assert classic.recv(0) is None


def test_direct_needs_a_receive_queue_and_has_no_single_fileno(hub, channel):
    with LocalBus(channel, direct=True, rx_queue=0) as quiet, LocalBus(channel, direct="true") as d:
        assert not quiet.direct and d.direct
        quiet.fileno()
        with pytest.raises(NotImplementedError):
            d.fileno()


def test_lockstep_with_direct_nodes_reproduces_simulate(tmp_path):
    doc = copy.deepcopy(yaml.safe_load((EXAMPLES / "ch5_fig5_4.yaml").read_text()))
    doc["duration_s"] = 0.2
    doc.setdefault("bus", {}).setdefault("options", {})["direct"] = True
    p = tmp_path / "ch5.yaml"
    p.write_text(yaml.safe_dump(doc))
    cfg = config.load(p)
    sim, _ = simulate(cfg, None)
    run = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    assert run["samples"] == sim["samples"]
    assert run["torque_sequence_sha256"] == sim["torque_sequence_sha256"]
    assert run["max_error_norm"] == sim["max_error_norm"]
    frames = run["bus"]["frames_per_id"]  # the frame counter (not direct) still saw every frame
    assert frames["0x080"] == 200 and frames["0x100"] == 400 and frames["0x181"] == frames["0x202"] == 200


def test_a_sender_delivers_to_the_nodes_it_exchanges_with_before_a_listener(hub, channel):
    """Direct sends go to one peer after the other: a listener that joined first (a bench's SYNC stamper,
    a monitor) must not stand before the node that answers. Once b has sent a a frame, a sends to b
    first; the listener still gets every frame."""
    with (LocalBus(channel, name="listener", direct=True) as lis, LocalBus(channel, name="a", direct=True) as a,
          LocalBus(channel, name="b", direct=True) as b):
        _link(lis, 2)
        _link(a, 2)
        assert a.delivery_order == [lis.node_id, b.node_id]  # join order: nobody has spoken yet
        assert b.delivery_order == [lis.node_id, a.node_id]
        b.send(numbered_frame(0, 0x181))
        assert counter_of(recv_n(a, 1)[0]) == 0
        assert a.delivery_order == [b.node_id, lis.node_id]
        a.send(numbered_frame(1, 0x201))
        assert counter_of(recv_n(b, 1)[0]) == 1
        assert b.delivery_order == [a.node_id, lis.node_id]
        assert sorted(a.direct_peers) == sorted([lis.node_id, b.node_id])
        assert sorted(counter_of(m) for m in recv_n(lis, 2)) == [0, 1] and lis.recv(0) is None  # two senders: no order between them
