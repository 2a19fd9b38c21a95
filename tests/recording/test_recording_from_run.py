"""The simulated trace: exactly the lockstep frame schedule, decoded through the codec, truth and internals."""

from __future__ import annotations

import base64
import json
import math

import numpy as np
import pytest

from hil.protocol import Layout
from hil.recording import read_trace
from hil.recording import schemas as sc
from hil.recording.from_run import channel_events, send_run_channels
from hil.recording.layouts import fit_layout, layout_for_config, scaling_for_config


def _frames(trace):
    return [(t, p["id"], base64.b64decode(p["data"])) for t, p in trace.topic(sc.FRAMES)]


def test_frames_are_exactly_what_a_lockstep_run_sends(sim, sim_trace):
    cfg, ts = sim.cfg, sim.ts
    lay = layout_for_config(cfg)
    T, d = cfg.lower_period_ns, cfg.computation_delay_ns
    assert d == 200_000
    want = []
    for k, t in enumerate(ts["fw_t_ns"].tolist()):
        assert t == k * T
        sample = [lay.encode_time(t), lay.encode_sync(k % 256), *lay.encode_feedback(ts["pos_counts"][k].tolist(),
                                                                                     ts["vel_counts"][k].tolist())]
        want += [(t, m.arbitration_id, bytes(m.data)) for m in sample]
        want += [(t + d, m.arbitration_id, bytes(m.data))
                 for m in [lay.encode_time(t + d), *lay.encode_command(ts["torque_counts"][k].tolist())]]  # fmt: skip
    trace = read_trace(sim_trace)
    assert _frames(trace) == want
    for t, p in trace.topic(sc.FRAMES):  # bus stamp = virtual time in simulate
        assert p["header"]["stamp"]["sec"] * 10**9 + p["header"]["stamp"]["nsec"] == t
        assert p["header"]["frame_id"] == "virtual"
    assert trace.layout() == lay


def test_decoded_values_are_the_codec_values_in_si_units(sim, sim_trace):
    cfg, ts = sim.cfg, sim.ts
    trace = read_trace(sim_trace)
    fb = trace.topic(sc.decoded_topic("feedback"))
    cmd = trace.topic(sc.decoded_topic("command"))
    cpr = cfg.drives.counts_per_rev
    nm = [r * cfg.drives.torque_unit for r in cfg.drives.rated_torque_nm]
    for k in range(len(ts["fw_t_ns"])):
        for j in range(cfg.n):
            (_t, p), = [(t, p) for t, p in fb[2 * k : 2 * k + 2] if p["frame"] == f"TPDO1_{j + 1}"]
            assert p["raw"][f"pos_{j + 1}"] == ts["pos_counts"][k, j]
            assert p["raw"][f"vel_{j + 1}"] == ts["vel_counts"][k, j]
            assert math.isclose(p[f"pos_{j + 1}"], ts["pos_counts"][k, j] * 2 * math.pi / cpr[j], rel_tol=1e-15)
            (_t, c), = [(t, c) for t, c in cmd[2 * k : 2 * k + 2] if c["frame"] == f"RPDO1_{j + 1}"]
            assert c["raw"][f"torque_{j + 1}"] == ts["torque_counts"][k, j]
            assert math.isclose(c[f"torque_{j + 1}"], ts["torque_counts"][k, j] * nm[j], rel_tol=1e-12)
    syncs = trace.topic(sc.decoded_topic("sync"))
    assert [p["counter"] for _t, p in syncs] == [k % 256 for k in range(len(ts["fw_t_ns"]))]
    times = trace.topic(sc.decoded_topic("time"))
    assert all(p["t_ns"] == t for t, p in times)


