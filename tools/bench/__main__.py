"""One command for the speed figures of issue 10, each against its baseline, measured in this process tree.

    python -m tools.bench                 # the table (a few minutes on 2 CPUs: the designs take ~3 s each)
    python -m tools.bench --quick         # fewer repetitions and shorter runs (a smoke run, ~30 s)
    python -m tools.bench --json          # one JSON document on stdout, progress on stderr
    python -m tools.bench --only plant_step --only closed_loop

Rows (value, baseline, ratio = value / baseline, and the target where the issue sets one):
  plant_step         one RK4 step of the 3-DOF arm through the Plant's stepper (p99 us) against the plain
                     reference function rk4_step (tools/bench_plant.py's benchmark; target <= 40 us)
  periodic_loop      wake-up lateness p99 of hil.clock.RealtimeTicker (method auto) against a plain absolute
                     sleep loop at the same period (tools/bench_loop.py, each in a child process)
  closed_loop_<ex>   `hil simulate`'s closed loop (hil.simulate.run_virtual, design computed beforehand) as
                     simulated s / wall s against real time (1x); targets ch5_fig5_4 >= 15x, ch6_case_ii >= 10x.
                     `closed_loop_<ex>_gc_paused`: the same with the garbage collector paused around the loop
                     (what a gc.disable() in run_virtual would give), for comparison only
  recording_<ex>     the MCAP trace (hil.recording.record_simulation) against the rest of the in-process run
                     (closed loop + time series + summary + npz/json outputs, design and start-up excluded: the
                     stricter reading of "recording adds <= 30 %")
  recording_command_<ex>  the whole `python -m hil simulate EX` (CPU of the child, design cached) against the
                     same with --no-trace, paired runs: what recording adds to a user's hil simulate run;
                     target <= 1.3x
  simulate_command   the whole `python -m hil simulate ch6_case_ii --out DIR` in a child process, wall s,
                     with its parts (import, design, loop, outputs, trace) from the in-process rows; target
                     <= 1.5 s with the design cached (one warm-up run fills the cache)
  lockstep_<ex>_default  `hil run ch5_fig5_4 --mode lockstep` on the local bus: the firmware's loop (first to
                     last SYNC) as simulated s / wall s (target >= 2x), and that loop over the in-process
                     one (`vs_in_process`); tools/bench/bench_lockstep.py has the variants (no trace, direct)

Medians of the repetitions are the figures (min and max beside them): the machine may be shared. Uses only
public APIs (hil.config, hil.compose, hil.simulate, hil.recording, plant_sim).
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ("ch5_fig5_4", "ch6_case_ii")
LOOP_TARGETS = {"ch5_fig5_4": 15.0, "ch6_case_ii": 10.0}


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def _spread(xs: list[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


# --- machine -------------------------------------------------------------------------------------------


def _fifo_allowed() -> bool:
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def machine() -> dict[str, Any]:
    try:
        import orjson  # noqa: F401, PLC0415

        encoder = "orjson"
    except ImportError:
        encoder = "json"
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpus": os.cpu_count(),
        "cpus_allowed": len(os.sched_getaffinity(0)),
        "cpu_model": model,
        "kernel": platform.release(),
        "python": platform.python_version(),
        "fifo_allowed": _fifo_allowed(),
        "json_encoder": encoder,
        "load_avg_1min": os.getloadavg()[0],
    }


# --- rows ---------------------------------------------------------------------------------------------


def bench_plant_step(quick: bool) -> list[dict[str, Any]]:
    sys.path.insert(0, str(ROOT / "tools"))
    from bench_plant import PARAMS, percentiles, time_calls  # noqa: PLC0415

    from plant_sim import get_model, make_stepper, rk4_step  # noqa: PLC0415

    reps = 2000 if quick else 20000
    rows = []
    for name in ("three_dof", "two_link_planar"):
        model = get_model(name)
        phi = model.phi_from_physical(PARAMS[name])
        n = model.n
        q, dq, u = [0.3, -0.5, 0.9][:n], [0.4, 1.0, -0.6][:n], [1.0, -2.0, 0.5][:n]
        step = make_stepper("rk4", model, phi)
        fast = percentiles(time_calls(lambda s=step, q=q, dq=dq, u=u: s(q, dq, u, 1e-4), reps))
        ref = percentiles(time_calls(lambda m=model, p=phi, q=q, dq=dq, u=u: rk4_step(m, p, q, dq, u, 1e-4), reps))
        rows.append({
            "name": f"plant_step_{name}", "unit": "us p99", "value": fast[1], "baseline": ref[1],
            "baseline_is": "rk4_step (plain reference function) p99", "ratio": fast[1] / ref[1],
            "target": "<= 40 us" if name == "three_dof" else None, "met": fast[1] <= 40.0 if name == "three_dof" else None,
            "detail": {"p50_us": fast[0], "max_us": fast[2], "baseline_p50_us": ref[0]},
        })  # fmt: skip
    return rows


def _bench_loop(args: list[str]) -> dict[str, Any]:
    p = subprocess.run([sys.executable, "-m", "tools.bench_loop", "--json", *args], cwd=ROOT, capture_output=True,
                       text=True, check=True)  # fmt: skip
    return json.loads(p.stdout.strip().splitlines()[-1])


def bench_periodic_loop(quick: bool) -> list[dict[str, Any]]:
    cycles = str(2000 if quick else 20000)
    ticker = _bench_loop(["--cycles", cycles, "--period-ms", "0.5"])
    bare = _bench_loop(["--cycles", cycles, "--period-ms", "0.5", "--method", "sleep", "--spin-us", "0"])
    return [{
        "name": "periodic_loop", "unit": "us lateness p99", "value": ticker["lateness_p99_us"],
        "baseline": bare["lateness_p99_us"], "baseline_is": "plain absolute sleep, same period (0.5 ms)",
        "ratio": ticker["lateness_p99_us"] / bare["lateness_p99_us"] if bare["lateness_p99_us"] else None,
        "target": None, "met": None,
        "detail": {"method": ticker["method"], "policy": ticker["policy"], "p50_us": ticker["lateness_p50_us"],
                   "max_us": ticker["lateness_max_us"], "overruns": ticker["overruns"], "cpu_use_pct": ticker["cpu_use_pct"],
                   "baseline_p50_us": bare["lateness_p50_us"], "baseline_max_us": bare["lateness_max_us"],
                   "cycles": int(cycles)},
    }]  # fmt: skip


def _config(name: str, duration_s: float | None):
    import yaml  # noqa: PLC0415

    from hil import config as cfgmod  # noqa: PLC0415

    path = cfgmod.resolve_path(name)
    if duration_s is None:
        return cfgmod.load(path)
    doc = yaml.safe_load(path.read_text())
    doc["duration_s"] = duration_s
    return cfgmod.from_mapping(doc, str(path))


def bench_closed_loop_and_recording(quick: bool) -> list[dict[str, Any]]:
    from hil import compose  # noqa: PLC0415
    from hil import simulate as sim  # noqa: PLC0415
    from hil.recording import record_simulation  # noqa: PLC0415

    reps = 1 if quick else 5
    rows = []
    for ex in EXAMPLES:
        cfg = _config(ex, 0.5 if quick else None)
        t0 = time.perf_counter()
        design = compose.design_of(cfg)
        t_design = time.perf_counter() - t0
        dur = cfg.duration_ns * 1e-9
        loop, loop_nogc, rest, trace = [], [], [], []
        digest = None
        with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
            for r in range(reps):
                log(f"  {ex}: repetition {r + 1}/{reps}")
                gc.collect()
                t0 = time.perf_counter()
                plant, fw, _ = sim.run_virtual(cfg, design)
                loop.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                P, F = sim.logs_of(plant, fw, cfg.ticks)
                ts = sim.timeseries(cfg, P, F)
                summary = sim.summary_of(cfg, ts, design, F)
                sim.write_outputs(Path(tmp), cfg, ts, summary, "npz")
                rest.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                record_simulation(Path(tmp), cfg, ts, summary)
                trace.append(time.perf_counter() - t0)
                digest = summary["torque_sequence_sha256"]
                del plant, fw, ts
                gc.collect()
                gc.disable()
                try:
                    t0 = time.perf_counter()
                    sim.run_virtual(cfg, design)
                    loop_nogc.append(time.perf_counter() - t0)
                finally:
                    gc.enable()
        ratios = [dur / x for x in loop]
        ratios_nogc = [dur / x for x in loop_nogc]
        overhead = [t / (lp + rs) for t, lp, rs in zip(trace, loop, rest, strict=True)]
        target = LOOP_TARGETS[ex]
        rows.append({
            "name": f"closed_loop_{ex}", "unit": "simulated s / wall s", "value": statistics.median(ratios),
            "baseline": 1.0, "baseline_is": "real time", "ratio": statistics.median(ratios),
            "target": f">= {target:g}x", "met": statistics.median(ratios) >= target,
            "detail": {"ratio": _spread(ratios), "loop_s": _spread(loop), "duration_s": dur,
                       "design_s": t_design, "torque_sequence_sha256": digest},
        })  # fmt: skip
        rows.append({
            "name": f"closed_loop_{ex}_gc_paused", "unit": "simulated s / wall s",
            "value": statistics.median(ratios_nogc), "baseline": statistics.median(ratios),
            "baseline_is": "the same loop with the collector running",
            "ratio": statistics.median(ratios_nogc) / statistics.median(ratios), "target": None, "met": None,
            "detail": {"ratio": _spread(ratios_nogc), "loop_s": _spread(loop_nogc)},
        })  # fmt: skip
        rows.append({
            "name": f"recording_{ex}", "unit": "trace s / run s", "value": statistics.median(overhead),
            "baseline": statistics.median([lp + rs for lp, rs in zip(loop, rest, strict=True)]),
            "baseline_is": "in-process run without the trace (loop + time series + summary + outputs), s",
            "ratio": statistics.median(overhead), "target": "<= 30 %", "met": statistics.median(overhead) <= 0.30,
            "detail": {"trace_s": _spread(trace), "outputs_s": _spread(rest)},
        })  # fmt: skip
    return rows


def bench_simulate_command(quick: bool) -> list[dict[str, Any]]:
    reps = 1 if quick else 3
    walls = []
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        # a warm-up run, not counted: it fills the design cache (and the OS's file cache)
        subprocess.run([sys.executable, "-m", "hil", "simulate", "ch6_case_ii", "--out", tmp, "--json"], cwd=ROOT,
                       check=True, capture_output=True)  # fmt: skip
        for _ in range(reps):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "hil", "simulate", "ch6_case_ii", "--out", tmp, "--json"], cwd=ROOT,
                           check=True, capture_output=True)  # fmt: skip
            walls.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import hil.simulate, hil.recording, hil.cli"], cwd=ROOT, check=True)
        t_import = time.perf_counter() - t0
    w = statistics.median(walls)
    return [{
        "name": "simulate_command_ch6_case_ii", "unit": "wall s", "value": w, "baseline": t_import,
        "baseline_is": "interpreter start + imports alone, s", "ratio": w / t_import,
        "target": "<= 1.5 s (design cached)", "met": w <= 1.5,
        "detail": {"wall_s": _spread(walls), "note": "design cached (after one warm-up run)"},
    }]  # fmt: skip


def _child_cpu(cmd: list[str]) -> tuple[float, float]:
    """(wall s, CPU s: user + system) of one child command, from getrusage(RUSAGE_CHILDREN) around it."""
    import resource  # noqa: PLC0415

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def bench_recording_command(quick: bool) -> list[dict[str, Any]]:
    """The whole `hil simulate EX` with its trace against `hil simulate EX --no-trace`, runs paired."""
    reps = 1 if quick else 5
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        for ex in EXAMPLES:
            base = [sys.executable, "-m", "hil", "simulate", ex, "--out", tmp, "--json"]
            subprocess.run(base, cwd=ROOT, check=True, capture_output=True)  # warm-up: the design cache
            traced, bare = [], []
            for r in range(reps):
                log(f"  {ex}: hil simulate with / without the trace, pair {r + 1}/{reps}")
                traced.append(_child_cpu(base))
                bare.append(_child_cpu([*base, "--no-trace"]))
            cpu = [a[1] / b[1] for a, b in zip(traced, bare, strict=True)]
            wall = [a[0] / b[0] for a, b in zip(traced, bare, strict=True)]
            ratio = statistics.median(cpu)
            rows.append({
                "name": f"recording_command_{ex}", "unit": "CPU s", "value": statistics.median(a[1] for a in traced),
                "baseline": statistics.median(b[1] for b in bare), "baseline_is": "the same command with --no-trace",
                "ratio": ratio, "target": "<= 1.3x", "met": ratio <= 1.3,
                "detail": {"cpu_ratio": _spread(cpu), "wall_ratio": _spread(wall),
                           "wall_s": _spread([a[0] for a in traced]), "baseline_wall_s": _spread([b[0] for b in bare]),
                           "note": "design cached (one warm-up run); ratio = median of the paired CPU ratios"},
            })  # fmt: skip
    return rows


def bench_lockstep(quick: bool) -> list[dict[str, Any]]:
    """ch5_fig5_4 in lockstep over the local bus against real time and the in-process loop (bench_lockstep)."""
    from . import bench_lockstep as bl  # noqa: PLC0415

    return bl.bench("ch5_fig5_4", 1 if quick else 3, ["default"])


BENCHES = {
    "plant_step": bench_plant_step,
    "periodic_loop": bench_periodic_loop,
    "closed_loop": bench_closed_loop_and_recording,
    "simulate_command": bench_simulate_command,
    "recording_command": bench_recording_command,
    "lockstep": bench_lockstep,
}


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def table(report: dict[str, Any]) -> str:
    m = report["machine"]
    lines = [
        f"{m['date']}: {m['cpus']} CPUs ({m['cpus_allowed']} allowed) {m['cpu_model']}, kernel {m['kernel']}, "
        f"python {m['python']}, SCHED_FIFO {'allowed' if m['fifo_allowed'] else 'not allowed'}, "
        f"JSON {m['json_encoder']}, load {m['load_avg_1min']:.2f}",
    ]
    head = ("figure", "value", "unit", "baseline", "ratio", "target", "met")
    rows = [head] + [(r["name"], _fmt(r["value"]), r["unit"], _fmt(r["baseline"]), _fmt(r["ratio"]), r["target"] or "-",
                      _fmt(r["met"])) for r in report["rows"]]  # fmt: skip
    widths = [max(len(str(row[i])) for row in rows) for i in range(len(head))]
    for row in rows:
        lines.append("  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    for r in report["rows"]:  # the cross-process rows: their loop against the in-process one
        if "vs_in_process" in r:
            d = r["detail"]
            lines.append(f"{r['name']}: loop {d['loop_s']['median']:.2f} s = {r['vs_in_process']:.1f}x the in-process "
                         f"loop ({d['in_process_loop_s']:.2f} s), same torque digest: {_fmt(r['bit_identical'])}")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout (progress on stderr)")
    p.add_argument("--quick", action="store_true", help="fewer repetitions, shorter runs (a smoke run)")
    p.add_argument("--only", action="append", choices=sorted(BENCHES), help="run only this figure (repeatable)")
    args = p.parse_args(argv)
    report: dict[str, Any] = {"machine": machine(), "quick": args.quick, "rows": []}
    for name, fn in BENCHES.items():
        if args.only and name not in args.only:
            continue
        log(f"bench: {name}")
        report["rows"] += fn(args.quick)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(table(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
