"""Reporting of bus runs: percentiles, SYNC -> actuation latency matching, the `timing` section and its text."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from ..config import RunConfig
from ..results import FirmwareLog, PlantLog


def percentiles_us(values) -> dict[str, Any]:
    """count, p50, p99, max of ns values, in us (numpy 'linear' percentiles); None where empty."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"count": 0, "p50_us": None, "p99_us": None, "max_us": None}
    p50, p99 = np.percentile(a, [50.0, 99.0])
    return {"count": int(a.size), "p50_us": float(p50) / 1e3, "p99_us": float(p99) / 1e3, "max_us": float(a.max()) / 1e3}


def latency_by_tick(P: PlantLog, F: FirmwareLog) -> dict[int, int]:
    """tick k -> SYNC sent (firmware) to torque applied (plant), ns, on the shared CLOCK_MONOTONIC: each
    application is matched to the last SYNC the plant received before it."""
    tx, rx, ap = F.sync_tx_mono, P.sync_rx_mono, P.apply_mono
    out: dict[int, int] = {}
    if tx.size and rx.size and ap.size:
        idx = np.searchsorted(rx, ap, side="right") - 1
        ks = F.tick_k.tolist()
        for a, i in zip(ap.tolist(), idx.tolist()):
            if 0 <= i < tx.size:
                out[ks[i]] = a - int(tx[i])
    return out


def _increasing(a: np.ndarray) -> bool:
    return bool(a.size < 2 or np.all(a[1:] > a[:-1]))


def _latency_rows(P: PlantLog, F: FirmwareLog) -> tuple[np.ndarray, np.ndarray] | None:
    """`latency_by_tick` as (row of F.tick_k, latency ns) in row order, from numpy columns (no dict of a
    Python int pair per tick); None where the dict's rule does not reduce to rows (repeated tick numbers,
    more SYNCs sent than ticks executed): the caller takes `latency_by_tick` then."""
    tx, rx, ap = F.sync_tx_mono, P.sync_rx_mono, P.apply_mono
    empty = np.zeros(0, dtype=np.int64)
    if not (tx.size and rx.size and ap.size):
        return empty, empty
    if tx.size > F.tick_k.size or not _increasing(F.tick_k):
        return None
    idx = np.searchsorted(rx, ap, side="right") - 1
    ok = (idx >= 0) & (idx < tx.size)
    idx, ap = idx[ok], ap[ok]
    # the dict keeps the last application matched to a SYNC: the first of each row in reversed order
    rows, first = np.unique(idx[::-1], return_index=True)
    last = idx.size - 1 - first
    return rows, ap[last].astype(np.int64) - tx[rows].astype(np.int64)


def timing_rows(cfg: RunConfig, P: PlantLog, F: FirmwareLog) -> list[dict[str, Any]]:
    """One row per executed lower-loop tick for the trace's /timing channel."""
    T = cfg.lower_period_ns
    comp = dict(zip(F.computed_k.tolist(), F.compute_lower_ns.tolist()))
    lat = latency_by_tick(P, F)
    sample, applied = plant_instants_by_tick(P, F)
    rows, prev = [], -1
    for k, late in zip(F.tick_k.tolist(), F.lateness_ns.tolist()):
        row = {"t_ns": k * T, "k": k, "lateness_ns": late, "overrun": k - prev - 1, "missed_feedback": k not in comp}
        if k in comp:
            row["compute_ns"] = comp[k]
        if k in lat:
            row["latency_ns"] = lat[k]
        if k in sample:
            row["sample_ns"], row["sample_seq"] = sample[k]
        if k in applied:
            row["applied_ns"], row["applied_seq"] = applied[k]
        rows.append(row)
        prev = k
    return rows


_INSTANT_KEYS = ("k", "sample_ns", "sample_seq", "applied_ns", "applied_seq", "latency_ns")


