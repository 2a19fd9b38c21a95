"""The firmware node pairs each sample with the answer to its own SYNC."""

from __future__ import annotations

import can
from firmware_testlib import firmware_and_plant_bus

from hil import config
from hil.runtime import common
from hil.runtime.firmware_node import FirmwareNode


def test_late_feedback_of_a_timed_out_sync_is_discarded(tmp_path):
    cfg = config.load("ch5_fig5_4")
    with firmware_and_plant_bus(cfg, tmp_path) as (node, plant_bus, lay):
        node._owe()  # SYNC k-1 sent ...
        late = lay.encode_feedback([111, 112], [0, 0])
        plant_bus.send(late[0])  # ... only its first TPDO came in time
        assert node._collect(20_000_000) is False
        node._owe()  # SYNC k sent
        plant_bus.send(late[1])  # the rest of the late answer to SYNC k-1
        for m in lay.encode_feedback([211, 212], [5, 6]):  # the answer to SYNC k
            plant_bus.send(m)
        assert node._collect(None) is True
        assert node.fb.pos == (211, 212) and node.fb.vel == (5, 6)
        assert node.stale_feedback == 1 and set(node.owed.values()) == {0}


def test_lower_loop_ticks_wait_for_the_first_upper_loop_sample(tmp_path):
    """Real time, case (ii) (upper loop every 16th tick): the answer to the first SYNC comes after its
    timeout (as on a saturated wire-accurate bus), the later lower-loop ticks' answers in time. The lower loop has no reference
    before the upper loop's first sample, so those ticks count as missed feedback (they used to raise
    RuntimeError in the controller and kill the firmware); the first computed tick is an upper-loop tick."""
    import threading

    cfg = config.load("ch6_case_ii").with_overrides({"duration_s": 0.05})
    fw_bus = can.Bus(interface="virtual", channel="fwnode-upper")
    plant_bus = can.Bus(interface="virtual", channel="fwnode-upper")
    lay = common.layout_of(cfg)
    done = threading.Event()

    def plant() -> None:
        syncs = 0
        while not done.is_set():
            m = plant_bus.recv(0.05)
            if m is None or m.arbitration_id != 0x080:
                continue
            syncs += 1
            if syncs == 1:
                continue  # the answer to the first SYNC is late: it comes with the second one's
            for _ in range(2 if syncs == 2 else 1):
                for f in lay.encode_feedback([0] * cfg.n, [0] * cfg.n):
                    plant_bus.send(f)

    t = threading.Thread(target=plant, daemon=True)
    t.start()
    try:
        node = FirmwareNode(cfg, fw_bus, "realtime", tmp_path)
        ratio = node.core.ratio
        assert ratio > 1
        node.run_realtime(cfg.run.spin_ns, cfg.run.feedback_timeout_fraction)  # no RuntimeError
        computed = node.log().computed_k.tolist()  # the whole log (the node spools its arrays as it runs)
        assert 0 not in computed and node.missed_feedback >= 1
        if computed:
            assert computed[0] % ratio == 0  # the upper loop's first sample comes first
    finally:
        done.set()
        t.join(timeout=5)
        fw_bus.shutdown()
        plant_bus.shutdown()


def test_a_tpdo_that_never_answers_its_sync_costs_a_few_samples_not_the_rest_of_the_run(tmp_path):
    """Real time: one TPDO of one SYNC is lost on the way (a full receive queue, a plant that skipped the
    SYNC: not an injected fault the node knows of). TPDOs carry no SYNC counter, so every later answer of
    that id looks like the late answer to an earlier SYNC; after RESYNC_PERIODS periods of late-only
    answers the lost one is written off (counted) and the samples are whole again."""
    from hil.runtime.firmware_node import RESYNC_PERIODS

    cfg = config.load("ch5_fig5_4")
    with firmware_and_plant_bus(cfg, tmp_path) as (node, plant_bus, lay):
        got = []
        for k in range(12):
            node._owe()  # SYNC k sent
            frames = lay.encode_feedback([100 + k, 200 + k], [k, -k])
            for i, m in enumerate(frames):
                if not (k == 2 and i == 1):  # the second TPDO of SYNC 2 never arrives
                    plant_bus.send(m)
            ok = node._collect(5_000_000)
            got.append((k, node.fb.pos) if ok else (k, None))
        # SYNC 2 and the RESYNC_PERIODS after it have no whole sample (their second TPDO is taken for the
        # late answer of the SYNC before), then every sample is the answer to its own SYNC again
        bad = [k for k, pos in got if pos is None]
        assert bad == list(range(2, 3 + RESYNC_PERIODS))
        assert all(pos == (100 + k, 200 + k) for k, pos in got if pos is not None)
        assert node.anomalies.counts()["unanswered_sync"] == 1
        assert set(node.owed.values()) == {0}


