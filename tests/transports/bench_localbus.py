"""Benchmark (not a test): local bus round trip and burst throughput between two processes through the hub.

    .venv/bin/python tests/transports/bench_localbus.py [--n 20000] [--transport local|socketcan]

Prints round-trip p50 / p99 / max (us) of an 8-byte frame ping-pong, per-call send / recv cost, and
the burst throughput of a one-way stream to a receiver process. Numbers depend on the machine's load:
use them to compare designs, never as test thresholds.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time

import can


def _open(transport: str, channel: str) -> can.BusABC:
    from hil.transports.select import open_bus

    return open_bus(transport, channel)


def _echo(transport: str, channel: str, ready, n: int) -> None:
    bus = _open(transport, channel)
    ready.set()
    for _ in range(n):
        m = bus.recv()
        m.arbitration_id = 0x201
        bus.send(m)
    bus.shutdown()


def _sink(transport: str, channel: str, ready, n: int, out) -> None:
    bus = _open(transport, channel)
    ready.set()
    got = 0
    last = -1
    ok = True
    while got < n:
        m = bus.recv()
        k = int.from_bytes(m.data[:4], "little")
        ok &= k == last + 1
        last = k
        got += 1
    out.put((got, ok))
    bus.shutdown()


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--burst", type=int, default=100000)
    ap.add_argument("--transport", default="local")
    a = ap.parse_args()
    os.environ.setdefault("HIL_BUS_DIR", tempfile.mkdtemp(prefix="hilbench"))
    channel = "vcan0" if a.transport == "socketcan" else "bench0"
    hub = None
    if a.transport == "local":
        from hil.transports.localbus import HubProcess

        hub = HubProcess(channel).start()
    ctx = mp.get_context("spawn")
    try:
        ready = ctx.Event()
        p = ctx.Process(target=_echo, args=(a.transport, channel, ready, a.n + 200))
        p.start()
        ready.wait()
        bus = _open(a.transport, channel)
        msg = can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(8))
        rtt = []
        t_send = []
        for i in range(a.n + 200):
            msg.data = bytearray(i.to_bytes(8, "little"))
            t0 = time.perf_counter_ns()
            bus.send(msg)
            t1 = time.perf_counter_ns()
            r = bus.recv()
            t2 = time.perf_counter_ns()
            assert r is not None and int.from_bytes(r.data, "little") == i
            if i >= 200:  # warm-up
                rtt.append((t2 - t0) / 1e3)
                t_send.append((t1 - t0) / 1e3)
        p.join()
        ready2 = ctx.Event()
        q = ctx.Queue()
        print(f"{a.transport}: round trip p50 {pct(rtt, 0.5):.1f} us, p99 {pct(rtt, 0.99):.1f} us, "
              f"max {max(rtt):.1f} us over {len(rtt)}; send call p50 {statistics.median(t_send):.2f} us")
        sink = ctx.Process(target=_sink, args=(a.transport, channel, ready2, a.burst, q))
        sink.start()
        ready2.wait()
        t0 = time.perf_counter_ns()
        for i in range(a.burst):
            msg.data = bytearray(i.to_bytes(8, "little"))
            bus.send(msg)
        got, ok = q.get()
        t1 = time.perf_counter_ns()
        sink.join()
        blocked = getattr(bus, "blocked_sends", None)
        print(f"{a.transport}: burst of {a.burst}: {got} received in order={ok}, "
              f"{a.burst / ((t1 - t0) / 1e9):.0f} frames/s, sender blocked {blocked} times")
        # per-call costs without waiting: 100 frames fit in the socket queues (a process must keep
        # reading every bus it holds, or a lossless bus blocks its own sends)
        rx = _open(a.transport, channel)
        sends, recvs = [], []
        for _ in range(50):
            t0 = time.perf_counter_ns()
            for _ in range(100):
                bus.send(msg)
            t1 = time.perf_counter_ns()
            for _ in range(100):
                assert rx.recv(1.0) is not None
            t2 = time.perf_counter_ns()
            sends.append((t1 - t0) / 100e3)
            recvs.append((t2 - t1) / 100e3)
        print(f"{a.transport}: per call, median of 50 batches of 100: send {statistics.median(sends):.2f} us, "
              f"recv (frame already queued) {statistics.median(recvs):.2f} us")
        rx.shutdown()
        bus.shutdown()
    finally:
        if hub:
            hub.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
