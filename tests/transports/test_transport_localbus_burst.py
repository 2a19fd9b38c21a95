"""Bursts on the local bus (`LocalBus.send_burst`): several frames in one packet, delivered, numbered,
filtered and counted exactly as if they had been sent one by one (the lockstep nodes send a tick's
frames this way: one send and one hub wake-up for TIME + SYNC, the TPDOs, TIME + RPDOs).

Deterministic: no sleeps; a frame that has been sent is in its receiver's socket once a later frame of
the same sender was read by another node (the hub forwards in order).
"""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from transport_testlib import counter_of, numbered_frame, recv_n

from hil.runtime import common
from hil.transports.localbus import LocalBus, channel_nodes, wire


def _by_name(channel):
    return {n.name: n for n in channel_nodes(channel)}


_frames = st.lists(
    st.builds(lambda arb, ext, fd, data: (arb if not ext else arb | 0x1000_0000, ext, fd, data),
              st.integers(0, 0x7FF), st.booleans(), st.booleans(), st.binary(max_size=8)),
    min_size=1, max_size=wire.MAX_BURST)  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(_frames)
def test_split_burst_gives_back_each_packed_frame(frames):
    pkts = [wire.pack_frame(arb, (wire.F_EXT if ext else 0) | (wire.F_FD if fd else 0), len(d), d)
            for arb, ext, fd, d in frames]  # fmt: skip
    parts = wire.split_burst(b"".join(pkts))
    assert parts == pkts
    assert [wire.unpack_frame(p)[1] for p in parts] == [f[0] for f in frames]


def test_split_burst_refuses_what_does_not_add_up():
    a, b = wire.pack_frame(0x181, 0, 8, bytes(8)), wire.pack_frame(0x182, 0, 2, b"\x01\x02")
    for bad in (a + b[:-1], a + b[:10], a + wire.pack_control(wire.CREDIT, 3), (a * (wire.MAX_BURST + 1))):
        with pytest.raises(wire.WireError):
            wire.split_burst(bad)
    assert wire.split_burst(a) == [a] and wire.split_burst(a + b) == [a, b]


def test_burst_keeps_the_total_order_and_one_seq_per_frame(hub, channel):
    with (LocalBus(channel, name="fw") as fw, LocalBus(channel, name="plant") as plant,
          LocalBus(channel, name="rec") as rec):
        fw.send(numbered_frame(0))
        fw.send_burst([numbered_frame(i) for i in range(1, 6)])
        plant.send_burst([numbered_frame(i, 0x281) for i in range(3)])  # after the burst: it read it first
        got = recv_n(plant, 6)
        assert [counter_of(m) for m in got] == list(range(6))
        assert [counter_of(m) for m in recv_n(fw, 3)] == [0, 1, 2]
        r = recv_n(rec, 9)
        assert [(m.arbitration_id, counter_of(m)) for m in r] == [(0x181, i) for i in range(6)] + [(0x281, i) for i in range(3)]
        seqs = [m.seq for m in r]
        assert seqs == list(range(seqs[0], seqs[0] + 9))  # one seq per frame, none skipped
        assert [m.seq for m in got] == seqs[:6]
        assert len({m.timestamp_ns for m in r[1:6]}) == 1  # one packet: one kernel stamp
        info = _by_name(channel)
        assert info["fw"].sent == 6 and info["plant"].sent == 3
        assert info["rec"].delivered == 9 and info["plant"].delivered == 6 and info["fw"].delivered == 3


def test_burst_splits_fd_frames_from_classic_receivers_and_echoes_to_the_sender(hub, channel):
    fd_frame = can.Message(arbitration_id=0x301, is_extended_id=False, is_fd=True, data=bytes(range(12)))
    with (LocalBus(channel, receive_own_messages=True, name="tx") as tx, LocalBus(channel, fd=False, name="classic") as classic,
          LocalBus(channel, name="fd") as fdnode):  # fmt: skip
        tx.send_burst([numbered_frame(0), fd_frame, numbered_frame(1)])
        tx.send(numbered_frame(2))
        assert [counter_of(m) for m in recv_n(classic, 3)] == [0, 1, 2]  # the FD frame is not for it
        got = recv_n(fdnode, 4)
        assert [m.arbitration_id for m in got] == [0x181, 0x301, 0x181, 0x181]
        assert bytes(got[1].data) == bytes(range(12)) and got[1].is_fd
        echo = recv_n(tx, 4)
        assert all(not m.is_rx for m in echo) and [m.seq for m in echo] == [m.seq for m in got]


