"""The example sweeps (hil/examples/sweeps, `examples/sweeps` in a checkout): each is a valid sweep file,
and the qualitative claims the README makes from them hold on shortened copies (never timing thresholds
of the host: these are virtual-time runs)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from hil.sweep.engine import run_sweep
from hil.sweep.spec import load

SWEEPS = Path(__file__).resolve().parents[2] / "hil" / "examples" / "sweeps"


def _copy(tmp_path: Path, name: str, **changes) -> Path:
    doc = yaml.safe_load((SWEEPS / f"{name}.yaml").read_text())
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            doc[section][field.replace("__", ".")] = value
        else:
            doc[section] = value
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.parametrize("name", sorted(p.stem for p in SWEEPS.glob("*.yaml")))
def test_example_sweep_files_are_valid(name):
    spec = load(SWEEPS / f"{name}.yaml")
    assert spec.points()


def _rows(path: Path) -> list[dict[str, str]]:
    import csv

    with path.open() as f:
        return list(csv.DictReader(f))


def test_ch5_delay_margin_brackets_a_run_that_holds_and_one_that_does_not(tmp_path):
    p = _copy(tmp_path, "ch5_delay_jitter", seeds=2, set__duration_s=0.6,
              vary={"timing.sync_jitter.std_s": [100.0e-6], "timing.computation.lower.delay_s": ["0.5T", "1.5T"]})
    res = run_sweep(load(p), tmp_path / "out", workers=2, find_margin_key="timing.computation.lower.delay_s",
                    tolerance="0.125T", progress=False, plots=False)  # fmt: skip
    (r,) = json.loads((tmp_path / "out" / "margin.json").read_text())["results"]
    assert r["status"] == "bracketed"
    lo, hi = r["bracket"]
    table = _rows(res.results_csv)
    at = {}
    for t in table:
        at.setdefault(float(t["timing.computation.lower.delay_s/T"]), []).append(t["bound_holds"] == "true")
    assert all(at[lo]) and not all(at[hi])  # lo holds for every seed, hi fails for at least one
    assert 0.5 <= lo < hi <= 1.5 and hi - lo <= 0.125 + 1e-9
    # the delay that breaks it is where a computation no longer fits its period (overruns appear)
    over = {float(t["timing.computation.lower.delay_s/T"]): int(t["overruns"]) for t in table}
    assert over[hi] > 0


def test_ch5_more_jitter_never_improves_the_worst_seed_by_more_than_the_seed_spread(tmp_path):
    p = _copy(tmp_path, "ch5_delay_jitter", seeds=3, set__duration_s=0.6,
              vary={"timing.sync_jitter.std_s": [0, 50.0e-6, 200.0e-6], "timing.computation.lower.delay_s": ["0.5T"]})
    res = run_sweep(load(p), tmp_path / "out", workers=2, progress=False, plots=False)
    by_std: dict[float, list[float]] = {}
    for t in _rows(res.results_csv):
        by_std.setdefault(float(t["timing.sync_jitter.std_s"]), []).append(float(t["margin"]))
    stds = sorted(by_std)
    assert len(stds) == 3 and all(len(v) == 3 for v in by_std.values())
    assert len(set(by_std[200.0e-6])) > 1  # the seeds do draw different jitter
    spread = max(max(v) - min(v) for v in by_std.values())
    for a, b in zip(stds, stds[1:]):
        assert min(by_std[b]) <= min(by_std[a]) + spread


def test_ch6_bus_layouts_fd_holds_case_ii_and_cia402_does_not(tmp_path):
    p = _copy(tmp_path, "ch6_bus_layouts", set__duration_s=0.05, vary={"bus.layout": ["cia402", "fd"],
                                                                        "bus.actuation": ["on_receipt"]})
    res = run_sweep(load(p), tmp_path / "out", workers=2, progress=False, plots=False)
    t = {r["bus.layout"]: r for r in _rows(res.results_csv)}
    assert t["fd"]["bound_holds"] == "true" and t["fd"]["velocity_bound_holds"] == "true"
    assert t["cia402"]["velocity_bound_holds"] == "false"
    # an overloaded bus: the wire model's load is 100 % and the RPDOs queue behind the next periods' frames
    assert float(t["cia402"]["bus_load"]) > 0.99 > float(t["fd"]["bus_load"])
    assert float(t["cia402"]["latency_mean_us"]) > 500.0 > float(t["fd"]["latency_mean_us"])


def _period_ns(overrides: dict, key: str = "firmware.period_s") -> int:
    return round(overrides[key] * 1e9)


def test_ch6_hier_vs_nonhier_runs_each_scheme_at_the_period_the_opcount_model_affords():
    """The sweep file's periods and counts are the operation-count model's (not numbers typed by hand)."""
    from hil.timing import opcount

    spec = load(SWEEPS / "ch6_hier_vs_nonhier.yaml")
    t = round(opcount.thesis_rig_time_per_operation(1))
    assert round(spec.fixed["timing.computation.lower.time_per_op_s"] * 1e9) == t  # the sec. 2.5 rig
    single, hier = spec.bases["ch6_case_i"].fixed, spec.bases["ch6_case_ii"].fixed
    ratio = _period_ns(hier, "firmware.upper_period_s") // _period_ns(hier)
    assert ratio * _period_ns(hier) == _period_ns(hier, "firmware.upper_period_s") and ratio == 16
    assert _period_ns(single) == opcount.affordable_period_ns("ch6_nonhierarchical", 3, single["timing.computation.lower.p"], t)
    assert _period_ns(hier) == opcount.affordable_period_ns("ch6_hierarchical", 3, 1, t, ratio)
    share = opcount.per_lower_period("ch6_hierarchical", 3, 1, ratio)
    assert (hier["timing.computation.lower.mul"], hier["timing.computation.lower.add"]) == (share.mul, share.add)


def test_ch6_hierarchical_affords_a_faster_lower_loop_and_reaches_a_tighter_error(tmp_path):
    p = _copy(tmp_path, "ch6_hier_vs_nonhier", set__duration_s=0.6)
    res = run_sweep(load(p), tmp_path / "out", workers=2, progress=False, plots=False)
    assert res.counts()["failed"] == 0
    by = {r["base"]: r for r in _rows(res.results_csv)}
    single, hier = by["ch6_case_i"], by["ch6_case_ii"]
    # each computation fits its period exactly: the model's delay is the period, no overrun
    for r in (single, hier):
        assert int(r["overruns"]) == 0 and float(r["latency_mean_us"]) * 1e3 == pytest.approx(
            load(p).bases[r["base"]].fixed["firmware.period_s"] * 1e9, abs=1)  # fmt: skip
    assert float(hier["latency_mean_us"]) < float(single["latency_mean_us"])  # the faster loop
    assert float(hier["max_error_norm"]) < float(single["max_error_norm"])  # ... and the tighter error
    assert hier["bound_holds"] == "true"  # Theorem 6.1's eps at its own period
    # and one step faster than affordable, the computation no longer fits: every tick overruns
    faster = _copy(tmp_path, "ch6_hier_vs_nonhier", set__duration_s=0.02,
                   vary={"base": {"ch6_case_i": {"firmware.period_s": 0.002089802, "timing.computation.lower.p": 1}}})
    (r,) = run_sweep(load(faster), tmp_path / "faster", workers=1, progress=False, plots=False).runs
    assert r.summary["timing"]["lower"]["overruns"] == r.summary["samples"] > 0
