"""Traces of runs from their time series: `hil simulate` (all channels) and the non-frame channels of bus runs.

`write_simulation_trace` synthesizes exactly the frames a lockstep bus run sends. Per lower-loop tick k
at t_k = k T (T = firmware.period_s, d = firmware.computation_delay_s):

    log_time t_k:      TIME(t_k), SYNC(k mod 256)                   firmware
                       TPDO frames of pos_counts[k], vel_counts[k]  drives (sampled at SYNC)
                       /firmware/internals, /timing/firmware         the firmware's sample k
    log_time t_k + d:  TIME(t_k + d), RPDO frames of torque_counts[k]   firmware

(a bus run also has the drives' heartbeats before the first tick and an NMT stop after the last; they
are not part of the per-tick timeline). /plant/truth carries every ground-truth sample of the time
series (the integrator's sub-steps, thinned by plant.record_decimation, and by `truth_decimation`
here), ordered before the frames of the same instant (the plant integrates to t_k, then samples).
Without measured timing, /timing/firmware is the lockstep model: lateness 0, compute time and
sensor-to-actuation latency = d (the modelled computation delay), no overruns. log_time is virtual
ns; the frames' header.stamp is the same virtual time.

`send_run_channels(sink, cfg, ts, summary, timing)` emits the same non-frame channels to anything with
``send(topic, log_time_ns, payload)`` (a blocking `SideChannel` to the recorder after a bus run) or
``write(...)`` (a TraceWriter), so a bus run's trace has the channel set of a simulated one.
"""

from __future__ import annotations

import heapq
import json
import operator
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import HilError
from ..protocol import Layout, Scaling
from ..schedule import LockstepFrames, Phase, Schedule
from . import schemas as sc
from .frames import FrameRecorder
from .layouts import bitrates_for_config, protocol_metadata, scaling_for_config
from .meta import write_run_facts
from .writer import DEFAULT_CHUNK_SIZE, TraceWriter, _finite, encode_json, json_rows
from .writer import NUMPY_JSON as _NUMPY_JSON

FRAME_ID = "virtual"

_INTERNALS = (("e", "fw_e"), ("de", "fw_de"), ("s", "fw_s"), ("switching_gain", "fw_switching_gain"),
              ("weight", "fw_weight"), ("u_L", "fw_u_linearizing"), ("u_R", "fw_u_robust"), ("u", "fw_u"))  # fmt: skip
_TRUTH = (("theta", "q"), ("dtheta", "dq"), ("tau", "u_applied"), ("theta_d", "q_d"), ("dtheta_d", "dq_d"),
          ("error_norm", "error_norm"), ("error_velocity_norm", "error_velocity_norm"))  # fmt: skip

TRUTH_DECIMATION_ENV = "HIL_TRACE_TRUTH_DECIMATION"  # override of `truth_decimation_for` (and of run.trace_truth_decimation)


