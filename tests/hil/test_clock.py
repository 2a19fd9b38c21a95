"""hil.runtime.clock and hil.runtime.rt: deadline and overrun logic, statistics, best-effort RT setup.

No timing thresholds: this runs on shared, noisy machines. Real-clock tests assert only logic that
holds however late the process is scheduled (bounds computed from clock readings taken around
each call).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.runtime import clock, rt
from hil.runtime.clock import (
    Clock,
    LoopStats,
    MonotonicClock,
    PeriodicTicker,
    RealtimeTicker,
    VirtualClock,
    VirtualTicker,
    monotonic_ns,
)

MS = 1_000_000

# --- clocks -----------------------------------------------------------------------------------------


def test_monotonic_ns_is_int_and_nondecreasing():
    a = monotonic_ns()
    b = monotonic_ns()
    assert type(a) is int and b >= a
    assert abs(a - time.clock_gettime_ns(time.CLOCK_MONOTONIC)) < 60 * 10**9  # same clock, not REALTIME


def test_virtual_clock_advances_and_refuses_to_go_backwards():
    c = VirtualClock(100)
    assert c.now_ns() == 100
    assert c.advance_to(100) == 100  # standing still is fine
    assert c.advance_to(250) == 250
    assert c.advance_by(50) == 300
    with pytest.raises(ValueError, match="backwards"):
        c.advance_to(299)
    assert c.now_ns() == 300  # a refused move changes nothing
    with pytest.raises(TypeError):
        c.advance_to(400.0)  # integer ns only
    with pytest.raises(ValueError):
        c.advance_by(-1)


def test_both_clocks_satisfy_the_clock_protocol():
    assert isinstance(VirtualClock(), Clock)
    m = MonotonicClock(0, "sleep")
    assert isinstance(m, Clock)
    t = m.now_ns() + 200_000
    assert m.advance_to(t) >= t
    before = m.now_ns()
    assert m.advance_to(before - 1) >= before  # a past instant returns at once


# --- deadlines --------------------------------------------------------------------------------------


def test_virtual_ticker_deadlines_are_absolute_integers():
    period, start = 333_333, 17  # a period that does not divide 1 s: any accumulation would drift
    tk = VirtualTicker(period, start)
    for i in range(3000):
        k, d, w = tk.next()
        assert (k, d, w) == (i, start + i * period, start + i * period)
        assert type(d) is int and type(w) is int
    assert tk.overruns == 0
    assert tk.deadline(10**9) == start + 10**9 * period


@settings(max_examples=200, deadline=None)
@given(start=st.integers(0, 10**6), period=st.integers(1, 10**6),
       stalls=st.lists(st.integers(0, 5 * 10**6), min_size=1, max_size=40), policy=st.booleans())  # fmt: skip
def test_virtual_ticker_next_is_the_general_wait(start, period, stalls, policy):
    """VirtualTicker.next's written-out common case returns, counts and leaves what PeriodicTicker.wait does."""
    pol = (lambda k, t: 2 * t + 1) if policy else None  # a strictly increasing policy: the general path
    fast, plain = VirtualTicker(period, start, policy=pol), PeriodicTicker(VirtualClock(start), period, start, pol)
    for stall in stalls:
        assert fast.next() == PeriodicTicker.wait(plain, plain.k + 1)
        assert (fast.k, fast.last_skipped, fast.overruns, fast._last_deadline) == (
            plain.k, plain.last_skipped, plain.overruns, plain._last_deadline)  # fmt: skip
        for tk in (fast, plain):
            tk.clock.advance_to(tk.clock.now_ns() + stall)


def test_period_and_times_must_be_integers():
    with pytest.raises(TypeError):
        VirtualTicker(0.5e6)
    with pytest.raises(ValueError):
        VirtualTicker(0)
    with pytest.raises(TypeError):
        VirtualClock(1.0)


def test_skips_passed_deadlines_and_counts_them_virtual():
    c = VirtualClock(0)
    tk = PeriodicTicker(c, 10, 0)
    assert tk.next() == (0, 0, 0)
    c.advance_to(35)  # the cycle took 3.5 periods: deadlines 10, 20, 30 have passed
    assert tk.next() == (4, 40, 40)
    assert tk.last_skipped == 3 and tk.overruns == 3
    assert tk.next() == (5, 50, 50)
    assert tk.last_skipped == 0 and tk.overruns == 3
    c.advance_to(60)  # exactly on the next deadline: on time, not an overrun
    assert tk.next() == (6, 60, 60) and tk.last_skipped == 0
    c.advance_to(71)  # 1 ns past deadline 70
    assert tk.next() == (8, 80, 80) and tk.last_skipped == 1 and tk.overruns == 4


