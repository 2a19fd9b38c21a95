"""`hil trace plot`: thesis-style PNG figures of a trace (matplotlib, Agg; no display needed).

    error_norm.png      ||e(t)|| (/plant/truth error_norm, continuous time) against the design bound,
                        and the firmware's sampled ||e_k|| (/firmware/internals e)
    torques.png         per joint: the controller output u and its parts u_L, u_R (firmware, sampled),
                        and the torque the plant actually applied (/plant/truth tau)
    switching_gain.png  the switching gain and the weighting z / W of the robust term
    timing.png          histograms of wake-up lateness, computation time and sensor-to-actuation
                        latency (/timing/<loop>), and SYNC -> RPDO latency from the frames

A figure whose channels are empty is skipped (the list of written files says which were made).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..recording import schemas as sc
from ..recording.reader import Trace
from .common import FrameClassifier

DPI = 120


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


def plot_error(trace: Trace, path: Path) -> Path | None:
    truth, internals = trace.topic(sc.TRUTH), trace.topic(sc.INTERNALS)
    t, e = _series(truth, "error_norm")
    ti, ei = _series(internals, "e")
    if not t.size and not ti.size:
        return None
    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    if t.size:
        ax.plot(t, e, lw=1.0, label="||e(t)|| (plant ground truth)")
    if ti.size:
        ax.plot(ti, np.linalg.norm(ei.reshape(len(ti), -1), axis=1), ".", ms=2, alpha=0.6,
                label="||e_k|| (firmware, sampled)")  # fmt: skip
    s = trace.summary() or {}
    bound = s.get("error_bound")
    if bound is None:
        _tb, b = _series(internals, "error_bound")
        bound = float(b[0]) if b.size else None
    if bound is not None:
        after = s.get("bound_evaluated_from_s") or 0.0
        xmax = max(t[-1] if t.size else 0.0, ti[-1] if ti.size else 0.0)
        ax.hlines(bound, after, xmax, colors="C3", linestyles="--", label=f"bound {bound:g}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error norm")
    if s.get("error_norm_definition"):
        ax.set_title(f"{_title(trace)}\n{s['error_norm_definition']}", fontsize=9)
    else:
        ax.set_title(_title(trace), fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_torques(trace: Trace, path: Path) -> Path | None:
    internals, truth = trace.topic(sc.INTERNALS), trace.topic(sc.TRUTH)
    series = {k: _series(internals, k) for k in ("u", "u_L", "u_R")}
    tt, tau = _series(truth, "tau")
    n = max([v[1].shape[1] if v[1].ndim == 2 else 0 for v in series.values()] + [tau.shape[1] if tau.ndim == 2 else 0])
    if n == 0:
        return None
    fig = Figure(figsize=(8, 2.6 * n + 0.6))
    axes = [fig.add_subplot(n, 1, j + 1) for j in range(n)]
    for j, ax in enumerate(axes):
        for key, style in (("u", "-"), ("u_L", "--"), ("u_R", ":")):
            t, v = series[key]
            if v.ndim == 2 and v.shape[1] > j:
                ax.step(t, v[:, j], style, where="post", lw=0.9, label=f"{key} (firmware)")
        if tau.ndim == 2 and tau.shape[1] > j:
            ax.plot(tt, tau[:, j], lw=0.8, alpha=0.7, label="applied (plant)")
        ax.set_ylabel(f"joint {j + 1} [N m]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[0].set_title(f"{_title(trace)}: input torques", fontsize=9)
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
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fn in FIGURES:
        p = fn(trace, out / name)
        if p is not None:
            written.append(p)
    return written

