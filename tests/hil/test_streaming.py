"""Live streaming (hil.recording.live): the nodes' log spools, the row-wise truth columns, and a node
SIGKILLed mid-run leaving a trace with truth and internals up to its last flush."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from array import array
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import results
from hil.nodes import GroundTruth
from hil.recording import read_trace
from hil.recording import schemas as sc
from hil.recording.live import FIRMWARE_SPOOL, PLANT_SPOOL
from tools.bench.bench_rss import children

GOLDEN = Path(__file__).resolve().parents[1] / "trace" / "data" / "golden.yaml"
ROOT = Path(__file__).resolve().parents[2]


# --- the spool ---------------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 7), min_size=0, max_size=8), st.integers(1, 3), st.integers(0, 2**31))
def test_spool_reads_back_the_concatenation_of_its_chunks(tmp_path_factory, sizes, width, seed):
    rng = np.random.default_rng(seed)
    d = tmp_path_factory.mktemp("spool") / "x.d"
    sp = results.Spool(d, "PlantLog")
    ints, floats = [], []
    for n in sizes:
        a = rng.integers(-(2**62), 2**62, size=n, dtype=np.int64)
        f = rng.standard_normal((n, width))
        sp.append("t_ns", a, np.int64)
        sp.append("q", f, float)
        ints.append(a)
        floats.append(f)
    sp.close()
    if not sizes:
        assert results.read_spool(d) == {}
        return
    got = results.read_spool(d, "PlantLog")
    assert np.array_equal(got["t_ns"], np.concatenate(ints)) and got["t_ns"].dtype == np.int64
    assert np.array_equal(got["q"], np.concatenate(floats).reshape(-1, width))


def test_spool_cut_mid_row_keeps_whole_rows_and_refuses_another_kind(tmp_path):
    sp = results.Spool(tmp_path / "s", "FirmwareLog")
    sp.append("pos", np.arange(12, dtype=np.int64).reshape(4, 3), np.int64)
    sp.close()
    f = tmp_path / "s" / "pos.bin"
    f.write_bytes(f.read_bytes()[:-5])  # a writer killed inside the last row
    assert results.read_spool(tmp_path / "s")["pos"].tolist() == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    with pytest.raises(ValueError, match="FirmwareLog spool"):
        results.read_spool(tmp_path / "s", "PlantLog")
    # a new spool in the same place starts empty
    results.Spool(tmp_path / "s", "FirmwareLog").close()
    assert results.read_spool(tmp_path / "s") == {}


def test_spool_declares_new_fields_in_one_header_write_per_chunk(tmp_path, monkeypatch):
    sp = results.Spool(tmp_path / "s", "FirmwareLog")
    writes = []
    monkeypatch.setattr(sp, "_write_header", lambda orig=sp._write_header: (writes.append(1), orig()))
    sp.append("k", np.arange(3, dtype=np.int64), np.int64)
    sp.sync()
    for name in ("a", "b", "c"):  # a chunk declaring three fields: one header write at its end
        sp.append(name, np.ones(3), float)
    assert results.read_spool(tmp_path / "s").keys() == {"k"}  # a writer killed here: the new fields not yet read
    sp.sync()
    sp.sync()  # nothing new: no write
    assert len(writes) == 2 and results.read_spool(tmp_path / "s").keys() == {"k", "a", "b", "c"}
    sp.append("d", np.ones(1), float)
    sp.close()  # close writes what is pending
    assert "d" in results.read_spool(tmp_path / "s")


def _fake_firmware(n: int = 2):
    """What FirmwareStream reads of a firmware node: its core's per-tick logs and the node's timing arrays."""
    import dataclasses
    from types import SimpleNamespace

    @dataclasses.dataclass
    class Bound:
        error_bound: float = 0.01
        velocity_bound: float = 0.02

    core = SimpleNamespace(log_k=[], log_t=[], log_telemetry=[], log_pos=[], log_vel=[], log_cmd=[], actuators=[0] * n)
    return SimpleNamespace(core=core, design=SimpleNamespace(bound=Bound()), mode="realtime",
                           **{a: array("q") for a in ("tick_k", "lateness", "computed_k", "compute_lower",
                                                      "compute_upper", "sync_tx")})  # fmt: skip


def test_firmware_flush_in_the_ticks_slack_gives_what_a_whole_flush_gives(tmp_path):
    """maybe_flush(t, until_ns) (real time) spreads a due flush over the next ticks in small steps, one per
    tick when there is no slack at all (here: a deadline already passed); the spooled log and the rows
    sent are those of the whole-flush path."""
    from hil import config
    from hil.recording.live import FLUSH_NS, FirmwareStream

    cfg = config.load(GOLDEN)
    T = cfg.lower_period_ns
    runs = {}
    for budget in (None, 0):
        node, sink = _fake_firmware(), _Sink()
        s = FirmwareStream(cfg, node, tmp_path / f"fw{budget}.d", sink)
        spread_ticks = 0
        for k in range(3 * FLUSH_NS // T):
            t = k * T
            c = node.core
            c.log_k.append(k), c.log_t.append(t), c.log_pos.append([k, -k]), c.log_vel.append([1, 2])
            c.log_cmd.append([3 * k, 4]), c.log_telemetry.append({key: [0.5 * k, 0.25] for key in ("e", "de", "u")})
            for a, v in (("tick_k", k), ("lateness", 100 + k), ("computed_k", k), ("compute_lower", 7000),
                         ("sync_tx", 10**9 + t)):  # fmt: skip
                getattr(node, a).append(v)
            if budget is None:
                s.maybe_flush(t)
            else:
                steps = s._steps
                s.maybe_flush(t, budget)
                spread_ticks += s._steps is not None and s._steps is steps  # one step this tick, more to come
        s.close()
        assert (spread_ticks > 10) == (budget is not None)
        runs[budget] = (results.read_spool(tmp_path / f"fw{budget}.d"), sink.msgs, s)
    (whole, msgs_whole, _), (spread, msgs_spread, s0) = runs[None], runs[0]
    assert whole.keys() == spread.keys() and len(whole) > 10
    for key in whole:
        assert np.array_equal(whole[key], spread[key]), key
    # per topic the same rows in the same order (a spread flush may start a later one later: the topics'
    # messages interleave differently, each topic's sequence is the same)
    topics = {m[0] for m in msgs_whole}
    assert topics == {sc.INTERNALS, sc.timing_topic("firmware")}
    for topic in topics:
        assert [m[1:] for m in msgs_whole if m[0] == topic] == [m[1:] for m in msgs_spread if m[0] == topic], topic
    assert len([m for m in msgs_whole if m[0] == sc.INTERNALS]) == 3 * FLUSH_NS // T
    assert s0._steps is None


def test_spooled_log_footer_loads_like_a_whole_log(tmp_path):
    sp = results.Spool(tmp_path / "plant.log.d", "PlantLog")
    t = np.arange(5, dtype=np.int64) * 100
    q = np.linspace(0, 1, 10).reshape(5, 2)
    for lo, hi in ((0, 2), (2, 2), (2, 5)):
        sp.append("t_ns", t[lo:hi], np.int64)
        for name in ("q", "dq", "u"):
            sp.append(name, q[lo:hi], float)
        sp.append("sync_rx_mono", t[lo:hi] + 1, np.int64)
    results.save_spooled(tmp_path / "plant.log.npz", results.PlantLog, sp, {"frames_in": 7, "anomalies": {"unknown_id": 2}})
    P = results.load(tmp_path / "plant.log.npz", results.PlantLog)
    assert np.array_equal(P.t_ns, t) and np.array_equal(P.q, q) and np.array_equal(P.sync_rx_mono, t + 1)
    assert P.apply_mono.size == 0 and P.frames_in == 7 and P.anomalies == {"unknown_id": 2}
    with pytest.raises(results.HilError, match="expected FirmwareLog"):
        results.load(tmp_path / "plant.log.npz", results.FirmwareLog)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 5), st.lists(st.integers(1, 9), min_size=1, max_size=12))
def test_ground_truth_drained_in_chunks_keeps_the_decimation_of_one_pass(decimation, chunks):
    whole, drained = GroundTruth(decimation), GroundTruth(decimation)
    got: list[int] = []
    i = 0
    for n in chunks:
        for _ in range(n):
            whole(i, [i], [i], [i])
            drained(i, [i], [i], [i])
            i += 1
        got += drained.drain()[0]
    assert got == whole.t_ns and drained.t_ns == []


def test_truth_columns_are_row_wise(tmp_path):
    """Any split into chunks gives the whole run's reference and error columns, bit for bit (what makes
    the live trace of a lockstep run equal `hil simulate`'s)."""
    from hil import config

    cfg = config.load(GOLDEN)
    ref = results.TruthSeries(cfg)
    rng = np.random.default_rng(5)
    t = np.sort(rng.integers(0, 20_000_000, 200)).astype(np.int64)
    q, dq = rng.standard_normal((200, 2)), rng.standard_normal((200, 2))
    whole = ref(t, q, dq)
    cuts = [0, 1, 37, 38, 150, 200]
    parts = [ref(t[a:b], q[a:b], dq[a:b]) for a, b in zip(cuts, cuts[1:])]
    blocked = results.TruthSeries(cfg)
    blocked.BLOCK = 7  # the reference evaluated in blocks (long runs) is the same too
    for key, v in whole.items():
        assert np.array_equal(np.concatenate([p[key] for p in parts]), v), key
        assert np.array_equal(blocked(t, q, dq)[key], v), key
    # and an independent evaluation: the reference of the cosine trajectory, the Ch.5 state error norm
    w = 2 * np.pi / 6.0
    qd = np.array([0.0, -1.0]) + np.array([-0.5, -0.5]) * np.cos(w * t[:, None] * 1e-9)
    assert np.allclose(whole["q_d"], qd, rtol=0, atol=1e-12)
    e, de = q - whole["q_d"], dq - whole["dq_d"]
    assert np.allclose(whole["error_norm"], np.sqrt((e**2).sum(1) + (de**2).sum(1)), rtol=1e-12)


