"""`hil trace plot`: thesis-style PNG figures of a trace (matplotlib, Agg; no display needed).

    error_norm.png      ||e(t)|| (/plant/truth error_norm: at each lower-loop tick by default, at each integrator
                        step with run.trace_truth_decimation: 1) against the design bound,
                        and the firmware's sampled ||e_k|| (/firmware/internals e); where the scheme has
                        a velocity bound (summary / internals velocity_bound: Ch.6 2 lam eps, Ch.2 eps_V),
                        a second panel: ||e'(t)|| (/plant/truth error_velocity_norm) and the sampled
                        ||de_k|| against it
    torques.png         per joint, on two axes: commanded (firmware internals u, with the linearizing
                        part u_L; the decoded RPDO torques where the trace has no internals) and applied
                        (/plant/truth tau), each raw (thin) with its centred 40 ms moving average (bold) so
                        that a chattering run stays readable
    switching_gain.png  the switching gain and the weighting z / W of the robust term
    timing.png          histograms of wake-up lateness, computation time and sensor-to-actuation
                        latency (/timing/<loop>), and SYNC -> RPDO latency from the frames

Overruns (/timing/<loop> `overrun`: a flag, or the number of cycles skipped before this one) and missed
feedback (the `missed_feedback` field where the trace has it, else a real-time firmware cycle without a
computation time: `hil.trace.common.missed_feedback`) are marked on the time axis of error_norm.png and
torques.png (vertical lines, counted in the legend).

The data behind each figure come from a function of its own (`error_series`, `torque_series`,
`timing_marks`, `moving_average`), which the tests check against the trace's messages.
A figure whose channels are empty is skipped (the list of written files says which were made).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..recording import schemas as sc
from ..recording.reader import Trace
from .common import FrameClassifier, OutputError, cannot_write, flag_count, missed_feedback

DPI = 120
#: moving-average window of the torque plot (the summary's ripple_window_s default)
MOVING_AVERAGE_S = 0.040


def _series(msgs: list[tuple[int, Any]], key: str) -> tuple[np.ndarray, np.ndarray]:
    rows = [(t, p[key]) for t, p in msgs if p.get(key) is not None]
    if not rows:
        return np.zeros(0), np.zeros(0)
    t = np.asarray([r[0] for r in rows], dtype=float) * 1e-9
    return t, np.asarray([r[1] for r in rows], dtype=float)


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def _title(trace: Trace) -> str:
    s = trace.summary() or {}
    cfg = trace.metadata.get("config", {})
    name = s.get("config") or cfg.get("name") or trace.path.stem
    scheme = s.get("scheme") or cfg.get("scheme") or ""
    mode = trace.metadata.get("run", {}).get("mode", "")
    return f"{name} ({scheme}, {mode})" if scheme else name


@dataclass
class Series:
    """One plotted line: times [s], values, its label."""

    t: np.ndarray
    v: np.ndarray
    label: str


@dataclass
class Mark:
    """Cycles of one loop with an overrun or a missed feedback: times [s] and how many each (skipped cycles)."""

    kind: str  # "overrun" | "missed_feedback"
    loop: str
    t: np.ndarray
    count: np.ndarray

    @property
    def total(self) -> int:
        return int(self.count.sum())


def timing_marks(trace: Trace) -> list[Mark]:
    """Overruns and missed feedback of every /timing/<loop> channel (only kinds that occur)."""
    out = []
    for topic in trace.topics(sc.TIMING_PREFIX):
        loop = topic[len(sc.TIMING_PREFIX) :]
        msgs = trace.topic(topic)
        mf = missed_feedback(trace, topic)
        counts = {"overrun": [flag_count(p.get("overrun")) for _t, p in msgs],
                  "missed_feedback": mf[0] if mf is not None else []}  # fmt: skip
        for kind, c in counts.items():
            rows = [(t, n) for (t, _p), n in zip(msgs, c) if n]
            if rows:
                out.append(Mark(kind, loop, np.asarray([r[0] for r in rows], dtype=float) * 1e-9,
                                np.asarray([r[1] for r in rows], dtype=np.int64)))  # fmt: skip
    return out


def _bound(trace: Trace, key: str) -> float | None:
    """The summary's bound `key`, else the first one /firmware/internals carries."""
    s = trace.summary() or {}
    if s.get(key) is not None:
        return float(s[key])
    _t, b = _series(trace.topic(sc.INTERNALS), key)
    return float(b[0]) if b.size else None