def test_burst_to_a_full_queue_drops_exactly_the_overflow_for_that_receiver(hub, channel):
    cap = 5
    with (LocalBus(channel, name="tx") as tx, LocalBus(channel, name="rx") as rx,
          LocalBus(channel, name="lazy", rx_queue=cap) as lazy):
        tx.send_burst([numbered_frame(i) for i in range(3)])
        tx.send_burst([numbered_frame(i) for i in range(3, 8)])  # 2 fit into lazy's queue, 3 are dropped
        assert [counter_of(m) for m in recv_n(rx, 8)] == list(range(8))
        first = recv_n(lazy, cap)
        assert [counter_of(m) for m in first] == list(range(cap)) and lazy.recv(0) is None
        info = _by_name(channel)
        assert info["lazy"].delivered == cap and info["lazy"].dropped == 3 and info["rx"].dropped == 0
        lazy.send(numbered_frame(0, 0x202))  # its read report is on its socket before this frame
        assert counter_of(rx.recv(30)) == 0
        tx.send_burst([numbered_frame(8), numbered_frame(9)])
        last = recv_n(lazy, 2)
        assert [counter_of(m) for m in last] == [8, 9] and lazy.rx_dropped == 3
        assert last[0].seq - first[-1].seq - 1 == 3 + 1  # the dropped ones and its own frame


def test_direct_peers_get_a_burst_in_one_piece_and_the_hub_forwards_it_to_the_others(hub, channel):
    with (LocalBus(channel, direct=True, name="a") as a, LocalBus(channel, direct=True, name="b") as b,
          LocalBus(channel, name="rec") as rec):
        for _ in range(4):  # a accepts b's connection and reads its LINK
            if a.direct_peers:
                break
            assert a.recv(0) is None
        assert b.direct_peers == [a.node_id] and a.direct_peers == [b.node_id]
        b.send_burst([numbered_frame(i) for i in range(4)])
        assert [m.seq for m in recv_n(a, 4)] == [0, 0, 0, 0]  # direct: no hub seq
        a.send_burst([numbered_frame(i, 0x281) for i in range(2)])
        assert [counter_of(m) for m in recv_n(b, 2)] == [0, 1]
        r = recv_n(rec, 6)  # each sender's frames in the order sent (direct: no order across senders)
        assert [counter_of(m) for m in r if m.arbitration_id == 0x181] == [0, 1, 2, 3]
        assert [counter_of(m) for m in r if m.arbitration_id == 0x281] == [0, 1] and rec.recv(0) is None


def test_send_all_sends_one_by_one_on_a_bus_without_bursts():
    with can.Bus(interface="virtual", channel="burst-test", receive_own_messages=False) as tx, \
            can.Bus(interface="virtual", channel="burst-test") as rx:  # fmt: skip
        assert not hasattr(tx, "send_burst")
        common.send_all(tx, [numbered_frame(i) for i in range(3)])
        assert [counter_of(rx.recv(5)) for _ in range(3)] == [0, 1, 2]


def test_a_long_burst_goes_in_chunks_in_order(hub, channel):
    n = 2 * wire.MAX_BURST + 3
    with LocalBus(channel, name="tx") as tx, LocalBus(channel, name="rx") as rx:
        tx.send_burst([numbered_frame(i) for i in range(n)])
        got = recv_n(rx, n)
        assert [counter_of(m) for m in got] == list(range(n)) and rx.recv(0) is None
        assert len({m.timestamp_ns for m in got}) <= 3


def test_the_hub_hands_a_frame_to_the_senders_before_the_listeners(channel):
    """Fan-out order (a lockstep tick's next node is written to before the recorder and the frame counter);
    what every receiver gets, and in which order, is the same either way."""
    import os
    import threading

    from hil.transports.localbus.hub import Hub

    hub = Hub(channel)
    hub.open()
    sr, sw = os.pipe()
    t = threading.Thread(target=hub.serve, args=(sr,))
    t.start()
    try:
        with (LocalBus(channel, name="listener") as listener, LocalBus(channel, name="a") as a,
              LocalBus(channel, name="b") as b):
            # the hub registers a node right after its ACK: a later query's answer comes after that
            assert [n.name for n in channel_nodes(channel)] == ["listener", "a", "b"]
            assert [n.name for n in hub._receivers()] == ["listener", "a", "b"]
            a.send(numbered_frame(0))
            assert counter_of(b.recv(30)) == 0 and counter_of(listener.recv(30)) == 0
            assert [n.name for n in hub._receivers()] == ["a", "listener", "b"]
            b.send_burst([numbered_frame(1), numbered_frame(2)])
            assert [counter_of(m) for m in recv_n(listener, 2)] == [1, 2] and [counter_of(m) for m in recv_n(a, 2)] == [1, 2]
            assert [n.name for n in hub._receivers()] == ["a", "b", "listener"]
    finally:
        os.write(sw, b"x")
        t.join(30)
        hub.close()
        os.close(sr)
        os.close(sw)