def test_truth_internals_and_timing_follow_the_time_series(sim, sim_trace):
    ts = sim.ts
    trace = read_trace(sim_trace)
    truth = trace.topic(sc.TRUTH)
    assert [t for t, _p in truth] == ts["t_ns"].tolist()
    assert np.array_equal(np.asarray([p["theta"] for _t, p in truth]), ts["q"])
    assert np.array_equal(np.asarray([p["tau"] for _t, p in truth]), ts["u_applied"])
    assert np.array_equal(np.asarray([p["error_norm"] for _t, p in truth]), ts["error_norm"])
    internals = trace.topic(sc.INTERNALS)
    assert [t for t, _p in internals] == ts["fw_t_ns"].tolist()
    for key, ts_key in (("e", "fw_e"), ("s", "fw_s"), ("u_L", "fw_u_linearizing"), ("u_R", "fw_u_robust"),
                        ("u", "fw_u"), ("switching_gain", "fw_switching_gain"), ("weight", "fw_weight"),
                        ("torque_counts", "torque_counts")):  # fmt: skip
        assert np.array_equal(np.asarray([p[key] for _t, p in internals]), ts[ts_key]), key
    assert {p["error_bound"] for _t, p in internals} == {sim.design.bound.error_bound}
    timing = trace.topic(sc.timing_topic("firmware"))
    d = sim.cfg.computation_delay_ns
    assert [p for _t, p in timing] == [{"k": k, "lateness_ns": 0, "compute_ns": d, "latency_ns": d, "overrun": False}
                                       for k in range(len(ts["fw_t_ns"]))]  # fmt: skip
    (t_sum, s), = trace.topic(sc.SUMMARY)
    assert t_sum == sim.cfg.duration_ns and s["max_error_norm"] == sim.summary["max_error_norm"]
    assert "design" not in s  # attached as design.json instead


