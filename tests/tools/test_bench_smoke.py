"""`python -m tools.bench` runs and prints one valid JSON document (a smoke run: no timing is judged here)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_quick_json_is_one_document_with_the_machine_and_its_rows():
    p = subprocess.run([sys.executable, "-m", "tools.bench", "--quick", "--json", "--only", "plant_step"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)  # the whole of stdout is the one document
    m = report["machine"]
    assert m["cpus"] >= 1 and isinstance(m["fifo_allowed"], bool) and m["kernel"] and m["json_encoder"] in ("json", "orjson")
    assert report["quick"] is True
    names = [r["name"] for r in report["rows"]]
    assert names == ["plant_step_three_dof", "plant_step_two_link_planar"]
    for r in report["rows"]:
        assert math.isfinite(r["value"]) and r["value"] > 0.0 and r["baseline"] > 0.0
        assert r["ratio"] == r["value"] / r["baseline"]
    assert "bench: plant_step" in p.stderr  # progress goes to stderr


def test_table_names_the_machine_and_every_row():
    p = subprocess.run([sys.executable, "-m", "tools.bench", "--quick", "--only", "plant_step"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert "CPUs" in lines[0] and "kernel" in lines[0] and "SCHED_FIFO" in lines[0]
    assert lines[1].split()[:3] == ["figure", "value", "unit"]
    assert [ln.split()[0] for ln in lines[2:]] == ["plant_step_three_dof", "plant_step_two_link_planar"]


def test_table_reports_a_cross_process_rows_ratio_to_the_in_process_loop():
    sys.path.insert(0, str(ROOT))
    from tools.bench.__main__ import table

    machine = {"date": "now", "cpus": 2, "cpus_allowed": 2, "cpu_model": "cpu", "kernel": "k", "python": "3",
               "fifo_allowed": False, "json_encoder": "json", "load_avg_1min": 0.5}  # fmt: skip
    loop, inproc = 2.5, 0.3125
    row = {"name": "lockstep_x_default", "value": 6.0 / loop, "unit": "simulated s / loop wall s", "baseline": 1.0,
           "ratio": 6.0 / loop, "target": ">= 2x", "met": True, "vs_in_process": loop / inproc, "bit_identical": True,
           "detail": {"loop_s": {"median": loop}, "in_process_loop_s": inproc}}  # fmt: skip
    lines = table({"machine": machine, "rows": [row]}).splitlines()
    assert lines[2].split()[:2] == ["lockstep_x_default", "2.4"]
    assert lines[3] == "lockstep_x_default: loop 2.50 s = 8.0x the in-process loop (0.31 s), same torque digest: yes"


def test_periodicity_finds_the_fundamental_of_phase_locked_instants():
    """tools.bench_loop.periodicity: instants every 10 ms (at random multiples, with 50 us jitter) are told
    from uniform ones, and 10 ms is found rather than a divisor (5, 2.5, 1 ms fold them just as tightly)."""
    import numpy as np

    from tools.bench_loop import periodicity

    rng = np.random.default_rng(7)
    n = rng.choice(3000, size=400, replace=False)
    locked = 3_217_000 + n * 10_000_000 + rng.integers(-50_000, 50_000, size=n.size)
    r = periodicity(locked)
    assert r["period_ms"] == 10.0 and r["R"] > 0.9 and r["share_in_tenth"] == 1.0
    uniform = rng.integers(0, 30_000_000_000, size=400)
    u = periodicity(uniform)
    assert u["R"] < 0.25 and u["share_in_tenth"] < 0.2
    assert periodicity([5])["period_ms"] is None