def test_wait_for_an_explicit_tick():
    c = VirtualClock(0)
    tk = PeriodicTicker(c, 100, 1000)
    assert tk.wait(5) == (5, 1500, 1500)  # jumping ahead on purpose is not an overrun
    assert tk.overruns == 0
    with pytest.raises(ValueError):
        tk.wait(5)  # no deadline is returned twice
    with pytest.raises(ValueError):
        tk.wait(3)
    c.advance_to(1850)
    assert tk.wait(7) == (9, 1900, 1900) and tk.last_skipped == 2


def test_start_in_the_past_skips_to_the_first_future_deadline():
    c = VirtualClock(1_000)
    tk = PeriodicTicker(c, 300, 0)
    k, d, _ = tk.next()
    assert (k, d) == (4, 1200) and tk.last_skipped == 4


@settings(max_examples=200, deadline=None)
@given(
    period=st.integers(1, 10_000),
    start=st.integers(-50_000, 50_000),
    steps=st.lists(st.integers(0, 60_000), min_size=1, max_size=60),
)
def test_skip_rule_properties(period, start, steps):
    """Strictly increasing ticks and deadlines; a skipped tick is exactly one whose deadline had passed."""
    c = VirtualClock(min(start, 0))
    tk = PeriodicTicker(c, period, start)
    prev_k, prev_d, total = -1, None, 0
    for work in steps:
        c.advance_by(work)  # the cycle's computation (or a stall)
        now = c.now_ns()
        k, d, w = tk.next()
        assert k > prev_k and (prev_d is None or d > prev_d)
        assert d == start + k * period and w == d >= now
        assert tk.last_skipped == k - prev_k - 1
        for j in range(prev_k + 1, k):
            assert start + j * period < now  # every skipped deadline had really passed
        total += tk.last_skipped
        prev_k, prev_d = k, d
    assert tk.overruns == total


def test_deadline_policy_maps_instants_and_skips_by_actual_instant():
    jitter = [0, 3, -2, 4, -4, 1, 0, 2, -3, 0, 0, 0]

    def policy(k, nominal):
        return nominal + jitter[k % len(jitter)]

    c = VirtualClock(0)
    tk = PeriodicTicker(c, 10, 0, policy=policy)
    assert [tk.next()[1] for _ in range(5)] == [0, 13, 18, 34, 36]
    assert tk.last_skipped == 0
    c.advance_to(50)  # tick 5 at 51 has not passed
    assert tk.next() == (5, 51, 51) and tk.last_skipped == 0
    c.advance_to(69)  # tick 6 at 60 passed, tick 7 at 72 not
    assert tk.next() == (7, 72, 72) and tk.last_skipped == 1 and tk.overruns == 1
    c.advance_to(80)  # tick 8 at 77 passed; tick 9 at 90
    assert tk.next()[:2] == (9, 90) and tk.overruns == 2


def test_non_monotone_policy_is_refused():
    tk = PeriodicTicker(VirtualClock(0), 10, 0, policy=lambda k, t: t if k != 2 else 5)
    tk.next()
    tk.next()
    with pytest.raises(RuntimeError, match="strictly increasing"):
        tk.next()


def test_stall_injected_by_advancing_the_clock_counts_like_an_overrun():
    tk = VirtualTicker(1_000 * 1000)
    tk.next()
    k, d, w = tk.next()
    tk.clock.advance_to(w + 2_500_000)  # a 2.5-period stall inside cycle 1
    assert tk.next()[0] == 4 and tk.overruns == 2


# --- the real-time ticker ---------------------------------------------------------------------------


