"""tools.bench.realtime: the jitter figure on sequences with a known answer, the repeat combination, and
one short smoke run printing one JSON document (no timing is judged: shared, noisy machines)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.bench.realtime import combine, period_jitter_us

ROOT = Path(__file__).resolve().parents[2]


@settings(max_examples=50, deadline=None)
@given(st.integers(1_000, 10_000_000), st.lists(st.integers(-400, 400), min_size=3, max_size=200), st.integers(0, 2**40))
def test_period_jitter_of_a_jittered_periodic_sequence(period, offsets, t0):
    # stamps k*T + o_k with |o_k| < T/2: the intervals are T + o_(k+1) - o_k
    stamps = [t0 + k * period + o for k, o in enumerate(offsets)]
    d = np.diff(stamps)
    expect = np.abs(d - np.median(d)) / 1e3
    j = period_jitter_us(stamps)
    assert j["count"] == len(stamps) - 1 and j["period_us"] == float(np.median(d)) / 1e3
    assert j["max_us"] == float(expect.max()) and j["p99_us"] == float(np.percentile(expect, 99))
    if len(set(offsets)) == 1:  # a perfectly periodic sender
        assert j["max_us"] == 0.0 and j["period_us"] == period / 1e3


def test_period_jitter_sees_a_skipped_period_as_one_whole_period():
    j = period_jitter_us([0, 1000, 2000, 4000, 5000])
    assert j["period_us"] == 1.0 and j["max_us"] == 1.0 and j["p50_us"] == 0.0
    assert period_jitter_us([5, 7])["count"] == 0  # too short to say


def test_combine_takes_medians_and_the_median_of_paired_ratios():
    def row(v, b):
        return {"name": "lateness_x", "unit": "us p99", "value": v, "baseline": b, "ratio": v / b, "target": "<= 1.5x",
                "met": v / b <= 1.5, "detail": {"v": v}}  # fmt: skip

    [r] = combine([[row(1.0, 10.0)], [row(100.0, 10.0)], [row(3.0, 1.0)]])
    assert r["value"] == 3.0 and r["baseline"] == 10.0 and r["ratio"] == 3.0 and r["met"] is False
    assert r["detail"]["ratios"] == [0.1, 10.0, 3.0] and r["detail"]["each"] == [{"v": 1.0}, {"v": 100.0}, {"v": 3.0}]
    assert combine([[row(1.0, 2.0)]]) == [row(1.0, 2.0)]


@pytest.mark.realtime
def test_one_short_run_prints_one_json_document_with_every_figure(bus_dir):
    p = subprocess.run([sys.executable, "-m", "tools.bench.realtime", "--example", "ch5_fig5_4", "--duration", "0.5",
                        "--json"], cwd=ROOT, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    rows = {r["name"]: r for r in report["rows"]}
    assert list(rows) == ["lateness_ch5_fig5_4", "sync_jitter_ch5_fig5_4", "recording_cpu_ch5_fig5_4"]
    for r in rows.values():
        assert r["value"] is not None and r["baseline"] and r["ratio"] == r["value"] / r["baseline"]
    jit = rows["sync_jitter_ch5_fig5_4"]["detail"]
    assert jit["hil"]["count"] > 0 and jit["send_periodic"]["count"] > 0
    cpu = rows["recording_cpu_ch5_fig5_4"]["detail"]
    assert "recorder" in cpu["cpu_by_role_s"] and "recorder" not in cpu["baseline_cpu_by_role_s"]
    assert "figure" in p.stderr and "load average" in p.stderr  # the table goes to stderr with --json