def truth_decimation_for(cfg, mode: str = "simulate") -> int:
    """Every how many GroundTruth samples go to /plant/truth (the time series, the spool and the summary keep
    all): by default one per lower-loop period (the sub-steps per period, at 0.1 ms sub-steps and 1 ms
    ticks 10), the same in simulate, lockstep and real time so that their traces compare. One message per
    integrator sub-step was most of a trace's messages and of its cost (issue 10: a trace took 1.4-1.7x the
    rest of a `hil simulate` run) and more than a live recorder keeps up with next to the frames; the
    intersample ripple is in the time series, and `run.trace_truth_decimation: 1` puts it in the trace.
    run.trace_truth_decimation sets it; $HIL_TRACE_TRUTH_DECIMATION (an integer >= 1) overrides both. `mode`
    is kept for the callers (every mode has the same rule now)."""
    env = os.environ.get(TRUTH_DECIMATION_ENV)
    if env:
        try:
            d = int(env)
        except ValueError:
            d = 0
        if d < 1:
            raise HilError(f"${TRUTH_DECIMATION_ENV}: an integer >= 1, got {env!r}")
        return d
    if cfg.run.trace_truth_decimation is not None:
        return cfg.run.trace_truth_decimation
    return max(1, cfg.lower_period_ns // (cfg.plant.substep_ns * cfg.plant.record_decimation))


# order of events at the same log_time
P_TRUTH, P_SAMPLE_FRAMES, P_INTERNALS, P_TIMING, P_COMMAND_FRAMES, P_SUMMARY = range(6)


def _lists(ts: dict[str, np.ndarray], pairs, step: int = 1) -> list[tuple[str, list]]:
    """(name, every `step`-th row of ts[key] as lists); thinned before the conversion (a long run's full-rate
    truth as Python lists is most of the trace's time)."""
    return [(name, np.asarray(ts[key])[::step].tolist()) for name, key in pairs if key in ts]


def lockstep_timing(cfg, ts: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """The lockstep timing model per sample (see the module doc), with "t_ns" = the sample instant; with
    timing models (the time series has the `tick_*` arrays of hil.schedule.Timeline) the modelled
    instants of every tick."""
    if "tick_k" in ts:
        return modelled_timing(ts)
    d = cfg.computation_delay_ns
    return [{"t_ns": t, "k": k, "lateness_ns": 0, "compute_ns": d, "latency_ns": d, "overrun": 0}
            for k, t in zip(_ticks(cfg, ts), np.asarray(ts["fw_t_ns"], dtype=np.int64).tolist())]


MODELLED = ("sync_ns", "sync_wire_ns", "sample_ns", "tpdo_ns", "ready_ns", "rpdo_ns", "applied_ns")


def modelled_timing(ts: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """/timing rows of a virtual-time run with timing models: per tick the modelled instants (absent where
    the event did not happen), compute = ready - start, latency = applied - SYNC, overrun 0/1."""
    cols = {key: np.asarray(ts["tick_" + key], dtype=np.int64).tolist() for key in (*MODELLED, "start_ns", "overrun")}
    actions = np.asarray(ts["tick_action"]).tolist()
    rows = []
    for i, k in enumerate(np.asarray(ts["tick_k"], dtype=np.int64).tolist()):
        row: dict[str, Any] = {"t_ns": cols["sync_ns"][i], "k": k, "lateness_ns": 0, "overrun": cols["overrun"][i],
                               "missed_feedback": actions[i] == "missed_feedback", "action": str(actions[i])}
        for key in MODELLED:
            if cols[key][i] >= 0:
                row[key] = cols[key][i]
        if cols["ready_ns"][i] >= 0:
            row["compute_ns"] = cols["ready_ns"][i] - cols["start_ns"][i]
        if cols["applied_ns"][i] >= 0:
            row["latency_ns"] = cols["applied_ns"][i] - cols["sync_ns"][i]
        rows.append(row)
    return rows


def channel_events(cfg, ts: dict[str, np.ndarray], summary: dict[str, Any] | None, *,
                   timing: Iterable[dict[str, Any]] | None = None, timing_loop: str = "firmware",
                   truth_decimation: int = 1,
                   topics: set[str] | None = None) -> Iterator[tuple[int, int, str, dict[str, Any]]]:  # fmt: skip
    """(log_time, order, topic, payload) of /plant/truth, /firmware/internals, /timing/<loop>, /run/summary,
    sorted by (log_time, order). `timing`: per-cycle dicts with "t_ns" (the cycle's log_time) plus the
    hil.timing.Cycle fields; None = the lockstep model. `topics`: only these (None: all); the others are
    not even built (a long run's truth as Python lists takes gigabytes)."""
    if topics is not None and topics <= {sc.SUMMARY}:  # a bus run whose nodes streamed the rest live
        if sc.SUMMARY in topics and summary is not None:
            yield _end_ns(cfg, summary), P_SUMMARY, sc.SUMMARY, {k: v for k, v in _finite(summary).items() if k != "design"}
        return
    if topics is not None:
        yield from (e for e in channel_events(cfg, ts, summary, timing=timing, timing_loop=timing_loop,
                                              truth_decimation=truth_decimation) if e[2] in topics)  # fmt: skip
        return
    if truth_decimation < 1:
        raise ValueError(f"truth_decimation must be >= 1, got {truth_decimation}")
    summary = _finite(summary) if summary is not None else None
    eb = summary.get("error_bound") if summary else None
    vb = summary.get("velocity_bound") if summary else None

    t_truth = np.asarray(ts["t_ns"], dtype=np.int64)[::truth_decimation].tolist()
    truth = _lists(ts, _TRUTH, truth_decimation)

    def truth_events():
        for j, t in enumerate(t_truth):
            yield t, P_TRUTH, sc.TRUTH, {name: vals[j] for name, vals in truth}

    internals = _lists(ts, _INTERNALS)
    cmd = np.asarray(ts["torque_counts"], dtype=np.int64).tolist()
    fw_t = np.asarray(ts["fw_t_ns"], dtype=np.int64).tolist()

    ks = _ticks(cfg, ts)

    def internal_events():
        for i, t in enumerate(fw_t):
            yield t, P_INTERNALS, sc.INTERNALS, {"k": ks[i], **{name: vals[i] for name, vals in internals},
                                                 "torque_counts": cmd[i], "error_bound": eb, "velocity_bound": vb}

    rows = lockstep_timing(cfg, ts) if timing is None else timing
    topic = sc.timing_topic(timing_loop)

    def timing_events():
        for r in rows:
            p = {k: v for k, v in r.items() if k != "t_ns"}
            yield int(r["t_ns"]), P_TIMING, topic, p

    def summary_events():
        if summary is not None:
            yield _end_ns(cfg, summary), P_SUMMARY, sc.SUMMARY, {k: v for k, v in summary.items() if k != "design"}

    key = lambda e: (e[0], e[1])  # noqa: E731
    yield from heapq.merge(truth_events(), internal_events(), sorted(timing_events(), key=key), summary_events(),
                           key=key)


def channel_messages(cfg, ts: dict[str, np.ndarray], summary: dict[str, Any] | None, *,
                     truth_decimation: int = 1) -> list[tuple[int, int, str, bytes]]:  # fmt: skip
    """`channel_events` with each payload already encoded: (log_time, order, topic, JSON) in the same order
    with the same bytes as ``encode_json(payload)`` (tested). Fixed-shape rows (truth, internals, the
    lockstep timing model) are encoded a column at a time (one orjson call per column, then one bytes
    template per row) instead of building and encoding one dict per row, most of a trace's cost besides the
    frames; rows without a fixed shape (modelled timing, non-finite values) take the per-row path."""
    return list(heapq.merge(*_channel_lists(cfg, ts, summary, truth_decimation), key=lambda e: (e[0], e[1])))


def channel_columns(cfg, ts: dict[str, np.ndarray], summary: dict[str, Any] | None, *,
                    truth_decimation: int = 1) -> tuple[list[int], list[int], list[str], list[bytes]]:  # fmt: skip
    """`channel_messages` as (log times, orders, topics, JSON) columns, topic after topic, each in its own
    (log_time, order) order but not merged: a stable sort by (log_time, order) gives `channel_messages`'s
    order (each topic has an order of its own, so no two topics tie)."""
    out: tuple[list, list, list, list] = ([], [], [], [])
    for rows in _channel_lists(cfg, ts, summary, truth_decimation):
        if rows:
            for col, part in zip(out, zip(*rows, strict=True), strict=True):
                col += part
    return out


def _channel_lists(cfg, ts: dict[str, np.ndarray], summary: dict[str, Any] | None,
                   truth_decimation: int) -> list[list[tuple[int, int, str, bytes]]]:  # fmt: skip
    """Per channel, its (log_time, order, topic, JSON) rows sorted by (log_time, order)."""
    if truth_decimation < 1:
        raise ValueError(f"truth_decimation must be >= 1, got {truth_decimation}")
    s = _finite(summary) if summary is not None else None
    eb = s.get("error_bound") if s else None
    vb = s.get("velocity_bound") if s else None
    per_row = lambda topics: [(t, o, topic, encode_json(p)) for t, o, topic, p in channel_events(  # noqa: E731
        cfg, ts, summary, truth_decimation=truth_decimation, topics=topics)]  # fmt: skip
    lists = []
    d = truth_decimation
    t_truth = np.asarray(ts["t_ns"], dtype=np.int64)[::d]
    truth = _row_json([(name, np.asarray(ts[key])[::d]) for name, key in _TRUTH if key in ts], len(t_truth))
    lists.append(per_row({sc.TRUTH}) if truth is None else
                 [(t, P_TRUTH, sc.TRUTH, b) for t, b in zip(t_truth.tolist(), truth)])  # fmt: skip
    fw_t = np.asarray(ts["fw_t_ns"], dtype=np.int64)
    ks = np.asarray(_ticks(cfg, ts), dtype=np.int64)
    internals = _row_json([("k", ks), *((name, np.asarray(ts[key])) for name, key in _INTERNALS if key in ts),
                           ("torque_counts", np.asarray(ts["torque_counts"], dtype=np.int64)),
                           ("error_bound", eb), ("velocity_bound", vb)], len(fw_t))  # fmt: skip
    lists.append(per_row({sc.INTERNALS}) if internals is None else
                 [(t, P_INTERNALS, sc.INTERNALS, b) for t, b in zip(fw_t.tolist(), internals)])  # fmt: skip
    timing = None
    if "tick_k" not in ts:  # the lockstep model: fixed-shape rows
        dd = cfg.computation_delay_ns
        zero = np.zeros(len(fw_t), dtype=np.int64)
        timing = _row_json([("k", ks), ("lateness_ns", zero), ("compute_ns", zero + dd), ("latency_ns", zero + dd),
                            ("overrun", zero)], len(fw_t))  # fmt: skip
    topic = sc.timing_topic("firmware")
    lists.append(per_row({topic}) if timing is None else
                 sorted(((t, P_TIMING, topic, b) for t, b in zip(fw_t.tolist(), timing)), key=lambda e: e[0]))  # fmt: skip
    if s is not None:
        lists.append([(_end_ns(cfg, summary), P_SUMMARY, sc.SUMMARY, encode_json({k: v for k, v in s.items() if k != "design"}))])
    return lists




def _row_json(fields: list[tuple[str, Any]], n: int) -> list[bytes] | None:
    """The JSON of n rows {name: column[i], ...} (a column: an (n,) or (n, m) numpy array; anything else is
    the same value in every row, left out where None), as `encode_json` gives each row; None where this
    path does not apply (no orjson, a non-finite or non-numeric value, another shape)."""
    if _NUMPY_JSON is None:
        return None
    template, cols = [], []
    for name, col in fields:
        key = json.dumps(name)
        if not isinstance(col, np.ndarray):
            if col is None:
                continue
            const = encode_json(col)
            if b"null" in const:
                return None
            template.append(f"{key}:" + const.decode().replace("%", "%%"))
            continue
        if col.dtype.kind not in "biuf" or len(col) != n or col.ndim not in (1, 2):
            return None
        if col.dtype.kind == "f" and not np.isfinite(col).all():
            return None
        if n == 0:
            return []
        cols.append(json_rows(col))
        template.append(f"{key}:%s" if col.ndim == 1 else f"{key}:[%s]")
    if n == 0:
        return []
    fmt = ("{" + ",".join(template) + "}").encode()
    if not cols:
        return [fmt] * n
    if any(len(c) != n for c in cols):
        return None
    return [fmt % row for row in zip(*cols)]


def frame_events(cfg, ts: dict[str, np.ndarray], layout: Layout) -> Iterator[tuple[int, int, Any]]:
    """(log_time, order, can.Message) of the frames a lockstep run sends, in bus order (`LockstepFrames`)."""
    if "tick_k" in ts:
        yield from _modelled_frame_events(cfg, ts, layout)
        return
    frames = LockstepFrames(Schedule.of(cfg), layout)
    pos = np.asarray(ts["pos_counts"], dtype=np.int64).tolist()
    vel = np.asarray(ts["vel_counts"], dtype=np.int64).tolist()
    cmd = np.asarray(ts["torque_counts"], dtype=np.int64).tolist()
    order = {Phase.SAMPLE: P_SAMPLE_FRAMES, Phase.RELEASE: P_COMMAND_FRAMES}
    for i, k in enumerate(_ticks(cfg, ts)):
        for phase, t, m in frames.tick(k, pos[i], vel[i], cmd[i]):
            yield t, order[phase], m


def frame_messages(cfg, ts: dict[str, np.ndarray], layout: Layout, frames: FrameRecorder,
                   ) -> tuple[list[int], list[int], list[str], list[bytes]] | None:  # fmt: skip
    """(log times, orders, topics, JSON) of the trace messages of `frame_events`'s frames, in the same order,
    made a frame slot at a time (`LockstepFrames.columns`, `pack_many`, `FrameRecorder.encoded_columns`)
    instead of a can.Message per frame (ch6_case_ii's 30000 frames: 0.29 -> 0.04 s). None with timing models (their frames
    depend on each tick's modelled events: `frame_events` makes them)."""
    if "tick_k" in ts:
        return None
    ks = _ticks(cfg, ts)
    n = len(ks)
    cols = LockstepFrames(Schedule.of(cfg), layout).columns(ks, ts["pos_counts"], ts["vel_counts"], ts["torque_counts"])
    order = {Phase.SAMPLE: P_SAMPLE_FRAMES, Phase.RELEASE: P_COMMAND_FRAMES}
    slots = []  # per frame slot of a tick: (log times, order, [(topic, JSON of each tick)..])
    for phase, t, spec, raw in cols:
        data = spec.packer.pack_many(raw)
        js, topic, decoded = frames.encoded_columns(layout.frame_message(spec, data[: spec.length]), data, raw,
                                                    np.asarray(t, dtype=np.int64))  # fmt: skip
        slots.append((t, order[phase], [(sc.FRAMES, js)] + ([(topic, decoded)] if topic is not None else [])))
    per_tick = sum(len(parts) for *_, parts in slots)  # messages of one tick, in bus order
    total = n * per_tick
    times_a = np.empty(total, dtype=np.int64)
    orders_a = np.empty(total, dtype=np.int64)
    topics: list[Any] = [None] * total
    datas: list[Any] = [None] * total
    at = 0
    for t, o, parts in slots:
        for topic, js in parts:
            times_a[at::per_tick] = t
            orders_a[at::per_tick] = o
            topics[at::per_tick] = [topic] * n
            datas[at::per_tick] = js
            at += 1
    return times_a.tolist(), orders_a.tolist(), topics, datas


def _modelled_frame_events(cfg, ts: dict[str, np.ndarray], layout: Layout) -> Iterator[tuple[int, int, Any]]:
    """With timing models: TIME(sample instant) + SYNC + the TPDOs at each drive sample, TIME(delivery) +
    the RPDOs where a command set reached the plant (as the lockstep firmware sends them)."""
    sched = Schedule.of(cfg)
    k_fw = np.asarray(ts["fw_k"], dtype=np.int64).tolist()
    row = {k: i for i, k in enumerate(k_fw)}
    pos = np.asarray(ts["tick_pos"], dtype=np.int64).tolist()
    vel = np.asarray(ts["tick_vel"], dtype=np.int64).tolist()
    cmd = np.asarray(ts["torque_counts"], dtype=np.int64).tolist()
    sample = np.asarray(ts["tick_sample_ns"], dtype=np.int64).tolist()
    rpdo = np.asarray(ts["tick_rpdo_ns"], dtype=np.int64).tolist()
    actions = np.asarray(ts["tick_action"]).tolist()
    events = []
    for j, k in enumerate(np.asarray(ts["tick_k"], dtype=np.int64).tolist()):
        t = sample[j]
        if t > cfg.duration_ns:
            continue
        events.append((t, P_SAMPLE_FRAMES, layout.encode_time(t)))
        events.append((t, P_SAMPLE_FRAMES, layout.encode_sync(sched.sync_counter(k))))
        events += [(t, P_SAMPLE_FRAMES, m) for m in layout.encode_feedback(pos[j], vel[j])]
        i = row.get(k)
        if i is not None:
            a = rpdo[j]
            if 0 <= a <= cfg.duration_ns and actions[j] in ("applied", "after_end"):
                events.append((a, P_COMMAND_FRAMES, layout.encode_time(a)))
                events += [(a, P_COMMAND_FRAMES, m) for m in layout.encode_command(cmd[i])]
    events.sort(key=lambda e: (e[0], e[1]))
    yield from events


def _ticks(cfg, ts: dict[str, np.ndarray]) -> list[int]:
    if "fw_k" in ts:
        return np.asarray(ts["fw_k"], dtype=np.int64).tolist()
    return (np.asarray(ts["fw_t_ns"], dtype=np.int64) // cfg.lower_period_ns).tolist()  # time series of older runs


def send_run_channels(sink, cfg, ts: dict[str, np.ndarray], summary: dict[str, Any] | None, *,
                      timing: Iterable[dict[str, Any]] | None = None, timing_loop: str = "firmware",
                      truth_decimation: int = 1, time_offset_ns: int = 0, attachments: bool = True,
                      topics: set[str] | None = None) -> int:  # fmt: skip
    """Emit the non-frame channels to `sink.send(topic, t, payload)` (SideChannel) or `sink.write(...)`
    (TraceWriter), every log_time shifted by `time_offset_ns` (real-time runs: the run's time origin
    relative to the recorder's t0); with `attachments`, also summary.json and design.json (from
    summary["design"]) through `sink.attach`. `topics`: only these (None: all; a bus run whose nodes
    streamed their channels live sends only the summary). Returns the number of messages."""
    put = sink.send if hasattr(sink, "send") else sink.write
    n = 0
    for t, _order, topic, payload in channel_events(cfg, ts, summary, timing=timing, timing_loop=timing_loop,
                                                    truth_decimation=truth_decimation, topics=topics):  # fmt: skip
        put(topic, t + time_offset_ns, payload)
        n += 1
    if attachments and summary is not None and hasattr(sink, "attach"):
        s = _finite(summary)
        if s.get("design") is not None:
            sink.attach("design.json", "application/json", json.dumps(s["design"], indent=2, default=str))
        sink.attach("summary.json", "application/json", json.dumps(s, indent=2, default=str),
                    _end_ns(cfg, summary) + time_offset_ns)
    return n


def write_simulation_trace(path: str | Path, cfg, ts: dict[str, np.ndarray], summary: dict[str, Any], layout: Layout,
                           *, scaling: Scaling | None = None, truth_decimation: int = 1,
                           notes: list[str] | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE) -> dict[str, int]:  # fmt: skip
    """Write the MCAP trace of a `hil simulate` run; returns the message count per topic."""
    scaling = scaling or scaling_for_config(cfg)
    bitrate, data_bitrate = bitrates_for_config(cfg)
    summary = _finite(summary)
    with TraceWriter(path, layout=layout, chunk_size=chunk_size) as w:
        w.metadata("protocol", protocol_metadata(layout, scaling, bitrate, data_bitrate))
        write_run_facts(
            w, cfg, mode="simulate", time_base="virtual", design_table=summary.get("design"),
            extra={"truth_decimation": str(cfg.plant.record_decimation * truth_decimation),
                   "substep_ns": str(cfg.plant.substep_ns), "frame_id": FRAME_ID},
        )  # fmt: skip
        for text in notes or []:
            w.write(sc.EVENT, 0, {"level": "warning", "source": "recorder", "text": text})
        frames = FrameRecorder(w, layout, scaling, FRAME_ID)
        fm = frame_messages(cfg, ts, layout, frames)
        if fm is None:  # with timing models: the frames one by one (frame_events)
            fe = list(frame_events(cfg, ts, layout))
            times, orders, topics, datas = [], [], [], []
            for (t, o, _), pair in zip(fe, frames.encoded_many([(m, t) for t, _, m in fe]), strict=True):
                for topic, data in pair:
                    times.append(t)
                    orders.append(o)
                    topics.append(topic)
                    datas.append(data)
        else:
            times, orders, topics, datas = fm
        for col, part in zip((times, orders, topics, datas),
                             channel_columns(cfg, ts, summary, truth_decimation=truth_decimation), strict=True):  # fmt: skip
            col += part
        # the frames in bus order and each channel sorted by (log_time, order): a stable sort of all by it, the
        # frames first on a tie (as merging them did; the channels' orders differ from the frames' and each other's)
        perm = np.lexsort((np.array(orders, dtype=np.int64), np.array(times, dtype=np.int64)))
        if len(perm) > 1:
            take = operator.itemgetter(*perm.tolist())
            w.write_columns(take(topics), np.array(times, dtype=np.int64)[perm], take(datas))
        elif len(perm):
            w.write_columns(topics, np.array(times, dtype=np.int64), datas)
        w.attach("summary.json", "application/json", json.dumps(summary, indent=2, default=str), _end_ns(cfg, summary))
        return dict(w.counts)


def _end_ns(cfg, summary: dict[str, Any] | None) -> int:
    """When the run ended: its summary's duration (an interrupted run ends early), else the configured one."""
    d = (summary or {}).get("duration_s")
    return int(round(d * 1e9)) if isinstance(d, int | float) else cfg.duration_ns
