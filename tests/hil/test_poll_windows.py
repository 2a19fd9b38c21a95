"""The real-time nodes' polling windows (hil.runtime.common): where a frame is due, a node polls its
socket instead of blocking (a halted vCPU's wake-up costs 60-100 us on these VMs). Pure functions of
the clock readings passed in: deterministic."""

from __future__ import annotations

from hil.runtime import common

US = 1_000


def test_the_plant_polls_from_before_the_sync_until_its_torque_is_applied():
    T = 500 * US
    start = 1_000_000 * US
    k = 7  # period k starts at start + k T
    boundary = start + k * T
    before = common.SYNC_SPIN_BEFORE_NS
    # the window opens SYNC_SPIN_BEFORE_NS before each boundary
    assert common.plant_poll_ns(k * T - before, T, start, [], []) == 0
    assert common.plant_poll_ns(k * T - before - 10 * US, T, start, [boundary - T + 5 * US], [boundary - T + 9 * US]) == 10 * US
    # after the boundary: the SYNC not seen yet -> poll; seen, its torque not applied -> poll; applied -> block
    sync = boundary + 50 * US
    assert common.plant_poll_ns(k * T + 30 * US, T, start, [boundary - T + 5 * US], [boundary - T + 9 * US]) == 0
    assert common.plant_poll_ns(k * T + 300 * US, T, start, [sync], [boundary - T + 9 * US]) == 0
    applied = boundary + 280 * US
    assert common.plant_poll_ns(k * T + 300 * US, T, start, [sync], [applied]) == T - before - 300 * US


def test_the_plant_stops_polling_at_the_window_end_however_late_the_torque():
    T = 1_000 * US
    start = 0
    after = common.SYNC_SPIN_AFTER_NS
    sync = 3 * T + 20 * US  # period 3's SYNC seen, its torque never applied
    assert common.plant_poll_ns(3 * T + after, T, start, [sync], [sync - T]) == 0
    late = 3 * T + after + 10 * US
    assert common.plant_poll_ns(late, T, start, [sync], [sync - T]) == T - common.SYNC_SPIN_BEFORE_NS - (after + 10 * US)


def test_the_windows_cover_this_vms_measured_chain():
    """The firmware polls for its TPDOs and the plant for its torque through the part of a 0.5 ms period
    where they arrive on this VM (SYNC -> actuation p50 200-230 us, p99 ~500 us in 30 s ch6 runs): windows
    of 150 / 200 us left the plant blocking for half of the torques (measured: README, Performance)."""
    assert common.FEEDBACK_SPIN_NS >= 300 * US
    assert common.SYNC_SPIN_AFTER_NS >= 450 * US


def test_recv_window_polls_until_the_window_end_then_blocks_for_the_rest():
    calls = []

    def recv(timeout):
        calls.append(timeout)
        return "frame" if len(calls) == 4 else None

    import time

    now = time.monotonic_ns()
    assert common.recv_window(recv, now + 10**9, now + 2 * 10**9) == "frame"
    assert calls == [0, 0, 0, 0]  # inside the window: non-blocking reads only
    calls.clear()
    got = common.recv_window(lambda t: calls.append(t), now - 1, now + 10**9)
    assert got is None and len(calls) == 1 and 0 < calls[0] <= 1.0  # past the window: one blocking read


def test_the_plants_flush_deadline_is_the_next_sync_window_or_now_inside_one():
    """sync_window_opens_ns: where plant_poll_ns's pre-SYNC window opens, the plant's flush deadline. Inside
    that window already (a command that came in the last SYNC_SPIN_BEFORE_NS of a period) it is now, not
    the next period's window: the flush then does one small step, not a period's worth into the SYNC."""
    T, before = 500 * US, common.SYNC_SPIN_BEFORE_NS
    assert common.sync_window_opens_ns(3 * T + 200 * US, T) == 4 * T - before
    assert common.sync_window_opens_ns(4 * T - before, T) == 4 * T - before  # just opened: now
    assert common.sync_window_opens_ns(4 * T - 10 * US, T) == 4 * T - 10 * US  # inside it: now
    assert common.sync_window_opens_ns(4 * T, T) == 5 * T - before  # at the boundary: the next one
    for now in (3 * T + 200 * US, 4 * T - before - 1):  # the poll wait is the time until it (no SYNC due)
        assert common.plant_poll_ns(now, T, 0, [3 * T], [3 * T + 1]) == common.sync_window_opens_ns(now, T) - now
