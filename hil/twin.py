"""`hil twin RUN_DIR_OR_TRACE`: the timing twin of a real-time run, rerun in virtual time.

A real-time run's trace records, per lower-loop tick (/timing/firmware, streamed by the firmware, and
/plant/instants, written by the launcher at the end from `report.timing_rows`; older traces have both in
/timing/firmware):
the SYNC's wake-up lateness, whether the feedback set arrived in time (`missed_feedback`), and the
plant's own instants: the plant time it sampled that SYNC at (`sample_ns`: the frame's kernel arrival
time, which the real-time plant integrates to) and the plant time the tick's torque took effect
(`applied_ns`: the RPDO set's arrival, or the next SYNC in `next_sync` actuation), with their places in
the plant's sequence of events (`sample_seq`, `applied_seq`). Skipped ticks (overruns) have no row.

The twin makes the same calls into the same plant and firmware code (`PlantCore.on_sync` /
`on_command`, `FirmwareCore.step`) at those instants, in that order, on a virtual clock: the
measured timing, without the host. `--ideal` reruns the config with no timing effects (`hil
simulate`). Both runs are computed; the summary's `twin` section compares the real-time run, the
twin and the ideal run (max ||e||, max ||e'||, total variation of u) and says how much of the real
run's deviation from the ideal one the measured timing explains ((twin - ideal) / (real - ideal)).

What a twin cannot reproduce (and `twin.limits` measures where it can):
- anything the trace does not carry: a tick whose plant instants are missing (a frame lost on the
  way; the matching of samples to SYNCs and applications to computed ticks is by order and is
  refused when the counts disagree), and the firmware's real computation time (it only shifts when
  the RPDOs leave, which `applied_ns` already contains);
- the real plant integrated to `max(kernel arrival, its current time)`, and a frame processed late by
  a busy plant process acts at its arrival stamp, not when the process saw it: the twin inherits
  exactly these instants, so this is reproduced; what is not is how far they are from the instants a
  real drive would have used (`limits.apply_after_arrival_*`: the host's processing delay between
  the arrival stamp and the moment the plant acted, from the plant's wall-clock log);
- torque held across an interrupted run's end (the twin integrates to the recorded duration).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from . import compose
from . import config as cfgmod
from .errors import HilError
from .nodes import GroundTruth
from .results import FirmwareLog, PlantLog, finalize, summary_of, timeseries, write_outputs

TIMING_TOPIC = "/timing/firmware"
PLANT_INSTANTS = "/plant/instants"


@dataclasses.dataclass
class Recorded:
    """What the twin needs from a real-time run's trace."""

    trace: Path
    cfg: cfgmod.RunConfig
    rows: list[dict[str, Any]]
    summary: dict[str, Any]


def _trace_path(src: str | Path) -> Path:
    p = Path(src)
    if p.is_dir():
        p = p / "trace.mcap"
    if not p.is_file():
        raise HilError(f"{src}: no such trace (give a run directory with trace.mcap, or the trace file)")
    return p


def load_recorded(src: str | Path) -> Recorded:
    from .recording.reader import read_trace

    path = _trace_path(src)
    tr = read_trace(path, topics={TIMING_TOPIC, PLANT_INSTANTS, "/run/summary"})
    att = tr.attachments.get("config.resolved.yaml")
    if att is None:
        raise HilError(f"{path}: the trace has no config.resolved.yaml attachment")
    cfg = cfgmod.from_mapping(yaml.safe_load(att.data.decode()), str(path), base_dir=path.parent)
    mode = tr.metadata.get("run", {}).get("mode")
    if mode != "realtime":
        raise HilError(f"{path}: a {mode or 'unknown'} run; hil twin reruns real-time runs (a virtual-time run is "
                       f"its own twin)")  # fmt: skip
    # a bus run's nodes stream /timing/firmware live without the plant's instants; the launcher adds them per
    # tick as /plant/instants at the end (older traces have them in /timing/firmware's rows)
    rows = [dict(p) for _t, p in tr.topic(TIMING_TOPIC)]
    instants = {int(p["k"]): p for _t, p in tr.topic(PLANT_INSTANTS)}
    for r in rows:
        r.update(instants.get(int(r["k"]), {}))
    if not rows or not any("sample_ns" in r for r in rows):
        raise HilError(f"{path}: no plant instants (sample_ns / applied_ns) in {PLANT_INSTANTS} or {TIMING_TOPIC}: "
                       f"record the run with this version's `hil run --mode realtime`")  # fmt: skip
    summary = tr.summary()
    if summary is None:
        raise HilError(f"{path}: the trace has no run summary")
    return Recorded(path, cfg, rows, summary)


