"""The drives' quick stop after the firmware dies, in real time: last SYNC -> every drive's torque zero.

    python -m tools.bench.bench_quickstop [--config YAML] [--runs 5] [--how inject|sigkill] [--set KEY=JSON ...] [--json]

Each run is `hil run CONFIG --mode realtime` (default examples/faults/firmware_dies.yaml; through the
launcher's API, so `--set` overrides apply: e.g. --set faults.watchdogs.sync_watchdog_periods=5). --how inject: the config's
`kill` injection (the firmware SIGKILLs itself at its at_s); --how sigkill: no injection, this process
SIGKILLs the firmware child of the launcher (found in /proc) once the plant has sampled `--kill-after-s`
of run time. Measured from the plant's own log (it saves it when the supervisor stops it, after the
drives' watchdog time): the plant time of the last SYNC it sampled, and the instant from which it
applied zero torque on every joint to the end of its log, and each drive's first EMCY after the last SYNC
(its drive_emcy event in the trace). A run whose drives faulted before the kill (a watchdog tripped by a stall of a
loaded machine: a false trip) is counted as such and left out of the latencies.

Prints one line per run and p50 / max of the latency; --json prints one JSON document instead.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hil import config, results
from hil.runtime import launcher

from .bench_rss import children

EXAMPLE = "examples/faults/firmware_dies.yaml"


def zero_from(P) -> int | None:
    """The plant time from which every joint's applied torque is zero to the end of the log, or None."""
    u = np.asarray(P.u)
    nonzero = np.nonzero(np.any(u != 0.0, axis=1))[0]
    if not nonzero.size or nonzero[-1] + 1 >= u.shape[0]:
        return None
    return int(P.t_ns[nonzero[-1]])  # the truth at t[i] is the torque of the step ending at t[i]


def _killer(stop: threading.Event, out: Path, after_ns: int, period_ns: int, done: dict) -> None:
    """SIGKILL the launcher's firmware child once the plant's spool shows `after_ns` of run time."""
    pid = None
    while not stop.is_set():
        kids = {role: p for p, role in children(os.getpid()).items()}
        pid = kids.get("firmware", pid)
        if pid is not None and _plant_time_ns(out) >= after_ns:
            os.kill(pid, signal.SIGKILL)
            done["killed_pid"] = pid
            return
        stop.wait(period_ns * 1e-9 * 20)


def _plant_time_ns(out: Path) -> int:
    """How far the plant's live spool got (its chunk files' t_ns), 0 before the first flush."""
    try:
        arrays = results.read_spool(out / "plant.log.d", "PlantLog")
    except Exception:  # noqa: BLE001 - not there yet / being written
        return 0
    t = arrays.get("t_ns")
    return int(t[-1]) if t is not None and len(t) else 0


def one_run(cfg, how: str, kill_after_s: float, out: Path) -> dict:
    stop = threading.Event()
    done: dict = {}
    if how == "sigkill":
        th = threading.Thread(target=_killer, args=(stop, out, round(kill_after_s * 1e9), cfg.lower_period_ns, done),
                              daemon=True)  # fmt: skip
        th.start()
    failure = None
    t0 = time.monotonic()
    try:
        launcher.run(cfg, "realtime", "local", out)
    except launcher.ChildFailed as e:
        failure = str(e)
    finally:
        stop.set()
    wall = time.monotonic() - t0
    P = results.load(out / "plant.log.npz", results.PlantLog)
    last_sync, emcy = sync_and_emcys(out / "trace.mcap", cfg, P)
    zero = zero_from(P)
    killed_by_signal = failure is not None and "killed by SIGKILL" in failure
    row = {"failure": failure, "wall_s": round(wall, 2), "last_sync_s": None if last_sync is None else last_sync * 1e-9,
           "killed": killed_by_signal, "every_drive_emcy": len(emcy) == cfg.n,
           "emcy_codes": {n: f"0x{c:04X}" for n, (_t, c) in emcy.items()}}  # fmt: skip
    if killed_by_signal and last_sync is not None and zero is not None:
        row["latency_ns"] = zero - last_sync
        row["latency_periods"] = (zero - last_sync) / cfg.lower_period_ns
        if row["every_drive_emcy"]:
            row["emcy_latency_ns"] = max(t for t, _c in emcy.values()) - last_sync
    else:
        row["false_trip_or_other"] = True
    return row


