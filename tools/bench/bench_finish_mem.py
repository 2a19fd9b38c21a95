"""Memory of `hil run`'s end of run, offline: the launcher's work after the nodes stopped, replayed on a run dir.

    python -m tools.bench.bench_finish_mem RUN_DIR [--json] [--no-tracemalloc] [--top 12]

RUN_DIR is the output directory of a real-time (or lockstep) `hil run` (plant.log.npz / firmware.log.npz
and their spools *.log.d, config.resolved.yaml, design.json, summary.json). This does what
`hil.runtime.launcher.Supervisor._finish` does after the nodes ended, in the same order and with the same
public functions, without the processes:

    load     hil.results.load of both footers (their spools read back)
    collect  hil.runtime.launcher.collect: time series, summary, timing, timeseries.npz + summary.json
             (written into a scratch directory, never into RUN_DIR)
    events   hil.results.anomaly_events
    instants hil.runtime.report.plant_instant_columns (real time: /plant/instants; lazy, so its cost
             lands in finish; an older tree's plant_instant_messages)
    finish   BusRunRecording.finish(ts, summary, live=True, messages=instants, events=...): the summary,
             instants and events serialized to a side-channel socket of this process whose reader hashes
             what arrives (no recorder, nothing written)

Per step: the tracemalloc peak above what was traced when the step began (numpy's buffers are traced),
what the step left live, and the wall time; overall: the tracemalloc peak and the growth of ru_maxrss
from before the load (the RSS includes tracemalloc's own bookkeeping: --no-tracemalloc measures the RSS
alone). The allocation sites (`statistics("lineno")`) of a snapshot taken by a sampling thread near the
overall peak (whenever traced memory reached a new high by 5 %) say what the peak is made of.

Digests of what the end of run produces, to check that a change keeps every output byte: each
timeseries.npz array (dtype, shape, bytes), summary.json, the trace messages sent (topic, log time,
JSON as the recorder encodes them, in order) and the raw side-channel datagrams. Run it before and after
a change on the same RUN_DIR and compare the `digests` (--json).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import resource
import shutil
import socket
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from hil import compose, config, results
from hil.recording import schemas as sc
from hil.recording.bus_run import BusRunRecording
from hil.recording.side import column_rows, decode_datagram
from hil.recording.writer import encode_json, encode_json_rows
from hil.runtime import common, report
from hil.runtime.launcher import collect

MIB = 1024 * 1024


class _Receiver(threading.Thread):
    """The recorder's end of the side channel, hashing instead of writing."""

    def __init__(self, path: str) -> None:
        super().__init__(daemon=True, name="side-receiver")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.raw = hashlib.sha256()
        self.msgs = hashlib.sha256()
        self.messages: dict[str, int] = {}
        self.datagrams = 0
        self.buf = bytearray(1 << 22)  # allocated before the measurement: a recv(n) would allocate n bytes each time

    def _msg(self, topic: str, t: int, js: bytes) -> None:
        self.msgs.update(f"{topic}\0{int(t)}\0".encode() + js + b"\n")
        self.messages[topic] = self.messages.get(topic, 0) + 1

    def run(self) -> None:
        while True:
            data = bytes(memoryview(self.buf)[: self.sock.recv_into(self.buf)])
            kind, content = decode_datagram(data)
            if kind == "S":
                return
            self.datagrams += 1
            self.raw.update(len(data).to_bytes(8, "little") + data)
            if kind != "B":
                continue
            for rec in content:
                if len(rec) == 4:
                    topic, times, names, cols = rec
                    for t, js in zip(times, encode_json_rows(column_rows(times, names, cols))):
                        self._msg(topic, t, js)
                else:
                    topic, t, payload = rec
                    self._msg(topic, t, encode_json(payload))


class _Sampler(threading.Thread):
    """A tracemalloc snapshot whenever traced memory reached a new high (by 5 %): the sites near the peak."""

    def __init__(self, meter: _Meter) -> None:
        super().__init__(daemon=True, name="peak-sampler")
        self.meter = meter
        self.best = 0
        self.snapshot: tracemalloc.Snapshot | None = None
        self.step = ""
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(0.01):
            cur = tracemalloc.get_traced_memory()[0]
            if cur > self.best * 1.05 and cur > 16 * MIB:
                self.best = cur
                self.snapshot = tracemalloc.take_snapshot()
                self.step = self.meter.current


