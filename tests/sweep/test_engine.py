"""Sweeps that run: resumability, a failing point among good ones, local processes vs a Dask
LocalCluster (same results.csv), find-margin brackets, a real-time point's host fingerprint."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest
import yaml

from hil.cli import main
from hil.sweep import executors, load, run_point, run_sweep


def write_sweep(dir_: Path, text: str, name: str = "sweep.yaml") -> Path:
    p = dir_ / name
    p.write_text(text)
    return p


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


def test_rerunning_a_sweep_executes_nothing_and_a_lost_run_is_redone(tiny, tmp_path):
    p = write_sweep(tiny.parent, """
base: tiny.yaml
vary:
  firmware.computation_delay_s: [0, 0.5T]
  bus.actuation: [on_receipt, next_sync]
""")
    out = tmp_path / "out"
    res = run_sweep(load(p), out, workers=2, progress=False)
    assert res.counts() == {"runs": 4, "executed": 4, "skipped": 0, "failed": 0}
    summaries = sorted(out.glob("runs/*/summary.json"))
    assert len(summaries) == 4
    stamps = {s: s.stat().st_mtime_ns for s in summaries}
    first_csv = res.results_csv.read_text()
    table = rows(res.results_csv)
    assert len(table) == 4
    # each row is its run's summary.json (not recomputed numbers)
    for r in table:
        s = json.loads((out / "runs" / r["key"] / "summary.json").read_text())
        assert float(r["max_error_norm"]) == s["max_error_norm"]
        assert float(r["margin"]) == s["error_bound"] - s["max_error_norm"]
        assert r["bound_holds"] == ("true" if s["bound_holds"] else "false")
        assert json.loads((out / "runs" / r["key"] / "point.json").read_text())["seed"] == int(r["seed"])
    assert {r["firmware.computation_delay_s/T"] for r in table} == {"0.0", "0.5"}
    assert {r["bus.actuation"] for r in table} == {"on_receipt", "next_sync"}
    assert [p.name for p in res.plots] == ["margin_firmware_computation_delay_s.png", "margin_bus_actuation.png"]
    for png in res.plots:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    again = run_sweep(load(p), out, workers=2, progress=False)
    assert again.counts() == {"runs": 4, "executed": 0, "skipped": 4, "failed": 0}
    assert {s: s.stat().st_mtime_ns for s in summaries} == stamps  # nothing rewritten
    assert again.results_csv.read_text() == first_csv

    lost = table[1]["key"]
    for f in (out / "runs" / lost).iterdir():
        f.unlink()
    (out / "runs" / lost).rmdir()
    third = run_sweep(load(p), out, workers=2, progress=False)
    assert third.counts() == {"runs": 4, "executed": 1, "skipped": 3, "failed": 0}
    assert [r.key for r in third.runs if r.status == "done"] == [lost]
    assert third.results_csv.read_text() == first_csv


def test_a_failing_point_is_named_in_one_line_and_the_others_are_kept(tiny, tmp_path, capsys):
    # delay 1T is invalid (caught when the point is resolved); omega_d 0.001 is below what the design
    # allows (caught in the worker, by the design procedure); only (0.065, 0) is a valid run
    p = write_sweep(tiny.parent, """
base: tiny.yaml
vary:
  firmware.omega_d: [0.065, 0.001]
  firmware.computation_delay_s: [0, 1T]
""")
    out = tmp_path / "out"
    status = main(["sweep", str(p), "--out", str(out), "--json", "--workers", "2", "--no-plots"])
    captured = capsys.readouterr()
    assert status == 1
    doc = json.loads(captured.out)  # exactly one JSON document on stdout
    assert doc["counts"] == {"runs": 4, "executed": 1, "skipped": 0, "failed": 3}
    failed = {(f["point"]["firmware.omega_d"], f["point"]["firmware.computation_delay_s"]): f["error"] for f in doc["failed"]}
    assert set(failed) == {(0.065, "1T"), (0.001, "0T"), (0.001, "1T")}
    assert "firmware.computation_delay_s: must be shorter than firmware.period_s" in failed[(0.065, "1T")]
    assert "omega_d" in failed[(0.001, "0T")] and "\n" not in failed[(0.001, "0T")]
    assert "hil sweep: failed: firmware.omega_d=0.001, firmware.computation_delay_s=0T, seed 1: " in captured.err
    assert "Traceback" not in captured.err
    table = rows(out / "results.csv")
    assert [(r["firmware.omega_d"], r["firmware.computation_delay_s"]) for r in table] == [("0.065", "0.0")]
    assert json.loads((out / "failures.json").read_text()) == doc["failed"]
    assert len(list(out.glob("runs/*/summary.json"))) == 1
    assert not list(out.glob("runs/.*part*"))  # a failed run leaves no half-written directory
    # failures are not cached: a rerun tries them again, the good run is skipped
    status = main(["sweep", str(p), "--out", str(out), "--json", "--workers", "2", "--no-plots", "--quiet"])
    doc = json.loads(capsys.readouterr().out)
    assert status == 1 and doc["counts"] == {"runs": 4, "executed": 0, "skipped": 1, "failed": 3}


def test_dask_local_cluster_gives_the_same_results_csv_as_local_processes(tiny, tmp_path):
    distributed = pytest.importorskip("distributed")
    p = write_sweep(tiny.parent, """
