"""`hil run`: start the bus hub when needed, the plant and the firmware as separate OS processes,
wait for the configured duration, stop everything cleanly (SIGINT included), then write and print
the same summary.json as `hil simulate` plus timing statistics.

Start-up uses explicit handshakes, never sleeps: each child writes one byte on a pipe once its bus
is open, and the firmware waits for every drive's heartbeat before its first SYNC.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .. import compose
from ..config import RunConfig
from ..errors import HilError
from ..simulate import summary_of, timeseries, write_outputs
from . import common


def resolve_transport(transport: str, cfg: RunConfig) -> tuple[str, str, str]:
    """(transport, channel, why): `config` means bus.transport of the config."""
    from ..transports import TransportError
    from ..transports.select import resolve

    t = cfg.bus["transport"] if transport == "config" else transport
    try:
        c = resolve(t, cfg.bus["channel"])
    except TransportError as e:
        raise HilError(str(e)) from None
    return c.transport, c.channel, c.reason


def _percentiles_us(values) -> dict[str, Any]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"count": 0, "p50_us": None, "p99_us": None, "max_us": None}
    return {"count": int(a.size), "p50_us": float(np.percentile(a, 50)) / 1e3,
            "p99_us": float(np.percentile(a, 99)) / 1e3, "max_us": float(a.max()) / 1e3}  # fmt: skip


class FrameCounter(threading.Thread):
    """A listener node in the launcher process: frames per COB-ID and arrival times (not in any loop)."""

    def __init__(self, bus) -> None:
        super().__init__(daemon=True)
        self.bus = bus
        self.counts: collections.Counter[int] = collections.Counter()
        self.stop_flag = False

    def run(self) -> None:
        while not self.stop_flag:
            msg = self.bus.recv(0.2)
            if msg is not None:
                self.counts[msg.arbitration_id] += 1


def _spawn(role: str, cfg: RunConfig, transport: str, channel: str, mode: str, out: Path,
           cpu: int | None, fifo: int | None, children: list) -> subprocess.Popen:  # fmt: skip
    r, w = os.pipe()
    cmd = [sys.executable, "-m", "hil", role, cfg.path, "--transport", transport, "--channel", channel,
           "--mode", mode, "--out", str(out), "--ready-fd", str(w)]  # fmt: skip
    if cpu is not None:
        cmd += ["--cpu", str(cpu)]
    if fifo is not None and mode == "realtime":
        cmd += ["--fifo", str(fifo)]
    # one BLAS thread: the nodes do tiny linear algebra, and extra spinning threads only steal the CPU
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    p = subprocess.Popen(cmd, pass_fds=(w,), stdin=subprocess.DEVNULL, start_new_session=True, env=env)
    children.append(p)  # before waiting: a Ctrl-C during start-up must stop it too
    os.close(w)
    with os.fdopen(r, "rb") as f:
        ok = f.read(1)
    if ok != b"R":
        p.wait(timeout=30)
        raise HilError(f"the {role} process exited during start-up (status {p.returncode}); see its message above")
    return p


def run(cfg: RunConfig, mode: str, transport: str, out: Path) -> dict[str, Any]:
    design = compose.design_of(cfg)  # input errors surface here, before any process starts
    transport, channel, why = resolve_transport(transport, cfg)
    layout = common.layout_of(cfg)
    load = _bus_load(cfg, layout, mode)
    print(f"hil: transport {transport} channel {channel} ({why}); layout {layout.name}; {load['headline']}", flush=True)
    if not load["fits"]:
        print(f"hil: warning: {load['advice']}", file=sys.stderr, flush=True)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("plant.pkl", "firmware.pkl"):
        (out / stale).unlink(missing_ok=True)
    if transport == "virtual":
        return _run_in_process(cfg, design, mode, channel, out, layout, load)

    hub = None
    rec = None
    children: list[subprocess.Popen] = []
    counter = None
    interrupted = False
    cpus = cfg.raw["run"]["cpus"] or _default_cpus()
    fifo = cfg.raw["run"]["fifo_priority"]
    try:
        if transport == "local":
            from ..transports import hub_running
            from ..transports.localbus import HubProcess

            if not hub_running(channel):
                hub = HubProcess(channel)
                hub.start()
                if mode == "realtime" and fifo and hub.pid:
                    _fifo(hub.pid, max(1, fifo - 10))  # below the nodes, above ordinary load
        from ..recording import BusRunRecording

        # the recorder is a node of its own (its MCAP chunk flushes never touch a control loop);
        # started before the nodes so the trace holds every frame, heartbeats included
        if cfg.raw["run"]["trace"]:
            rec = BusRunRecording.start(out, cfg, transport=transport, channel=channel, mode=mode)
            if mode == "realtime" and fifo:
                # a listener that falls behind stalls a lossless bus: let it drain promptly, below the hub
                _fifo(rec.proc.proc.pid, max(1, fifo - 20))
        listen = common.open_bus(transport, channel, cfg, fd=layout.name == "fd")
        counter = FrameCounter(listen)
        counter.start()
        plant = _spawn("plant", cfg, transport, channel, mode, out, cpus[0], fifo, children)
        fw = _spawn("firmware", cfg, transport, channel, mode, out, cpus[1], fifo, children)
        budget = None if mode == "lockstep" else cfg.duration_ns * 1e-9 + 60.0
        t0 = time.monotonic()
        while fw.poll() is None:
            if budget is not None and time.monotonic() - t0 > budget:
                raise HilError("the firmware did not finish in time")
            time.sleep(0.05)
        if fw.returncode != 0:
            plant.send_signal(signal.SIGTERM)  # the firmware failed: its message says why
        try:
            plant.wait(timeout=60)
        except subprocess.TimeoutExpired:
            raise HilError("the plant did not stop within 60 s after the firmware finished") from None
    except KeyboardInterrupt:
        interrupted = True
        for p in children:
            if p.poll() is None:
                # SIGTERM, not SIGINT: the nodes treat both alike, and a child still starting
                # Python dies quietly on SIGTERM instead of printing a fatal import error
                p.send_signal(signal.SIGTERM)
        for p in children:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    finally:
        for p in children:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
        if rec is not None and any(p.returncode not in (0, None) for p in children) and not interrupted:
            rec.stop()  # a node failed: finalize what was recorded
            rec = None
        if counter is not None:
            counter.stop_flag = True
            counter.join(timeout=2)
            counter.bus.shutdown()
        if sys.exc_info()[0] is not None:  # start-up or run failure: tear down the rest now
            if rec is not None:
                rec.stop()
                rec = None
            if hub is not None:
                hub.stop()
                hub = None
    for role, p in zip(("plant", "firmware"), children):
        if p.returncode not in (0, None) and not interrupted:
            if hub is not None:
                hub.stop()
            raise HilError(f"the {role} process failed (exit status {p.returncode}); see its message above")
    if interrupted and not ((out / "plant.pkl").exists() and (out / "firmware.pkl").exists()):
        if rec is not None:
            rec.stop()
        if hub is not None:
            hub.stop()
        raise Interrupted("interrupted before the run started: nothing to summarize")
    try:
        summary, ts, P, F = collect(cfg, design, out, mode, transport, channel, layout, load,
                                    counter.counts if counter else {}, interrupted)  # fmt: skip
        if rec is not None:
            if mode == "realtime":
                rec.finish(ts, summary, timing=timing_rows(cfg, P, F))  # trace t = 0 is the run start
            else:
                rec.finish(ts, summary)
            rec = None
    finally:
        if rec is not None:
            rec.stop()
        if hub is not None:
            hub.stop()  # last: the recorder is still a node of this bus until it finishes
    return summary


class Interrupted(HilError):
    exit_status = 130


def _run_in_process(cfg, design, mode: str, channel: str, out: Path, layout, load) -> dict[str, Any]:
    """python-can `virtual` reaches only buses of the same process: the plant, the firmware and the
    recorder run as threads here (same node code, same frames; one GIL, so real time is only indicative)."""
    import tempfile

    import can

    from ..recording.from_run import send_run_channels
    from ..recording.recorder import Recorder
    from ..recording.side import SideChannel
    from .firmware_node import FirmwareNode
    from .plant_node import PlantNode

    def bus():
        return can.Bus(interface="virtual", channel=channel, **cfg.bus["options"])

    buses = [bus() for _ in range(4)]
    counter = FrameCounter(buses[3])
    counter.start()
    work = Path(tempfile.mkdtemp(prefix="hil-vrun-"))
    rec = rec_thread = None
    if cfg.raw["run"]["trace"]:
        rec = Recorder(out / "trace.mcap", bus=buses[2], side_path=str(work / "side.sock"), cfg=cfg,
                       clock="virtual" if mode == "lockstep" else "time_origin", mode=mode)  # fmt: skip
        rec.start()
        rec_thread = threading.Thread(target=rec.run, name="recorder", daemon=True)
        rec_thread.start()
    plant = PlantNode(cfg, buses[0], mode, out)
    fw = FirmwareNode(cfg, buses[1], mode, out)
    plant_thread = threading.Thread(target=plant.run, name="plant", daemon=True)
    plant_thread.start()
    interrupted = False
    try:
        fw.run()
    except KeyboardInterrupt:
        interrupted = True
        plant.interrupted = True
    finally:
        if interrupted:
            fw.stop_plant()
        fw.save()
        # the plant stops on the NMT stop, after the frames before it: stopping it from here
        # could drop the last command (a race the bit-identity test caught)
        plant_thread.join(timeout=60)
        if plant_thread.is_alive():
            plant.stopped = True
            plant_thread.join(timeout=10)
        counter.stop_flag = True
        counter.join(timeout=2)
    try:
        summary, ts, P, F = collect(cfg, design, out, mode, "virtual", channel, layout, load, counter.counts, interrupted)
        if rec is not None:
            with SideChannel(str(work / "side.sock"), "launcher", blocking=True) as side:
                send_run_channels(side, cfg, ts, summary, timing=timing_rows(cfg, P, F) if mode == "realtime" else None)
    finally:
        if rec is not None:
            rec.request_stop()
            rec_thread.join(timeout=60)
        for b in buses:
            b.shutdown()
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return summary


def _fifo(pid: int, prio: int) -> None:
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(prio))
    except (PermissionError, OSError) as e:
        print(f"hil: warning: bus hub stays at normal priority ({e.strerror})", file=sys.stderr)


def _default_cpus() -> list[int | None]:
    try:
        from ..rt import pick_cpus

        cpus = pick_cpus(2)
        return [cpus[0], cpus[1]] if len(cpus) >= 2 else [None, None]
    except Exception:  # noqa: BLE001 - placement is best effort
        avail = sorted(os.sched_getaffinity(0))
        return [avail[0], avail[1]] if len(avail) >= 2 else [None, None]


def _bus_load(cfg: RunConfig, layout, mode: str) -> dict[str, Any]:
    from ..protocol import busload

    bl = busload.bus_load(layout, cfg.lower_period_ns, cfg.bus["bitrate"], cfg.bus["data_bitrate"],
                          time_frame=mode == "lockstep")  # fmt: skip
    alts = busload.compare(cfg.n, cfg.lower_period_ns, cfg.bus["bitrate"], cfg.bus["data_bitrate"],
                           max_counts=common.max_counts(cfg), time_frame=mode == "lockstep")  # fmt: skip
    return {"layout": layout.name, "headline": bl.headline(), "fits": bool(bl.fits), "advice": busload.advise(bl, alts),
            "load_percent": float(bl.load) * 100.0 if hasattr(bl, "load") else None}  # fmt: skip


def collect(cfg, design, out: Path, mode, transport, channel, layout, load, counts, interrupted) -> dict[str, Any]:
    pf, ff = out / "plant.pkl", out / "firmware.pkl"
    if not pf.exists() or not ff.exists():
        raise HilError(f"no results in {out}: a node did not save its logs")
    P, F = common.load(pf), common.load(ff)
    tr = P["truth"]
    plant = SimpleNamespace(truth=SimpleNamespace(**tr))
    fw = SimpleNamespace(log_t=F["log_t"], log_pos=F["log_pos"], log_vel=F["log_vel"], log_cmd=F["log_cmd"],
                         log_telemetry=F["log_telemetry"])  # fmt: skip
    ts = timeseries(cfg, plant, fw)
    # an interrupted run is summarized over what ran (the plant stops where it was)
    ran_ns = int(tr["t_ns"][-1]) if interrupted and tr["t_ns"] else None
    summary = summary_of(cfg, ts, design, fw, ran_ns)
    summary["run"] = {"mode": mode, "transport": transport, "channel": channel, "interrupted": interrupted,
                      "ticks_planned": F["ticks_planned"], "ticks_executed": len(F["tick_k"])}  # fmt: skip
    summary["timing"] = timing(cfg, P, F)
    summary["bus"] = {**load, "frames_per_id": {f"0x{k:03X}": v for k, v in sorted(counts.items())}}
    write_outputs(out, cfg, ts, summary, "npz")
    return summary, ts, P, F


def _latency_by_tick(P, F) -> dict[int, int]:
    """tick k -> SYNC sent (firmware) to torque applied (plant), ns, on the shared CLOCK_MONOTONIC."""
    tx = np.asarray(F["sync_tx_mono"], dtype=np.int64)
    rx = np.asarray(P["sync_rx_mono"], dtype=np.int64)
    ap = np.asarray(P["apply_mono"], dtype=np.int64)
    ks = F["tick_k"]
    out: dict[int, int] = {}
    if tx.size and rx.size and ap.size:
        idx = np.searchsorted(rx, ap, side="right") - 1
        for a, i in zip(ap.tolist(), idx.tolist()):
            if 0 <= i < tx.size:
                out[ks[i]] = a - int(tx[i])
    return out


def timing_rows(cfg, P, F) -> list[dict[str, Any]]:
    """One row per executed lower-loop tick for the trace's /timing channel."""
    T = cfg.lower_period_ns
    comp = dict(zip(F["computed_k"], F["compute_lower_ns"]))
    lat = _latency_by_tick(P, F)
    rows, prev = [], -1
    for k, late in zip(F["tick_k"], F["lateness_ns"]):
        row = {"t_ns": k * T, "k": k, "lateness_ns": late, "overrun": k - prev - 1}
        if k in comp:
            row["compute_ns"] = comp[k]
        if k in lat:
            row["latency_ns"] = lat[k]
        rows.append(row)
        prev = k
    return rows