class _Meter:
    """Per step: the tracemalloc peak while it ran (nested steps: the parent's peak includes the child's)."""

    def __init__(self, traced: bool) -> None:
        self.traced = traced
        self.steps: list[dict[str, Any]] = []
        self.stack: list[dict[str, Any]] = []
        self.current = ""
        self.peak = 0

    @contextlib.contextmanager
    def step(self, name: str):
        parent = self.stack[-1] if self.stack else None
        me = {"name": name, "acc": 0, "t0": time.perf_counter()}
        row: dict[str, Any] = {"step": ("  " * len(self.stack)) + name}
        self.steps.append(row)
        if self.traced:
            cur, peak = tracemalloc.get_traced_memory()
            if parent is not None:
                parent["acc"] = max(parent["acc"], peak)
            me["base"] = cur
            tracemalloc.reset_peak()
        self.stack.append(me)
        outer, self.current = self.current, name
        try:
            yield
        finally:
            self.stack.pop()
            self.current = outer
            row["wall_s"] = round(time.perf_counter() - me["t0"], 3)
            if self.traced:
                cur, peak = tracemalloc.get_traced_memory()
                peak = max(peak, me["acc"])
                if parent is not None:
                    parent["acc"] = max(parent["acc"], peak)
                self.peak = max(self.peak, peak)
                row.update(peak_above_start_mib=round((peak - me["base"]) / MIB, 1), peak_traced_mib=round(peak / MIB, 1),
                           left_live_mib=round((cur - me["base"]) / MIB, 1))  # fmt: skip


@contextlib.contextmanager
def _metered(meter: _Meter, module, names: tuple[str, ...]):
    """module.NAME measured as a nested step wherever it is called through the module (as collect does)."""
    saved = {n: getattr(module, n) for n in names}

    def wrap(n, f):
        def inner(*a, **kw):
            with meter.step(n):
                return f(*a, **kw)

        return inner

    for n, f in saved.items():
        setattr(module, n, wrap(n, f))
    try:
        yield
    finally:
        for n, f in saved.items():
            setattr(module, n, f)


def _array_digest(a: np.ndarray) -> str:
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _log_nbytes(log) -> int:
    n = 0
    for v in vars(log).values():
        if isinstance(v, np.ndarray):
            n += v.nbytes
        elif isinstance(v, dict):
            n += sum(a.nbytes for a in v.values() if isinstance(a, np.ndarray))
    return n


# as the launcher: the instants as lazy column records where this tree has them (older: a list of messages)
if hasattr(report, "plant_instant_columns"):
    _instants, _INSTANTS_ARG = report.plant_instant_columns, "columns"
else:
    _instants, _INSTANTS_ARG = report.plant_instant_messages, "messages"


