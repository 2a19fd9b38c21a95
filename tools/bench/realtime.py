"""The real-time figures of issue 10, target 5, each against its baseline, measured in this process tree.

    python -m tools.bench.realtime                     # ch5_fig5_4 and ch6_case_ii, 8 s of real time each
    python -m tools.bench.realtime --duration 5 --json # one JSON document on stdout, progress on stderr
    python -m tools.bench.realtime --example ch6_case_ii --only sync_jitter
    python -m tools.bench.realtime --repeat 3 --duration 5   # medians of 3 (the machine may be shared)

Rows, per example (value, baseline, ratio = value / baseline, target):
  lateness_<ex>       lower-loop wake-up lateness p99 of `hil run EX --mode realtime --transport local` (the
                      run's summary, timing.lower.lateness) against a bare periodic loop of the same clock
                      method (tools.bench_loop: hil.runtime.clock.RealtimeTicker, the run's SCHED_FIFO priority,
                      spin margin and firmware CPU, the same period and as many cycles, nothing else in the
                      loop); target <= 1.5x
  sync_jitter_<ex>    SYNC period jitter p99, |t(i+1) - t(i) - T| (T the median interval) of the kernel receive
                      stamps of consecutive SYNC frames at a listening direct node of the local bus (it gets
                      each frame from the sender's own send(), as a vcan socket would), against python-can's
                      `send_periodic` of a SYNC-id frame at the same period over the same transport (a
                      `can.Bus(interface="hil_local", direct=True)` in a child process, python-can's defaults
                      otherwise), stamped by the same listener; target <= 0.25x
  recording_cpu_<ex>  CPU time (user + system) of the whole process tree of the same real-time run with the
                      trace recorded against `--no-trace` (resource.getrusage(RUSAGE_CHILDREN) around each
                      run: launcher, recorder, plant, firmware and the hub); target <= 1.1x. The detail
                      has the CPU by process, sampled from /proc every 0.25 s (so a little short), and the
                      recorder's own CPU by part (its trace's ``recorder`` metadata ``cpu_s``)

Each run joins a hub this benchmark starts (`hil run --channel`, the hub placed as `hil run` places its
own: SCHED_FIFO 10 below the nodes), so the listener can be on the bus from the first SYNC; the design is
computed (cached) before the first run, so every run starts alike. Every figure runs sequentially (nothing of this benchmark runs beside another figure); the machine may be
shared: the table states the load average before and after. Uses only public interfaces: the `hil run`
CLI and its summary.json, hil.config / hil.compose.design_of, the local bus
(hil.transports.localbus: HubProcess, LocalBus, the hil_local python-can plugin), tools.bench_loop.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ("ch5_fig5_4", "ch6_case_ii")
FIGURES = ("lateness", "sync_jitter", "recording_cpu")
COB_SYNC = 0x080
TARGETS = {"lateness": 1.5, "sync_jitter": 0.25, "recording_cpu": 1.1}


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _pct(values, q: float) -> float | None:
    a = np.asarray(values, dtype=float)
    return float(np.percentile(a, q)) if a.size else None


def period_jitter_us(stamps_ns) -> dict[str, Any]:
    """|t(i+1) - t(i) - T| of consecutive stamps, T = the median interval (the nominal period of a periodic
    sender): p50 / p99 / max in us and the interval count."""
    s = np.asarray(stamps_ns, dtype=np.int64)
    if s.size < 3:
        return {"count": 0, "period_us": None, "p50_us": None, "p99_us": None, "max_us": None}
    d = np.diff(s)
    period = float(np.median(d))
    j = np.abs(d - period) / 1e3
    return {"count": int(d.size), "period_us": period / 1e3, "p50_us": _pct(j, 50), "p99_us": _pct(j, 99),
            "max_us": float(j.max())}  # fmt: skip


# --- the real-time run ---------------------------------------------------------------------------------


def _config_file(example: str, duration_s: float, tmp: Path) -> tuple[Path, Any]:
    from hil import config as cfgmod  # noqa: PLC0415

    path = cfgmod.resolve_path(example)
    doc = yaml.safe_load(path.read_text())
    doc["duration_s"] = float(duration_s)
    out = tmp / f"{example}.yaml"
    out.write_text(yaml.safe_dump(doc))
    return out, cfgmod.load(out)


class _Listener:
    """A direct node of the local bus (it gets every frame from its sender's own send(), as a vcan socket
    does) in a thread of this process: the kernel receive stamp of every SYNC-id frame."""

    def __init__(self, channel: str) -> None:
        import threading  # noqa: PLC0415

        from hil.transports.localbus import RECORDER_RX_QUEUE, LocalBus  # noqa: PLC0415

        self.bus = LocalBus(channel, name="bench-listener", direct=True, rx_queue=RECORDER_RX_QUEUE)
        self.stamps: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        bus, out, stop = self.bus, self.stamps, self._stop
        try:
            while not stop.is_set():
                m = bus.recv(0.1)
                if m is not None and m.arbitration_id == COB_SYNC and not m.is_extended_id:
                    out.append(m.timestamp_ns)
        except Exception as e:  # noqa: BLE001 - the bus went away: what was stamped stays; say so
            log(f"bench realtime: the listener stopped: {e}")

    def close(self) -> tuple[list[int], int]:
        """(stamps, frames its queue lost)."""
        self._stop.set()
        self._thread.join(10)
        dropped = int(getattr(self.bus, "rx_dropped", 0) or 0)
        self.bus.shutdown()
        return self.stamps, dropped


def _hub(channel: str, fifo: int | None):
    """A hub for the channel, placed as `hil run` places its own (SCHED_FIFO 10 below the nodes, best effort;
    on a machine with more than two CPUs `hil run` also keeps its own hub off the two control CPUs, which
    this one is not: on 2 CPUs there is nowhere else)."""
    from hil.transports.localbus import HubProcess  # noqa: PLC0415

    hub = HubProcess(channel).start()
    if fifo and hub.pid:
        try:
            os.sched_setscheduler(hub.pid, os.SCHED_FIFO, os.sched_param(max(1, fifo - 10)))
        except OSError:
            pass
    return hub


def _cpu_of(pid: int) -> float | None:
    """utime + stime of a live process, s (/proc/PID/stat)."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):  # gone (or going) meanwhile
        return None


