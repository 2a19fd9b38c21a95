"""Run summaries computed from recorded time series (shared by `hil simulate` and `hil run`)."""

from __future__ import annotations

from typing import Any

import numpy as np


def chattering(t_ns: np.ndarray, u: np.ndarray, duration_s: float, window_s: float) -> dict[str, list[float]]:
    """Per joint: total variation per second sum|u[k+1]-u[k]| / duration, and the ripple amplitude,
    the mean |u - its centred moving average over `window_s`| (the 40 ms default spans many
    switching periods but follows the trajectory's own torque profile)."""
    u = np.asarray(u, dtype=float)
    if u.ndim != 2 or len(u) < 2:
        n = u.shape[1] if u.ndim == 2 else 0
        return {"total_variation_per_s": [0.0] * n, "ripple_amplitude": [0.0] * n}
    tv = np.abs(np.diff(u, axis=0)).sum(axis=0) / duration_s
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    w = max(1, int(round(window_s / dt)))
    ripple = []
    for j in range(u.shape[1]):
        x = u[:, j]
        if w >= len(x):
            ripple.append(float(np.mean(np.abs(x - x.mean()))))
            continue
        kernel = np.ones(w) / w
        ma = np.convolve(x, kernel, mode="valid")  # centred where the whole window fits
        lo = (w - 1) // 2
        ripple.append(float(np.mean(np.abs(x[lo : lo + len(ma)] - ma))))
    return {"total_variation_per_s": [float(v) for v in tv], "ripple_amplitude": ripple}


def summarize(
    *,
    truth_t_ns: np.ndarray,
    error_norm: np.ndarray,
    error_velocity_norm: np.ndarray,
    fw_t_ns: np.ndarray,
    u_applied: np.ndarray,
    switching_gain: np.ndarray,
    duration_s: float,
    bound: dict[str, Any],
    bound_after_s: float,
    ripple_window_s: float,
) -> dict[str, Any]:
    mask = truth_t_ns >= int(round(bound_after_s * 1e9))
    first = int(np.argmax(mask)) if mask.size else 0
    any_ = bool(mask.size and mask[first])
    if any_ and mask[first:].all():  # a suffix (sorted times): views; a boolean index copies (a bus run's whole truth)
        mask = slice(first, None)
    max_e = float(np.max(error_norm[mask])) if any_ else float("nan")
    max_de = float(np.max(error_velocity_norm[mask])) if any_ else float("nan")
    eb = bound.get("error_bound")
    vb = bound.get("velocity_bound")
    out: dict[str, Any] = {
        "max_error_norm": max_e,
        "max_error_norm_at_s": float(truth_t_ns[mask][np.argmax(error_norm[mask])] * 1e-9) if any_ else None,
        "max_error_velocity_norm": max_de,
        "error_norm_definition": bound.get("error_norm_definition"),
        "error_bound": eb,
        "bound_holds": (bool(max_e < eb) if eb is not None else None),
        "velocity_bound": vb,
        "velocity_bound_holds": (bool(max_de < vb) if vb is not None else None),
        "bound_basis": bound.get("basis"),
        "bound_evaluated_from_s": bound_after_s,
        "chattering": chattering(fw_t_ns, u_applied, duration_s, ripple_window_s),
        "switching_gain_mean": float(np.mean(switching_gain)) if len(switching_gain) else None,
        "duration_s": duration_s,
    }
    return out