base: tiny.yaml
seeds: 2
vary:
  firmware.w: [0.992, 1.2]
  plant.viscous_friction: [0.0, 20.0]
""")
    local = run_sweep(load(p), tmp_path / "local", workers=2, progress=False, plots=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:  # fmt: skip
        dask = run_sweep(load(p), tmp_path / "dask", executor="dask", scheduler=cluster.scheduler_address,
                         progress=False, plots=False)  # fmt: skip
    assert dask.counts() == local.counts() == {"runs": 8, "executed": 8, "skipped": 0, "failed": 0}
    assert dask.results_csv.read_text() == local.results_csv.read_text()
    assert len(rows(dask.results_csv)) == 8
    # and the Dask workers wrote the full outputs where they were asked to
    assert len(list((tmp_path / "dask").glob("runs/*/trace.mcap"))) == 8


def test_outputs_summary_keeps_only_the_summaries_and_the_same_table(tiny, tmp_path):
    text = "base: tiny.yaml\nvary:\n  firmware.w: [0.992, 1.2]\n"
    full = run_sweep(load(write_sweep(tiny.parent, text, "a.yaml")), tmp_path / "a", workers=2, progress=False, plots=False)
    lean = run_sweep(load(write_sweep(tiny.parent, text + "executor: {outputs: summary}\n", "b.yaml")), tmp_path / "b",
                     workers=2, progress=False, plots=False)  # fmt: skip
    assert lean.results_csv.read_text() == full.results_csv.read_text()
    for r in lean.runs:
        assert sorted(p.name for p in (tmp_path / "b" / "runs" / r.key).iterdir()) == ["point.json", "summary.json"]
        assert (tmp_path / "a" / "runs" / r.key / "timeseries.npz").is_file()


def test_a_swept_base_runs_each_config_with_its_overrides_and_resumes(tiny, tmp_path):
    doc = yaml.safe_load(tiny.read_text())
    doc["duration_s"] = 0.03
    (tiny.parent / "other.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    p = write_sweep(tiny.parent, """
vary:
  base: {tiny.yaml: {firmware.period_s: 0.002}, other.yaml: null}
  firmware.w: [0.992, 1.2]
executor: {outputs: summary}
""")
    out = tmp_path / "out"
    res = run_sweep(load(p), out, workers=2, progress=False, plots=False)
    assert res.counts() == {"runs": 4, "executed": 4, "skipped": 0, "failed": 0}
    table = rows(res.results_csv)
    assert list(table[0])[:2] == ["base", "firmware.w"]
    assert [(r["base"], r["firmware.w"]) for r in table] == [("tiny.yaml", "0.992"), ("tiny.yaml", "1.2"),
                                                             ("other.yaml", "0.992"), ("other.yaml", "1.2")]  # fmt: skip
    # each row is the run of its own base: the same numbers as `run_point` on that config
    for r in table:
        over = {"firmware.w": float(r["firmware.w"])} | ({"firmware.period_s": 0.002} if r["base"] == "tiny.yaml" else {})
        s = run_point(str(tiny.parent / r["base"]), over, 1, None, outputs="summary")
        assert float(r["max_error_norm"]) == s["max_error_norm"]
        assert s["samples"] == (50 if r["base"] == "tiny.yaml" else 30)  # 0.1 s at 2 ms, 0.03 s at 1 ms
        point_doc = json.loads((out / "runs" / r["key"] / "point.json").read_text())
        assert point_doc["base"] == str(tiny.parent / r["base"]) and point_doc["values"]["base"] == r["base"]
    again = run_sweep(load(p), out, workers=2, progress=False, plots=False)
    assert again.counts() == {"runs": 4, "executed": 0, "skipped": 4, "failed": 0}
    assert again.results_csv.read_text() == res.results_csv.read_text()


def test_dask_without_a_scheduler_or_without_the_extra_is_one_line(tiny, tmp_path, monkeypatch, capsys):
    pytest.importorskip("distributed")
    from hil.errors import HilError

    with pytest.raises(HilError, match="needs a scheduler address"):
        executors.make("dask", scheduler=None)
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if the [dask] extra were not installed
    p = write_sweep(tiny.parent, "base: tiny.yaml\n")
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--executor", "dask", "--scheduler", "tcp://127.0.0.1:1"]) == 1
    err = capsys.readouterr().err
    assert err == "hil: error: --executor dask needs dask.distributed: pip install 'hil-emulator[dask]'\n"


def test_find_margin_brackets_a_run_that_holds_and_one_that_fails(tiny, tmp_path):
    # a monotone toy: unmodelled viscous friction grows the error, the bound (omega) does not change
    p = write_sweep(tiny.parent, """