def test_file_order_is_time_order_with_truth_before_the_frames_of_an_instant(sim_trace):
    from mcap.reader import make_reader

    with open(sim_trace, "rb") as f:
        order = [(m.log_time, c.topic) for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [t for t, _ in order] == sorted(t for t, _ in order)
    for i, (t, topic) in enumerate(order):
        if topic == sc.TRUTH:
            assert all(tp != sc.FRAMES for tt, tp in order[:i] if tt == t), "truth of an instant precedes its frames"


def test_channel_events_are_sorted_and_can_be_sent_to_any_sink(sim):
    ev = list(channel_events(sim.cfg, sim.ts, sim.summary))
    keys = [(t, o) for t, o, _topic, _p in ev]
    assert keys == sorted(keys)

    class Sink:
        def __init__(self):
            self.got = []

        def send(self, topic, t, payload):
            self.got.append((topic, t))

    s = Sink()
    n = send_run_channels(s, sim.cfg, sim.ts, sim.summary)
    assert n == len(ev) == len(sim.ts["t_ns"]) + 2 * len(sim.ts["fw_t_ns"]) + 1
    assert s.got[-1] == (sc.SUMMARY, sim.cfg.duration_ns)
    s = Sink()
    send_run_channels(s, sim.cfg, sim.ts, sim.summary, time_offset_ns=5_000)
    assert s.got[0] == (sc.TRUTH, 5_000) and s.got[-1] == (sc.SUMMARY, sim.cfg.duration_ns + 5_000)


def test_fit_layout_widens_only_when_needed():
    lay = Layout.build(2, "cia402", torque_bits=16)
    same, note = fit_layout(lay, 1000, 1000, 30000)
    assert same is lay and note is None
    wider, note = fit_layout(lay, 1000, 1000, 10**6)
    assert wider.torque_bits == 32 and "do not fit" in note


def test_layout_and_scaling_of_a_config(sim):
    from hil.runtime.common import layout_of

    assert layout_for_config(sim.cfg) == layout_of(sim.cfg)
    sc_ = scaling_for_config(sim.cfg)
    assert sc_.counts_per_rev == (16777216.0, 16777216.0)
    assert math.isclose(sc_.torque_unit_nm[0], 1e-5)


def test_channel_events_of_some_topics_are_those_of_all_filtered(sim):
    """A bus run whose nodes streamed live sends only the summary (topics={SUMMARY}), without building the rest."""
    every = list(channel_events(sim.cfg, sim.ts, sim.summary))
    for topics in ({sc.SUMMARY}, {sc.TRUTH}, {sc.INTERNALS, sc.SUMMARY}, set()):
        assert list(channel_events(sim.cfg, sim.ts, sim.summary, topics=topics)) == [e for e in every if e[2] in topics]
    # nothing but the summary is touched: time series without any column still give it
    assert [e[2] for e in channel_events(sim.cfg, {}, sim.summary, topics={sc.SUMMARY})] == [sc.SUMMARY]


def test_run_trace_truth_decimation_thins_only_the_truth(sim, sim_trace, tmp_path):
    """run.trace_truth_decimation = 3: /plant/truth is every third sample of the time series (the first
    included), the metadata says so, and every other channel is the full trace's, message for message."""
    from hil.recording import record_simulation

    full = read_trace(sim_trace)
    cfg = sim.cfg.with_overrides({"run.trace_truth_decimation": 3})
    thin = read_trace(record_simulation(tmp_path, cfg, sim.ts, sim.summary))
    truth = thin.topic(sc.TRUTH)
    assert [t for t, _p in truth] == sim.ts["t_ns"][::3].tolist() and len(truth) < len(full.topic(sc.TRUTH))
    assert np.array_equal(np.asarray([p["theta"] for _t, p in truth]), sim.ts["q"][::3])
    assert thin.metadata["run"]["truth_decimation"] == str(3 * sim.cfg.plant.record_decimation)
    for topic in (sc.FRAMES, sc.INTERNALS, "/timing/firmware"):
        assert thin.topic(topic) == full.topic(topic)


@pytest.mark.parametrize("example,overrides", [
    ("ch5_fig5_4", {}), ("ch6_case_ii", {}), ("ch2_robust", {}),
    ("ch5_fig5_4", {"timing": {"seed": 3, "sync_jitter": {"kind": "normal", "std_s": 5e-5, "clip_s": 2e-4}}}),
])  # fmt: skip
def test_channel_messages_are_the_encoded_channel_events(example, overrides):
    """The column-at-a-time encoding of the trace's channels gives the bytes of encoding each row's payload
    (at full and default truth rate; with timing models the modelled rows; non-finite values per row)."""

    from hil import compose
    from hil import config as cfgmod
    from hil import simulate as simmod
    from hil.recording.from_run import channel_columns, channel_events, channel_messages, truth_decimation_for
    from hil.recording.writer import encode_json

    cfg = cfgmod.load(cfgmod.resolve_path(example)).with_overrides({"duration_s": 2.5, **overrides})
    design = compose.design_of(cfg)
    plant, fw, _ = simmod.run_virtual(cfg, design)
    P, F = simmod.logs_of(plant, fw, cfg.ticks)
    ts = simmod.timeseries(cfg, P, F)
    summary = simmod.summary_of(cfg, ts, design, F)
    bad = dict(ts)
    bad["fw_e"] = np.array(ts["fw_e"], dtype=float)
    bad["fw_e"][3] = np.nan  # a non-finite value: that channel per row (null members dropped)
    for series in (ts, bad):
        for d in (1, truth_decimation_for(cfg)):
            want = [(t, o, topic, encode_json(p)) for t, o, topic, p in channel_events(cfg, series, summary, truth_decimation=d)]
            assert channel_messages(cfg, series, summary, truth_decimation=d) == want
            # the columns the trace writer sorts itself: a stable sort by (log_time, order) is that order
            t, o, topics, datas = channel_columns(cfg, series, summary, truth_decimation=d)
            perm = np.lexsort((np.array(o), np.array(t))).tolist()
            assert [(t[i], o[i], topics[i], datas[i]) for i in perm] == want


def test_simulate_no_trace_writes_every_output_but_the_trace(tmp_path, capsys):
    """`hil simulate --no-trace` (run.trace: false): the same summary and time series, no trace.mcap."""
    from hil.cli import main

    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "tests/trace/data/golden.yaml", "--out", str(a), "--json"]) == 0
    sa = json.loads(capsys.readouterr().out)
    assert main(["simulate", "tests/trace/data/golden.yaml", "--out", str(b), "--json", "--no-trace"]) == 0
    sb = json.loads(capsys.readouterr().out)
    assert (a / "trace.mcap").exists() and not (b / "trace.mcap").exists()
    assert sorted(p.name for p in b.iterdir()) == sorted(p.name for p in a.iterdir() if p.name != "trace.mcap")
    assert sa["torque_sequence_sha256"] == sb["torque_sequence_sha256"]