def test_an_answer_late_for_one_period_is_still_discarded_not_written_off(tmp_path):
    """The case the owed count exists for: a set late for one period (its first frame in time, the
    second after the next SYNC) is dropped as stale, and nothing is written off."""
    cfg = config.load("ch5_fig5_4")
    with firmware_and_plant_bus(cfg, tmp_path) as (node, plant_bus, lay):
        results = []
        held = None
        for k in range(8):
            node._owe()
            frames = lay.encode_feedback([100 + k, 200 + k], [0, 0])
            if held is not None:
                plant_bus.send(held)  # the late second TPDO of the SYNC before, then this SYNC's answer
                held = None
            plant_bus.send(frames[0])
            if k in (2, 5):
                held = frames[1]
            else:
                plant_bus.send(frames[1])
            results.append(node._collect(5_000_000) and node.fb.pos)
        assert [k for k, r in enumerate(results) if not r] == [2, 5]
        assert all(r == (100 + k, 200 + k) for k, r in enumerate(results) if r)
        assert "unanswered_sync" not in node.anomalies.counts() and node.stale_feedback == 2


def test_answers_that_are_always_late_are_never_written_off(tmp_path):
    """A bus too slow for the period (wire-accurate cia402 at 0.5 ms): every SYNC's answer arrives after
    its feedback timeout but before the next SYNC. Those are late answers, not lost ones: each is dropped
    (the tick misses its feedback) and none is written off, however long it lasts."""
    cfg = config.load("ch5_fig5_4")
    with firmware_and_plant_bus(cfg, tmp_path) as (node, plant_bus, lay):
        results = []
        for k in range(10):
            node._owe()  # SYNC k sent; the answer to SYNC k-1 is already waiting
            results.append(node._collect(2_000_000))
            for m in lay.encode_feedback([100 + k, 200 + k], [0, 0]):
                plant_bus.send(m)  # ... after the timeout, before the next SYNC
        assert not any(results)
        assert "unanswered_sync" not in node.anomalies.counts() and node.stale_feedback == 2 * 9


def test_a_lost_first_tpdo_is_written_off_too_but_a_last_tpdo_late_past_the_next_sync_is_not(tmp_path):
    """Which answer is lost and which is late is told by the burst order (the plant sends a SYNC's TPDOs
    in id order): the first TPDO of SYNC 2 lost -> written off after RESYNC_PERIODS periods; the last
    TPDO of every SYNC arriving after the next SYNC, before that SYNC's first one (a lag above one period
    for it alone) -> every tick misses its feedback and nothing is written off (no set may mix SYNCs)."""
    from hil.runtime.firmware_node import RESYNC_PERIODS

    cfg = config.load("ch5_fig5_4")
    with firmware_and_plant_bus(cfg, tmp_path) as (node, plant_bus, lay):
        got = []
        for k in range(10):
            node._owe()
            for i, m in enumerate(lay.encode_feedback([100 + k, 200 + k], [0, 0])):
                if not (k == 2 and i == 0):
                    plant_bus.send(m)
            got.append(node._collect(5_000_000) and node.fb.pos)
        assert [k for k, r in enumerate(got) if not r] == list(range(2, 3 + RESYNC_PERIODS))
        assert all(r == (100 + k, 200 + k) for k, r in enumerate(got) if r)
        assert node.anomalies.counts()["unanswered_sync"] == 1
    with firmware_and_plant_bus(cfg, tmp_path) as (node, plant_bus, lay):
        got, held = [], None
        for k in range(10):
            node._owe()
            first, last = lay.encode_feedback([100 + k, 200 + k], [0, 0])
            if held is not None:
                plant_bus.send(held)  # the last TPDO of the SYNC before, then this SYNC's first
            plant_bus.send(first)
            held = last
            got.append(node._collect(2_000_000))
        assert not any(got)
        assert "unanswered_sync" not in node.anomalies.counts()