def test_plant_stream_without_recorder_spools_and_clears(tmp_path):
    from hil import config
    from hil.recording.live import PlantStream

    cfg = config.load(GOLDEN)
    truth = GroundTruth(1)
    rx, ap = array("q"), array("q")
    s = PlantStream(cfg, truth, tmp_path / "p.d", None, sync_rx=rx, apply_wall=ap)
    for i in range(10):
        truth(i * 100, [0.1 * i, 0.2], [0.0, 0.0], [1.0, 2.0])
        rx.append(i)
        if i % 3 == 0:
            s.maybe_flush(i * 100)  # the first flush is at once, then every FLUSH_NS of run time
    assert len(truth.t_ns) == 9 and len(rx) == 9  # one flush so far, at t = 0
    s.close()
    assert truth.t_ns == [] and len(rx) == 0
    a = s.arrays()
    assert a["t_ns"].tolist() == [i * 100 for i in range(10)] and a["sync_rx_mono"].tolist() == list(range(10))
    assert a["q"][:, 0].tolist() == [0.1 * i for i in range(10)] and a["u"].tolist() == [[1.0, 2.0]] * 10


def test_plant_flushes_after_actuation_or_when_commands_stall(tmp_path):
    from hil import config
    from hil.recording.live import FLUSH_NS, STALL_FLUSHES, PlantStream

    cfg = config.load(GOLDEN)
    truth = GroundTruth(1)
    s = PlantStream(cfg, truth, tmp_path / "p.d", None, sync_rx=array("q"), apply_wall=array("q"))
    s.next_ns = FLUSH_NS
    truth(0, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    s.after_frame(FLUSH_NS, actuated=False)  # due, but a SYNC: it waits for the actuation
    assert len(truth.t_ns) == 1
    s.after_frame(FLUSH_NS, actuated=True)
    assert truth.t_ns == [] and s.next_ns == 2 * FLUSH_NS
    truth(1, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    s.after_frame(2 * FLUSH_NS + STALL_FLUSHES * FLUSH_NS - 1, actuated=False)
    assert len(truth.t_ns) == 1
    s.after_frame(2 * FLUSH_NS + STALL_FLUSHES * FLUSH_NS, actuated=False)  # no command for that long: flush anyway
    assert truth.t_ns == []
    s.close()
    assert s.arrays()["t_ns"].tolist() == [0, 1]


def test_plant_flush_in_steps_gives_what_the_two_step_flush_gives(tmp_path):
    """after_frame(..., until_ns) (real time) runs a due flush in small steps after the actuations, one per
    actuation when there is no slack (a deadline already passed): the same spooled log and the same truth
    and apply-stamp messages as the two-step flush."""
    from hil import config
    from hil.recording.live import FLUSH_NS, PlantStream

    cfg = config.load(GOLDEN)
    T = cfg.lower_period_ns
    runs = {}
    for budget in (None, 0):
        truth, rx, ap, sink = GroundTruth(1), array("q"), array("q"), _Sink()
        s = PlantStream(cfg, truth, tmp_path / f"p{budget}.d", sink, sync_rx=rx, apply_wall=ap, apply_stamps=True)
        stepped = 0
        for k in range(4 * FLUSH_NS // T):
            t = k * T
            truth(t, [0.01 * k, 0.2], [0.1, -0.1 * k], [1.0, 2.0 * k])
            rx.append(10**9 + t)
            s.after_frame(t, actuated=False, until_ns=budget)  # the SYNC: nothing flushes before the actuation
            ap.append(10**9 + t + 200_000)
            before = s._steps
            s.after_frame(t + 200_000, actuated=True, until_ns=budget)
            stepped += before is not None and s._steps is before
        s.close()
        assert (stepped > 5) == (budget is not None)
        runs[budget] = (results.read_spool(tmp_path / f"p{budget}.d"), sink.msgs)
    (whole, m1), (steps, m2) = runs[None], runs[0]
    assert whole.keys() == steps.keys() and {"t_ns", "q", "sync_rx_mono", "apply_mono"} <= whole.keys()
    for key in whole:
        assert np.array_equal(whole[key], steps[key]), key
    topics = {m[0] for m in m1}
    assert sc.TRUTH in topics and topics == {m[0] for m in m2}
    for topic in topics:
        if topic == sc.TRUTH:  # the truth rows: the same, whatever the chunks
            assert [m[1:] for m in m1 if m[0] == topic] == [m[1:] for m in m2 if m[0] == topic]
    # the stamps for the latency join: the same SYNC -> application pairs, whatever the chunks
    def pairs(msgs):
        return sorted((i, a) for tp, _t, p in msgs if tp != sc.TRUTH for i, a in zip(p["i"], p["apply_mono"]))
    assert pairs(m1) == pairs(m2) and len(pairs(m1)) == 4 * FLUSH_NS // T


class _Sink:
    """Collects what a stream sends (the SideChannel interface)."""

    def __init__(self) -> None:
        self.msgs: list[tuple[str, int, dict]] = []
        self.meta: dict[str, dict] = {}
        self.closed = False

    def send(self, topic, t, payload):
        self.msgs.append((topic, t, dict(payload)))

    def flush(self):
        pass

    def metadata(self, name, values):
        self.meta[name] = values
        return True

    def close(self):
        self.closed = True
        return len(self.msgs), 0


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 4), st.lists(st.integers(0, 9), min_size=1, max_size=10))
def test_plant_stream_decimates_the_live_truth_on_one_grid_across_flushes(tmp_path_factory, d, chunks):
    from hil import config
    from hil.recording.live import PlantStream

    cfg = config.load(GOLDEN)
    truth, sink = GroundTruth(1), _Sink()
    s = PlantStream(cfg, truth, tmp_path_factory.mktemp("p") / "p.d", sink, sync_rx=array("q"), apply_wall=array("q"),
                    truth_decimation=d)  # fmt: skip
    i = 0
    for n in chunks:
        for _ in range(n):
            truth(i * 1000, [0.001 * i, -1.0], [0.0, 0.01 * i], [1.0, -1.0])
            i += 1
        s.flush()
    s.close()
    assert sink.closed and sink.meta["plant_stream"]["truth_decimation"] == str(cfg.plant.record_decimation * d)
    a = s.arrays()
    assert a["t_ns"].tolist() == [j * 1000 for j in range(i)]  # the spool keeps every sample
    want = results.TruthSeries(cfg)(a["t_ns"][::d], a["q"][::d], a["dq"][::d])
    assert [t for _, t, _ in sink.msgs] == a["t_ns"][::d].tolist() and {m[0] for m in sink.msgs} <= {sc.TRUTH}
    assert [p["theta"] for *_, p in sink.msgs] == a["q"][::d].tolist()
    assert [p["error_norm"] for *_, p in sink.msgs] == want["error_norm"].tolist()


def test_truth_decimation_defaults_and_override(monkeypatch):
    from hil import config
    from hil.recording.live import TRUTH_DECIMATION_ENV, truth_decimation_for

    cfg = config.load(GOLDEN)  # 1 ms ticks, 0.1 ms sub-steps, record_decimation 10
    monkeypatch.delenv(TRUTH_DECIMATION_ENV, raising=False)
    assert truth_decimation_for(cfg, "lockstep") == 1 and truth_decimation_for(cfg, "realtime") == 1
    cfg = cfg.with_overrides({"plant.record_decimation": 1})
    # one sample per 1 ms tick in every mode (simulate's trace too), so their traces compare
    assert truth_decimation_for(cfg, "realtime") == truth_decimation_for(cfg, "lockstep") == 10
    assert truth_decimation_for(cfg) == 10
    assert truth_decimation_for(cfg.with_overrides({"run.trace_truth_decimation": 1}), "lockstep") == 1
    keyed = cfg.with_overrides({"run.trace_truth_decimation": 4})  # the config key sets both modes
    assert truth_decimation_for(keyed, "lockstep") == truth_decimation_for(keyed, "realtime") == 4
    monkeypatch.setenv(TRUTH_DECIMATION_ENV, "3")
    assert truth_decimation_for(cfg, "lockstep") == truth_decimation_for(cfg, "realtime") == 3
    assert truth_decimation_for(keyed, "lockstep") == 3  # the environment overrides the key
    monkeypatch.setenv(TRUTH_DECIMATION_ENV, "0")
    with pytest.raises(results.HilError, match=TRUTH_DECIMATION_ENV):
        truth_decimation_for(cfg, "realtime")


# --- a node killed mid-run -----------------------------------------------------------------------------


def _rows(spool: Path, field: str) -> int:
    try:
        return results.read_spool(spool)[field].shape[0]
    except (OSError, ValueError, KeyError):
        return 0  # not started yet


def _child(ppid: int, role: str) -> int | None:
    """The launcher's child process of `role` (the RSS benchmark's /proc scan)."""
    return next((pid for pid, r in children(ppid).items() if r == role), None)


@pytest.mark.parametrize("victim", ["plant", "firmware"])
def test_a_node_killed_mid_run_leaves_a_trace_with_truth_and_internals(victim, tmp_path):
    doc = yaml.safe_load(GOLDEN.read_text())
    doc["duration_s"] = 3.0  # long enough to be killed in the middle (lockstep: 3000 ticks)
    cfg = tmp_path / "long.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    out = tmp_path / "run"
    err = (tmp_path / "stderr").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", str(cfg), "--mode", "lockstep", "--transport", "local",
                             "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)  # fmt: skip
    spool, field = (out / PLANT_SPOOL, "t_ns") if victim == "plant" else (out / FIRMWARE_SPOOL, "k")
    try:
        # wait for the victim to have spooled a good part of the run (about a sixth), then a little more
        deadline = time.monotonic() + 300
        while _rows(spool, field) < 500 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        seen = _rows(spool, field)
        while _rows(spool, field) <= seen and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        pid = _child(proc.pid, victim)
        assert pid is not None and proc.poll() is None, (tmp_path / "stderr").read_text()
        os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
    stderr = (tmp_path / "stderr").read_text()
    assert proc.returncode == 1 and f"the {victim} process failed (killed by SIGKILL)" in stderr, stderr

    tr = read_trace(out / "trace.mcap")
    assert tr.complete  # the recorder outlived the node and finalized the trace
    truth, internals = tr.topic(sc.TRUTH), tr.topic(sc.INTERNALS)
    timing = tr.topic(sc.timing_topic("firmware"))
    P, F = results.read_spool(out / PLANT_SPOOL), results.read_spool(out / FIRMWARE_SPOOL)
    # what the victim spooled before the kill reached the trace, up to its last flush (the survivor
    # was stopped by the launcher and flushed everything): the trace is a prefix of the spools
    n_victim = len(truth) if victim == "plant" else len(internals)
    assert seen <= n_victim <= _rows(spool, field) < 3000
    assert 0 < len(truth) <= P["t_ns"].size and 0 < len(internals) == len(timing) <= F["k"].size
    if victim == "plant":
        assert len(internals) == F["k"].size  # the firmware was stopped, not killed
    else:
        assert len(truth) == P["t_ns"].size
    assert [t for t, _ in truth] == P["t_ns"][: len(truth)].tolist()
    assert [p["theta"] for _, p in truth] == P["q"][: len(truth)].tolist()
    assert [p["k"] for _, p in internals] == F["k"][: len(internals)].tolist()
    assert [p["torque_counts"] for _, p in internals] == F["cmd"][: len(internals)].tolist()
    assert [t for t, _ in internals] == F["t_ns"][: len(internals)].tolist()
    events = [p["text"] for _, p in tr.topic(sc.EVENT)]
    assert any(f"the {victim} process failed (killed by SIGKILL)" in e for e in events), events
