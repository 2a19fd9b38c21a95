"""CAN wire model benchmark and comparison with the worst-case bus-load formulas (not a test).

    python -m tools.bench.bench_canbus                 # cost per frame, then exact vs worst-case load
    python -m tools.bench.bench_canbus --cycles 4000 --json

1. Cost: hil.timing.canbus.frame_bits per frame, and CanBusModel.submit + run_until per frame.
2. Load: the per-period schedule of hil.protocol.busload (SYNC, every TPDO and RPDO once, a heartbeat per
   drive node every 100 ms) run through CanBusModel for --cycles periods, with payloads drawn by a seeded
   generator: "random" (uniform over each field's range: many bit changes, few stuff bits) and "small"
   (|counts| < 4096, signs random: the mostly-0x00/0xFF bytes of a slow arm, more stuff bits). Printed
   beside busload's worst case (stuffing bound) and unstuffed numbers. Also the wire-only latency of one
   cycle: SYNC SOF -> last TPDO delivered (the drives answer at the SYNC's EOF) and last TPDO -> last RPDO
   delivered (the firmware submits its RPDOs at that instant, zero computation time).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from hil.protocol import Layout
from hil.protocol import busload as bl
from hil.timing.canbus import CanBusModel, frame_bits, frame_duration_ns

#: (name, joints, layout, pos/vel/torque bits, lower-loop period ns, bitrate, data bitrate): the shipped
#: examples as they resolve in this version (`hil examples`), and cia402 for the Ch.6 period for contrast
SCENARIOS = [
    ("ch5_fig5_4", 2, "cia402", (32, 32, 32), 1_000_000, 1_000_000, None),
    ("ch5_fig5_4_realistic", 2, "cia402", (32, 32, 16), 1_000_000, 1_000_000, None),
    ("ch2_adaptive_robust", 2, "cia402", (32, 32, 32), 1_360_000, 1_000_000, None),
    ("ch6_case_ii", 3, "fd", (32, 32, 32), 500_000, 1_000_000, 5_000_000),
    ("ch6_case_ii_realistic", 3, "fd", (32, 32, 16), 500_000, 1_000_000, 5_000_000),
    ("ch6_case_i", 3, "fd", (32, 32, 32), 5_000_000, 1_000_000, 5_000_000),
    ("ch6 with cia402", 3, "cia402", (32, 32, 32), 500_000, 1_000_000, None),
    ("ch6 with packed", 3, "packed", (32, 32, 32), 500_000, 1_000_000, None),
]
HEARTBEAT_NS = bl.HEARTBEAT_PERIOD_NS


def _values(rng: np.random.Generator, n: int, bits: int, kind: str) -> list[int]:
    if kind == "small":
        mag = rng.integers(0, 4096, n)
        return [int(v) for v in np.where(rng.random(n) < 0.5, -mag, mag)]
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1))
    return [int(v) for v in rng.integers(lo, hi, n)]


def _cycle(lo: Layout, rng: np.random.Generator, kind: str, k: int):
    n = lo.n_joints
    fb = lo.encode_feedback(_values(rng, n, lo.pos_bits, kind), _values(rng, n, lo.vel_bits, kind))
    cmd = lo.encode_command(_values(rng, n, lo.torque_bits, kind))
    return lo.encode_sync(k % 256), fb, cmd


def _run_to(bus: CanBusModel, ids: set[int]) -> tuple[int, int]:
    """Run the bus until every identifier in ids has been delivered: (first SOF, last EOF) of those frames."""
    left, first, last = set(ids), None, 0
    while left:
        for d in bus.run_until(bus.next_delivery_ns()):
            if d.msg.arbitration_id in left:
                left.discard(d.msg.arbitration_id)
                first = d.start_ns if first is None else min(first, d.start_ns)
                last = max(last, d.delivery_ns)
    return first, last


def run_load(lo: Layout, period: int, nbr: int, dbr: int | None, cycles: int, kind: str, seed: int = 1) -> dict:
    """The busload schedule on the wire model; a cycle whose frames are still on the bus when the next one
    is due starts late (counted), as an overloaded bus would force."""
    rng = np.random.default_rng(seed)
    bus = CanBusModel(nbr, dbr)
    hb_every = max(1, HEARTBEAT_NS // period)
    s2f, f2c, late, demand = [], [], 0, 0
    for k in range(cycles):
        t = max(k * period, bus.now_ns)
        late += t > k * period
        sync, fb, cmd = _cycle(lo, rng, kind, k)
        if k % hb_every == 0:
            for node in lo.nodes:
                demand += frame_duration_ns(bus.submit(t, f"drive{node}", lo.encode_heartbeat(node)), nbr, dbr)
        demand += sum(frame_duration_ns(m, nbr, dbr) for m in (sync, *fb, *cmd))
        bus.submit(t, "fw", sync)
        sync_start, t_sync = _run_to(bus, {sync.arbitration_id})
        for m in fb:
            bus.submit(t_sync, f"drive{lo.decode(m).node}", m)
        _, last_fb = _run_to(bus, {m.arbitration_id for m in fb})
        for m in cmd:
            bus.submit(last_fb, "fw", m)
        _, last_cmd = _run_to(bus, {m.arbitration_id for m in cmd})
        s2f.append(last_fb - sync_start)
        f2c.append(last_cmd - last_fb)
    end = max(cycles * period, bus.now_ns)
    bus.run_until(end)
    bus.run_until(end + 10**9)  # let the last frames finish; the load window stays [0, end)
    per_cycle = [bus.busy_ns(k * period, (k + 1) * period) / period for k in range(cycles)]
    return {"load_percent": 100.0 * bus.busy_fraction(0, end), "worst_cycle_percent": 100.0 * max(per_cycle),
            "demand_percent": 100.0 * demand / (cycles * period),
            "late_cycles": late, "sync_to_feedback_us": [min(s2f) / 1e3, max(s2f) / 1e3],
            "feedback_to_command_us": [min(f2c) / 1e3, max(f2c) / 1e3]}


def bench_cost(reps: int) -> dict:
    lo2 = Layout.build(3, "cia402")
    lofd = Layout.build(3, "fd")
    import can

    frames = {
        "SYNC 1 B": lo2.encode_sync(3),
        "TPDO 8 B": lo2.encode_feedback([123456, -5, 7], [-99, 1000, 3])[0],
        "RPDO 2 B": lo2.encode_command([17, -3, 0])[0],
        "ext 8 B": can.Message(arbitration_id=0x18FF1234, is_extended_id=True, data=bytes(range(8))),
        "FD 24 B": lofd.encode_feedback([123456, -5, 7], [-99, 1000, 3])[0],
        "FD 64 B": can.Message(arbitration_id=0x181, is_fd=True, bitrate_switch=True, data=bytes(range(64))),
    }
    out = {}
    for name, m in frames.items():
        t0 = time.perf_counter_ns()
        for _ in range(reps):
            frame_bits(m)
        out[f"frame_bits {name} us"] = (time.perf_counter_ns() - t0) / reps / 1e3
    bus = CanBusModel(1_000_000, 5_000_000)
    sync, fb, cmd = lofd.encode_sync(0), lofd.encode_feedback([1, 2, 3], [4, 5, 6]), lofd.encode_command([1, 2, 3])
    t0 = time.perf_counter_ns()
    n = 0
    for k in range(reps // 3):
        t = k * 500_000
        bus.submit(t, "fw", sync)
        bus.submit(t + 60_000, "d", fb[0])
        bus.submit(t + 150_000, "fw", cmd[0])
        bus.run_until(t + 500_000)
        n += 3
    out["bus submit+run per frame us (fd, 3 frames / 0.5 ms)"] = (time.perf_counter_ns() - t0) / n / 1e3
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.bench_canbus", description=__doc__.split("\n")[0])
    p.add_argument("--cycles", type=int, default=2000)
    p.add_argument("--reps", type=int, default=3000)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    result: dict = {"cost": bench_cost(a.reps), "load": {}}
    for name, n, layout, (pb, vb, tb), period, nbr, dbr in SCENARIOS:
        lo = Layout.build(n, layout, pos_bits=pb, vel_bits=vb, torque_bits=tb)
        worst = bl.bus_load(lo, period, nbr, dbr)
        row = {"layout": layout, "joints": n, "period_us": period / 1e3, "rates": worst.rates,
               "busload_worst_percent": 100.0 * worst.load, "busload_unstuffed_percent": 100.0 * worst.load_unstuffed}
        for kind in ("random", "small"):
            row[kind] = run_load(lo, period, nbr, dbr, a.cycles, kind)
        result["load"][name] = row
    if a.json:
        print(json.dumps(result, indent=2))
        return 0
    for k, v in result["cost"].items():
        print(f"{k:<55} {v:8.2f}", file=sys.stderr)
    print("exact: load on the wire model (demand = exact frame time per period, can exceed 100 %)", file=sys.stderr)
    print(f"{'scenario':<22} {'setup':<34} {'worst':>7} {'unstuf':>7} {'random load/demand':>19} "
          f"{'small load/demand':>18}  SYNC->last TPDO / ->last RPDO us (small)", file=sys.stderr)
    for name, r in result["load"].items():
        setup = f"{r['layout']} n={r['joints']} T={r['period_us']:g}us {r['rates']}"
        s = r["small"]
        print(f"{name:<22} {setup[:34]:<34} {r['busload_worst_percent']:6.1f}% {r['busload_unstuffed_percent']:6.1f}% "
              f"{r['random']['load_percent']:9.1f}% /{r['random']['demand_percent']:6.1f}% "
              f"{s['load_percent']:8.1f}% /{s['demand_percent']:6.1f}%  "
              f"{s['sync_to_feedback_us'][0]:.1f}-{s['sync_to_feedback_us'][1]:.1f} / "
              f"{s['feedback_to_command_us'][0]:.1f}-{s['feedback_to_command_us'][1]:.1f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