def _sampled_norm(msgs, key: str, label: str) -> Series | None:
    t, v = _series(msgs, key)
    if not t.size:
        return None
    return Series(t, np.linalg.norm(v.reshape(len(t), -1), axis=1), label)


def _velocity_bound_name(scheme: str) -> str:
    if scheme.startswith("ch6"):
        return "2 lam eps"
    if scheme.startswith("ch2"):
        return "eps_V"
    return "velocity bound"


def error_series(trace: Trace) -> dict[str, Any]:
    """The data of error_norm.png.

    {"position": [Series], "bound": float | None, "velocity": [Series] (empty without a velocity bound),
    "velocity_bound": float | None, "velocity_bound_name", "bound_from_s", "t_end"}"""
    truth, internals = trace.topic(sc.TRUTH), trace.topic(sc.INTERNALS)
    s = trace.summary() or {}
    pos: list[Series] = []
    t, e = _series(truth, "error_norm")
    if t.size:
        pos.append(Series(t, e, "||e(t)|| (plant ground truth)"))
    fw = _sampled_norm(internals, "e", "||e_k|| (firmware, sampled)")
    if fw is not None:
        pos.append(fw)
    vb = _bound(trace, "velocity_bound")
    vel: list[Series] = []
    if vb is not None:
        t, ev = _series(truth, "error_velocity_norm")
        if t.size:
            vel.append(Series(t, ev, "||e'(t)|| (plant ground truth)"))
        fw = _sampled_norm(internals, "de", "||de_k|| (firmware, sampled)")
        if fw is not None:
            vel.append(fw)
    ends = [x.t[-1] for x in pos + vel if x.t.size]
    return {"position": pos, "bound": _bound(trace, "error_bound"), "velocity": vel, "velocity_bound": vb,
            "velocity_bound_name": _velocity_bound_name(str(s.get("scheme") or "")),
            "bound_from_s": float(s.get("bound_evaluated_from_s") or 0.0), "t_end": max(ends) if ends else 0.0}  # fmt: skip


_MARK_STYLE = {"overrun": ("C3", "-"), "missed_feedback": ("C4", "--")}


def _draw_marks(ax, marks: list[Mark], legend: bool = True, height: float = 1.0) -> None:
    """Vertical lines at the marked cycles (full height, or a rug of `height` of the axes at the bottom)."""
    for m in marks:
        color, ls = _MARK_STYLE.get(m.kind, ("k", "-"))
        label = f"{m.loop} {m.kind.replace('_', ' ')} ({m.total} cycles)" if legend else None
        ax.vlines(m.t, 0.0, height, transform=ax.get_xaxis_transform(), colors=color, linestyles=ls,
                  lw=0.6 if height >= 1.0 else 0.9, alpha=0.35 if height >= 1.0 else 0.9, label=label)  # fmt: skip