def timing(cfg, P, F) -> dict[str, Any]:
    ratio = cfg.upper_ratio
    k = np.asarray(F["tick_k"], dtype=np.int64)
    lat = np.asarray(F["lateness_ns"], dtype=np.int64)
    out: dict[str, Any] = {
        "lower": {"lateness": _percentiles_us(lat), "computation": _percentiles_us(F["compute_lower_ns"]),
                  "overruns": int(F["overruns"]), "missed_feedback": int(F["missed_feedback"]),
                  "stale_feedback_discarded": int(F.get("stale_feedback", 0))},  # fmt: skip
    }
    if ratio > 1:
        up = lat[(k % ratio) == 0] if lat.size == k.size else lat[:0]
        out["upper"] = {"lateness": _percentiles_us(up), "computation": _percentiles_us(F["compute_upper_ns"]),
                        "overruns": int(np.count_nonzero(np.diff(k // ratio) > 1)) if k.size > 1 else 0}  # fmt: skip
    else:
        out["lower"]["computation_including_upper_part"] = True
    # sensor-to-actuation latency: SYNC sent (firmware clock) -> torque applied (plant), same CLOCK_MONOTONIC
    tx = np.asarray(F["sync_tx_mono"], dtype=np.int64)
    rx = np.asarray(P["sync_rx_mono"], dtype=np.int64)
    ap = np.asarray(P["apply_mono"], dtype=np.int64)
    if tx.size and rx.size and ap.size:
        idx = np.searchsorted(rx, ap, side="right") - 1
        ok = (idx >= 0) & (idx < tx.size)
        out["sensor_to_actuation"] = _percentiles_us(ap[ok] - tx[idx[ok]])
    else:
        out["sensor_to_actuation"] = _percentiles_us([])
    out["note"] = ("lateness: wake-up minus absolute deadline (real time only); computation: update time per loop; "
                   "sensor_to_actuation: SYNC sent -> torque applied in the plant (wall clock, both modes)")  # fmt: skip
    return out


def print_timing(summary: dict) -> str:
    lines = []
    t = summary.get("timing", {})
    for loop in ("upper", "lower"):
        if loop not in t:
            continue
        d = t[loop]
        la, co = d["lateness"], d["computation"]
        lines.append(f"  {loop:5s} loop: lateness p50/p99/max {_f(la['p50_us'])}/{_f(la['p99_us'])}/{_f(la['max_us'])} us, "
                     f"computation p50/p99/max {_f(co['p50_us'])}/{_f(co['p99_us'])}/{_f(co['max_us'])} us, "
                     f"overruns {d['overruns']}" + (f", feedback timeouts {d['missed_feedback']}"
                                                    if d.get("missed_feedback") else ""))  # fmt: skip
    s = t.get("sensor_to_actuation")
    if s:
        lines.append(f"  sensor->actuation: p50/p99/max {_f(s['p50_us'])}/{_f(s['p99_us'])}/{_f(s['max_us'])} us")
    b = summary.get("bus", {})
    if b:
        lines.append(f"  bus: {b.get('headline')}")
        lines.append("  frames per id: " + ", ".join(f"{k}:{v}" for k, v in b.get("frames_per_id", {}).items()))
    return "\n".join(lines)


def _f(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def dumps(summary: dict) -> str:
    return json.dumps(summary, indent=2)
