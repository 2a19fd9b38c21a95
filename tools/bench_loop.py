"""Periodic-loop timing benchmark (not a test): wake-up lateness of hil.runtime.clock.RealtimeTicker.

    python -m tools.bench_loop                                  # 0.5 ms, 20k cycles, method auto
    python -m tools.bench_loop --method sleep --spin-us 0       # plain absolute sleep
    python -m tools.bench_loop --fifo 80 --cpu 1 --spin-us 150  # SCHED_FIFO, pinned, sleep then spin
    python -m tools.bench_loop --fifo 80 --cpu 1 --neighbour    # ... with a busy process on that CPU
    python -m tools.bench_loop --fifo 80 --cpu 1 --cycles 80000 --load 0.7   # ... the machine 70 % busy

--load DUTY runs one SCHED_OTHER process per allowed CPU, busy for DUTY of every 3.7 ms (a period on purpose
unrelated to the loop's and to round numbers of ms), so the loop meets a machine as busy as a traced run makes
it. The report then says whether the late cycles (later than --fold-us) are periodic in CLOCK_MONOTONIC: their
deadlines folded at every period from 1 to 50 ms in 0.5 ms steps, the period whose phases bunch the most
(Rayleigh concentration R: 0 uniform, 1 all at one phase) and the share of late cycles within the densest
tenth of that period (0.1 if uniform). A late cycle that comes from the loop or its load has no reason to keep a fixed phase of
a round period of the clock for thousands of periods; one that comes from the host (a hypervisor's timer) does.

Prints lateness p50/p99/max (woke - absolute deadline), cycles later than --late-us, overruns
(skipped ticks), and the loop's CPU use (process CPU time / wall time). Real-time settings are
best-effort (hil.runtime.rt.configure): what could not be applied is printed, the run goes on.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import time

from hil.runtime import rt
from hil.runtime.clock import DEFAULT_SPIN_NS, LoopStats, RealtimeTicker, monotonic_ns


def _busy_neighbour(cpu: int | None) -> subprocess.Popen:
    # explicitly SCHED_OTHER: a child forked from a FIFO parent inherits FIFO, and a FIFO busy loop
    # would own its CPU (bar the 5 % that RT throttling leaves)
    code = (
        "import os,sys\n"
        "os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
        "if len(sys.argv)>1: os.sched_setaffinity(0,{int(sys.argv[1])})\n"
        "while True: pass\n"
    )
    args = [sys.executable, "-c", code] + ([str(cpu)] if cpu is not None else [])
    return subprocess.Popen(args)


def _duty_loaders(duty: float) -> list[subprocess.Popen]:
    """One SCHED_OTHER process per allowed CPU, busy `duty` of every LOAD_CYCLE_S."""
    code = (
        "import os,sys,time\n"
        "os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
        "os.sched_setaffinity(0,{int(sys.argv[1])})\n"
        "busy,idle=float(sys.argv[2]),float(sys.argv[3])\n"
        "m=time.monotonic\n"
        "while True:\n"
        " t=m()\n"
        " while m()-t<busy: pass\n"
        " if idle: time.sleep(idle)\n"
    )
    busy, idle = LOAD_CYCLE_S * duty, LOAD_CYCLE_S * (1.0 - duty)
    return [subprocess.Popen([sys.executable, "-c", code, str(c), repr(busy), repr(idle)])
            for c in sorted(os.sched_getaffinity(0))]  # fmt: skip


LOAD_CYCLE_S = 0.0037
FOLD_PERIODS_NS = tuple(range(1_000_000, 50_000_001, 500_000))


def periodicity(times_ns, periods_ns=FOLD_PERIODS_NS) -> dict:
    """How periodic a set of instants is: for each candidate period, the Rayleigh concentration R = |mean of
    exp(2 pi i phase)| of the instants folded at it; the period with the largest R, and the share of the
    instants within the densest tenth of that period (a sliding window over the folded phases; 0.1 for
    uniform instants)."""
    import numpy as np

    t = np.asarray(times_ns, dtype=np.int64)
    if t.size < 2:
        return {"n": int(t.size), "period_ms": None, "R": None, "share_in_tenth": None}
    rs = []
    for p in periods_ns:
        ph = (t % p).astype(float) * (2 * np.pi / p)
        rs.append(float(np.hypot(np.cos(ph).mean(), np.sin(ph).mean())))
    # instants periodic at P are periodic at every divisor of P too (and not at its multiples): the
    # fundamental is the longest period about as concentrated as the best
    top = max(rs)
    best_p, best_r = max((p, r) for p, r in zip(periods_ns, rs) if r >= 0.9 * top)
    ph = np.sort(t % best_p)
    wrapped = np.concatenate([ph, ph + best_p])
    window = np.searchsorted(wrapped, wrapped[: ph.size] + best_p // 10) - np.arange(ph.size)
    return {"n": int(t.size), "period_ms": best_p / 1e6, "R": best_r, "share_in_tenth": float(window.max()) / ph.size}


def run(args: argparse.Namespace) -> dict:
    neighbour = _busy_neighbour(args.cpu) if args.neighbour else None  # before configure: no inheritance
    loaders = _duty_loaders(args.load) if args.load else []
    try:
        report = rt.configure(
            args.cpu, args.fifo, timer_slack_ns=args.slack_ns, lock_memory=args.mlock, cpu_latency_us=args.cpu_latency_us
        )
        print(report.describe(), file=sys.stderr)
        period = int(round(args.period_ms * 1e6))
        spin = DEFAULT_SPIN_NS if args.spin_us is None else int(round(args.spin_us * 1e3))
        work = int(round(args.work_us * 1e3))
        stats = LoopStats("bench", capacity=args.cycles)
        ticker = RealtimeTicker(period, monotonic_ns() + 20 * period, spin_ns=spin, method=args.method)
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter_ns()
        clock = monotonic_ns
        fold_ns = int(args.fold_us * 1e3)
        late_at: list[int] = []  # deadlines of the cycles later than --fold-us (rare: no per-cycle cost)
        with ticker:
            for _ in range(args.cycles):
                k, deadline, woke = ticker.next()
                if woke - deadline > fold_ns:
                    late_at.append(deadline)
                if work:
                    end = woke + work
                    while clock() < end:
                        pass
                stats.record(woke - deadline, clock() - woke, ticker.last_skipped)
        wall = time.perf_counter_ns() - t0
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
    finally:
        for p in ([neighbour] if neighbour is not None else []) + loaders:
            p.send_signal(signal.SIGKILL)
            p.wait()
    cpu_s = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    s = stats.summary(late_threshold_us=args.late_us)
    s.update(
        {
            "method": ticker.method,
            "requested_method": args.method,
            "spin_us": ticker.spin_ns * 1e-3,
            "period_ms": args.period_ms,
            "policy": report.policy + (f"/{report.fifo_priority}" if report.fifo_priority else ""),
            "cpu": report.cpu,
            "timer_slack_ns": report.timer_slack_ns,
            "cpu_latency_us": report.cpu_latency_us,
            "neighbour": bool(args.neighbour),
            "load_duty": args.load,
            "late_fold_us": args.fold_us,
            "late_periodicity": periodicity(late_at),
            "cpu_use_pct": 100.0 * cpu_s / (wall * 1e-9),
            "vol_ctx_switches": ru1.ru_nvcsw - ru0.ru_nvcsw,
            "invol_ctx_switches": ru1.ru_nivcsw - ru0.ru_nivcsw,
            "rt_warnings": report.warnings,
        }
    )
    return s


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--period-ms", type=float, default=0.5)
    p.add_argument("--cycles", type=int, default=20_000)
    p.add_argument("--method", choices=("auto", "sleep", "timerfd", "spin"), default="auto")
    p.add_argument("--spin-us", type=float, default=None, help=f"spin margin (default {DEFAULT_SPIN_NS / 1e3:g})")
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO", help="SCHED_FIFO priority (1..99)")
    p.add_argument("--cpu", type=int, default=None, help="pin to this CPU")
    p.add_argument("--slack-ns", type=int, default=1, help="PR_SET_TIMERSLACK (default 1; -1: leave as is)")
    p.add_argument("--mlock", action="store_true", help="mlockall")
    p.add_argument("--cpu-latency-us", type=int, default=None, help="hold /dev/cpu_dma_latency at this value")
    p.add_argument("--work-us", type=float, default=0.0, help="busy work per cycle")
    p.add_argument("--late-us", type=float, default=250.0, help="count cycles later than this")
    p.add_argument("--neighbour", action="store_true", help="run a busy SCHED_OTHER process on the same CPU")
    p.add_argument("--load", type=float, default=0.0, metavar="DUTY",
                   help="busy SCHED_OTHER processes on every CPU, DUTY (0..1) of every 3.7 ms")
    p.add_argument("--fold-us", type=float, default=20.0, help="late cycles' periodicity: cycles later than this")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if not 0.0 <= args.load <= 1.0:
        p.error(f"--load: a duty between 0 and 1, got {args.load:g}")
    if args.slack_ns < 0:
        args.slack_ns = None
    s = run(args)
    if args.json:
        print(json.dumps(s))
        return 0
    qos = "" if s["cpu_latency_us"] is None else f" qos={s['cpu_latency_us']}us"
    print(
        f"{s['method']:>8} spin={s['spin_us']:g}us {s['policy']} cpu={s['cpu']} slack={s['timer_slack_ns']}ns"
        f"{qos}"
        f"{' +neighbour' if s['neighbour'] else ''}: "
        f"lateness p50 {s['lateness_p50_us']:.2f} / p99 {s['lateness_p99_us']:.2f} / max {s['lateness_max_us']:.1f} us, "
        f">{s['late_threshold_us']:g}us: {s['late_cycles']}, overruns {s['overruns']}, "
        f"CPU {s['cpu_use_pct']:.1f} %, ctx vol/invol {s['vol_ctx_switches']}/{s['invol_ctx_switches']}"
    )
    lp = s["late_periodicity"]
    load = f" (load {s['load_duty']:g} on every CPU)" if s["load_duty"] else ""
    if lp["period_ms"] is None:
        print(f"late cycles (> {s['late_fold_us']:g} us){load}: {lp['n']}, too few to fold")
    else:
        print(f"late cycles (> {s['late_fold_us']:g} us){load}: {lp['n']}, most periodic at {lp['period_ms']:g} ms "
              f"of CLOCK_MONOTONIC (R {lp['R']:.2f}; {100 * lp['share_in_tenth']:.0f} % within a tenth of it)")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
