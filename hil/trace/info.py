"""`hil trace info`: what is in a trace and how the bus behaved.

Definitions (all from log_time, i.e. virtual time in simulate / lockstep traces):
- rate of an id: (frames - 1) / (last - first log_time);
- inter-arrival jitter: per id, and per position within the SYNC cycle when an id is sent several times
  per cycle (TIME is sent at the sample and with the command): |dt - median dt| of consecutive frames;
- SYNC -> TPDO: SYNC to the last feedback frame of that cycle (the sample is complete);
  TPDO -> RPDO: that to the last command frame of the cycle; SYNC -> RPDO: the sum; only cycles with
  every feedback and command frame count;
- bus load: worst-case (bit-stuffed) frame lengths of `hil.protocol.busload` at the trace's bit rates
  (metadata protocol; 1 Mbit/s if absent), busy time / time: mean over the SYNC cycles (or the whole
  trace without SYNC) and the worst single cycle;
- overruns, lateness, computation time, sensor-to-actuation latency: from /timing/<loop> (overruns: the
  cycles skipped, an `overrun` flag counting 1 and a count its value); missed feedback: the
  `missed_feedback` field where the channel has it, else in a real-time trace the firmware cycles
  without a computation time (`hil.trace.common.missed_feedback`), else None;
- the bound: the summary's (max ||e||, error_bound, bound_holds), and the largest error_norm in
  /plant/truth, which is all there is for a truncated trace;
- the verdict: the summary's `verdict` (ok / bound_violated / timing_degraded) and `verdict_reason`,
  the last line of the text; None in the JSON (and no line) for traces whose summary has none.
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Any

import numpy as np

from ..protocol.busload import frame_bits
from ..protocol.codec import COMMAND, DEFAULT_BITRATE, FEEDBACK, SYNC, CodecError
from ..recording import schemas as sc
from ..recording.reader import Trace
from .common import FrameClassifier, flag_count, fmt, fmt_stats, id_text, missed_feedback, percentiles


def _bits_time_ns(p: dict[str, Any], bitrate: int, data_bitrate: int) -> float:
    n = p["dlc"]
    fd = p["is_fd"]
    try:
        b = frame_bits(n, extended=p["is_extended"], fd=fd, brs=fd and p["bitrate_switch"])
    except CodecError:
        return 0.0
    return b.nominal * 1e9 / bitrate + b.data * 1e9 / data_bitrate


def frame_stats(trace: Trace) -> dict[str, Any]:
    """Per-id counts, rates and jitter; SYNC -> TPDO -> RPDO latencies; bus load."""
    frames = trace.topic(sc.FRAMES)
    cls = FrameClassifier(trace)
    proto = trace.metadata.get("protocol", {})
    bitrate = int(proto.get("bitrate", DEFAULT_BITRATE))
    data_bitrate = int(proto.get("data_bitrate", bitrate))
    lay = cls.layout
    n_fb = len(lay.feedback_frames) if lay is not None else None
    n_cmd = len(lay.command_frames) if lay is not None else None

    times: dict[tuple[int, bool], list[int]] = defaultdict(list)
    per_cycle: dict[tuple[int, bool, int], list[int]] = defaultdict(list)
    seen_in_cycle: dict[tuple[int, bool], int] = defaultdict(int)
    cycles: list[dict[str, Any]] = []
    cur: dict[str, Any] | None = None
    busy_before_sync = 0.0
    for t, p in frames:
        key = (p["id"], p["is_extended"])
        times[key].append(t)
        kind = cls.kind(p["id"], p["is_extended"])
        busy = _bits_time_ns(p, bitrate, data_bitrate)
        if kind == SYNC:
            cur = {"t": t, "fb": [], "cmd": [], "busy": 0.0}
            cycles.append(cur)
            seen_in_cycle.clear()
        if cur is None:  # before the first SYNC: not part of a cycle
            busy_before_sync += busy
            continue
        occ = seen_in_cycle[key]
        seen_in_cycle[key] = occ + 1
        per_cycle[(*key, occ)].append(t)
        cur["busy"] += busy
        if kind == FEEDBACK:
            cur["fb"].append(t)
        elif kind == COMMAND:
            cur["cmd"].append(t)

    ids = []
    for key in sorted(times):
        cob, ext = key
        ts = np.asarray(times[key], dtype=np.int64)
        span = float(ts[-1] - ts[0]) if ts.size > 1 else 0.0
        streams = sorted(k for k in per_cycle if k[:2] == key) or [(*key, -1)]
        if streams == [(*key, -1)]:
            per_cycle[(*key, -1)] = times[key]
        jitter = []
        for s in streams:
            st = np.asarray(per_cycle[s], dtype=np.int64)
            if st.size > 2:
                d = np.diff(st)
                jitter.append({"occurrence": s[2] + 1, "period_us": float(np.median(d)) / 1e3,
                               **{f"jitter_{k}": v for k, v in percentiles(np.abs(d - np.median(d)), 1e-3).items()
                                  if k in ("p50", "p99", "max")}})  # fmt: skip
        ids.append({
            "id": id_text(cob, ext), "cob_id": cob, "extended": ext, "name": cls.name(cob, ext),
            "kind": cls.kind(cob, ext), "count": int(ts.size),
            "rate_hz": (ts.size - 1) / span * 1e9 if span > 0 else None,
            "jitter": jitter,
        })  # fmt: skip

    s2f, f2c, s2c = [], [], []
    for c in cycles:
        fb_ok = c["fb"] and (n_fb is None or len(c["fb"]) == n_fb)
        cmd_ok = c["cmd"] and (n_cmd is None or len(c["cmd"]) == n_cmd)
        if fb_ok and cmd_ok:
            tf, tc = max(c["fb"]), max(c["cmd"])
            s2f.append(tf - c["t"])
            f2c.append(tc - tf)
            s2c.append(tc - c["t"])
    latency = {"sync_to_feedback_us": percentiles(s2f, 1e-3), "feedback_to_command_us": percentiles(f2c, 1e-3),
               "sync_to_command_us": percentiles(s2c, 1e-3), "cycles": len(cycles), "complete_cycles": len(s2c)}

    total_busy = sum(c["busy"] for c in cycles) + busy_before_sync
    load: dict[str, Any] = {"bitrate": bitrate, "data_bitrate": data_bitrate, "busy_ms": total_busy / 1e6}
    if len(cycles) >= 2:
        starts = np.asarray([c["t"] for c in cycles], dtype=np.int64)
        period = float(np.median(np.diff(starts)))
        lengths = np.append(np.diff(starts), period).astype(float)
        per = np.asarray([c["busy"] for c in cycles]) / np.where(lengths > 0, lengths, np.nan)
        load["cycle_us"] = period / 1e3
        load["mean_percent"] = 100.0 * sum(c["busy"] for c in cycles) / float(lengths.sum())
        load["worst_cycle_percent"] = float(np.nanmax(per)) * 100.0 if np.isfinite(per).any() else None
    elif frames:
        span = frames[-1][0] - frames[0][0]
        load["mean_percent"] = 100.0 * total_busy / span if span > 0 else None
        load["worst_cycle_percent"] = None
    return {"total": len(frames), "per_id": ids, "latency": latency, "bus_load": load}


def timing_stats(trace: Trace) -> dict[str, Any]:
    out = {}
    for topic in trace.topics(sc.TIMING_PREFIX):
        msgs = trace.topic(topic)
        if not msgs:
            continue

        def col(k: str, msgs=msgs) -> list:
            return [p[k] for _t, p in msgs if p.get(k) is not None]

        faults = sum(len(p.get("faults") or []) for _t, p in msgs)
        mf = missed_feedback(trace, topic)
        out[topic[len(sc.TIMING_PREFIX):]] = {
            "cycles": len(msgs), "overruns": sum(flag_count(p.get("overrun")) for _t, p in msgs), "faults": faults,
            "missed_feedback": sum(mf[0]) if mf is not None else None,
            "missed_feedback_source": mf[1] if mf is not None else None,
            "lateness_us": percentiles(col("lateness_ns"), 1e-3), "compute_us": percentiles(col("compute_ns"), 1e-3),
            "latency_us": percentiles(col("latency_ns"), 1e-3),
        }  # fmt: skip
    return out


def bound_stats(trace: Trace) -> dict[str, Any]:
    s = trace.summary() or {}
    out = {k: s.get(k) for k in ("config", "scheme", "samples", "duration_s", "max_error_norm", "max_error_norm_at_s",
                                 "error_bound", "bound_holds", "max_error_velocity_norm", "velocity_bound",
                                 "velocity_bound_holds", "bound_basis", "switching_gain_mean",
                                 "torque_sequence_sha256") if k in s}  # fmt: skip
    if "chattering" in s:
        out["chattering"] = s["chattering"]
    truth = [(t, p["error_norm"]) for t, p in trace.topic(sc.TRUTH) if p.get("error_norm") is not None]
    if truth:
        i = int(np.argmax([e for _t, e in truth]))
        out["trace_max_error_norm"] = truth[i][1]
        out["trace_max_error_norm_at_s"] = truth[i][0] * 1e-9
    bound = s.get("error_bound")
    if bound is None:
        internals = trace.topic(sc.INTERNALS)
        bound = next((p.get("error_bound") for _t, p in internals if p.get("error_bound") is not None), None)
        if bound is not None:
            out["error_bound"] = bound
    if "bound_holds" not in out and bound is not None and "trace_max_error_norm" in out:
        out["bound_holds_in_trace"] = bool(out["trace_max_error_norm"] < bound)
    return out


def verdict_of(trace: Trace) -> dict[str, Any] | None:
    """{"verdict", "reason"} from the summary, None if it has no verdict (older traces, truncated ones)."""
    s = trace.summary() or {}
    v = s.get("verdict")
    if v is None:
        return None
    return {"verdict": str(v), "reason": s.get("verdict_reason")}


def format_verdict(v: dict[str, Any] | None) -> str | None:
    if v is None:
        return None
    return f"verdict: {v['verdict']}" + (f" ({v['reason']})" if v.get("reason") else "")


def info(trace: Trace) -> dict[str, Any]:
    """Everything `hil trace info` reports, as plain data (JSON-ready)."""
    channels = []
    for topic, ch in trace.channels.items():
        msgs = trace.topic(topic)
        first, last = (msgs[0][0], msgs[-1][0]) if msgs else (None, None)
        span = (last - first) if msgs else 0
        channels.append({"topic": topic, "schema": ch.schema_name, "messages": len(msgs),
                         "first_s": first * 1e-9 if first is not None else None,
                         "last_s": last * 1e-9 if last is not None else None,
                         "rate_hz": (len(msgs) - 1) / span * 1e9 if span > 0 else None})
    events = [p for _t, p in trace.topic(sc.EVENT)]
    side = {k: v for k, v in trace.metadata.get("side_channel", {}).items()}
    return {
        **_recorder_facts(trace.metadata.get("recorder")),
        "file": str(trace.path), "bytes": trace.size, "complete": trace.complete, "note": trace.note,
        "library": trace.library, "mode": trace.metadata.get("run", {}).get("mode"), "time_base": trace.time_base,
        "messages": trace.message_count, "start_s": (trace.first_ns or 0) * 1e-9, "end_s": (trace.last_ns or 0) * 1e-9,
        "duration_s": trace.duration_ns * 1e-9,
        "layout": trace.metadata.get("protocol", {}).get("layout"),
        "channels": channels, "frames": frame_stats(trace), "timing": timing_stats(trace),
        "bound": bound_stats(trace), "events": events, "side_channel": side,
        "attachments": sorted(trace.attachments), "metadata": sorted(trace.metadata),
        "verdict": verdict_of(trace),
    }  # fmt: skip


def _recorder_facts(meta: dict[str, str] | None) -> dict[str, Any]:
    """{"recorder": ...} of a bus run's trace: the recorder's counts as numbers and its own CPU s by part
    (``cpu_s``, traces since 2026-12-25); {} for a trace without the metadata (hil simulate's)."""
    if not meta:
        return {}
    out: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            out[k] = json.loads(v) if k == "cpu_s" else int(v)
        except (TypeError, ValueError):
            out[k] = v  # a value of another version: as written
    return {"recorder": out}


def format_info(r: dict[str, Any]) -> str:
    L = []
    state = "complete" if r["complete"] else "INCOMPLETE"
    L.append(f"{r['file']}: {r['bytes']} bytes, {r['messages']} messages, {state}; mode {r['mode']}, "
             f"time base {r['time_base']}")
    if r["note"]:
        L.append(f"  note: {r['note']}")
    L.append(f"  time {r['start_s']:.6f} .. {r['end_s']:.6f} s ({r['duration_s']:.6f} s); layout {r['layout']}")
    L.append("channels:")
    for c in r["channels"]:
        span = f"{c['first_s']:.6f} .. {c['last_s']:.6f} s" if c["messages"] else "-"
        rate = f"{c['rate_hz']:.6g} Hz" if c["rate_hz"] else ""
        L.append(f"  {c['topic']:<24} {c['schema']:<26} {c['messages']:>8}  {span:<28} {rate}")
    f = r["frames"]
    L.append(f"frames: {f['total']}")
    for i in f["per_id"]:
        rate = f"{i['rate_hz']:.6g} Hz" if i["rate_hz"] else "-"
        L.append(f"  {i['id']} {i['name']:<9} {i['kind']:<9} {i['count']:>8}  {rate:>12}")
        for j in i["jitter"]:
            tag = f"#{j['occurrence']} in cycle" if len(i["jitter"]) > 1 else "inter-arrival"
            L.append(f"      {tag:<14} period {fmt(j['period_us'], 6)} us, jitter p50/p99/max "
                     f"{fmt(j['jitter_p50'])}/{fmt(j['jitter_p99'])}/{fmt(j['jitter_max'])} us")
    lat = f["latency"]
    L.append(f"latency ({lat['complete_cycles']} of {lat['cycles']} SYNC cycles complete):")
    L.append(f"  SYNC -> TPDO  {fmt_stats(lat['sync_to_feedback_us'])}")
    L.append(f"  TPDO -> RPDO  {fmt_stats(lat['feedback_to_command_us'])}")
    L.append(f"  SYNC -> RPDO  {fmt_stats(lat['sync_to_command_us'])}")
    bl = f["bus_load"]
    L.append(f"bus load (worst-case stuffed, {bl['bitrate'] / 1e6:g}/{bl['data_bitrate'] / 1e6:g} Mbit/s): "
             f"mean {fmt(bl.get('mean_percent'))} %, worst cycle {fmt(bl.get('worst_cycle_percent'))} %")
    for loop, t in r["timing"].items():
        missed = ""
        if t.get("missed_feedback") is not None:
            how = " (cycles without computation)" if t.get("missed_feedback_source") == "inferred" else ""
            missed = f", {t['missed_feedback']} missed feedback{how}"
        L.append(f"timing {loop}: {t['cycles']} cycles, {t['overruns']} overruns{missed}, {t['faults']} faults")
        L.append(f"  lateness      {fmt_stats(t['lateness_us'])}")
        L.append(f"  computation   {fmt_stats(t['compute_us'])}")
        L.append(f"  sensor->act.  {fmt_stats(t['latency_us'])}")
    b = r["bound"]
    if b:
        holds = {True: "holds", False: "VIOLATED", None: "n/a"}
        L.append("summary:")
        if "max_error_norm" in b:
            L.append(f"  max ||e||  {fmt(b['max_error_norm'], 6)} (at {fmt(b.get('max_error_norm_at_s'))} s), "
                     f"bound {fmt(b.get('error_bound'), 6)}: {holds.get(b.get('bound_holds'))}")
        if b.get("velocity_bound") is not None:
            L.append(f"  max ||de|| {fmt(b.get('max_error_velocity_norm'), 6)}, bound {fmt(b['velocity_bound'], 6)}: "
                     f"{holds.get(b.get('velocity_bound_holds'))}")
        if "trace_max_error_norm" in b:
            extra = ""
            if "bound_holds_in_trace" in b:
                extra = f" - bound {fmt(b['error_bound'], 6)} {holds[b['bound_holds_in_trace']]} up to there"
            L.append(f"  largest error_norm in /plant/truth {fmt(b['trace_max_error_norm'], 6)} "
                     f"(at {fmt(b['trace_max_error_norm_at_s'])} s){extra}")
        if "chattering" in b:
            ch = b["chattering"]
            L.append(f"  chattering TV/s {[fmt(x) for x in ch.get('total_variation_per_s', [])]}, ripple "
                     f"{[fmt(x) for x in ch.get('ripple_amplitude', [])]}")
    for name, v in r["side_channel"].items():
        L.append(f"side channel {name}: {v}")
    rec = r.get("recorder")
    if rec:
        line = (f"recorder: {rec.get('frames', '?')} frames ({rec.get('undecoded_frames', '?')} undecoded), "
                f"{rec.get('side_messages', '?')} side messages, {rec.get('bus_frames_dropped', '?')} bus frames "
                f"dropped")  # fmt: skip
        cpu = rec.get("cpu_s")
        if isinstance(cpu, dict) and all(isinstance(x, int | float) for x in cpu.values()):
            line += f"; its CPU {sum(cpu.values()):.2f} s: " + ", ".join(f"{k} {x:.2f}" for k, x in cpu.items())
        L.append(line)
    for e in r["events"]:
        L.append(f"event [{e.get('level')}] {e.get('source')}: {e.get('text')}")
    L.append(f"metadata: {', '.join(r['metadata'])}; attachments: {', '.join(r['attachments']) or '-'}")
    v = format_verdict(r.get("verdict"))
    if v is not None:
        L.append(v)
    return "\n".join(L)