def replay(rec: Recorded, design) -> tuple[PlantLog, FirmwareLog, dict[str, np.ndarray], int]:
    """The real-time run's plant and firmware calls, in its order, at its plant instants."""
    from .schedule import Schedule

    cfg = rec.cfg
    sched = Schedule.of(cfg.with_overrides({"timing": None}))
    plant = compose.plant_of(cfg, GroundTruth(cfg.plant.record_decimation))
    fw = compose.firmware_of(cfg, design)
    events = []
    for r in rec.rows:
        if "sample_ns" in r:
            events.append((int(r["sample_seq"]), 0, int(r["sample_ns"]), int(r["k"]), not r.get("missed_feedback")))
        if "applied_ns" in r:
            events.append((int(r["applied_seq"]), 1, int(r["applied_ns"]), int(r["k"]), True))
    events.sort()
    ticks = sorted({int(r["k"]) for r in rec.rows})
    index = {k: i for i, k in enumerate(ticks)}
    n = len(ticks)
    rec_sample = np.full(n, -1, np.int64)
    rec_applied = np.full(n, -1, np.int64)
    pos_log = np.zeros((n, cfg.n), np.int64)
    vel_log = np.zeros((n, cfg.n), np.int64)
    cmds: dict[int, list[int]] = {}
    unmatched = 0
    for _seq, kind, t, k, computed in events:
        i = index[k]
        if kind == 0:
            pos, vel = plant.on_sync(t)
            rec_sample[i] = t
            pos_log[i], vel_log[i] = pos, vel
            if computed:
                cmds[k] = fw.step(k, sched.sample_instant(k), pos, vel)[0]
        else:
            c = cmds.pop(k, None)
            if c is None:
                unmatched += 1
                continue
            plant.on_command(t, c)
            rec_applied[i] = t
    end = int(round(float(rec.summary.get("duration_s") or cfg.duration_ns * 1e-9) * 1e9))
    plant.finish(max(end, plant.t_ns))
    actions = []
    by_k = {int(r["k"]): r for r in rec.rows}
    for k in ticks:
        r = by_k[k]
        actions.append("missed_feedback" if r.get("missed_feedback") else
                       "applied" if rec_applied[index[k]] >= 0 else "after_end")  # fmt: skip
    T = cfg.lower_period_ns
    sync = np.asarray([k * T + int(by_k[k].get("lateness_ns", 0)) for k in ticks], np.int64)
    schedule = {"k": np.asarray(ticks, np.int64), "sync_ns": sync, "sync_wire_ns": np.full(n, -1, np.int64),
                "sample_ns": rec_sample, "tpdo_ns": np.full(n, -1, np.int64), "start_ns": np.full(n, -1, np.int64),
                "ready_ns": np.full(n, -1, np.int64), "rpdo_ns": rec_applied, "applied_ns": rec_applied,
                "overrun": np.asarray([int(by_k[k].get("overrun", 0)) for k in ticks], np.int64),
                "action": np.asarray(actions, dtype=str), "pos": pos_log, "vel": vel_log}  # fmt: skip
    lower = (rec.summary.get("timing") or {}).get("lower") or {}
    P = PlantLog.of(plant.truth)
    F = FirmwareLog.of(fw, ticks_planned=cfg.ticks, overruns=int(lower.get("overruns") or 0),
                       missed_feedback=sum(1 for r in rec.rows if r.get("missed_feedback")), schedule=schedule)  # fmt: skip
    return P, F, schedule, unmatched


def _metrics(s: dict[str, Any]) -> dict[str, Any]:
    tv = (s.get("chattering") or {}).get("total_variation_per_s") or []
    return {"max_error_norm": s.get("max_error_norm"), "max_error_velocity_norm": s.get("max_error_velocity_norm"),
            "total_variation_per_s": tv, "total_variation_sum": float(sum(tv)) if tv else None,
            "bound_holds": s.get("bound_holds"), "velocity_bound_holds": s.get("velocity_bound_holds"),
            "torque_sequence_sha256": s.get("torque_sequence_sha256")}  # fmt: skip