def measure(run_dir: Path, *, traced: bool = True, top: int = 12) -> dict[str, Any]:
    cfg = config.load(run_dir / "config.resolved.yaml")
    design = compose.load_design(cfg, run_dir / "design.json")
    prior = json.loads((run_dir / "summary.json").read_text())
    mode, run = prior["run"]["mode"], prior["run"]
    bus = prior["bus"]
    load = {k: v for k, v in bus.items() if k not in ("frames_per_id", "ignored_frames", "dropped_frames")}
    drops = {k: v for k, v in bus["dropped_frames"].items() if k not in ("plant", "firmware")}
    std = {"mode", "transport", "channel", "interrupted", "ticks_planned", "ticks_executed"}
    extra = {k: v for k, v in run.items() if k not in std}
    scratch = Path(tempfile.mkdtemp(prefix="hil-finish-mem-"))
    receiver = _Receiver(str(scratch / "side.sock"))
    receiver.start()

    meter = _Meter(traced)
    sampler = _Sampler(meter)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if traced:
        tracemalloc.start(1)
        sampler.start()
    with meter.step("load"):
        P = results.load(run_dir / common.PLANT_LOG, results.PlantLog)
        F = results.load(run_dir / common.FIRMWARE_LOG, results.FirmwareLog)
    logs_bytes = _log_nbytes(P) + _log_nbytes(F)
    with meter.step("collect"), _metered(meter, results, ("timeseries", "summary_of", "write_outputs")), \
            _metered(meter, report, ("timing",)):  # fmt: skip
        summary, ts = collect(cfg, design, scratch / "out", mode, run["transport"], run["channel"], load,
                              bus["frames_per_id"], P, F, stopped=bool(run["interrupted"]), run_extra=extra,
                              listener_drops=drops)  # fmt: skip
    with meter.step("events"):
        events = results.anomaly_events(P, F)
    with meter.step("instants"):
        instants = _instants(cfg, P, F) if mode == "realtime" else ()
    with meter.step("finish"):
        also = {sc.timing_topic("firmware")} if mode == "lockstep" and F.timing_model else set()
        rec = BusRunRecording(None, cfg, scratch, 0, scratch / "trace.mcap")
        rec.finish(ts, summary, events=events, live=True, also=also, **{_INSTANTS_ARG: instants})
    sampler.stop.set()
    if traced:
        sampler.join()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    stopper = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    stopper.sendto(b"S", str(scratch / "side.sock"))
    receiver.join(timeout=60)

    sites = []
    if traced and sampler.snapshot is not None:
        for s in sampler.snapshot.statistics("lineno")[:top]:
            f = s.traceback[0]
            sites.append({"site": f"{Path(f.filename).name}:{f.lineno}", "mib": round(s.size / MIB, 1), "blocks": s.count})
    if traced:
        tracemalloc.stop()
    with np.load(scratch / "out" / "timeseries.npz") as z:
        ts_digest = {k: _array_digest(z[k]) for k in sorted(z.files)}
    summary_text = (scratch / "out" / "summary.json").read_text()
    ticks = int(F.tick_k.size)
    peak = meter.peak
    out = {
        "run_dir": str(run_dir), "mode": mode, "ticks": ticks, "plant_rows": int(P.t_ns.size),
        "logs_mib": round(logs_bytes / MIB, 1), "logs_bytes_per_tick": round(logs_bytes / max(ticks, 1)),
        "tracemalloc": traced,
        "peak_traced_mib": round(peak / MIB, 1) if traced else None,
        "peak_traced_bytes_per_tick": round(peak / max(ticks, 1)) if traced else None,
        "peak_over_logs": round(peak / logs_bytes, 2) if traced and logs_bytes else None,
        "maxrss_growth_mib": round((rss1 - rss0) / 1024, 1),
        "steps": meter.steps, "peak_step": sampler.step, "peak_sites": sites,
        "messages_sent": receiver.messages, "datagrams": receiver.datagrams,
        "digests": {"timeseries": ts_digest, "summary_json": hashlib.sha256(summary_text.encode()).hexdigest()[:16],
                    "messages": receiver.msgs.hexdigest()[:16], "datagrams": receiver.raw.hexdigest()[:16]},
    }  # fmt: skip
    shutil.rmtree(scratch, ignore_errors=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-tracemalloc", action="store_true", help="RSS only (tracemalloc's bookkeeping inflates it)")
    ap.add_argument("--top", type=int, default=12)
    a = ap.parse_args(argv)
    r = measure(a.run_dir, traced=not a.no_tracemalloc, top=a.top)
    if a.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{r['run_dir']}: {r['mode']}, {r['ticks']} ticks, {r['plant_rows']} plant rows; logs {r['logs_mib']} MiB "
          f"({r['logs_bytes_per_tick']} B/tick)")  # fmt: skip
    if r["tracemalloc"]:
        print(f"peak traced {r['peak_traced_mib']} MiB ({r['peak_traced_bytes_per_tick']} B/tick, {r['peak_over_logs']}x "
              f"the logs), in step {r['peak_step']!r}")  # fmt: skip
    print(f"ru_maxrss growth {r['maxrss_growth_mib']} MiB" + (" (with tracemalloc's own)" if r["tracemalloc"] else ""))
    for s in r["steps"]:
        print("  " + ", ".join(f"{k} {v}" for k, v in s.items()))
    if r["peak_sites"]:
        print("near the peak:")
        for s in r["peak_sites"]:
            print(f"  {s['mib']:8.1f} MiB {s['blocks']:8d} blocks  {s['site']}")
    print("messages sent: " + ", ".join(f"{k} {v}" for k, v in r["messages_sent"].items()))
    print("digests: " + json.dumps(r["digests"]["timeseries"] | {k: v for k, v in r["digests"].items() if k != "timeseries"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
