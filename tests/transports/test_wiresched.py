"""The wire-accurate local bus: the online wire scheduler of the hub against the offline CAN model.

Driven by a virtual clock, `WireScheduler` must deliver exactly what `hil.timing.canbus.CanBusModel` gives
for the same send instants (same frames, same order, same end-of-frame instants), however often or late
the hub polls it; its statistics are cross-checked against the offline model's transmissions. Then the
hub itself (real clock): no frame reaches a receiver before its modelled end of frame, every receiver
sees one order, and `HubProcess.wire_stats` reports what the hub modelled."""

from __future__ import annotations

import threading
import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.timing.canbus import CanBusModel, frame_times_ns
from hil.transports.localbus import wire
from hil.transports.localbus.wiresched import WireScheduler, message_of


class Clock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        return self.t


def packet(ident: int, data: bytes, *, fd: bool = False, brs: bool = False, ext: bool = False) -> bytes:
    flags = (wire.F_FD if fd else 0) | (wire.F_BRS if brs else 0) | (wire.F_EXT if ext else 0)
    return wire.pack_frame(ident, flags, len(data), data)


# each node sends its own identifiers (two nodes never start the same arbitration field)
NODE_IDS = {0: (0x080, 0x201, 0x202), 1: (0x181, 0x281), 2: (0x182, 0x282), 3: (0x700, 0x1ABCDE)}


@st.composite
def sends(draw):
    n = draw(st.integers(1, 40))
    out = []
    for _ in range(n):
        node = draw(st.sampled_from(sorted(NODE_IDS)))
        ident = draw(st.sampled_from(NODE_IDS[node]))
        ext = ident > 0x7FF
        fd = not ext and draw(st.booleans())
        length = draw(st.sampled_from((0, 1, 8, 12, 64) if fd else (0, 1, 2, 8)))
        data = bytes(draw(st.lists(st.integers(0, 255), min_size=length, max_size=length)))
        t = draw(st.integers(0, 2_000_000))
        out.append((t, node, packet(ident, data, fd=fd, brs=fd and draw(st.booleans()), ext=ext)))
    out.sort(key=lambda s: s[0])  # the hub reads frames in time order
    return out


def offline(events, bitrate, data_bitrate):
    bus = CanBusModel(bitrate, data_bitrate)
    tags = {}
    for t, node, pkt in events:
        bus.submit(t, node, message_of(pkt))
        tags[id(bus.last_submitted)] = pkt
    ds = bus.run_until(10**12)
    return [(tags[id(d.msg)], d.node, d.delivery_ns) for d in ds], list(bus.transmissions())


def online(events, bitrate, data_bitrate, polls=()):
    """The hub's loop on a virtual clock: wake at each frame's arrival, at each modelled end of frame the
    scheduler asks for, and at the extra instants `polls` (late or spurious wake-ups)."""
    clock = Clock()
    s = WireScheduler(bitrate, data_bitrate, clock=clock)
    out = []
    wakes = sorted(polls)
    i = 0
    while True:
        nxt = s.next_ns()
        candidates = [x for x in (events[i][0] if i < len(events) else None, nxt, wakes[0] if wakes else None)
                      if x is not None]
        if not candidates:
            return out, s
        clock.t = max(clock.t, min(candidates))
        if wakes and wakes[0] <= clock.t:
            wakes.pop(0)
        out += s.due()
        while i < len(events) and events[i][0] <= clock.t:
            t, node, pkt = events[i]
            assert s.submit(node, pkt, t)
            i += 1


@settings(max_examples=150, deadline=None)
@given(sends(), st.sampled_from([(1_000_000, None), (500_000, 2_000_000), (1_000_000, 5_000_000)]),
       st.lists(st.integers(0, 3_000_000), max_size=30))
def test_online_scheduler_equals_the_offline_model(events, rates, polls):
    expect, _ = offline(events, *rates)
    got, sched = online(events, *rates, polls)
    assert [(p, n, t) for p, n, t in got] == expect  # same frames, same (wire) order, same end-of-frame instants
    assert sched.frames == len(events) and sched.next_ns() is None


@settings(max_examples=60, deadline=None)
@given(sends())
def test_statistics_follow_the_offline_transmissions(events):
    _, txs = offline(events, 1_000_000, None)
    _, s = online(events, 1_000_000, None)
    st_ = s.stats()
    q = sorted((tx.start_ns - tx.submit_ns) / 1e3 for tx in txs)
    assert st_["queueing_delay_us"]["count"] == len(txs)
    assert st_["queueing_delay_us"]["max"] == pytest.approx(q[-1])
    assert st_["queueing_delay_us"]["mean"] == pytest.approx(sum(q) / len(q))
    busy = sum(tx.end_ns - tx.start_ns for tx in txs)
    span = max(tx.end_ns for tx in txs) - min(tx.submit_ns for tx in txs)
    assert st_["bus_load_percent"] == pytest.approx(100.0 * busy / span)
    worst = max(tx.delivery_ns - tx.submit_ns for tx in txs) / 1e3
    assert st_["submit_to_end_of_frame_us"]["max"] == pytest.approx(worst)