def sync_and_emcys(trace: Path, cfg, P) -> tuple[int | None, dict[int, tuple[int, int]]]:
    """On the plant's time base (CLOCK_MONOTONIC minus the run's origin, which the firmware's TIME frame
    carries): the last SYNC the plant received (its log's sync_rx_mono), and per drive its first EMCY at or
    after it (the plant's drive_emcy events: time, code). Not the frames' stamps: the local bus stamps a
    frame when the reader takes it, and a recorder behind on a loaded machine takes them late, in batches."""
    import can

    from hil.protocol.from_config import layout_of
    from hil.recording import schemas as sc
    from hil.recording.reader import read_trace

    tr = read_trace(trace, {sc.FRAMES, sc.EVENT})
    lay = layout_of(cfg)
    start = next((lay.decode(can.Message(arbitration_id=0x100, data=base64.b64decode(p["data"]), is_extended_id=False)).values["t_ns"]
                  for _t, p in tr.topic(sc.FRAMES) if p["id"] == 0x100 and not p["is_extended"]), None)  # fmt: skip
    if start is None or not len(P.sync_rx_mono):
        return None, {}
    last = int(P.sync_rx_mono[-1]) - start
    emcy: dict[int, tuple[int, int]] = {}
    for t, e in tr.topic(sc.EVENT):
        if e.get("kind") == "drive_emcy" and t >= last and e["node"] not in emcy:
            emcy[e["node"]] = (t, e["error_code"])
    return last, emcy


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.bench_quickstop", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=EXAMPLE, help=f"a config with drives (default {EXAMPLE})")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--how", choices=("inject", "sigkill"), default="inject")
    ap.add_argument("--kill-after-s", type=float, default=0.5, help="sigkill: after this much plant time")
    ap.add_argument("--duration-s", type=float, default=1.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="a config override")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    overrides = {"duration_s": a.duration_s}
    for kv in a.set:
        k, _, v = kv.partition("=")
        overrides[k] = json.loads(v)
    if a.how == "sigkill":
        overrides["faults.inject"] = []
    cfg = config.load(a.config).with_overrides(overrides)
    rows = []
    for i in range(a.runs):
        with tempfile.TemporaryDirectory(prefix="hil-qs-") as d:
            row = one_run(cfg, a.how, a.kill_after_s, Path(d) / "out")
        rows.append(row)
        if not a.json:
            lat = f"{row['latency_ns'] / 1e6:.3f} ms ({row['latency_periods']:.2f} T)" if "latency_ns" in row else "-"
            if "emcy_latency_ns" in row:
                lat += f", last EMCY after {row['emcy_latency_ns'] / 1e6:.3f} ms"
            print(f"run {i}: last SYNC {row['last_sync_s']} s, torque zero after {lat}, every drive EMCY "
                  f"{row['every_drive_emcy']}; {row['failure']}", file=sys.stderr, flush=True)  # fmt: skip
    lats = [r["latency_ns"] for r in rows if "latency_ns" in r]
    summary = {"how": a.how, "overrides": overrides, "runs": len(rows), "measured": len(lats),
               "false_trips_or_other": len(rows) - len(lats), "load_avg": os.getloadavg(),
               "p50_ms": float(np.median(lats)) / 1e6 if lats else None, "max_ms": max(lats) / 1e6 if lats else None,
               "period_ms": cfg.lower_period_ns / 1e6, "rows": rows}  # fmt: skip
    if a.json:
        print(json.dumps(summary))
    else:
        print(f"{a.how}: {len(lats)} of {len(rows)} runs measured: last SYNC -> every drive's torque zero p50 "
              f"{summary['p50_ms']} ms, max {summary['max_ms']} ms (T = {summary['period_ms']} ms); load average "
              f"{summary['load_avg'][0]:.1f}", file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
