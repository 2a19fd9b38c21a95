"""results.csv (one row per run) and the margin-to-bound plots of a sweep."""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

FIXED_COLUMNS = ("seed", "max_error_norm", "error_bound", "bound_holds", "margin", "margin_relative",
                 "max_error_velocity_norm", "velocity_bound", "velocity_bound_holds")  # fmt: skip


def metrics(summary: dict[str, Any]) -> dict[str, Any]:
    """The per-run numbers of a summary.json that a sweep tabulates."""
    e = summary.get("max_error_norm")
    b = summary.get("error_bound")
    margin = (b - e) if (b is not None and e is not None and math.isfinite(e)) else None
    ch = summary.get("chattering") or {}
    lower = (summary.get("timing") or {}).get("lower") or {}
    return {
        "max_error_norm": e,
        "error_bound": b,
        "bound_holds": summary.get("bound_holds"),
        "margin": margin,
        "margin_relative": (margin / b) if (margin is not None and b) else None,
        "max_error_velocity_norm": summary.get("max_error_velocity_norm"),
        "velocity_bound": summary.get("velocity_bound"),
        "velocity_bound_holds": summary.get("velocity_bound_holds"),
        "tv": list(ch.get("total_variation_per_s") or []),
        "ripple": list(ch.get("ripple_amplitude") or []),
        "switching_gain_mean": summary.get("switching_gain_mean"),
        "overruns": lower.get("overruns"),
        "missed_feedback": lower.get("missed_feedback"),
        # timing models (virtual time): mean SYNC -> torque applied, and the wire model's bus load
        "latency_mean_us": _us(((summary.get("timing") or {}).get("sensor_to_actuation_ns") or {}).get("mean")),
        "bus_load": (summary.get("timing_model") or {}).get("bus_load"),
    }


def _us(ns: float | None) -> float | None:
    return None if ns is None else ns / 1e3


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def columns(axes, runs, with_host: bool) -> list[str]:
    n = max((len(metrics(r.summary)["tv"]) for r in runs if r.summary), default=0)
    cols: list[str] = []
    for a in axes:
        cols.append(a.key)
        if a.in_T:
            cols.append(f"{a.key}/T")
    cols += list(FIXED_COLUMNS)
    cols += [f"tv_per_s_{j + 1}" for j in range(n)] + [f"ripple_{j + 1}" for j in range(n)]
    cols += ["switching_gain_mean", "overruns", "missed_feedback", "latency_mean_us", "bus_load"]
    if with_host:
        cols.append("host")
    cols.append("key")
    return cols


def row(axes, run, cols: list[str]) -> dict[str, str]:
    m = metrics(run.summary)
    d: dict[str, Any] = {"seed": run.seed, "key": run.key, "host": run.host_text}
    for a in axes:
        d[a.key] = run.resolved[a.key]
        if a.in_T:
            d[f"{a.key}/T"] = run.in_T[a.key]
    for c in FIXED_COLUMNS[1:]:
        d[c] = m[c]
    for j, v in enumerate(m["tv"]):
        d[f"tv_per_s_{j + 1}"] = v
    for j, v in enumerate(m["ripple"]):
        d[f"ripple_{j + 1}"] = v
    for c in ("switching_gain_mean", "overruns", "missed_feedback", "latency_mean_us", "bus_load"):
        d[c] = m[c]
    return {c: _cell(d.get(c)) for c in cols}


def csv_text(axes, runs, with_host: bool = False) -> str:
    done = [r for r in runs if r.summary is not None]
    cols = columns(axes, done, with_host)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in done:
        w.writerow(row(axes, r, cols))
    return buf.getvalue()


def _x_of(axis, run) -> Any:
    return run.in_T[axis.key] if axis.in_T else run.resolved[axis.key]


def _label(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def plot_margins(axes, runs, out_dir: Path, title: str) -> list[Path]:
    """One PNG per swept key: max ||e|| with the bound (top) and the margin bound - max ||e|| (bottom)
    against the key; per value the median over seeds, the band from min to max; one line per
    combination of the other keys (up to 6; beyond that the band spans them too)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [r for r in runs if r.summary is not None and metrics(r.summary)["margin"] is not None]
    written = []
    for a in axes:
        others = [b for b in axes if b.key != a.key]
        groups: dict[tuple, list] = defaultdict(list)
        for r in done:
            groups[tuple(_label(_x_of(b, r)) for b in others)].append(r)
        if len(groups) > 6:
            groups = {("all",): done}
        xs_all = [_x_of(a, r) for r in done]
        numeric = all(isinstance(x, int | float) and not isinstance(x, bool) for x in xs_all)
        cats = sorted({str(x) for x in xs_all}) if not numeric else None
        fig, (ax_e, ax_m) = plt.subplots(2, 1, sharex=True, figsize=(7, 6.5))
        for gkey, rs in groups.items():
            by_x: dict[Any, list] = defaultdict(list)
            for r in rs:
                by_x[_x_of(a, r)].append(r)
            xs = sorted(by_x) if numeric else sorted(by_x, key=str)
            px = xs if numeric else [cats.index(str(x)) for x in xs]
            lab = ", ".join(f"{b.key}={v}" for b, v in zip(others, gkey)) if others and gkey != ("all",) else None
            if gkey == ("all",) and others:
                lab = "spread over seeds and the other keys"
            for ax, field_ in ((ax_e, "max_error_norm"), (ax_m, "margin")):
                vals = [sorted(metrics(r.summary)[field_] for r in by_x[x]) for x in xs]
                med = [v[len(v) // 2] if len(v) % 2 else 0.5 * (v[len(v) // 2 - 1] + v[len(v) // 2]) for v in vals]
                (line,) = ax.plot(px, med, marker="o", label=lab if ax is ax_e else None)
                ax.fill_between(px, [v[0] for v in vals], [v[-1] for v in vals], alpha=0.2, color=line.get_color())
        bounds = defaultdict(list)
        for r in done:
            bounds[_x_of(a, r)].append(metrics(r.summary)["error_bound"])
        bx = sorted(bounds) if numeric else sorted(bounds, key=str)
        bpx = bx if numeric else [cats.index(str(x)) for x in bx]
        basis = next((r.summary.get("bound_basis") for r in done if r.summary.get("bound_basis")), None)
        ax_e.plot(bpx, [min(bounds[x]) for x in bx], "k--", label="bound" + (f" ({_short(basis)})" if basis else ""))
        ax_m.axhline(0.0, color="k", linestyle="--", label="bound (margin 0)")
        ax_e.set_ylabel("max ||e||")
        ax_m.set_ylabel("margin: bound - max ||e||")
        ax_m.set_xlabel(f"{a.key} [T]" if a.in_T else a.key)
        if not numeric:
            ax_m.set_xticks(range(len(cats)), cats)
        ax_e.set_title(f"{title}: median over seeds, band min..max")
        ax_e.legend(fontsize=7)
        ax_m.legend(fontsize=7)
        for ax in (ax_e, ax_m):
            ax.grid(True, alpha=0.3)
        fig.tight_layout()
        p = out_dir / f"margin_{a.key.replace('.', '_').replace('/', '_')}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written


def _short(basis: str) -> str:
    s = str(basis)
    return s if len(s) <= 50 else s[:47] + "..."