class _CpuByRole:
    """Samples the CPU time of the launcher's processes by role (bench_rss's /proc scan) every `every` s: the
    last sample of each process, so up to `every` of its end is missing (the total comes from getrusage)."""

    def __init__(self, root_pid: int, extra: dict[int, str], every: float = 0.25) -> None:
        import threading  # noqa: PLC0415

        self.root, self.extra, self.every = root_pid, extra, every
        self.last: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-cpu", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from tools.bench.bench_rss import children  # noqa: PLC0415

        while not self._stop.wait(self.every):
            for pid, role in {self.root: "launcher", **self.extra, **children(self.root)}.items():
                c = _cpu_of(pid)
                if c is not None:
                    self.last[pid] = (role, c)

    def close(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join(10)
        out: dict[str, float] = {}
        for role, c in self.last.values():
            out[role] = out.get(role, 0.0) + c
        return out


def hil_run(cfg_file: Path, cfg, out: Path, trace: bool) -> dict[str, Any]:
    """`hil run CFG --mode realtime --transport local --channel CH` in a child process, on a hub of this
    benchmark (a child too, so its CPU time counts) with a listening direct node: the summary, wall and
    process-tree CPU time (launcher, hub, recorder, plant, firmware) and the SYNC receive stamps."""
    from hil.transports.localbus import unique_channel  # noqa: PLC0415

    channel = unique_channel("bench")
    cmd = [sys.executable, "-m", "hil", "run", str(cfg_file), "--mode", "realtime", "--transport", "local",
           "--channel", channel, "--out", str(out), "--json"] + ([] if trace else ["--no-trace"])  # fmt: skip
    log(f"  hil {' '.join(cmd[3:])}")
    with tempfile.TemporaryFile() as so, tempfile.TemporaryFile() as se:
        cpu0, t0 = _children_cpu_s(), time.monotonic()
        hub = _hub(channel, cfg.run.fifo_priority)
        try:
            lis = _Listener(channel)
            try:
                proc = subprocess.Popen(cmd, stdout=so, stderr=se, cwd=ROOT)
                sampler = _CpuByRole(proc.pid, {hub.pid: "bus hub"} if hub.pid else {})
                rc = proc.wait()
                by_role = sampler.close()
            finally:
                stamps, dropped = lis.close()
        finally:
            hub_cpu = _cpu_of(hub.pid) if hub.pid else None
            hub.stop()
        if hub_cpu is not None:
            by_role["bus hub"] = hub_cpu
        wall, cpu = time.monotonic() - t0, _children_cpu_s() - cpu0
        so.seek(0)
        se.seek(0)
        text, err = so.read(), se.read().decode(errors="replace")
    try:
        summary = json.loads(text)
    except ValueError:
        tail = [ln for ln in err.splitlines() if ln.strip()][-3:]
        raise SystemExit(f"bench realtime: `hil run` exit {rc}, no summary: {' | '.join(tail)}") from None
    return {"summary": summary, "exit_status": rc, "wall_s": wall, "cpu_s": cpu, "sync_stamps": stamps,
            "listener_dropped": dropped, "cpu_by_role_s": {k: round(v, 2) for k, v in sorted(by_role.items())}}  # fmt: skip


# --- the baselines ---------------------------------------------------------------------------------------


def firmware_placement(cfg) -> tuple[int | None, int | None, int]:
    """(CPU, SCHED_FIFO priority, spin ns) the firmware's lower loop runs with (as `hil run` places it)."""
    from hil.runtime.rt import pick_cpus  # noqa: PLC0415

    cpus = list(cfg.run.cpus) if cfg.run.cpus else pick_cpus(2)
    cpu = cpus[1] if len(cpus) > 1 else None
    return cpu, cfg.run.fifo_priority, cfg.run.spin_ns


def bare_loop(cfg, cycles: int) -> dict[str, Any]:
    """tools.bench_loop with the firmware's clock method, placement and period, nothing else in the loop."""
    cpu, fifo, spin_ns = firmware_placement(cfg)
    args = ["--json", "--cycles", str(cycles), "--period-ms", repr(cfg.lower_period_ns / 1e6),
            "--spin-us", repr(spin_ns / 1e3), "--cpu-latency-us", "0"]  # fmt: skip (as the nodes hold it)
    if fifo is not None:
        args += ["--fifo", str(fifo)]
    if cpu is not None:
        args += ["--cpu", str(cpu)]
    log(f"  python -m tools.bench_loop {' '.join(args)}")
    p = subprocess.run([sys.executable, "-m", "tools.bench_loop", *args], cwd=ROOT, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"bench realtime: tools.bench_loop failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


_SENDER = """
import sys, time, can
channel, period, duration = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
bus = can.Bus(interface="hil_local", channel=channel, direct=True)
task = bus.send_periodic(can.Message(arbitration_id=0x080, is_extended_id=False, data=b""), period)
time.sleep(duration)
task.stop()
bus.shutdown()
"""


def send_periodic_stamps(period_ns: int, duration_s: float, fifo: int | None) -> tuple[list[int], int]:
    """python-can's send_periodic of a SYNC-id frame at period_ns (a child process, python-can's defaults)
    over the local bus in direct mode (as the firmware sends), the same hub and listener as the run's."""
    from hil.transports.localbus import unique_channel  # noqa: PLC0415

    channel = unique_channel("bench")
    hub = _hub(channel, fifo)
    try:
        lis = _Listener(channel)
        try:
            sender = subprocess.run([sys.executable, "-c", _SENDER, channel, repr(period_ns / 1e9), repr(duration_s)],
                                    cwd=ROOT)  # fmt: skip
        finally:
            stamps, dropped = lis.close()
    finally:
        hub.stop()
    if sender.returncode != 0:
        raise SystemExit(f"bench realtime: the send_periodic sender exited with {sender.returncode}")
    return stamps, dropped


# --- rows ------------------------------------------------------------------------------------------------


def _row(name: str, unit: str, value, baseline, baseline_is: str, figure: str, detail: dict) -> dict[str, Any]:
    ratio = value / baseline if value is not None and baseline else None
    target = TARGETS[figure]
    return {"name": name, "unit": unit, "value": value, "baseline": baseline, "baseline_is": baseline_is,
            "ratio": ratio, "target": f"<= {target:g}x", "met": None if ratio is None else ratio <= target,
            "detail": detail}  # fmt: skip


def bench_example(example: str, duration_s: float, figures: set[str], tmp: Path) -> list[dict[str, Any]]:
    from hil import compose  # noqa: PLC0415

    cfg_file, cfg = _config_file(example, duration_s, tmp)
    T = cfg.lower_period_ns
    compose.design_of(cfg)  # the design cache warm: every run below starts alike
    rows = []
    on = off = None
    if figures & {"lateness", "sync_jitter", "recording_cpu"}:
        on = hil_run(cfg_file, cfg, tmp / f"{example}-on", trace=True)
    if "recording_cpu" in figures:
        off = hil_run(cfg_file, cfg, tmp / f"{example}-off", trace=False)
    s = on["summary"]
    lower = s["timing"]["lower"]
    run_facts = {"verdict": s.get("verdict"), "ticks_executed": s["run"].get("ticks_executed"),
                 "overruns": lower.get("overruns"), "missed_feedback": lower.get("missed_feedback"),
                 "sensor_to_actuation": s["timing"].get("sensor_to_actuation"), "wall_s": on["wall_s"]}  # fmt: skip
    if "lateness" in figures:
        bare = bare_loop(cfg, int(duration_s * 1e9 // T))
        la = lower["lateness"]
        rows.append(_row(f"lateness_{example}", "us p99", la["p99_us"], bare["lateness_p99_us"],
                         f"bare RealtimeTicker loop ({bare['method']}, {bare['policy']}), {T / 1e6:g} ms",
                         "lateness", {"p50_us": la["p50_us"], "max_us": la["max_us"], "run": run_facts,
                                      "baseline_p50_us": bare["lateness_p50_us"], "baseline_max_us": bare["lateness_max_us"],
                                      "baseline_overruns": bare["overruns"], "baseline_cycles": bare.get("cycles")}))  # fmt: skip
    if "sync_jitter" in figures:
        mine = period_jitter_us(on["sync_stamps"])
        stamps, dropped = send_periodic_stamps(T, duration_s, cfg.run.fifo_priority)
        base = period_jitter_us(stamps)
        rows.append(_row(f"sync_jitter_{example}", "us p99", mine["p99_us"], base["p99_us"],
                         f"python-can send_periodic over hil_local (direct), {T / 1e6:g} ms", "sync_jitter",
                         {"hil": {**mine, "listener_dropped": on["listener_dropped"]},
                          "send_periodic": {**base, "listener_dropped": dropped}}))  # fmt: skip
    if "recording_cpu" in figures:
        rows.append(_row(f"recording_cpu_{example}", "CPU s", on["cpu_s"], off["cpu_s"],
                         "the same run with --no-trace", "recording_cpu",
                         {"wall_s": on["wall_s"], "baseline_wall_s": off["wall_s"],
                          "baseline_verdict": off["summary"].get("verdict"), "cpu_by_role_s": on["cpu_by_role_s"],
                          "baseline_cpu_by_role_s": off["cpu_by_role_s"],
                          "recorder_cpu_by_part_s": recorder_cpu_by_part(tmp / f"{example}-on" / "trace.mcap")}))  # fmt: skip
    return rows


def recorder_cpu_by_part(trace: Path) -> dict[str, float] | None:
    """The recorder's own CPU s by part, from the trace's ``recorder`` metadata (``cpu_s``; traces from before
    2026-12-25 have none): read through the file's summary index, not its messages."""
    from mcap.reader import make_reader  # noqa: PLC0415

    try:
        with open(trace, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == "recorder" and "cpu_s" in m.metadata:
                    return json.loads(m.metadata["cpu_s"])
    except (OSError, ValueError, KeyError) as e:  # no usable trace: the row goes without it
        log(f"bench realtime: no recorder CPU in {trace}: {e}")
    return None


def _median(rows: list[dict[str, Any]], key: str) -> float | None:
    import statistics  # noqa: PLC0415

    v = [r[key] for r in rows if r[key] is not None]
    return statistics.median(v) if v else None


def combine(reps: list[list[dict[str, Any]]]) -> list[dict[str, Any]]:
    """One row per figure from repeated measurements: the medians of value and baseline, the median of the
    per-repeat ratios (each value paired with the baseline measured right after it), every repeat in detail."""
    import statistics  # noqa: PLC0415

    if len(reps) == 1:
        return reps[0]
    out = []
    for i, first in enumerate(reps[0]):
        rows = [rep[i] for rep in reps]
        ratios = [r["ratio"] for r in rows if r["ratio"] is not None]
        ratio = statistics.median(ratios) if ratios else None
        target = TARGETS[next(f for f in FIGURES if first["name"].startswith(f))]
        out.append({**first, "value": _median(rows, "value"), "baseline": _median(rows, "baseline"), "ratio": ratio,
                    "met": None if ratio is None else ratio <= target,
                    "detail": {"repeats": len(rows), "ratios": ratios, "values": [r["value"] for r in rows],
                               "baselines": [r["baseline"] for r in rows], "each": [r["detail"] for r in rows]}})  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    from tools.bench.__main__ import machine, table  # noqa: PLC0415

    p = argparse.ArgumentParser(prog="python -m tools.bench.realtime", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--example", action="append", choices=EXAMPLES, help="only this example (repeatable)")
    p.add_argument("--duration", type=float, default=8.0, help="real-time run length, s (default 8)")
    p.add_argument("--only", action="append", choices=FIGURES, help="only this figure (repeatable)")
    p.add_argument("--repeat", type=int, default=1, help="measure each figure this many times: medians (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON document on stdout (progress on stderr)")
    a = p.parse_args(argv)
    if a.duration <= 0:
        p.error("--duration must be > 0")
    if a.repeat < 1:
        p.error("--repeat must be >= 1")
    report: dict[str, Any] = {"machine": machine(), "duration_s": a.duration, "repeat": a.repeat, "rows": []}
    report["machine"]["load_avg_before"] = os.getloadavg()
    figures = set(a.only or FIGURES)
    with tempfile.TemporaryDirectory(prefix="bench-rt-") as tmp:
        for ex in a.example or EXAMPLES:
            log(f"bench realtime: {ex}")
            report["rows"] += combine([bench_example(ex, a.duration, figures, Path(tmp)) for _ in range(a.repeat)])
    report["machine"]["load_avg_after"] = os.getloadavg()
    for r in report["rows"]:
        if r["name"].startswith("recording_cpu_"):
            d = r["detail"]["each"][-1] if "each" in r["detail"] else r["detail"]
            text_roles = ", ".join(f"{k} {v:.1f}/{d['baseline_cpu_by_role_s'].get(k, 0.0):.1f}"
                                   for k, v in d["cpu_by_role_s"].items())  # fmt: skip
            log(f"{r['name']}: CPU s by process (sampled), traced/untraced: {text_roles}")
            for each in r["detail"].get("each", [r["detail"]]):
                parts = each.get("recorder_cpu_by_part_s")
                if parts:
                    log(f"{r['name']}: the recorder's CPU s by part (its own count): "
                        + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))  # fmt: skip
    text = table(report) + f"\nload average before {_load(report['machine']['load_avg_before'])}, after " \
                           f"{_load(report['machine']['load_avg_after'])}"  # fmt: skip
    if a.json:
        log(text)
        print(json.dumps(report, indent=2, default=str))
    else:
        print(text)
    return 0


def _load(v) -> str:
    return "/".join(f"{x:.2f}" for x in v)


if __name__ == "__main__":
    sys.exit(main())