def plant_instant_messages(cfg: RunConfig, P: PlantLog, F: FirmwareLog) -> list[tuple[str, int, dict[str, Any]]]:
    """(/plant/instants, log time, payload) per executed tick whose plant instants are known (`timing_rows`)."""
    from ..recording.schemas import PLANT_INSTANTS

    return [(PLANT_INSTANTS, r["t_ns"], {key: r[key] for key in _INSTANT_KEYS if key in r})
            for r in timing_rows(cfg, P, F) if "sample_ns" in r]


def plant_instant_columns(cfg: RunConfig, P: PlantLog, F: FirmwareLog) -> Iterator[tuple[str, list[int], tuple[str, ...], list[list[int]]]]:
    """`plant_instant_messages` as column records (topic, log times, names, columns), one per run of ticks
    with one set of keys and at most COLUMN_ROWS rows (the records `SideChannel.send_columns` makes of
    those runs, so the trace gets the same messages in the same datagrams), built from the logs' numpy
    columns a record at a time: a long run's instants never exist as Python objects per tick (they were
    most of the launcher's end-of-run memory). Logs the column rule does not cover (repeated tick numbers)
    take `plant_instant_messages`."""
    from ..recording.schemas import PLANT_INSTANTS
    from ..recording.side import COLUMN_ROWS

    ticks, computed = F.tick_k, F.computed_k
    lat = _latency_rows(P, F)
    if lat is None or not _increasing(computed):
        yield from _runs_as_columns(plant_instant_messages(cfg, P, F))
        return
    n = ticks.size
    st, sq, at, aq = P.sample_t_ns, P.sample_seq, P.applied_t_ns, P.applied_seq
    if not n or st.size != n:  # as plant_instants_by_tick: the samples do not match the ticks
        return
    ns = min(n, sq.size, F.lateness_ns.size)  # the rows of timing_rows that have a sample (zip's lengths)
    if not ns:
        return
    has_app = np.zeros(n, dtype=bool)
    app_t = np.zeros(n, dtype=np.int64)
    app_q = np.zeros(n, dtype=np.int64)
    if at.size in (computed.size, computed.size - 1):
        m = min(computed.size, at.size, aq.size)
        c = computed[:m]
        j = np.minimum(np.searchsorted(c, ticks), max(m - 1, 0))
        if m:
            has_app = c[j] == ticks
            app_t[has_app], app_q[has_app] = at[j[has_app]], aq[j[has_app]]
    has_lat = np.zeros(n, dtype=bool)
    lat_v = np.zeros(n, dtype=np.int64)
    has_lat[lat[0]] = True
    lat_v[lat[0]] = lat[1]
    times = ticks.astype(np.int64) * cfg.lower_period_ns
    code = has_app[:ns].astype(np.int8) * 2 + has_lat[:ns]
    edges = [0, *(np.flatnonzero(code[1:] != code[:-1]) + 1).tolist(), ns]
    for g0, g1 in zip(edges[:-1], edges[1:]):
        cols = [ticks, st, sq]
        if has_app[g0]:
            cols += [app_t, app_q]
        if has_lat[g0]:
            cols.append(lat_v)
        names = _INSTANT_KEYS[:3] + (_INSTANT_KEYS[3:5] if has_app[g0] else ()) + (_INSTANT_KEYS[5:] if has_lat[g0] else ())
        for a in range(g0, g1, COLUMN_ROWS):
            b = min(g1, a + COLUMN_ROWS)
            yield PLANT_INSTANTS, times[a:b].tolist(), names, [c[a:b].tolist() for c in cols]


def _runs_as_columns(messages) -> Iterator[tuple[str, list[int], tuple[str, ...], list[list]]]:
    """(topic, log_time, payload) messages as column records, a record per run of one topic and one set of keys."""
    key, times, rows = None, [], []
    for topic, t, payload in messages:
        k = (topic, tuple(payload))
        if k != key:
            if rows:
                yield key[0], times, key[1], [[r[n] for r in rows] for n in key[1]]
            key, times, rows = k, [], []
        times.append(int(t))
        rows.append(payload)
    if rows:
        yield key[0], times, key[1], [[r[n] for r in rows] for n in key[1]]