def _rel(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return abs(a - b) / abs(b)


def _explained(twin: float | None, ideal: float | None, real: float | None) -> float | None:
    if None in (twin, ideal, real) or real == ideal:
        return None
    return (twin - ideal) / (real - ideal)


def comparison(real: dict, twin: dict, ideal: dict) -> dict[str, Any]:
    R, W, I = _metrics(real), _metrics(twin), _metrics(ideal)
    out: dict[str, Any] = {"real": R, "twin": W, "ideal": I, "twin_vs_real": {}, "explained_by_timing": {}}
    for key in ("max_error_norm", "max_error_velocity_norm", "total_variation_sum"):
        out["twin_vs_real"][key + "_rel_diff"] = _rel(W[key], R[key])
        out["explained_by_timing"][key] = _explained(W[key], I[key], R[key])
    out["twin_vs_real"]["same_torque_sequence"] = W["torque_sequence_sha256"] == R["torque_sequence_sha256"]
    out["note"] = ("explained_by_timing: (twin - ideal) / (real - ideal); 1 = the measured timing explains the "
                   "real-time run's whole deviation from the ideal run, 0 = none of it")  # fmt: skip
    return out


def twin(src: str | Path, out_dir: Path | None, *, ideal: bool = False, fmt: str = "npz",
         design=None) -> tuple[dict[str, Any], list[Path]]:  # fmt: skip
    """Rerun the real-time run of `src` in virtual time with its measured timing (ideal: without any
    timing effects); write the outputs of `hil simulate` for the run asked for into out_dir."""
    from .simulate import simulate

    rec = load_recorded(src)
    cfg = rec.cfg
    design = design or compose.design_of(cfg)
    P, F, _sched, unmatched = replay(rec, design)
    ts = timeseries(cfg, P, F)
    ran_ns = int(round(float(rec.summary.get("duration_s") or cfg.duration_ns * 1e-9) * 1e9))
    s = summary_of(cfg, ts, design, F, ran_ns)
    s["timing"] = {"lower": {"overruns": F.overruns, "missed_feedback": F.missed_feedback}, "time_base": "virtual",
                   "source": "measured (real-time trace)"}  # fmt: skip
    s["run"] = {"mode": "twin", "ticks_executed": len(rec.rows)}
    twin_summary = finalize(s, cfg)
    ideal_cfg = cfg.with_overrides({"timing": None})
    ideal_summary, _ = simulate(ideal_cfg, None, design=design)
    cmp = comparison(rec.summary, twin_summary, ideal_summary)
    cmp["source"] = str(rec.trace)
    cmp["events_unmatched"] = unmatched
    cmp["limits"] = limits_of(rec)
    chosen = ideal_summary if ideal else twin_summary
    chosen["twin"] = {**cmp, "written": "ideal" if ideal else "twin"}
    written: list[Path] = []
    if out_dir is not None:
        if ideal:
            _s, written = simulate(ideal_cfg, out_dir, fmt, design=design)
            (out_dir / "summary.json").write_text(json.dumps(chosen, indent=2, default=_json) + "\n")
        else:
            from .recording import record_simulation

            written = write_outputs(out_dir, cfg, ts, chosen, fmt)
            written.append(record_simulation(out_dir, cfg, ts, chosen))
    return chosen, written


def limits_of(rec: Recorded) -> dict[str, Any]:
    """Measured sizes of what the twin takes as given (see the module doc)."""
    lat = [r["latency_ns"] for r in rec.rows if "latency_ns" in r]
    late = [r["lateness_ns"] for r in rec.rows if "lateness_ns" in r]
    skipped = sum(int(r.get("overrun", 0)) for r in rec.rows)
    sample_after_sync = [r["sample_ns"] - (r["k"] * rec.cfg.lower_period_ns + r.get("lateness_ns", 0))
                         for r in rec.rows if "sample_ns" in r]  # fmt: skip
    return {
        "ticks_recorded": len(rec.rows),
        "ticks_skipped": skipped,
        "ticks_without_plant_instants": sum(1 for r in rec.rows if "sample_ns" not in r),
        "sync_wakeup_to_plant_sample_us": _pct(sample_after_sync),
        "sync_to_actuation_wall_us": _pct(lat),
        "lateness_us": _pct(late),
        "note": ("sync_wakeup_to_plant_sample: the firmware's SYNC deadline + lateness to the plant time the "
                 "SYNC was sampled at (the hub hop and the send path, which the twin takes as measured)"),
    }


def _pct(v: list[int]) -> dict[str, Any]:
    if not v:
        return {"count": 0}
    a = np.asarray(v, dtype=float) / 1e3
    return {"count": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}  # fmt: skip


def _json(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)