def _legend_outside(ax, fontsize: int = 8) -> None:
    ax.legend(fontsize=fontsize, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def plot_error(trace: Trace, path: Path) -> Path | None:
    d = error_series(trace)
    if not d["position"]:
        return None
    marks = timing_marks(trace)
    panels = [("error norm", d["position"], d["bound"], "bound")]
    if d["velocity_bound"] is not None and d["velocity"]:
        panels.append(("velocity error norm [rad/s]", d["velocity"], d["velocity_bound"], d["velocity_bound_name"]))
    fig = Figure(figsize=(10.5, 3.6 * len(panels) + 0.9))
    s = trace.summary() or {}
    ax0 = None
    for i, (ylabel, series, bound, bname) in enumerate(panels):
        ax = fig.add_subplot(len(panels), 1, i + 1, sharex=ax0)
        ax0 = ax0 or ax
        for x in series:
            if x.label.startswith("||e") and "sampled" not in x.label:
                ax.plot(x.t, x.v, lw=1.0, label=x.label)
            else:
                ax.plot(x.t, x.v, ".", ms=2, alpha=0.6, label=x.label)
        if bound is not None:
            ax.hlines(bound, d["bound_from_s"], d["t_end"], colors="C3", linestyles="--",
                      label=f"{bname} {bound:g}")  # fmt: skip
        _draw_marks(ax, marks)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        _legend_outside(ax)
        if i < len(panels) - 1:
            ax.tick_params(labelbottom=False)
    ax.set_xlabel("t [s]")
    title = _title(trace) + (f"\n{s['error_norm_definition']}" if s.get("error_norm_definition") else "")
    ax0.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def moving_average(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Centred moving average over `window_s` of a zero-order-hold signal, at its sample times.

    x[i] holds from t[i] to t[i+1] (the last sample for the median positive step); the average at t[i] is the
    exact mean of the held signal over [t[i] - w/2, t[i] + w/2], clipped to the signal's span (so the
    grid may be non-uniform and the ends use the part of the window that exists)."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if t.size < 2:
        return x.copy()
    d = np.diff(t)
    step = float(np.median(d[d > 0])) if (d > 0).any() else window_s
    knots = np.append(t, t[-1] + step)
    cum = np.concatenate([[0.0], np.cumsum(x * np.diff(knots))])
    a = np.clip(t - window_s / 2, knots[0], knots[-1])
    b = np.clip(t + window_s / 2, knots[0], knots[-1])
    return (np.interp(b, knots, cum) - np.interp(a, knots, cum)) / (b - a)


def _commanded_from_rpdo(trace: Trace, n: int) -> list[Series | None]:
    """Per joint: the torque the decoded RPDOs carry (signal torque_<j>, N m), at the frames' log_time."""
    out: list[Series | None] = []
    msgs = trace.topic(sc.decoded_topic("command"))
    for j in range(n):
        t, v = _series(msgs, f"torque_{j + 1}")
        out.append(Series(t, v, "commanded (decoded RPDO)") if t.size else None)
    return out


def _n_joints(msgs, key: str) -> int:
    return max((len(p[key]) for _t, p in msgs[:1] if isinstance(p.get(key), list)), default=0)


def torque_series(trace: Trace, window_s: float = MOVING_AVERAGE_S) -> list[dict[str, Any]]:
    """The data of torques.png, per joint: {"commanded": Series | None, "commanded_avg", "u_L": Series | None,
    "applied": Series | None, "applied_avg"} (the *_avg: `moving_average` over window_s)."""
    internals, truth = trace.topic(sc.INTERNALS), trace.topic(sc.TRUTH)
    ti, u = _series(internals, "u")
    tl, ul = _series(internals, "u_L")
    tt, tau = _series(truth, "tau")
    rpdo_msgs = trace.topic(sc.decoded_topic("command"))
    n_rpdo = max((int(k.split("_")[-1]) for _t, p in rpdo_msgs for k in p if k.startswith("torque_")
                  and k.split("_")[-1].isdigit()), default=0)  # fmt: skip
    n = max(_n_joints(internals, "u"), _n_joints(truth, "tau"), n_rpdo)
    rpdo = _commanded_from_rpdo(trace, n) if u.ndim != 2 else [None] * n
    out = []
    for j in range(n):
        if u.ndim == 2 and u.shape[1] > j:
            cmd = Series(ti, u[:, j], "commanded u (firmware)")
        else:
            cmd = rpdo[j]
        app = Series(tt, tau[:, j], "applied tau (plant)") if tau.ndim == 2 and tau.shape[1] > j else None
        out.append({
            "commanded": cmd,
            "commanded_avg": Series(cmd.t, moving_average(cmd.t, cmd.v, window_s), f"{window_s * 1e3:g} ms average")
            if cmd is not None else None,
            "u_L": Series(tl, ul[:, j], "u_L (firmware)") if ul.ndim == 2 and ul.shape[1] > j else None,
            "applied": app,
            "applied_avg": Series(app.t, moving_average(app.t, app.v, window_s), f"{window_s * 1e3:g} ms average")
            if app is not None else None,
        })  # fmt: skip
    return out


def plot_torques(trace: Trace, path: Path, window_s: float = MOVING_AVERAGE_S) -> Path | None:
    joints = torque_series(trace, window_s)
    if not joints:
        return None
    marks = timing_marks(trace)
    n = len(joints)
    fig = Figure(figsize=(11, 3.2 * n + 0.6))
    axes = []
    for j, d in enumerate(joints):
        ax_c = fig.add_subplot(2 * n, 1, 2 * j + 1, sharex=axes[0] if axes else None)
        ax_a = fig.add_subplot(2 * n, 1, 2 * j + 2, sharex=ax_c)
        for ax, raw, avg, color in ((ax_c, d["commanded"], d["commanded_avg"], "C0"),
                                    (ax_a, d["applied"], d["applied_avg"], "C2")):  # fmt: skip
            if raw is None:
                ax.text(0.5, 0.5, "not in this trace", transform=ax.transAxes, ha="center", fontsize=8)
                continue
            ax.step(raw.t, raw.v, where="post", lw=0.5, alpha=0.4, color=color, label=f"{raw.label}, raw")
            ax.plot(avg.t, avg.v, lw=1.5, color="k", label=avg.label)
        if d["u_L"] is not None:
            ax_c.step(d["u_L"].t, d["u_L"].v, "--", where="post", lw=0.9, color="C1", label=d["u_L"].label)
        lims = [ax.get_ylim() for ax in (ax_c, ax_a) if ax.lines]
        if len(lims) == 2:  # commanded and applied of one joint on the same scale
            lo, hi = min(a for a, _b in lims), max(b for _a, b in lims)
            ax_c.set_ylim(lo, hi)
            ax_a.set_ylim(lo, hi)
        for ax, what in ((ax_c, "commanded"), (ax_a, "applied")):
            _draw_marks(ax, marks, legend=j == 0, height=0.08)  # a rug along the time axis
            ax.set_ylabel(f"joint {j + 1} {what}\n[N m]", fontsize=8)
            ax.grid(True, alpha=0.3)
            if j == 0:  # the same styles for every joint: one legend per kind of axes
                _legend_outside(ax, 7)
        axes += [ax_c, ax_a]
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    axes[0].set_title(f"{_title(trace)}: input torques (raw and {window_s * 1e3:g} ms moving average)", fontsize=9)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return _save(fig, path)


def plot_switching_gain(trace: Trace, path: Path) -> Path | None:
    internals = trace.topic(sc.INTERNALS)
    t, g = _series(internals, "switching_gain")
    tw, w = _series(internals, "weight")
    if not t.size:
        return None
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot(2, 1, 1)
    ax.step(t, g, where="post", lw=0.9)
    ax.set_ylabel("switching gain")
    ax.set_title(f"{_title(trace)}: robust term", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax)
    if tw.size:
        ax2.step(tw, w, where="post", lw=0.9, color="C1")
    ax2.set_ylabel("weight z / W")
    ax2.set_xlabel("t [s]")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_timing(trace: Trace, path: Path) -> Path | None:
    panels: list[tuple[str, np.ndarray]] = []
    for topic in trace.topics(sc.TIMING_PREFIX):
        loop = topic[len(sc.TIMING_PREFIX):]
        msgs = trace.topic(topic)
        for key, label in (("lateness_ns", "wake-up lateness"), ("compute_ns", "computation time"),
                           ("latency_ns", "sensor-to-actuation latency")):
            _t, v = _series(msgs, key)
            if v.size:
                panels.append((f"{loop}: {label} [us]", v * 1e-3))
    s2c = _sync_to_command(trace)
    if s2c.size:
        panels.append(("bus: SYNC -> last RPDO [us]", s2c))
    if not panels:
        return None
    fig = Figure(figsize=(8, 2.2 * len(panels) + 0.6))
    for i, (label, v) in enumerate(panels):
        ax = fig.add_subplot(len(panels), 1, i + 1)
        lo, hi = float(v.min()), float(v.max())
        bins = 60 if hi > lo else 1
        ax.hist(v, bins=bins, range=(lo, hi) if hi > lo else (lo - 0.5, lo + 0.5), color=f"C{i % 10}")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("cycles")
        ax.grid(True, alpha=0.3)
        p99 = float(np.percentile(v, 99))
        ax.set_title(f"p50 {np.percentile(v, 50):.4g}, p99 {p99:.4g}, max {hi:.4g} (n = {v.size})", fontsize=8)
    fig.suptitle(f"{_title(trace)}: timing", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _sync_to_command(trace: Trace) -> np.ndarray:
    cls = FrameClassifier(trace)
    out, t_sync, last_cmd = [], None, None
    for t, p in trace.topic(sc.FRAMES):
        kind = cls.kind(p["id"], p["is_extended"])
        if kind == "sync":
            if t_sync is not None and last_cmd is not None:
                out.append(last_cmd - t_sync)
            t_sync, last_cmd = t, None
        elif kind == "command" and t_sync is not None:
            last_cmd = t
    if t_sync is not None and last_cmd is not None:
        out.append(last_cmd - t_sync)
    return np.asarray(out, dtype=float) * 1e-3


FIGURES = (("error_norm.png", plot_error), ("torques.png", plot_torques),
           ("switching_gain.png", plot_switching_gain), ("timing.png", plot_timing))  # fmt: skip


def plot_all(trace: Trace, out_dir: str | Path) -> list[Path]:
    """Write every figure the trace has data for into out_dir; returns the files written."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: is a file; the plots need an output directory")
    written = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name, fn in FIGURES:
            p = fn(trace, out / name)
            if p is not None:
                written.append(p)
    except OSError as e:
        raise cannot_write(out, e) from None
    return written

