"""`LocalBus.recv_raw` (the recorder's bulk receive): the same frames as `recv`, in the same order, with the
same counts, without a can.Message per frame.

Deterministic: no sleeps; every frame a sender sent is in a receiver's socket once the receiver got a
later frame of it (the hub forwards in order), and `recv_raw` waits (bounded) for the first packet.
"""

from __future__ import annotations

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from transport_testlib import recv_n

from hil.transports.localbus import LocalBus, wire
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
@given(frames=_frames, cuts=_cuts, max_frames=st.integers(1, 200))
def test_recv_raw_gives_what_recv_gives_frame_for_frame(hub, channel, frames, cuts, max_frames):
    with (LocalBus(channel, name="tx", rx_queue=0) as tx, LocalBus(channel, name="msgs") as a,
          LocalBus(channel, name="raw") as b):  # fmt: skip
        assert b.raw_receive
        _send(tx, frames, cuts)
        want = recv_n(a, len(frames))
        got = _raw_all(b, len(frames), max_frames)
        assert b.recv_raw(0.0) == []  # nothing else came
        assert [(m.arbitration_id, _flags_of(m), bytes(m.data)) for m in want] == [g[:3] for g in got]
        assert [(m.arbitration_id, m.is_extended_id, m.is_fd, m.is_remote_frame, m.is_error_frame, bytes(m.data))
                for m in want] == [(f.arbitration_id, f.is_extended_id, f.is_fd, f.is_remote_frame,
                                    f.is_error_frame, bytes(f.data)) for f in frames]  # fmt: skip
        assert all(isinstance(g[3], int) and g[3] > 0 for g in got)  # the kernel's stamp, in ns
        assert b.rx_dropped == 0 and b._read == len(frames)  # counted as recv counts


def test_recv_raw_counts_drops_and_credits_like_recv(hub, channel):
    n, cap = 500, 64  # the raw node's queue holds 64 frames: the hub drops the rest for it alone, counted
    with (LocalBus(channel, name="tx", rx_queue=0) as tx, LocalBus(channel, name="raw", rx_queue=cap) as b,
          LocalBus(channel, name="msgs") as a):  # fmt: skip
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=i.to_bytes(4, "little")))
        recv_n(a, n)  # every frame is through the hub now
        got = _raw_all(b, cap, 1000)
        assert [int.from_bytes(g[2], "little") for g in got] == list(range(cap))
        # the drops are known with the next frame the node gets
        tx.send(can.Message(arbitration_id=0x182, is_extended_id=False, data=b"x"))
        recv_n(a, 1)
        last = _raw_all(b, 1, 10)
        assert [g[0] for g in last] == [0x182] and b.rx_dropped == n - cap


def test_a_filtered_or_direct_bus_has_no_raw_receive(hub, channel):
    with (LocalBus(channel, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}]) as f,
          LocalBus(channel, direct=True) as d, LocalBus(channel) as plain):  # fmt: skip
        assert not f.raw_receive and not d.raw_receive and plain.raw_receive
