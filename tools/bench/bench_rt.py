"""Real-time latency benchmark of the local bus, per hop (not a test: numbers depend on the machine's load).

    python -m tools.bench.bench_rt [--n 4000] [--period-us 500] [--json]

Two processes, each pinned to its own CPU under SCHED_FIFO where permitted (as `hil run --mode realtime`
places the plant and the firmware), plus a third node that only listens (the recorder's place on the
bus). Every period the "firmware" process sends a frame carrying its CLOCK_MONOTONIC send stamp; the
"plant" process answers with one carrying its own; each side records send -> receiver's recv() returned
(one hop: the frame's way through the kernel, the hub if any, and the receiver's wake-up). Variants:

  hub            every frame through the hub process (LocalBus default): two wake-ups per hop
  direct         sender -> receiver's socket (direct=True): one wake-up per hop
  direct+spin    direct, and the receiver busy-polls (recv(0)) inside the window where the frame is due
                 (the plant from shortly before the period's frame, the firmware right after its send)

Prints a table (p50 / p99 / max per hop, us) and with --json one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

import can

FIFO_PRIO = 70
_AVAIL = sorted(os.sched_getaffinity(0))
SPIN_BEFORE_NS = 150_000  # the plant spins from this long before the frame is due (its sleep overshoots)...
SPIN_MAX_NS = 200_000  # ... for at most this long after it was due (then blocks)


def _place(cpu: int | None) -> str:
    notes = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            notes.append(f"cpu {cpu}")
        except OSError as e:
            notes.append(f"no affinity ({e.strerror})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIO))
        notes.append(f"FIFO {FIFO_PRIO}")
    except OSError as e:
        notes.append(f"no FIFO ({e.strerror})")
    return ", ".join(notes)


def _sleep_until(t_ns: int) -> None:
    left = t_ns - time.monotonic_ns()
    if left > 0:
        time.sleep(left * 1e-9)


def _recv(bus, spin: bool, due_ns: int) -> tuple[can.Message | None, int]:
    """The next frame and the monotonic instant recv returned it; spinning inside the window if asked."""
    if spin:
        _sleep_until(due_ns - SPIN_BEFORE_NS)
        end = due_ns + SPIN_MAX_NS
        while time.monotonic_ns() < end:
            m = bus.recv(0)
            if m is not None:
                return m, time.monotonic_ns()
    m = bus.recv(5.0)
    return m, time.monotonic_ns()


def _stamp(m: can.Message) -> int:
    return int.from_bytes(m.data[:8], "little")


def _msg(arb: int, t_ns: int) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=False, data=t_ns.to_bytes(8, "little"))


def _plant(channel: str, direct: bool, spin: bool, cpu, n: int, period: int, start: int, ready, out) -> None:
    from hil.transports.localbus import LocalBus

    bus = LocalBus(channel, name="plant", direct=direct)
    note = _place(cpu)
    ready.put(note)
    hops = []
    for k in range(n):
        m, t = _recv(bus, spin, start + k * period)
        if m is None:
            break
        hops.append(t - _stamp(m))
        bus.send(_msg(0x181, time.monotonic_ns()))
    out.put(hops)
    bus.shutdown()


def _listener(channel: str, n: int, ready, out) -> None:
    from hil.transports.localbus import RECORDER_RX_QUEUE, LocalBus

    bus = LocalBus(channel, name="recorder", rx_queue=RECORDER_RX_QUEUE)
    ready.put("listener")
    got = 0
    while got < 2 * n:
        if bus.recv(2.0) is None:
            break
        got += 1
    out.put(got)
    bus.shutdown()


def run_variant(name: str, direct: bool, spin: bool, n: int, period_ns: int, cpus) -> dict:
    from hil.transports.localbus import HubProcess, LocalBus, unique_channel

    ctx = mp.get_context("fork")
    channel = unique_channel()
    with HubProcess(channel) as hub:
        if hub.pid:  # as `hil run` places it: FIFO below the nodes, on no CPU of its own (2 CPUs here)
            try:
                os.sched_setscheduler(hub.pid, os.SCHED_FIFO, os.sched_param(FIFO_PRIO - 10))
            except OSError:
                pass
        ready, out_p, out_l = ctx.Queue(), ctx.Queue(), ctx.Queue()
        start = time.monotonic_ns() + 2_000_000_000  # after everybody joined and linked
        lis = ctx.Process(target=_listener, args=(channel, n, ready, out_l))
        lis.start()
        ready.get(timeout=60)
        fw = LocalBus(channel, name="firmware", direct=direct)
        pl = ctx.Process(target=_plant, args=(channel, direct, spin, cpus[0], n, period_ns, start, ready, out_p))
        pl.start()
        plant_note = ready.get(timeout=60)
        note = _place(cpus[1])
        hops = []
        while time.monotonic_ns() < start - 500_000_000:
            fw.recv(0.05)  # accept the plant's direct connection (it joined after us)
        for k in range(n):
            t_due = start + k * period_ns
            _sleep_until(t_due)
            fw.send(_msg(0x080, time.monotonic_ns()))
            m, t = _recv(fw, spin, time.monotonic_ns())
            if m is None:
                break
            hops.append(t - _stamp(m))
        plant_hops = out_p.get(timeout=60)
        listened = out_l.get(timeout=60)
        pl.join(10)
        lis.join(10)
        fw.shutdown()
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # the next variant starts from scratch
    os.sched_setaffinity(0, set(range(os.cpu_count() or 1)) & set(_AVAIL))
    return {"variant": name, "firmware_to_plant": _pct(plant_hops), "plant_to_firmware": _pct(hops),
            "listener_frames": listened, "placement": {"plant": plant_note, "firmware": note}}


def _pct(v: list[int]) -> dict:
    if not v:
        return {"count": 0, "p50_us": None, "p99_us": None, "max_us": None}
    s = sorted(v)
    return {"count": len(s), "p50_us": s[len(s) // 2] / 1e3, "p99_us": s[min(len(s) - 1, int(0.99 * len(s)))] / 1e3,
            "max_us": s[-1] / 1e3}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.bench_rt", description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4000, help="periods per variant (default 4000)")
    p.add_argument("--period-us", type=float, default=500.0)
    p.add_argument("--variants", default="hub,direct,direct+spin")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    cpus = (_AVAIL[0], _AVAIL[1]) if len(_AVAIL) >= 2 else (None, None)
    table = {"hub": (False, False), "direct": (True, False), "direct+spin": (True, True)}
    rows = []
    for name in a.variants.split(","):
        direct, spin = table[name]
        rows.append(run_variant(name, direct, spin, a.n, int(a.period_us * 1000), cpus))
        r = rows[-1]
        print(f"{name:12s} fw->plant p50/p99/max {_f(r['firmware_to_plant'])}  plant->fw {_f(r['plant_to_firmware'])}"
              f"  (listener got {r['listener_frames']} of {2 * a.n})", file=sys.stderr)
    doc = {"n": a.n, "period_us": a.period_us, "cpus": os.cpu_count(), "loadavg": os.getloadavg(), "rows": rows}
    if a.json:
        print(json.dumps(doc))
    return 0


def _f(d: dict) -> str:
    if not d["count"]:
        return "-"
    return f"{d['p50_us']:.1f}/{d['p99_us']:.1f}/{d['max_us']:.0f} us"


if __name__ == "__main__":
    raise SystemExit(main())