def test_arbitration_by_identifier_and_fifo_per_node():
    clock = Clock()
    s = WireScheduler(1_000_000, clock=clock)
    a = packet(0x300, b"\0" * 8)
    s.submit("A", a)  # the bus is idle: A starts at once
    clock.t = 1_000
    b1, b2, c = packet(0x400, b"\1"), packet(0x100, b"\2"), packet(0x200, b"\3")
    s.submit("B", b1)
    s.submit("B", b2)  # behind B's first frame in B's transmit queue, although its identifier is lower
    s.submit("C", c)
    order = []
    while (t := s.next_ns()) is not None:
        clock.t = t
        order += [wire.unpack_frame(p)[1] for p, _src, _t in s.due()]
    assert order == [0x300, 0x200, 0x400, 0x100]
    eof, total = frame_times_ns(message_of(a), 1_000_000)
    assert s.stats()["queueing_delay_us_per_id"]["0x200"]["max"] == pytest.approx((total - 1_000) / 1e3)


def test_error_frames_and_ties_do_not_stop_the_hub():
    clock = Clock()
    s = WireScheduler(1_000_000, clock=clock)
    assert not s.submit("A", wire.pack_frame(0, wire.F_ERR, 0, b""))  # delivered at once by the hub
    s.submit("A", packet(0x181, b"\0"))
    s.submit("B", packet(0x181, b"\0"))  # a spoofed twin at the same instant: a bit error on a real bus
    got = []
    while (t := s.next_ns()) is not None:
        clock.t = t
        got += [src for _p, src, _t in s.due()]
    assert got == ["A", "B"]  # the earlier submission wins
    st_ = s.stats()
    assert st_["unmodelled_frames"] == 1 and st_["arbitration_ties"] == 1


# --- the hub (real clock) ---------------------------------------------------------------------------------


def test_hub_delivers_no_frame_before_its_end_of_frame(bus_dir):
    from hil.transports.localbus import HubProcess, LocalBus

    bitrate = 125_000
    with HubProcess("wirert", wire_accurate={"bitrate": bitrate, "data_bitrate": None}) as hub:
        tx = LocalBus("wirert", name="tx")
        rx1, rx2 = LocalBus("wirert", name="rx1"), LocalBus("wirert", name="rx2")
        try:
            msgs = [can.Message(arbitration_id=0x181 + i % 3, data=bytes([i] * 8), is_extended_id=False)
                    for i in range(30)]
            t0 = time.monotonic_ns()
            for m in msgs:
                tx.send(m)
            got = {rx1: [], rx2: []}
            for bus in (rx1, rx2):
                while len(got[bus]) < len(msgs):
                    m = bus.recv(timeout=30)
                    assert m is not None
                    got[bus].append((time.monotonic_ns(), bytes(m.data)))
            # one node's frames leave in the order sent, one after the other: the j-th cannot arrive before
            # t0 + the bus time of the j frames before it + its own SOF .. EOF
            floor = t0
            for j, m in enumerate(msgs):
                eof, total = frame_times_ns(m, bitrate)
                for bus in (rx1, rx2):
                    t_rx, data = got[bus][j]
                    assert data == bytes(m.data)
                    assert t_rx >= floor + eof
                floor += total
            st_ = hub.wire_stats()
            assert st_ is not None and st_["frames"] == len(msgs) and st_["bitrate"] == bitrate
            assert 0 < st_["bus_load_percent"] <= 100.0
            assert st_["hub_delivery_late_us"]["count"] == len(msgs) and st_["hub_delivery_late_us"]["p50"] >= 0
        finally:
            for b in (tx, rx1, rx2):
                b.shutdown()


def test_hub_total_order_with_several_senders(bus_dir):
    from hil.transports.localbus import HubProcess, LocalBus

    with HubProcess("wirert2", wire_accurate={"bitrate": 1_000_000, "data_bitrate": None}):
        senders = [LocalBus("wirert2", name=f"s{i}") for i in range(3)]
        rx = [LocalBus("wirert2", name=f"r{i}") for i in range(2)]
        try:
            def burst(bus, base):
                for i in range(50):
                    bus.send(can.Message(arbitration_id=base, data=i.to_bytes(2, "little"), is_extended_id=False))

            threads = [threading.Thread(target=burst, args=(b, 0x181 + i)) for i, b in enumerate(senders)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            seqs = []
            for bus in rx:
                seen = [bus.recv(timeout=30) for _ in range(150)]
                assert all(m is not None for m in seen)
                seqs.append([(m.arbitration_id, bytes(m.data)) for m in seen])
                for base in (0x181, 0x182, 0x183):  # per sender: the order sent (one transmit queue each)
                    mine = [int.from_bytes(d, "little") for i, d in seqs[-1] if i == base]
                    assert mine == list(range(50))
            assert seqs[0] == seqs[1]  # one total order: the wire's
        finally:
            for b in senders + rx:
                b.shutdown()


def test_peak_load_window():
    clock = Clock()
    s = WireScheduler(1_000_000, clock=clock)
    frames = [packet(0x181, bytes([i]) * 8) for i in range(20)]
    for p in frames:
        s.submit("A", p)  # back to back from t = 0: the bus is busy for the whole burst
    while (t := s.next_ns()) is not None:
        clock.t = t
        s.due()
    busy = sum(frame_times_ns(message_of(p), 1_000_000)[1] for p in frames)
    st_ = s.stats()
    assert st_["busy_ns"] == busy and st_["bus_load_percent"] == pytest.approx(100.0)
    assert st_["bus_load_percent_peak_100ms"] == pytest.approx(100.0 * busy / 100_000_000)
