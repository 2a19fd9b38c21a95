"""`hil simulate`: plant and firmware in one process on a virtual clock.

Exact multirate sample instants (integer ns); the two sides exchange only the integers the bus
frames carry (encoder increments, increments/s, torque counts), so a lockstep run over a bus must
reproduce this run bit for bit. The tick is `hil.schedule`'s: the plant samples at SYNC, the firmware
computes, the command is released at t_k + computation delay and actuated on receipt or at the next
SYNC; time comes from a virtual ticker, values travel by direct calls.
"""

from __future__ import annotations

import gc
from pathlib import Path
from typing import Any

from . import compose
from .config import RunConfig
from .nodes import FirmwareCore, GroundTruth, PlantCore
from .results import FirmwareLog, PlantLog, finalize, summary_of, timeseries, write_outputs
from .runtime.clock import VirtualTicker
from .schedule import Schedule, Timeline
from .schemes import Design


class Progress:
    """A light progress line on a stream (stderr) at most every `every_s` seconds of wall time:
    `hil simulate: 41 % (2.46 of 6 s simulated, 4.1 s elapsed, about 5.9 s left)`. `clock` is injectable
    (tests); the check costs one clock read every `stride` ticks."""

    def __init__(self, stream, every_s: float = 3.0, clock=None, stride: int = 256) -> None:
        import time

        self.stream = stream
        self.every_s = every_s
        self.clock = clock or time.monotonic
        self.stride = max(1, int(stride))
        self.t0 = self.clock()
        self.last = self.t0
        self.lines = 0

    def __call__(self, done: int, total: int, t_ns: int, duration_ns: int) -> None:
        if done % self.stride:
            return
        now = self.clock()
        if now - self.last < self.every_s:
            return
        self.last = now
        frac = done / total if total else 1.0
        elapsed = now - self.t0
        left = elapsed * (1.0 - frac) / frac if frac > 0 else float("nan")
        print(f"hil simulate: {100.0 * frac:.0f} % ({t_ns * 1e-9:.6g} of {duration_ns * 1e-9:g} s simulated, "
              f"{elapsed:.1f} s elapsed, about {left:.1f} s left)", file=self.stream, flush=True)  # fmt: skip
        self.lines += 1


def run_virtual(cfg: RunConfig, design: Design | None = None, progress=None) -> tuple[PlantCore, FirmwareCore, Design]:
    """progress: None, or called as progress(ticks done, ticks, t_ns, duration_ns) after every tick."""
    if cfg.faults.inject:
        from .errors import ConfigError

        raise ConfigError(f"{cfg.path}: faults.inject: injected faults act on bus frames and nodes; run them with "
                          f"`hil run --mode lockstep` (exact) or --mode realtime (hil simulate has no bus)")  # fmt: skip
    design = design or compose.design_of(cfg)
    plant = compose.plant_of(cfg, GroundTruth(cfg.plant.record_decimation))
    fw = compose.firmware_of(cfg, design)
    sched = Schedule.of(cfg)
    n_ticks = sched.n_ticks
    if sched.is_identity:
        # the identity schedule: sample_instant(k) is the ticker's own nominal deadline k * period (no policy
        # to map it) and release_instant(k, t) is t + a constant delay; the per-tick calls are bound once
        ticker = VirtualTicker(sched.period_ns)
        delay = sched.release_delay_ns
        next_tick, on_sync, compute, on_command = ticker.next, plant.on_sync, fw.compute, plant.on_command
        for i in range(n_ticks):
            k, t, _woke = next_tick()
            pos, vel = on_sync(t)
            cmd = compute(k, t, pos, vel)  # fw.step without the clock reads (virtual time)
            on_command(t + delay, cmd)
            if progress is not None:
                progress(i + 1, n_ticks, t, cfg.duration_ns)
    else:
        timeline = run_timeline(sched, cfg, plant, fw)
        fw.timeline = timeline  # logs_of() reads it
    plant.finish(cfg.duration_ns)
    return plant, fw, design


def run_timeline(sched: Schedule, cfg: RunConfig, plant: PlantCore, fw: FirmwareCore) -> Timeline:
    """The tick with the timing models (`hil.schedule.Timeline`), by direct calls."""
    from .protocol.from_config import layout_of

    timeline = Timeline(sched, layout_of(cfg))
    timeline.run(lambda k, t: plant.on_sync(t), fw.compute,
                 lambda k, t, counts: plant.on_command(t, counts))  # fmt: skip
    return timeline


def logs_of(plant: PlantCore, fw: FirmwareCore, n_ticks: int) -> tuple[PlantLog, FirmwareLog]:
    tl = getattr(fw, "timeline", None)
    if tl is None:
        return PlantLog.of(plant.truth), FirmwareLog.of(fw, ticks_planned=n_ticks)
    t = tl.summary()
    return PlantLog.of(plant.truth), FirmwareLog.of(
        fw, ticks_planned=n_ticks, overruns=t["lower"]["overruns"], missed_feedback=t["lower"]["missed_feedback"],
        stale_feedback=t["lower"]["stale_feedback_discarded"], schedule=tl.records.arrays(), timing_model=tl.facts())  # fmt: skip


def simulate(cfg: RunConfig, out_dir: Path | None, fmt: str = "npz", *, design: Design | None = None,
             progress=None) -> tuple[dict[str, Any], list[Path]]:  # fmt: skip
    # nothing on this path makes reference cycles worth collecting; a full collection over the growing
    # logs costs 44 ms (ch6_case_ii) to 174 ms (ch5_fig5_4) each time (tools/bench)
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        return _simulate(cfg, out_dir, fmt, design, progress)
    finally:
        if was_enabled:
            gc.enable()


def _simulate(cfg: RunConfig, out_dir: Path | None, fmt: str, design: Design | None,
              progress) -> tuple[dict[str, Any], list[Path]]:  # fmt: skip
    plant, fw, design = run_virtual(cfg, design, progress)
    P, F = logs_of(plant, fw, cfg.ticks)
    ts = timeseries(cfg, P, F)
    s = summary_of(cfg, ts, design, F)
    if F.timing_model:  # the modelled timing, under the keys bus runs use (the verdict reads them)
        s["timing"] = F.timing_model["timing"]
        s["run"] = {"mode": "simulate", "ticks_executed": cfg.ticks}
    summary = finalize(s, cfg)
    written = write_outputs(out_dir, cfg, ts, summary, fmt) if out_dir is not None else []
    if out_dir is not None and cfg.run.trace:  # run.trace: false / `hil simulate --no-trace`: no trace.mcap
        from .recording import record_simulation

        written.append(record_simulation(out_dir, cfg, ts, summary))  # out_dir/trace.mcap
    return summary, written
