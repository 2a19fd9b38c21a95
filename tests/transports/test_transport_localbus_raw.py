"""`LocalBus.recv_raw` (the recorder's bulk receive): the same frames as `recv`, in the same order, with the
same counts, without a can.Message per frame.

Deterministic: no sleeps as synchronization (one bounded poll of the hub's counts); every frame a sender sent is in a receiver's socket once the receiver got a
later frame of it (the hub forwards in order), and `recv_raw` waits (bounded) for the first packet.
"""

from __future__ import annotations

import time

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from transport_testlib import recv_n

from hil.transports.localbus import LocalBus, channel_nodes, wire
from hil.transports.localbus.bus import _flags_of


def _msg(arb, ext, fd, brs, rtr, err, data):
    if rtr or err:
        fd = brs = False
    return can.Message(arbitration_id=arb | (0x1000_0000 if ext else 0), is_extended_id=ext, is_fd=fd,
                       bitrate_switch=brs and fd, is_remote_frame=rtr, is_error_frame=err,
                       data=b"" if rtr else data[: 64 if fd else 8], dlc=0 if rtr else None, check=False)  # fmt: skip


_frames = st.lists(st.builds(_msg, st.integers(0, 0x7FF), st.booleans(), st.booleans(), st.booleans(),
                             st.booleans(), st.booleans(), st.binary(max_size=64)),
                   min_size=1, max_size=150)  # fmt: skip
_cuts = st.lists(st.integers(1, 70), min_size=1, max_size=8)


def _send(tx, frames, cuts):
    """frames sent one by one and in bursts of the sizes in cuts, in turn."""
    i, j = 0, 0
    while i < len(frames):
        n = cuts[j % len(cuts)]
        j += 1
        if n == 1:
            tx.send(frames[i])
        else:
            tx.send_burst(frames[i:i + n])
        i += n


def _raw_all(bus, n, max_frames):
    out = []
    while len(out) < n:
        got = bus.recv_raw(30, max_frames)
        assert got, f"got {len(out)} of {n} frames"
        assert len(got) <= max_frames + wire.MAX_BURST - 1  # whole packets: at most one beyond
        out += got
    return out


# one hub for every example: each opens its own nodes (they leave with BYE before the next)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=_frames, cuts=_cuts, max_frames=st.integers(1, 200), bulk=st.booleans())
def test_recv_raw_gives_what_recv_gives_frame_for_frame(hub, channel, frames, cuts, max_frames, bulk):
    """Also for a bulk node (the recorder: the hub holds its frames and sends them in bursts, each frame
    with the hub's stamp), read with recv_raw and with recv: the same frames, seq numbers and counts."""
    with (LocalBus(channel, name="tx", rx_queue=0) as tx, LocalBus(channel, name="msgs") as a,
          LocalBus(channel, name="raw", bulk=bulk) as b, LocalBus(channel, name="bulk", bulk=True) as c):  # fmt: skip
        assert b.raw_receive and b.bulk == bulk and c.bulk
        t0 = time.time_ns()
        _send(tx, frames, cuts)
        want = recv_n(a, len(frames))
        got = _raw_all(b, len(frames), max_frames)  # a bulk node's last frames come after the hub's window
        t1 = time.time_ns()
        assert b.recv_raw(0.0) == []  # nothing else came
        bulk_msgs = recv_n(c, len(frames))
        assert [(m.arbitration_id, _flags_of(m), bytes(m.data), m.seq) for m in bulk_msgs] == \
            [(m.arbitration_id, _flags_of(m), bytes(m.data), m.seq) for m in want]  # fmt: skip
        for stamps in ([g[3] for g in got], [m.timestamp_ns for m in bulk_msgs], [m.timestamp_ns for m in want]):
            assert stamps == sorted(stamps) and t0 <= stamps[0] and stamps[-1] <= t1  # when the hub queued each
        assert [(m.arbitration_id, _flags_of(m), bytes(m.data)) for m in want] == [g[:3] for g in got]
        assert [(m.arbitration_id, m.is_extended_id, m.is_fd, m.is_remote_frame, m.is_error_frame, bytes(m.data))
                for m in want] == [(f.arbitration_id, f.is_extended_id, f.is_fd, f.is_remote_frame,
                                    f.is_error_frame, bytes(f.data)) for f in frames]  # fmt: skip
        assert b.rx_dropped == c.rx_dropped == 0 and b._read == c._read == len(frames)  # counted as recv counts


@pytest.mark.parametrize("bulk", [False, True])
def test_recv_raw_counts_drops_and_credits_like_recv(hub, channel, bulk):
    n, cap = 500, 64  # the raw node's queue holds 64 frames: the hub drops the rest for it alone, counted
    with (LocalBus(channel, name="tx", rx_queue=0) as tx, LocalBus(channel, name="raw", rx_queue=cap, bulk=bulk) as b,
          LocalBus(channel, name="msgs") as a):  # fmt: skip
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=i.to_bytes(4, "little")))
        recv_n(a, n)  # every frame is through the hub now
        got = _raw_all(b, cap, 1000)
        assert [int.from_bytes(g[2], "little") for g in got] == list(range(cap))
        # its credit for them reaches the hub (from its own socket: no order with tx's): then the next frame
        # is taken, and the drops are known with it
        deadline = time.monotonic() + 30
        while next(i for i in channel_nodes(channel) if i.name == "raw").queued:
            assert time.monotonic() < deadline, "the hub never got the raw node's credit"
            time.sleep(0.01)
        tx.send(can.Message(arbitration_id=0x182, is_extended_id=False, data=b"x"))
        recv_n(a, 1)
        last = _raw_all(b, 1, 10)
        assert [g[0] for g in last] == [0x182] and b.rx_dropped == n - cap


def test_a_filtered_or_direct_bus_has_no_raw_receive(hub, channel):
    with (LocalBus(channel, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}]) as f,
          LocalBus(channel, direct=True, bulk=True) as d, LocalBus(channel) as plain):  # fmt: skip
        assert not f.raw_receive and not d.raw_receive and plain.raw_receive
        assert not d.bulk  # a direct node wants its frames at once


def test_a_bulk_node_gets_a_lone_frame_after_the_window(hub, channel):
    """No later traffic: the hub's timer sends what it holds for a bulk node (within BULK_WINDOW_NS)."""
    with LocalBus(channel, name="tx", rx_queue=0) as tx, LocalBus(channel, name="rec", bulk=True) as b:
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01"))
        got = b.recv_raw(30)
        assert [(g[0], g[2]) for g in got] == [(0x123, b"\x01")]
