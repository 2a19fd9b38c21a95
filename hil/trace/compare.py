"""`hil trace compare A B`: do two runs follow the same timeline, and how far apart are their signals?

Timeline: the per-tick frames (SYNC, TIME, TPDO, RPDO) of both traces, in order, compared by log_time,
id, flags and data. Other frames (heartbeats, NMT, EMCY: start-up and shut-down traffic of bus runs) are
listed per id but not compared. header.stamp (the host's receive clock) is never compared.

Signals: every numeric field of /can/decoded/<sync|time|feedback|command> (per frame name), /plant/truth,
/firmware/internals and /run/summary (except its host-dependent parts: run, timing, bus, and the
software version) is matched message by message in order and the largest |A - B| is reported with
where it occurred. /timing/<loop> (host scheduling) only with `include_timing`. Lockstep and simulate
traces of one config must show no divergence at all.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

from ..recording import schemas as sc
from ..recording.reader import Trace
from .common import TIMELINE_KINDS, FrameClassifier, fmt, id_text

SUMMARY_SKIP = {"run", "timing", "bus", "software_version", "design"}


def _flatten(obj: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(v, f"{prefix}.{k}" if prefix else k, out)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _flatten(v, f"{prefix}[{i}]", out)
    else:
        out[prefix] = obj


def _timeline(trace: Trace) -> tuple[list[tuple], dict[str, int]]:
    cls = FrameClassifier(trace)
    line, other = [], defaultdict(int)
    for t, p in trace.topic(sc.FRAMES):
        if cls.kind(p["id"], p["is_extended"]) in TIMELINE_KINDS:
            line.append((t, p["id"], p["is_extended"], p["is_fd"], p["is_rtr"], p["is_error"], p["data"]))
        else:
            name = cls.name(p["id"], p["is_extended"])
            other[f"{id_text(p['id'], p['is_extended'])}{' ' + name if name else ''}"] += 1
    return line, dict(other)


def _signal_streams(trace: Trace, include_timing: bool) -> dict[str, list[tuple[int, dict[str, Any]]]]:
    """stream name -> [(log_time, flat fields)]; decoded frames split per frame name."""
    out: dict[str, list] = defaultdict(list)
    for topic in trace.channels:
        if topic.startswith(sc.DECODED_PREFIX):
            if topic[len(sc.DECODED_PREFIX):] not in TIMELINE_KINDS:
                continue  # heartbeat / EMCY: counted with the other frames, not compared
            for t, p in trace.topic(topic):
                flat: dict[str, Any] = {}
                _flatten({k: v for k, v in p.items() if k not in ("frame", "cob_id", "node")}, "", flat)
                out[f"{topic}{{{p.get('frame')}}}"].append((t, flat))
        elif topic in (sc.TRUTH, sc.INTERNALS) or (include_timing and topic.startswith(sc.TIMING_PREFIX)):
            for t, p in trace.topic(topic):
                flat = {}
                _flatten(p, "", flat)
                out[topic].append((t, flat))
        elif topic == sc.SUMMARY:
            for _t, p in trace.topic(topic):
                flat = {}
                _flatten({k: v for k, v in p.items() if k not in SUMMARY_SKIP}, "", flat)
                out[topic].append((0, flat))  # when the summary was written is not a signal
    return out


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, int | float):
        return float(v)
    return None


def compare(a: Trace, b: Trace, *, tol: float = 0.0, include_timing: bool = False) -> dict[str, Any]:
    """The comparison as plain data; ``same`` is True when the timelines are equal and no signal diverges
    by more than `tol` (absolute)."""
    la, oa = _timeline(a)
    lb, ob = _timeline(b)
    first = None
    n_data = n_time = 0
    max_dt = 0
    for i, (x, y) in enumerate(zip(la, lb)):
        dt = abs(x[0] - y[0])
        max_dt = max(max_dt, dt)
        same_frame = x[1:] == y[1:]
        if not same_frame:
            n_data += 1
        if dt:
            n_time += 1
        if first is None and (dt or not same_frame):
            first = {"index": i, "a": _frame_text(x), "b": _frame_text(y)}
    timeline = {"frames_a": len(la), "frames_b": len(lb), "frames_differing": n_data, "times_differing": n_time,
                "max_time_difference_ns": max_dt, "first_difference": first,
                "same": len(la) == len(lb) and n_data == 0 and n_time == 0, "other_frames_a": oa,
                "other_frames_b": ob}  # fmt: skip

    sa, sb = _signal_streams(a, include_timing), _signal_streams(b, include_timing)
    signals: list[dict[str, Any]] = []
    only_a = sorted(set(sa) - set(sb))
    only_b = sorted(set(sb) - set(sa))
    diverging = False
    for stream in sorted(set(sa) & set(sb)):
        xa, xb = sa[stream], sb[stream]
        fields: dict[str, dict[str, Any]] = {}
        dt_max, dt_at = 0, None
        for (ta, fa), (tb, fb) in zip(xa, xb):
            if ta != tb and abs(ta - tb) > dt_max:
                dt_max, dt_at = abs(ta - tb), ta * 1e-9
            for key in fa.keys() | fb.keys():
                va, vb = fa.get(key), fb.get(key)
                rec = fields.get(key)
                if rec is None:
                    rec = fields[key] = {"max_abs": 0.0, "at_s": None, "mismatches": 0, "compared": 0}
                rec["compared"] += 1
                na, nb = _number(va), _number(vb)
                if na is not None and nb is not None:
                    if math.isnan(na) and math.isnan(nb):
                        continue
                    d = abs(na - nb)
                    if d > rec["max_abs"] or (math.isnan(d) and not math.isnan(rec["max_abs"])):
                        rec["max_abs"], rec["at_s"] = d, ta * 1e-9
                elif va != vb:
                    rec["mismatches"] += 1
                    if rec["at_s"] is None:
                        rec["at_s"] = ta * 1e-9
        for key in sorted(fields):
            r = fields[key]
            bad = r["mismatches"] > 0 or not (r["max_abs"] <= tol)
            diverging |= bad
            signals.append({"signal": f"{stream}.{key}", "stream": stream, "field": key, **r, "diverges": bad})
        if dt_max:
            diverging = True
            signals.append({"signal": f"{stream} (log_time)", "stream": stream, "field": "(log_time, ns)",
                            "max_abs": float(dt_max), "at_s": dt_at, "mismatches": 0, "compared": min(len(xa), len(xb)),
                            "diverges": True})  # fmt: skip
        if len(xa) != len(xb):
            diverging = True
            signals.append({"signal": f"{stream} (messages)", "stream": stream, "field": "(message count)", "max_abs": float(abs(len(xa) - len(xb))),
                            "at_s": None, "mismatches": abs(len(xa) - len(xb)), "compared": min(len(xa), len(xb)),
                            "diverges": True, "counts": [len(xa), len(xb)]})  # fmt: skip
    same = timeline["same"] and not diverging and not only_a and not only_b
    return {"a": str(a.path), "b": str(b.path), "tol": tol, "timeline": timeline, "signals": signals,
            "streams_only_in_a": only_a, "streams_only_in_b": only_b, "same": same,
            "notes": [n for n in (a.note, b.note) if n]}  # fmt: skip


def _frame_text(f: tuple) -> str:
    import base64  # noqa: PLC0415

    t, cob, ext, _fd, rtr, err, data = f
    flags = "".join(c for c, on in (("R", rtr), ("E", err)) if on)
    return f"t={t} ns {id_text(cob, ext)}{' ' + flags if flags else ''} [{base64.b64decode(data).hex()}]"


def format_compare(r: dict[str, Any], all_signals: bool = False) -> str:
    L = [f"A: {r['a']}", f"B: {r['b']}"]
    for n in r["notes"]:
        L.append(f"  note: {n}")
    tl = r["timeline"]
    if tl["same"]:
        L.append(f"timeline: same ({tl['frames_a']} SYNC/TIME/TPDO/RPDO frames identical in log_time, id and data)")
    else:
        L.append(f"timeline: DIFFERENT: {tl['frames_a']} vs {tl['frames_b']} frames, {tl['frames_differing']} differ "
                 f"in id/data, {tl['times_differing']} in time (max {tl['max_time_difference_ns']} ns)")
        if tl["first_difference"]:
            fd = tl["first_difference"]
            L.append(f"  first difference at frame {fd['index']}: A {fd['a']}  |  B {fd['b']}")
        elif tl["frames_a"] != tl["frames_b"]:
            L.append(f"  one timeline is a prefix of the other (first {min(tl['frames_a'], tl['frames_b'])} frames equal)")
    for side in ("a", "b"):
        other = tl[f"other_frames_{side}"]
        if other:
            L.append(f"other frames in {side.upper()} (not compared): " + ", ".join(f"{k} x{v}" for k, v in other.items()))
    div = [s for s in r["signals"] if s["diverges"]]
    L.append(f"signals: {len(r['signals'])} compared, {len(div)} diverge (tolerance {r['tol']:g})")
    # the largest divergence per stream, then every diverging field
    by_stream: dict[str, dict[str, Any]] = {}
    for s in r["signals"]:
        stream = s["stream"]
        best = by_stream.get(stream)
        if best is None or s["max_abs"] > best["max_abs"] or s["mismatches"] > best["mismatches"]:
            by_stream[stream] = s
    shown = r["signals"] if all_signals else div
    L.append("  largest divergence per stream:")
    for stream, s in by_stream.items():
        at = f" at t={fmt(s['at_s'], 9)} s" if s["at_s"] is not None and (s["max_abs"] or s["mismatches"]) else ""
        mm = f", {s['mismatches']} non-numeric mismatches" if s["mismatches"] else ""
        L.append(f"    {stream:<40} {s['field']:<24} {fmt(s['max_abs'], 6)}{mm}{at}")
    if shown:
        L.append("  diverging signals:" if not all_signals else "  all signals:")
        for s in shown:
            at = f" at t={fmt(s['at_s'], 9)} s" if s["at_s"] is not None else ""
            L.append(f"    {s['signal']:<70} max |A-B| {fmt(s['max_abs'], 6)}"
                     f"{', mismatches ' + str(s['mismatches']) if s['mismatches'] else ''}{at}")
    for side, key in (("A", "streams_only_in_a"), ("B", "streams_only_in_b")):
        if r[key]:
            L.append(f"only in {side}: {', '.join(r[key])}")
    L.append("verdict: same timeline, no divergence" if r["same"] else "verdict: the runs DIFFER")
    return "\n".join(L)