def test_real_ticker_skips_after_a_late_cycle():
    period = 20 * MS
    tk = RealtimeTicker(period, monotonic_ns() + period, spin_ns=0, method="sleep")
    k0, d0, w0 = tk.next()
    assert k0 == 0 and w0 >= d0
    tk.clock.advance_to(tk.deadline(3) + period // 2)  # "compute" past deadlines 1, 2 and 3
    t_before = monotonic_ns()
    k, d, w = tk.next()
    t_after = monotonic_ns()
    # the ticker reads the clock between t_before and its return: these bounds hold however late we run
    passed_before = sum(1 for j in range(1, k + 1) if tk.deadline(j) < t_before)
    passed_by_return = sum(1 for j in range(1, k + 1) if tk.deadline(j) < w)
    assert passed_before <= tk.last_skipped <= passed_by_return
    assert k == 1 + tk.last_skipped and tk.overruns == tk.last_skipped >= 3
    assert d == tk.deadline(k) >= t_before and d <= w <= t_after
    if t_before < tk.deadline(4):  # the usual case: the late cycle ended between deadlines 3 and 4
        assert (k, tk.overruns) == (4, 3)
    k2, d2, _ = tk.next()
    assert k2 > k and d2 > d  # never a deadline twice


@pytest.mark.parametrize("method", clock.available_methods())
def test_short_real_run_records_every_cycle(method):
    n, period = 200, 1 * MS
    stats = LoopStats("smoke", capacity=n)
    seen = set()
    spin = 0 if method == "spin" else 100_000
    with RealtimeTicker(period, monotonic_ns() + period, spin_ns=spin, method=method) as tk:
        start = tk.start_ns
        for _ in range(n):
            k, d, w = tk.next()
            assert d == start + k * period and w >= d and d not in seen
            seen.add(d)
            stats.record(w - d, monotonic_ns() - w, tk.last_skipped)
    s = stats.summary()
    assert len(stats) == s["cycles"] == n
    assert s["overruns"] == tk.overruns
    assert all(x >= 0 for x in stats.lateness_ns())


def test_auto_method_spins_only_under_fifo(monkeypatch):
    monkeypatch.setattr(clock, "_is_realtime_thread", lambda: False)
    assert RealtimeTicker(MS, 0).spin_ns == 0
    monkeypatch.setattr(clock, "_is_realtime_thread", lambda: True)
    if (os.cpu_count() or 1) >= 2:
        assert RealtimeTicker(MS, 0, spin_ns=150_000).spin_ns == 150_000
    # the spin is capped at half a period whatever is asked
    assert RealtimeTicker(200_000, 0, spin_ns=150_000, method="sleep").spin_ns == 100_000
    with pytest.raises(ValueError, match="throttling"):
        RealtimeTicker(MS, 0, method="spin")  # pure spinning under FIFO is refused
    with pytest.raises(ValueError):
        RealtimeTicker(MS, 0, method="busy")


# --- statistics -------------------------------------------------------------------------------------


@pytest.mark.parametrize("capacity", [0, 100, 5000])
def test_loopstats_percentiles_match_numpy(capacity):
    rng = np.random.default_rng(7)
    lat = rng.integers(0, 3_000_000, size=1000)
    lat[::97] = 40_000_000  # a few outliers
    comp = rng.integers(1_000, 90_000, size=1000)
    s = LoopStats("firmware", capacity=capacity)
    for i, (a, b) in enumerate(zip(lat.tolist(), comp.tolist())):
        s.record(a, b, 2 if i in (10, 500) else 0)
    out = s.summary(late_threshold_us=250.0)
    assert out["cycles"] == 1000 and out["overruns"] == 4 and out["overrun_events"] == 2
    for key, arr in (("lateness", lat), ("compute", comp)):
        assert out[f"{key}_p50_us"] == pytest.approx(np.percentile(arr, 50) / 1e3, rel=1e-12)
        assert out[f"{key}_p99_us"] == pytest.approx(np.percentile(arr, 99) / 1e3, rel=1e-12)
        assert out[f"{key}_max_us"] == pytest.approx(arr.max() / 1e3, rel=1e-12)
    assert out["late_cycles"] == int(np.count_nonzero(lat > 250_000))
    raw = s.raw()
    assert raw["lateness_ns"] == lat.tolist() and raw["compute_ns"] == comp.tolist()
    assert all(type(x) is int for x in raw["lateness_ns"])
    assert raw["overrun_cycle"] == [10, 500] and raw["overrun_skipped"] == [2, 2]


def test_loopstats_empty_and_explicit_overruns():
    s = LoopStats("plant", capacity=10)
    out = s.summary()
    assert out["cycles"] == 0 and out["lateness_p99_us"] is None and out["late_cycles"] == 0
    s.add_overruns(3)
    s.record(5, 6)
    assert s.summary()["overruns"] == 3 and s.lateness_ns() == [5] and s.compute_ns() == [6]


# --- rt setup ---------------------------------------------------------------------------------------


@pytest.fixture
def no_real_changes(monkeypatch):
    """Keep the test process itself unpinned and SCHED_OTHER whatever configure tries."""
    calls = []

    def deny(*a):
        calls.append(a)
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", deny)
    monkeypatch.setattr(os, "sched_setaffinity", deny)
    return calls


class _FailingLibc:
    """prctl/mlockall that fail like an unprivileged call (return -1)."""

    def prctl(self, *a):
        return -1

    def mlockall(self, flags):
        return -1


def test_configure_without_permission_warns_and_never_raises(no_real_changes, monkeypatch):
    monkeypatch.setattr(rt, "_rtprio_limit", lambda: 0)
    monkeypatch.setattr(rt, "_libc", lambda: _FailingLibc())
    cpu = min(os.sched_getaffinity(0))
    rep = rt.configure(cpu, 80, timer_slack_ns=1, lock_memory=True)
    assert not rep.ok
    text = "\n".join(rep.warnings)
    assert "SCHED_FIFO not permitted (needs root or CAP_SYS_NICE" in text and "falling back to" in text
    assert "CPU pinning" in text and "PR_SET_TIMERSLACK" in text and "mlockall failed" in text
    assert all("\n" not in w for w in rep.warnings)  # one line each
    assert rep.policy == "SCHED_OTHER" and not rep.realtime and not rep.memory_locked
    assert "rt warning: SCHED_FIFO not permitted" in rep.describe()


def test_configure_falls_back_to_the_rtprio_allowance(monkeypatch):
    applied = []

    def setsched(pid, policy, param):
        if param.sched_priority > 10:
            raise PermissionError(1, "Operation not permitted")
        applied.append(param.sched_priority)

    monkeypatch.setattr(os, "sched_setscheduler", setsched)
    monkeypatch.setattr(rt, "_rtprio_limit", lambda: 10)
    rep = rt.configure(None, 80, timer_slack_ns=None)
    assert applied == [10]
    assert any("RLIMIT_RTPRIO=10" in w for w in rep.warnings)


def test_configure_missing_cpu_and_missing_os_support(monkeypatch, no_real_changes):
    rep = rt.configure(10_000, None, timer_slack_ns=None)
    assert rep.cpu is None
    assert any("CPU 10000 not available" in w for w in rep.warnings)
    assert no_real_changes == []  # never even tried a CPU outside the mask
    monkeypatch.delattr(os, "sched_setscheduler")
    monkeypatch.delattr(os, "sched_setaffinity")
    monkeypatch.setattr(rt, "_libc", lambda: None)
    rep = rt.configure(0, 50, timer_slack_ns=1, lock_memory=True, cpu_latency_us=None)
    assert len(rep.warnings) == 4 and rep.policy == "SCHED_OTHER"


def test_configure_cpu_latency_without_device(monkeypatch):
    def no_device(*a, **k):
        raise FileNotFoundError(2, "No such file or directory")

    monkeypatch.setattr(os, "open", no_device)
    rep = rt.configure(None, None, timer_slack_ns=None, cpu_latency_us=0)
    assert rep.cpu_latency_us is None and any("cpu_dma_latency" in w for w in rep.warnings)


def test_configure_rejects_programming_errors():
    with pytest.raises(ValueError):
        rt.configure(None, 0)
    with pytest.raises(ValueError):
        rt.configure(None, 100)
    with pytest.raises(ValueError):
        rt.configure(-1, None)


def test_configure_for_real_in_a_child_process():
    """Whatever the permissions, a real configure returns a report (run in a child: it pins and FIFOs)."""
    code = (
        "from hil.runtime import rt; from hil.runtime.clock import RealtimeTicker, monotonic_ns\n"
        "cpu = rt.pick_cpus(2)[-1]\n"
        "r = rt.configure(cpu, 10, lock_memory=False)\n"
        "t = RealtimeTicker(1_000_000, monotonic_ns() + 1_000_000)\n"
        "for _ in range(20): t.next()\n"
        "print(r.describe()); print('spin', t.spin_ns, r.realtime)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("rt: policy=")
    spin, realtime = p.stdout.split("spin ")[1].split()
    assert (int(spin) > 0) == (realtime == "True" and (os.cpu_count() or 1) >= 2)


@pytest.mark.parametrize(
    "allowed, n, rt_cpus, housekeeping",
    [
        ([0, 1], 2, [0, 1], []),
        ([0, 1, 2, 3], 2, [1, 2], [0, 3]),
        ([0, 1, 2], 2, [1, 2], [0]),
        ([3], 2, [None, None], []),
        ([0, 1], 3, [0, 1, 0], []),
        ([2, 5, 7], 1, [5], [2, 7]),
    ],
)
def test_cpu_plan(allowed, n, rt_cpus, housekeeping):
    plan = rt.cpu_plan(n, allowed)
    assert plan.rt == rt_cpus and plan.housekeeping == housekeeping
    assert plan.describe().startswith("cpus: loops on")
    real = [c for c in plan.rt if c is not None]
    if len(allowed) >= n:
        assert len(set(real)) == len(real)  # distinct when the mask allows it


def test_pick_cpus_uses_the_affinity_mask():
    cpus = rt.pick_cpus(2)
    allowed = os.sched_getaffinity(0)
    assert len(cpus) == 2
    assert all(c is None or c in allowed for c in cpus)
