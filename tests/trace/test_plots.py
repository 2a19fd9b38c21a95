"""hil trace plot: the data behind each figure are the right series of the trace (checked against the
messages and independent computations, not pixels), and every figure renders to a PNG."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.cli import main
from hil.recording import TraceWriter, read_trace
from hil.recording import schemas as sc
from hil.trace.info import format_info, info
from hil.trace.plot import (
    MOVING_AVERAGE_S,
    error_series,
    moving_average,
    plot_all,
    timing_marks,
    torque_series,
)

PNG = b"\x89PNG\r\n\x1a\n"


def _rewrite(src, dst, *, timing=None, drop=(), run=None):
    """A copy of trace `src` at `dst`: /timing payloads through timing(payload), topics in `drop` left out,
    metadata `run` updated with `run`."""
    trace = read_trace(src)
    with TraceWriter(dst, layout=trace.layout()) as w:
        for name, values in trace.metadata.items():
            w.metadata(name, {**values, **(run or {})} if name == "run" else values)
        for topic, msgs in trace.messages.items():
            if topic in drop:
                continue
            for t, p in msgs:
                if timing is not None and topic.startswith(sc.TIMING_PREFIX):
                    p = timing(dict(p))
                w.write(topic, t, p)
        for a in trace.attachments.values():
            w.attach(a.name, a.media_type, a.data, a.log_time)
    return dst


def _column(trace, topic, key):
    msgs = [(t, p[key]) for t, p in trace.topic(topic) if key in p]
    return np.asarray([t for t, _v in msgs], dtype=float) * 1e-9, np.asarray([v for _t, v in msgs], dtype=float)


# --- moving average -------------------------------------------------------------------------------------


def _brute_average(t, x, w):
    """Exact mean of the zero-order-hold signal over [t_i - w/2, t_i + w/2] clipped to its span, by overlaps."""
    step = float(np.median(np.diff(t)))
    ends = list(t[1:]) + [t[-1] + step]
    out = []
    for ti in t:
        a, b = max(ti - w / 2, t[0]), min(ti + w / 2, ends[-1])
        acc = sum(xj * max(0.0, min(b, e) - max(a, s)) for s, e, xj in zip(t, ends, x))
        out.append(acc / (b - a))
    return np.asarray(out)


@settings(max_examples=60, deadline=None)
@given(steps=st.lists(st.floats(1e-4, 5e-3), min_size=2, max_size=40),
       values=st.lists(st.floats(-100, 100), min_size=41, max_size=41),
       window=st.floats(1e-4, 0.1))  # fmt: skip
def test_moving_average_is_the_exact_mean_of_the_held_signal(steps, values, window):
    t = np.concatenate([[0.25], 0.25 + np.cumsum(steps)])
    x = np.asarray(values[: t.size])
    np.testing.assert_allclose(moving_average(t, x, window), _brute_average(t, x, window), rtol=1e-9, atol=1e-9)


def test_moving_average_identities():
    t = np.arange(400) * 5e-4
    np.testing.assert_allclose(moving_average(t, np.full(t.size, 1.7), 0.04), 1.7, rtol=1e-12)
    # chattering +-a every sample: a window of an even number of samples averages it out exactly
    x = np.where(np.arange(t.size) % 2 == 0, 2.5, -2.5) + 1.0
    ma = moving_average(t, x, 40 * 5e-4)
    inner = slice(20, t.size - 20)  # where the whole window lies inside the signal
    np.testing.assert_allclose(ma[inner], 1.0, atol=1e-9)


# --- error plot -----------------------------------------------------------------------------------------


def test_error_series_of_a_ch6_trace_include_the_velocity_error_against_2_lam_eps(fd_trace):
    trace = read_trace(fd_trace)
    d = error_series(trace)
    lam, eps = 1.0, 0.0045  # examples/ch6_case_ii.yaml
    assert d["bound"] == pytest.approx(eps) and d["velocity_bound"] == pytest.approx(2 * lam * eps)
    assert d["velocity_bound_name"] == "2 lam eps"
    t, e = _column(trace, sc.TRUTH, "error_norm")
    tv, ev = _column(trace, sc.TRUTH, "error_velocity_norm")
    truth_e, fw_e = d["position"]
    truth_v, fw_v = d["velocity"]
    np.testing.assert_array_equal(truth_e.t, t)
    np.testing.assert_array_equal(truth_e.v, e)
    np.testing.assert_array_equal(truth_v.t, tv)
    np.testing.assert_array_equal(truth_v.v, ev)
    de = [np.sqrt(sum(x * x for x in p["de"])) for _t, p in trace.topic(sc.INTERNALS)]
    np.testing.assert_allclose(fw_v.v, de, rtol=1e-12)
    es = [np.sqrt(sum(x * x for x in p["e"])) for _t, p in trace.topic(sc.INTERNALS)]
    np.testing.assert_allclose(fw_e.v, es, rtol=1e-12)
    # the truth velocity error is ||dtheta - dtheta_d||, which the plot shows against the bound
    direct = [np.linalg.norm(np.subtract(p["dtheta"], p["dtheta_d"])) for _t, p in trace.topic(sc.TRUTH)]
    np.testing.assert_allclose(truth_v.v, direct, rtol=1e-9, atol=1e-15)


def test_error_series_of_a_ch5_trace_have_no_velocity_panel(golden):
    d = error_series(read_trace(golden))
    assert d["velocity_bound"] is None and d["velocity"] == []
    assert d["bound"] == 0.065 and len(d["position"]) == 2


# --- overruns and missed feedback -----------------------------------------------------------------------

OVERRUN = {3: True, 7: 3}  # k -> flag (lockstep model) or the number of cycles skipped (real-time rows)
MISSED = {5: True, 7: True, 11: 1}


def _degrade(p):
    k = p["k"]
    p["overrun"] = OVERRUN.get(k, False)
    p["missed_feedback"] = MISSED.get(k, False)
    return p


@pytest.fixture(scope="module")
def degraded(golden, tmp_path_factory):
    return _rewrite(golden, tmp_path_factory.mktemp("degraded") / "degraded.mcap", timing=_degrade)


def test_timing_marks_are_the_cycles_with_overruns_and_missed_feedback(degraded):
    trace = read_trace(degraded)
    marks = {m.kind: m for m in timing_marks(trace)}
    assert set(marks) == {"overrun", "missed_feedback"} and {m.loop for m in marks.values()} == {"firmware"}
    period = 1e-3  # golden.yaml
    np.testing.assert_allclose(marks["overrun"].t, [k * period for k in sorted(OVERRUN)], rtol=1e-12)
    assert marks["overrun"].count.tolist() == [1, 3] and marks["overrun"].total == 4
    np.testing.assert_allclose(marks["missed_feedback"].t, [k * period for k in sorted(MISSED)], rtol=1e-12)
    assert marks["missed_feedback"].total == 3
    t = info(trace)["timing"]["firmware"]
    assert t["overruns"] == 4 and t["missed_feedback"] == 3
    assert "20 cycles, 4 overruns, 3 missed feedback, 0 faults" in format_info(info(trace))


def test_a_real_time_trace_without_the_field_counts_cycles_without_computation(golden, tmp_path):
    """hil run's real-time /timing rows carry no missed_feedback field; the firmware computes every cycle
    whose feedback arrived, so a row without compute_ns is a feedback timeout."""
    missed = {4, 9, 10}

    def drop_compute(p):
        if p["k"] in missed:
            del p["compute_ns"], p["latency_ns"]
        return p

    rt = _rewrite(golden, tmp_path / "rt.mcap", timing=drop_compute, run={"mode": "realtime"})
    marks = {m.kind: m for m in timing_marks(read_trace(rt))}
    assert set(marks) == {"missed_feedback"}
    np.testing.assert_allclose(marks["missed_feedback"].t, [k * 1e-3 for k in sorted(missed)], rtol=1e-12)
    t = info(read_trace(rt))["timing"]["firmware"]
    assert (t["missed_feedback"], t["missed_feedback_source"]) == (3, "inferred")
    assert "3 missed feedback (cycles without computation)" in format_info(info(read_trace(rt)))
    # the same rows in a lockstep trace say nothing about feedback (it never times out there)
    ls = _rewrite(golden, tmp_path / "ls.mcap", timing=drop_compute)
    assert timing_marks(read_trace(ls)) == [] and info(read_trace(ls))["timing"]["firmware"]["missed_feedback"] is None


def test_a_clean_trace_has_no_marks(golden):
    trace = read_trace(golden)
    assert timing_marks(trace) == []
    assert info(trace)["timing"]["firmware"]["missed_feedback"] is None  # the channel has no such field


# --- torque plot ----------------------------------------------------------------------------------------


def test_torque_series_are_commanded_u_and_applied_tau_with_their_moving_averages(golden):
    trace = read_trace(golden)
    joints = torque_series(trace)
    assert len(joints) == 2
    ti, u = _column(trace, sc.INTERNALS, "u")
    tt, tau = _column(trace, sc.TRUTH, "tau")
    _tl, ul = _column(trace, sc.INTERNALS, "u_L")
    for j, d in enumerate(joints):
        np.testing.assert_array_equal(d["commanded"].t, ti)
        np.testing.assert_array_equal(d["commanded"].v, u[:, j])
        np.testing.assert_array_equal(d["applied"].t, tt)
        np.testing.assert_array_equal(d["applied"].v, tau[:, j])
        np.testing.assert_array_equal(d["u_L"].v, ul[:, j])
        np.testing.assert_allclose(d["commanded_avg"].v, _brute_average(ti, u[:, j], MOVING_AVERAGE_S), rtol=1e-9)
        np.testing.assert_allclose(d["applied_avg"].v, _brute_average(tt, tau[:, j], MOVING_AVERAGE_S), rtol=1e-9)
        assert d["commanded_avg"].label == "40 ms average"


def test_without_internals_the_commanded_torque_is_the_decoded_rpdo(golden, tmp_path):
    p = _rewrite(golden, tmp_path / "no_internals.mcap", drop={sc.INTERNALS})
    joints = torque_series(read_trace(p))
    full = read_trace(golden)
    ti, u = _column(full, sc.INTERNALS, "u")
    step = 100.0 * 1e-7  # golden.yaml: rated 100 N m, torque unit 1e-7 of it
    for j, d in enumerate(joints):
        assert d["commanded"].label == "commanded (decoded RPDO)" and d["u_L"] is None
        np.testing.assert_allclose(d["commanded"].t, ti + 200e-6, rtol=1e-12)  # sent computation delay later
        assert np.max(np.abs(d["commanded"].v - u[:, j])) <= step / 2 + 1e-12  # u, quantized
    assert [x.name for x in plot_all(read_trace(p), tmp_path / "plots")] == ["error_norm.png", "torques.png",
                                                                              "timing.png"]  # fmt: skip


# --- PNGs -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["fd", "degraded"])
def test_every_figure_renders(which, fd_trace, degraded, tmp_path, capsys):
    src = {"fd": fd_trace, "degraded": degraded}[which]
    assert main(["trace", "plot", str(src), "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("wrote ")
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert names == ["error_norm.png", "switching_gain.png", "timing.png", "torques.png"]
    for p in tmp_path.glob("*.png"):
        data = p.read_bytes()
        assert data[:8] == PNG and len(data) > 5000, p


def test_plot_and_export_print_nothing_on_stdout_and_info_json_is_one_document(golden, tmp_path, capsys):
    assert main(["trace", "export", str(golden), "--format", "log", "-o", str(tmp_path / "g.log")]) == 0
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("wrote 140 frames")
    assert main(["trace", "info", str(golden), "--json"]) == 0
    out, err = capsys.readouterr()
    assert isinstance(json.loads(out), dict) and err == ""
    assert main(["trace", "compare", str(golden), str(golden), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["same"] is True and err == ""


def test_unwritable_outputs_are_one_line_errors(golden, tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [(["plot", str(golden), "--out", str(a_file)], f"hil: error: {a_file}: is a file"),
             (["plot", str(golden), "--out", str(a_file / "sub")], f"hil: error: {a_file}"),
             (["export", str(golden), "--format", "log", "-o", str(tmp_path)], f"hil: error: {tmp_path}: cannot write"),
             (["export", str(golden), "--format", "blf", "-o", str(a_file / "x.blf")], f"hil: error: {a_file}")]  # fmt: skip
    for args, start in cases:
        assert main(["trace", *args]) == 2, args
        out, err = capsys.readouterr()
        assert out == "" and len(err.splitlines()) == 1 and err.startswith(start), (args, err)
