"""The live real-time /timing/firmware rows carry latency_ns: the plant streams its application stamps
(PlantStream, APPLY_TOPIC), the recorder joins them with the firmware rows' SYNC send stamps
(LatencyJoin). Checked against the end-of-run rule (hil.runtime.report.latency_by_tick) on random
event sequences cut into random flushes, and on the trace of a real-time smoke run."""

from __future__ import annotations

import copy
import random
from array import array
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import config, results
from hil.nodes import GroundTruth
from hil.recording import read_trace
from hil.recording import schemas as sc
from hil.recording.live import APPLY_TOPIC, SYNC_I_KEY, SYNC_TX_KEY, LatencyJoin, PlantStream
from hil.runtime import report

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "trace" / "data" / "golden.yaml"
EXAMPLES = ROOT / "hil" / "examples"


class _Side:
    """A SideChannel stand-in that keeps what was sent (the plant stream's only use of it here)."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, int, dict]] = []

    def send(self, topic, t, payload) -> None:
        self.sent.append((topic, t, payload))

    def flush(self) -> None:
        pass

    def metadata(self, *a) -> None:
        pass

    def close(self) -> tuple[int, int]:
        return len(self.sent), 0


# events: "s" = a SYNC received, "a" = a torque applied, "f" = the plant flushes its stream
events = st.lists(st.sampled_from("ssaaf"), min_size=0, max_size=80)


@settings(max_examples=60, deadline=None)
@given(events, st.integers(0, 2**31), st.integers(1, 6))
def test_live_join_equals_the_end_of_run_latency(tmp_path_factory, evs, seed, hold):
    rng = random.Random(seed)
    cfg = config.load(GOLDEN)
    rx, ap = array("q"), array("q")
    side = _Side()
    stream = PlantStream(cfg, GroundTruth(1), tmp_path_factory.mktemp("p") / "p.d", side, sync_rx=rx, apply_wall=ap,
                         apply_stamps=True)  # fmt: skip
    t, all_rx, all_ap = 0, [], []
    for e in evs:
        t += rng.randint(1, 1000)
        if e == "s":
            rx.append(t)
            all_rx.append(t)
        elif e == "a":
            ap.append(t)
            all_ap.append(t)
        else:
            stream.flush()
    stream.close()
    # the firmware sent each SYNC some time before the plant got it; one row per SYNC, k with gaps (overruns)
    tx = [r - rng.randint(0, 500) for r in all_rx]
    ks = sorted(rng.sample(range(3 * len(tx) + 1), len(tx)))
    P = SimpleNamespace(sync_rx_mono=np.array(all_rx, np.int64), apply_mono=np.array(all_ap, np.int64))
    F = SimpleNamespace(sync_tx_mono=np.array(tx, np.int64), tick_k=np.array(ks, np.int64))
    expected = report.latency_by_tick(P, F)

    # the recorder sees the two streams interleaved in any order (two sockets, two senders)
    plant_msgs = [p for topic, _, p in side.sent if topic == APPLY_TOPIC]
    assert len(plant_msgs) == len([x for x in side.sent])  # the plant sent nothing else (no truth here)
    fw = [(k * 1000, {"k": k, "lateness_ns": 0, SYNC_TX_KEY: s}) for k, s in zip(ks, tx)]
    join, out = LatencyJoin(hold=hold), []
    while plant_msgs or fw:
        if fw and (not plant_msgs or rng.random() < 0.5):
            out += join.firmware(*fw.pop(0))
        else:
            out += join.plant(plant_msgs.pop(0))
    out += join.drain()
    assert [r["k"] for _, r in out] == ks and [t for t, _ in out] == [k * 1000 for k in ks]  # every row, in order
    assert all(SYNC_TX_KEY not in r for _, r in out)
    got = {r["k"]: r["latency_ns"] for _, r in out if "latency_ns" in r}
    # rows that waited longer than `hold` for the plant's stamps go out without latency (counted), never wrong
    assert join.joined == len(got) and join.joined + join.unjoined <= len(ks)
    assert all(expected[k] == v for k, v in got.items())
    if join.unjoined == 0:
        assert got == expected
    assert len(join.rows) == 0 and len(join.applied) <= join.max_stamps


def test_a_join_without_plant_stamps_stays_bounded_and_counts():
    join = LatencyJoin(hold=8)
    out = []
    for k in range(100):
        out += join.firmware(k, {"k": k, SYNC_TX_KEY: k})
        assert len(join.rows) <= 9
    out += join.drain()
    assert [r["k"] for _, r in out] == list(range(100)) and join.unjoined == 100 and join.joined == 0
    stamps = LatencyJoin(hold=8, max_stamps=16)  # stamps of rows that never come: the oldest go
    stamps.plant({"i": list(range(100)), "apply_mono": list(range(100)), "final_below": 100})
    assert sorted(stamps.applied) == list(range(84, 100))


def test_rows_lost_on_the_side_channel_shift_no_later_latency():
    """A starved recorder loses whole datagrams of the firmware's rows (counted by the side channel): the
    rows after the gap still pair with their own SYNC's stamp (each row says its SYNC index), where
    counting rows paired them with another SYNC's (seen as negative latencies in a starved 150 s run)."""
    n = 120
    tx = [1000 * i for i in range(n)]
    ap = [1000 * i + 300 + 7 * (i % 5) for i in range(n)]
    lost = set(range(30, 60))  # one datagram of rows never reached the recorder

    def run(with_index: bool):
        join, out = LatencyJoin(hold=16), []
        for i in range(n):
            if i not in lost:
                row = {"k": 2 * i, SYNC_TX_KEY: tx[i], **({SYNC_I_KEY: i} if with_index else {})}
                out += join.firmware(tx[i], row)
            if i % 10 == 9:  # the plant's stamps come in batches, after the rows
                done = list(range(i - 9, i + 1))
                out += join.plant({"i": done, "apply_mono": [ap[j] for j in done], "final_below": i + 1})
        return out + join.drain(), join

    out, join = run(True)
    assert [r["k"] for _, r in out] == [2 * i for i in range(n) if i not in lost]
    assert all(SYNC_I_KEY not in r and SYNC_TX_KEY not in r for _, r in out)
    assert {r["k"] // 2: r["latency_ns"] for _, r in out} == {i: ap[i] - tx[i] for i in range(n) if i not in lost}
    assert join.joined == n - len(lost) and join.unjoined == 0
    assert join.applied == {}  # the lost rows' stamps are not kept for rows that cannot come any more
    counted, _ = run(False)  # the old rule: the i-th row seen = the i-th SYNC
    assert any(r.get("latency_ns") != ap[r["k"] // 2] - tx[r["k"] // 2] for _, r in counted)


@pytest.fixture
def _private_bus(bus_dir):
    return bus_dir


@pytest.mark.realtime
def test_realtime_trace_timing_rows_carry_the_end_of_run_latency(tmp_path, _private_bus):
    from hil.runtime import launcher

    doc = copy.deepcopy(yaml.safe_load((EXAMPLES / "ch5_fig5_4.yaml").read_text()))
    doc["duration_s"] = 1.0
    p = tmp_path / "ch5.yaml"
    p.write_text(yaml.safe_dump(doc))
    cfg = config.load(p)
    out = tmp_path / "out"
    s = launcher.run(cfg, "realtime", "local", out)
    P = results.load(out / "plant.log.npz", results.PlantLog)
    F = results.load(out / "firmware.log.npz", results.FirmwareLog)
    expected = report.latency_by_tick(P, F)
    rows = [r for _, r in read_trace(out / "trace.mcap", topics={sc.timing_topic("firmware")}).topic(
        sc.timing_topic("firmware"))]  # fmt: skip
    assert [r["k"] for r in rows] == F.tick_k.tolist() and len(rows) == s["run"]["ticks_executed"]
    got = {r["k"]: r["latency_ns"] for r in rows if "latency_ns" in r}
    assert len(got) > 0 and all(SYNC_TX_KEY not in r for r in rows)
    assert got == expected  # the live join is the end-of-run rule, tick for tick
    assert s["timing"]["sensor_to_actuation"]["count"] == len(got)