def plant_instants_by_tick(P: PlantLog, F: FirmwareLog) -> tuple[dict[int, tuple[int, int]], dict[int, tuple[int, int]]]:
    """tick k -> (plant time, event number) of its sample and of its torque application.

    The plant answers every SYNC the firmware sent, in order (the i-th sample is tick tick_k[i]), and
    applies every complete RPDO set in order (the j-th application is computed tick computed_k[j]);
    when the counts say a frame was lost on the way, the ticks cannot be matched and nothing is returned."""
    ticks, computed = F.tick_k.tolist(), F.computed_k.tolist()
    st, sq, at, aq = (P.sample_t_ns.tolist(), P.sample_seq.tolist(), P.applied_t_ns.tolist(), P.applied_seq.tolist())
    sample = {k: (t, q) for k, t, q in zip(ticks, st, sq)} if len(st) == len(ticks) else {}
    ok = len(at) in (len(computed), len(computed) - 1)  # the last command may arrive after the plant stopped
    applied = {k: (t, q) for k, t, q in zip(computed, at, aq)} if sample and ok else {}
    return sample, applied


def timing(cfg: RunConfig, P: PlantLog, F: FirmwareLog) -> dict[str, Any]:
    ratio = cfg.upper_ratio
    k, lat = F.tick_k, F.lateness_ns
    out: dict[str, Any] = {
        "lower": {"lateness": percentiles_us(lat), "computation": percentiles_us(F.compute_lower_ns),
                  "overruns": int(F.overruns), "missed_feedback": int(F.missed_feedback),
                  "stale_feedback_discarded": int(F.stale_feedback)},  # fmt: skip
    }
    if ratio > 1:
        up = lat[(k % ratio) == 0] if lat.size == k.size else lat[:0]
        out["upper"] = {"lateness": percentiles_us(up), "computation": percentiles_us(F.compute_upper_ns),
                        "overruns": int(np.count_nonzero(np.diff(k // ratio) > 1)) if k.size > 1 else 0}  # fmt: skip
        modelled = ((F.timing_model or {}).get("timing") or {}).get("upper")
        if modelled:  # lockstep with timing models: the modelled upper-loop overruns, as in `hil simulate`
            out["upper"]["overruns"] = int(modelled["overruns"])
    else:
        out["lower"]["computation_including_upper_part"] = True
    lat = _latency_rows(P, F)
    out["sensor_to_actuation"] = percentiles_us(list(latency_by_tick(P, F).values()) if lat is None else lat[1])
    out["note"] = ("lateness: wake-up minus absolute deadline (real time only); computation: update time per loop; "
                   "sensor_to_actuation: SYNC sent -> torque applied in the plant (wall clock, both modes)")  # fmt: skip
    return out


def timing_text(summary: dict) -> str:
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
        w = b.get("wire_accurate")
        if w:  # the wire-accurate local bus (hil.transports.localbus.wiresched)
            q, late = w["queueing_delay_us"], w["hub_delivery_late_us"]
            load = w.get("bus_load_percent_peak_100ms")
            lines.append(f"  wire-accurate bus: {w['frames']} frames, load {_f(load)} % (busiest 100 ms), queueing delay "
                         f"p50/p99/max {_f(q.get('p50'))}/{_f(q.get('p99'))}/{_f(q.get('max'))} us, hub delivery late "
                         f"p50/p99 {_f(late.get('p50'))}/{_f(late.get('p99'))} us")  # fmt: skip
        for node, counts in (b.get("ignored_frames") or {}).items():
            if counts:
                lines.append(f"  frames ignored by the {node}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return "\n".join(lines)


def _f(v) -> str:
    return "-" if v is None else f"{v:.1f}"
