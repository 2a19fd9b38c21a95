"""The run verdict: one word a script can check, with the reason a person can read.

    ok               the bound(s) held and the timing stayed within the configured tolerances
    bound_violated   ||e|| (or ||e'||) reached the bound the run is held to
    timing_degraded  the bound held, but overruns or feedback timeouts exceeded their configured
                     fraction of the ticks, or frames were dropped or ignored: the run did not execute
                     the schedule it claims, so its numbers say little about the control law; or a
                     node died and its log was recovered from its spool (`run.recovered_logs`)

A violated bound in a run with degraded timing is reported as bound_violated with the timing named
in the reason (`hil twin` tells which of the two caused it).
"""

from __future__ import annotations

from typing import Any

OK, BOUND_VIOLATED, TIMING_DEGRADED = "ok", "bound_violated", "timing_degraded"


def verdict_of(summary: dict[str, Any], max_overrun_fraction: float, max_missed_feedback_fraction: float) -> tuple[str, str]:
    bound = []
    if summary.get("bound_holds") is False:
        bound.append(f"max ||e|| {summary['max_error_norm']:.4g} >= bound {summary['error_bound']:.4g}")
    if summary.get("velocity_bound_holds") is False:
        bound.append(f"max ||e'|| {summary['max_error_velocity_norm']:.4g} >= bound {summary['velocity_bound']:.4g}")
    timing = _timing_problems(summary, max_overrun_fraction, max_missed_feedback_fraction)
    if bound:
        return BOUND_VIOLATED, "; ".join(bound + timing)
    if timing:
        return TIMING_DEGRADED, "; ".join(timing)
    # the same words with or without timing statistics: a lockstep trace compares equal to `hil simulate`'s
    return OK, "bound held" if summary.get("error_bound") is not None else "no bound to hold"


def _timing_problems(s: dict[str, Any], max_over: float, max_missed: float) -> list[str]:
    out = []
    run, timing = s.get("run") or {}, s.get("timing") or {}
    recovered = run.get("recovered_logs") or []
    if recovered:  # a node died before its footer (hil.results.recover_spooled): its counts are unknown
        out.append(f"the {' and '.join(recovered)} log recovered from its spool (the node died; its counts unknown)")
    ticks = max(1, int(run.get("ticks_executed") or s.get("samples") or 0))
    lower = timing.get("lower") or {}
    for key, limit, what in (("overruns", max_over, "lower-loop overruns"),
                             ("missed_feedback", max_missed, "feedback timeouts")):  # fmt: skip
        n = int(lower.get(key) or 0)
        if n > limit * ticks:
            out.append(f"{what} {n} of {ticks} ticks ({100.0 * n / ticks:.2g} % > {100.0 * limit:.2g} %)")
    up = (timing.get("upper") or {}).get("overruns") or 0
    if up:
        out.append(f"upper-loop overruns {up}")
    bus = s.get("bus") or {}
    dropped = {k: v for k, v in (bus.get("dropped_frames") or {}).items() if v}
    if dropped:
        out.append("frames dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(dropped.items())))
    ignored = {node: sum(c.values()) for node, c in (bus.get("ignored_frames") or {}).items() if c and sum(c.values())}
    if ignored:
        out.append("frames ignored: " + ", ".join(f"{k} {v}" for k, v in sorted(ignored.items())))
    return out


def stamp(summary: dict[str, Any], cfg) -> dict[str, Any]:
    v, why = verdict_of(summary, cfg.metrics.max_overrun_fraction, cfg.metrics.max_missed_feedback_fraction)
    summary["verdict"] = v
    summary["verdict_reason"] = why
    return summary


def line(summary: dict[str, Any]) -> str:
    return f"verdict: {summary.get('verdict', '-')} ({summary.get('verdict_reason', '')})"