base: tiny.yaml
vary:
  plant.viscous_friction: [0.0, 1000.0]
""")
    out = tmp_path / "out"
    res = run_sweep(load(p), out, workers=2, find_margin_key="plant.viscous_friction", tolerance="100",
                    progress=False, plots=False)  # fmt: skip
    m = json.loads((out / "margin.json").read_text())
    assert m == res.margin
    (r,) = m["results"]
    assert r["status"] == "bracketed"
    lo, hi = r["bracket"]
    assert r["largest_holding"] == lo and 0.0 <= lo < hi <= 1000.0 and hi - lo <= 100.0
    # every evaluation is consistent with the bracket
    for e in r["evaluations"]:
        assert e["holds_all_seeds"] == (e["value"] <= lo), e
    # independently of the sweep machinery: a direct run at lo holds, at hi it does not
    base = yaml.safe_load(tiny.read_text())
    at = {x: run_point(base, {"plant.viscous_friction": x}, 1, None, base_path=str(tiny)) for x in (lo, hi)}
    assert at[lo]["bound_holds"] is True and at[hi]["bound_holds"] is False
    table = rows(res.results_csv)
    assert len(table) == len(r["evaluations"])  # one seed: one run per evaluation
    by_x = {float(t["plant.viscous_friction"]): t for t in table}
    assert by_x[lo]["bound_holds"] == "true" and by_x[hi]["bound_holds"] == "false"
    assert float(by_x[hi]["max_error_norm"]) == at[hi]["max_error_norm"]


def test_find_margin_reports_a_range_that_holds_throughout(tiny, tmp_path):
    p = write_sweep(tiny.parent, "base: tiny.yaml\nvary:\n  plant.viscous_friction: [0.0, 10.0]\n")
    res = run_sweep(load(p), tmp_path / "o", workers=1, find_margin_key="plant.viscous_friction", progress=False,
                    plots=False)  # fmt: skip
    (r,) = res.margin["results"]
    assert r["status"] == "holds_at_high_end" and r["bracket"] is None and r["largest_holding"] == 10.0
    assert res.margin["rounds"] == 1


def test_realtime_points_always_run_one_at_a_time():
    assert isinstance(executors.make("local", workers=4, mode="realtime"), executors.SerialExecutor)
    assert isinstance(executors.make("dask", scheduler="tcp://127.0.0.1:1", mode="realtime"), executors.SerialExecutor)


@pytest.mark.realtime
def test_a_realtime_point_stores_the_host_fingerprint(tiny, tmp_path, bus_dir):
    doc = yaml.safe_load(tiny.read_text())
    doc["duration_s"] = 0.2  # (at 0.1 s the plant node does not stop: reported to the runtime's owner)
    tiny.write_text(yaml.safe_dump(doc, sort_keys=False))
    p = write_sweep(tiny.parent, """
base: tiny.yaml
mode: realtime
set: {bus.transport: local, bus.channel: hilsweep}
""")
    out = tmp_path / "out"
    res = run_sweep(load(p), out, progress=False, plots=False)
    assert res.counts()["executed"] == 1, [r.error for r in res.runs]
    (run,) = res.runs
    host = json.loads((out / "runs" / run.key / "point.json").read_text())["host"]
    assert set(host) >= {"kernel", "cpus", "fifo_allowed"} and isinstance(host["fifo_allowed"], bool)
    (row,) = rows(res.results_csv)
    assert row["host"].startswith(f"{host['system']} {host['kernel']}")
    assert row["overruns"] != "" and row["missed_feedback"] != ""  # from summary["timing"]
    summary = json.loads((out / "runs" / run.key / "summary.json").read_text())
    assert int(row["overruns"]) == summary["timing"]["lower"]["overruns"]
