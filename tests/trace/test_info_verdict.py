"""hil trace info shows the run's verdict (summary `verdict`, `verdict_reason`) as its last line and in
--json; older traces without one are read as before."""

from __future__ import annotations

import json

import pytest

from hil.cli import main
from hil.recording import read_trace
from hil.recording.from_run import write_simulation_trace
from hil.recording.layouts import layout_for_config
from hil.trace.info import format_info, info


def _with_summary(sim, path, **extra):
    older = {k: v for k, v in sim.summary.items() if k not in ("verdict", "verdict_reason")}
    write_simulation_trace(path, sim.cfg, sim.ts, {**older, **extra}, layout_for_config(sim.cfg))
    return path


def test_a_trace_without_verdict_reads_as_before(sim, tmp_path, capsys):
    old = _with_summary(sim, tmp_path / "old.mcap")  # a trace written before summaries had a verdict
    r = info(read_trace(old))
    assert "verdict" not in (read_trace(old).summary() or {})
    assert r["verdict"] is None
    assert not any(line.startswith("verdict") for line in format_info(r).splitlines())
    assert main(["trace", "info", str(old), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["verdict"] is None and err == ""


@pytest.mark.parametrize(("verdict", "reason"), [
    ("ok", "bound holds, 0 overruns, 0 feedback timeouts"),
    ("bound_violated", "max ||e|| 0.07 > 0.065 at 1.2 s"),
    ("timing_degraded", "5.1 % overruns (limit 1 %), 1000 feedback timeouts"),
])  # fmt: skip
def test_the_verdict_is_the_last_line_and_in_json(sim, tmp_path, capsys, verdict, reason):
    p = _with_summary(sim, tmp_path / "v.mcap", verdict=verdict, verdict_reason=reason)
    r = info(read_trace(p))
    assert r["verdict"] == {"verdict": verdict, "reason": reason}
    lines = format_info(r).splitlines()
    assert lines[-1] == f"verdict: {verdict} ({reason})"
    assert sum(line.startswith("verdict:") for line in lines) == 1
    assert main(["trace", "info", str(p)]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines()[-1] == lines[-1] and err == ""
    assert main(["trace", "info", str(p), "--json"]) == 0
    out, err = capsys.readouterr()
    doc = json.loads(out)  # the whole of stdout is one document
    assert doc["verdict"] == {"verdict": verdict, "reason": reason} and err == ""


def test_a_verdict_without_reason(sim, tmp_path):
    p = _with_summary(sim, tmp_path / "v.mcap", verdict="ok")
    assert format_info(info(read_trace(p))).splitlines()[-1] == "verdict: ok"
