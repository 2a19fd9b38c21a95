"""Design check of the hierarchical robust controller, thesis sections 6.2-6.4 and 6.6
(Lemma 6.1, Theorem 6.1): rho (6.27), alpha (6.8), beta (6.9), the gains a_k of g (6.53),
g_max (6.28), gamma (6.29), delta (6.45) and condition (6.44).

Sampling of the worst-case constants (seeded; each can be overridden by a given value):

* alpha, beta: theta over Omega_p (6.3) (|theta_j| <= theta_jmax), one xi in Pi_p(theta) (6.5)
  (|xi_j - theta_j| <= 2 dtheta_jmax T), phi over the physical box (all vertices, then half at
  vertices, half uniform);
* a_k, k = 1..K (one per regressor block of the model): sup of the largest singular value of
  M(phi, theta)^-1 Delta E_k, Delta E_k = block k's columns of E(phi) - E(phi_hat), theta over Omega_p;
* a_{K+1}: sup ||M(phi, theta(t_i))^-1 E(phi) Delta y_i|| (6.18)-(6.20) with theta_{i-1} over
  Omega_p, dtheta_{i-1} over Omega_d (6.4) (|dtheta_j| <= dtheta_jmax), theta(t_i) - theta_{i-1} in
  the 2T box of (6.5) and dtheta(t_i) - dtheta_{i-1} in that of (6.6), iT uniform over the
  trajectory, t_i - iT uniform in [0, T); r_{i-1} = ddtheta_d(iT) - lam (dtheta_{i-1} - dtheta_d(iT))
  (6.16) and the current argument ddtheta_d(t_i) - lam (dtheta(t_i) - dtheta_d(t_i));
* g_max: sup of g(y^) = sum_k a_k ||y^_k|| + a_{K+1} (6.53) over the sample (theta_{i-1},
  dtheta_{i-1}) and iT over the trajectory, with the a_k in force (given or computed), under both
  readings of the state set of (6.28) (`state_set`, below).

Two readings of the state set of (6.28) (`design.state_set`; both are computed and shown side by
side, the checks use the one in force):

* `mechanical`: the literal Omega_p x Omega_d of (6.3)-(6.4), |theta_j| <= theta_jmax,
  |dtheta_j| <= dtheta_jmax. Valid without conditions (no state can leave it), but far too wide:
  g_max ~ 80 for Table 6.5, so gamma > eps lam and Theorem 6.1 guarantees nothing at eps = 0.0045.
* `tube`: the set the bound itself keeps the state in, around the desired trajectory:
  ||theta_{i-1} - theta_d(t_s)|| <= eps, ||dtheta_{i-1} - dtheta_d(t_s)|| <= 2 lam eps (Euclidean
  balls, (6.46)-(6.47)), t_s = (i-1)T the time of the sample (t_s = 0 in the first interval, which
  uses theta_0), with the desired values of r_{i-1} at iT (6.16). (The invariant set of the proof is
  the smaller {||e|| <= eps, ||de + lam e|| <= lam eps}; the tube contains it, so its g_max is
  still an upper bound over that set.)

Using g_max of the tube is circular (the bound keeps the state in the tube only if g_max over the
tube holds), and the proof of Theorem 6.1 closes the circle only under these conditions:

1. initial state inside: ||e(0)|| < eps and ||s(0)|| = ||de(0) + lam e(0)|| < lam eps = delta + rho
   (6.41), (6.45); the thesis assumes e(0) = de(0) = 0. Then ||s(t)|| < delta + rho gives
   ||e(t)|| <= e^{-lam t} ||e(0)|| + (1 - e^{-lam t}) (delta + rho) / lam < eps and
   ||de(t)|| <= ||s|| + lam ||e|| < 2 lam eps: the state is in the tube.
2. the bound from t = 0: every sample that enters y^_{i-1} (6.15) is a measurement taken at a time
   in [0, t], in the tube as soon as 1 holds; the controllers of firmware_model.controllers.ch6
   meet it (the first interval uses theta_0, never a default or pre-start state). A run started
   from a state not on the trajectory (a homing move, a restart) breaks it.
3. first exit (continuity): s(t) is continuous (bounded torque), so if ||s|| ever reached
   delta + rho there is a first time t* where it does; on [0, t*] the state is in the closed tube,
   so every sample so far is in the set g_max was taken over, (6.38) holds at t* and gives
   dV/dt < 0 there, a contradiction. The Delta y_i of (6.18)-(6.20) still use the mechanical reach
   sets Pi_p, Pi_d of (6.5)-(6.6) (built on dtheta_max, ddtheta_max), so the tube must lie inside
   Omega_p x Omega_d: |theta_dj(t)| + eps <= theta_jmax, |dtheta_dj(t)| + 2 lam eps <= dtheta_jmax.
4. eps lam > gamma (6.44) with gamma from the tube of that same eps.

Conditions 1 and 3 are checked on the given configuration (`tube conditions`), 4 is (6.44), 2 is a
property of the controller. The other constants (alpha, beta (6.8)-(6.9), a_k (6.19)) stay on the
mechanical sets in both readings: a bound over a superset remains a bound over the tube.
The lower loop is continuous in the theorem (sec. 6.2); both readings share that assumption.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from . import worst_case as wc
from .table import STATE_SETS, DesignError, DesignTable, Readings

OVERRIDABLE = ("rho", "alpha", "beta", "a", "g_max")


def interpolation_rho(
    trajectory: Any, T: float, T_high: float, lam: float, duration: float, subdivisions: int = 64
) -> dict[str, float]:
    """(6.27) with the first-order interpolation (6.11)-(6.12) between upper samples iT, (i+1)T,
    on the lower-loop grid (step T_high) and on a grid of T/subdivisions; `rho` is the larger.
    Also the velocity and position parts alone and the time of the sup."""
    n_up = int(math.ceil(duration / T - 1e-9))
    iT = np.arange(n_up + 1) * T
    q, dq, _ = wc.trajectory_samples(trajectory, iT)

    def on_grid(frac: np.ndarray) -> dict[str, float]:
        i = np.repeat(np.arange(n_up), len(frac))
        f = np.tile(frac, n_up)
        t = (i + f) * T
        keep = t <= duration + 1e-12
        i, f, t = i[keep], f[keep], t[keep]
        qt, dqt, _ = wc.trajectory_samples(trajectory, t)
        q_i = q[i] + (q[i + 1] - q[i]) * f[:, None]
        dq_i = dq[i] + (dq[i + 1] - dq[i]) * f[:, None]
        vel = np.linalg.norm(dq_i - dqt, axis=1)
        pos = lam * np.linalg.norm(q_i - qt, axis=1)
        full = np.linalg.norm((dq_i - dqt) + lam * (q_i - qt), axis=1)
        k = int(np.argmax(full))
        return {"rho": float(full[k]), "t": float(t[k]), "vel": float(vel.max()), "pos": float(pos.max())}

    ratio = T / T_high
    steps = max(1, int(round(ratio)))
    lower = on_grid(np.arange(steps) / steps)
    fine = on_grid(np.arange(subdivisions) / subdivisions)
    best = fine if fine["rho"] >= lower["rho"] else lower
    return {
        "rho": best["rho"],
        "rho_lower_grid": lower["rho"],
        "rho_fine_grid": fine["rho"],
        "rho_velocity": max(lower["vel"], fine["vel"]),
        "rho_position": max(lower["pos"], fine["pos"]),
        "t_sup": best["t"],
    }


def rho_small_T(trajectory: Any, T: float, lam: float, duration: float, points: int = 4001) -> float:
    """T^2/8 sup ||dddtheta_d + lam ddtheta_d||: the leading term of (6.27) (linear interpolation
    error h^2/8 |f''| at mid-interval, f = dtheta_d + lam theta_d); dddtheta_d by central differences."""
    ts = np.linspace(0.0, duration, points)
    hstep = 1e-4
    _, _, a_p = wc.trajectory_samples(trajectory, ts + hstep)
    _, _, a_m = wc.trajectory_samples(trajectory, ts - hstep)
    _, _, a_0 = wc.trajectory_samples(trajectory, ts)
    jerk = (a_p - a_m) / (2.0 * hstep)
    return float(T * T / 8.0 * np.max(np.linalg.norm(jerk + lam * a_0, axis=1)))


def design_ch6(
    model: Any,
    nominal: Mapping[str, float],
    ranges: Mapping[str, Sequence[float]],
    *,
    T: float,
    T_high: float | None,
    lam: float,
    eps: float,
    k: float,
    p: float,
    theta_max: float | Sequence[float],
    dtheta_max: float | Sequence[float],
    ddtheta_max: float | Sequence[float],
    trajectory: Any,
    duration: float,
    overrides: Mapping[str, Any] | None = None,
    printed: Mapping[str, Any] | None = None,
    samples: int = 20000,
    seed: int = 0,
    rho_subdivisions: int = 64,
    state_set: str = "mechanical",
    e0: Sequence[float] | None = None,
) -> DesignTable:
    """Theorem 6.1 for a hierarchical controller with upper period T (T_low) and lower period
    T_high: gamma (6.29) and the condition eps lam > gamma (6.44), with every constant.
    T_high = None: a single-rate loop without interpolated desired values (Remark 6.2), rho = 0.

    `nominal` holds every physical parameter (uncertain ones at their nominal value), `ranges`
    the [min, max] of the uncertain ones. `overrides` (keys in OVERRIDABLE; "a" is the list
    a_1..a_{K+1}) replace computed values; `printed` holds the thesis's values by entry name.
    `state_set` ("mechanical" or "tube", see the module docstring) is the reading of (6.28) the
    checks are held to; `e0` = [theta(0) - theta_d(0); dtheta(0) - dtheta_d(0)] (2n, default 0 as
    the thesis assumes) enters the conditions of the tube reading.
    """
    n = model.n
    K = len(model.blocks)
    overrides = dict(overrides or {})
    printed = dict(printed or {})
    bad = sorted(set(overrides) - set(OVERRIDABLE))
    if bad:
        raise ValueError(f"cannot override {bad}: overridable are {list(OVERRIDABLE)}")
    if "a" in overrides and len(overrides["a"]) != K + 1:
        raise ValueError(f"override 'a' needs K + 1 = {K + 1} gains (one per regressor block, then a_K+1)")
    if min(T, lam, eps, duration) <= 0.0 or (T_high is not None and T_high <= 0.0):
        raise ValueError("T, T_high, lam, eps and duration must be positive")
    if T_high is not None and T_high > T:
        raise ValueError("T_high (lower loop) must not exceed T (upper loop)")
    if k < 0.0:
        raise ValueError("k must be non-negative")
    th_max = wc.joint_vector(theta_max, n, "theta_max")
    dth_max = wc.joint_vector(dtheta_max, n, "dtheta_max")
    ddth_max = wc.joint_vector(ddtheta_max, n, "ddtheta_max")
    if trajectory.n != n:
        raise ValueError(f"trajectory has {trajectory.n} joints, the arm has {n}")
    if state_set not in STATE_SETS:
        raise ValueError(f"state_set must be one of {list(STATE_SETS)}, got {state_set!r}")
    e0v = np.zeros(2 * n) if e0 is None else np.asarray(e0, dtype=float)
    if e0v.shape != (2 * n,):
        raise ValueError(f"e0 must have 2n = {2 * n} elements [theta error; dtheta error]")
    box = wc.ParamBox.build(model, nominal, ranges)

    periods = f"T = {T * 1e3:g} ms" + (
        f", T_high = {T_high * 1e3:g} ms" if T_high is not None else ", single rate"
    )
    tab = DesignTable(f"Ch.6 hierarchical robust control design ({model.name}, {periods})")
    tab.info.update(
        {
            "model": model.name,
            "uncertain": {kk: [float(lo), float(hi)] for kk, lo, hi in zip(box.names, box.lo, box.hi)},
            "samples": int(samples),
            "seed": int(seed),
            "state_sets": "(6.28) mechanical: Omega_p x Omega_d (6.3)-(6.4); tube: ||e|| <= eps, ||de|| <= 2 lam eps; "
            "alpha, beta, a_k on Omega_p, Omega_d; Pi_p, Pi_d = 2T reach (6.5)-(6.6)",
            "state_set": state_set,
            "blocks": [list(b) for b in model.blocks],
        }
    )

    def pr(name: str) -> Any:
        return printed.get(name)

    if T_high is not None:
        ratio = T / T_high
        tab.check("T / T_high is an integer", abs(ratio - round(ratio)) < 1e-9, f"T / T_high = {ratio:.6g}")
    tab.add("T", "T_low", "(6.11)", T, given=T, printed=pr("T"))
    tab.add("T_high", "T_high", "6.6", T_high, given=T_high, printed=pr("T_high"))
    tab.add("lam", "lambda", "(6.16)", lam, given=lam)
    tab.add("eps", "epsilon", "(6.44)", eps, given=eps, printed=pr("eps"))
    tab.add("k", "k", "(6.23)", k, given=k, printed=pr("k"))
    tab.add(
        "p", "p", "(6.22)", p, given=p, printed=pr("p"), note="weighting exponent: does not enter the bound"
    )

    # --- rho
    if T_high is None:
        rho = tab.add("rho", "rho", "(6.27)", 0.0, given=overrides.get("rho"), printed=pr("rho"),
                      note="no interpolated desired values (Remark 6.2): rho = 0").value  # fmt: skip
    else:
        r = interpolation_rho(trajectory, T, T_high, lam, duration, rho_subdivisions)
        rho_note = f"sup at t = {r['t_sup']:.4g} s; lower grid {r['rho_lower_grid']:.4g}, fine grid {r['rho_fine_grid']:.4g}"
        if pr("rho") is not None:
            parts = {"velocity part": r["rho_velocity"], "position part": r["rho_position"]}
            hit = [nm for nm, v in parts.items() if abs(v - pr("rho")) <= 0.01 * abs(pr("rho"))]
            if hit and abs(r["rho"] - pr("rho")) > 0.01 * abs(pr("rho")):
                rho_note += f"; the printed value matches the {hit[0]} alone"
        rho = tab.add("rho", "rho", "(6.27)", r["rho"], given=overrides.get("rho"), printed=pr("rho"),
                      note=rho_note).value  # fmt: skip
        tab.add("rho_velocity", "sup ||dtheta~_d - dtheta_d||", "(6.27)", r["rho_velocity"])
        tab.add("rho_position", "sup lam ||theta~_d - theta_d||", "(6.27)", r["rho_position"])
        tab.add("rho_small_T", "T^2/8 sup ||dddtheta_d + lam ddtheta_d||", "(6.27)",
                rho_small_T(trajectory, T, lam, duration), note="leading term of rho for small T")  # fmt: skip

    # --- alpha, beta, a_1..a_K
    ab = _worst_alpha_beta_a(model, box, th_max, dth_max, T, samples, seed)
    tab.info["worst_case_at"] = ab["where"]
    alpha_note = ""
    if (pr("alpha") or 0) > 1.0 and box.nominal_inside:
        alpha_note = (
            "the printed value is not reachable: the sets contain phi = phi_hat, xi = theta, so alpha <= 1"
        )
    alpha = tab.add("alpha", "alpha", "(6.8)", ab["alpha"], given=overrides.get("alpha"), printed=pr("alpha"),
                    note=alpha_note, worst_case=True).value  # fmt: skip
    beta = tab.add("beta", "beta", "(6.9)", ab["beta"], given=overrides.get("beta"), printed=pr("beta"),
                   worst_case=True).value  # fmt: skip
    tab.check("alpha > 0", alpha > 0.0, f"alpha = {alpha:.4g}", "Assumption 6.4, (6.8)")
    if alpha <= 0.0:
        raise DesignError(f"Assumption 6.4 fails: alpha = {alpha:.4g} <= 0 over the parameter box", tab)

    # --- a_{K+1}
    a7 = _worst_a_last(model, box, th_max, dth_max, ddth_max, T, lam, trajectory, duration, samples, seed + 1)
    tab.info["worst_case_at"]["a_last"] = a7["where"]
    a_comp = ab["a"] + [a7["value"]]
    a = tab.add("a", "a_1..a_K+1", "(6.53)", a_comp, given=overrides.get("a"), printed=pr("a"), worst_case=True,
                note=f"a_1..a_{K}: sup lambda_M(M^-1 Delta E_k); a_{K + 1}: sup ||M^-1 E Delta y||").value  # fmt: skip

    # --- g_max, gamma, delta
    gms = {
        ss: _worst_g(model, th_max, dth_max, lam, trajectory, duration, a, samples, seed + 2,
                     state_set=ss, T=T, eps=eps)  # fmt: skip
        for ss in STATE_SETS
    }
    gm = gms[state_set]
    tab.info["worst_case_at"]["g_max"] = gm["where"]
    tab.info["worst_case_at"]["g_max_by_state_set"] = {ss: g["where"] for ss, g in gms.items()}
    g_note = f"state set: {state_set}; with the {'given' if 'a' in overrides else 'computed'} a_k"
    if all(pr(x) is not None for x in ("gamma", "rho", "alpha", "beta")) and k > 0.0 and pr("rho") > 0.0:
        implied = (pr("gamma") / (pr("rho") * (1.0 + pr("beta") / pr("alpha"))) - 1.0) * k
        g_note += f"; the printed gamma, rho, alpha, beta imply g_max = {implied:.4g} at k = {k:g}"
    g_max = tab.add("g_max", "g_max", "(6.28)", gm["value"], given=overrides.get("g_max"), printed=pr("g_max"),
                    worst_case=True, note=g_note).value  # fmt: skip
    gamma, g_note = _gamma(rho, alpha, beta, g_max, k)
    tab.add("gamma", "gamma", "(6.29)", gamma, printed=pr("gamma"), note=g_note)
    delta = eps * lam - rho
    tab.add("delta", "delta", "(6.45)", delta, printed=pr("delta"))
    tab.add("s_bound", "delta + rho", "(6.41)", delta + rho)
    tab.add("e_bound", "epsilon", "(6.46)", eps, note="||e(t)|| < epsilon")
    tab.add("de_bound", "2 lam epsilon", "(6.47)", 2.0 * lam * eps, note="||de/dt(t)|| < 2 lam epsilon")
    tab.add("eps_min", "gamma / lam", "(6.44)", gamma / lam, note="smallest epsilon (6.44) admits")
    if rho > 0.0:
        tab.check("k > 0", k > 0.0, f"k = {k:.4g}", "(6.29)")
    tab.check(
        "eps lam > gamma", eps * lam > gamma, f"eps lam = {eps * lam:.4g}, gamma = {gamma:.4g}", "(6.44)"
    )
    tab.check("delta > gamma - rho", delta > gamma - rho, f"delta = {delta:.4g}, gamma - rho = {gamma - rho:.4g}",
              "(6.31)")  # fmt: skip
    _trajectory_checks(tab, trajectory, duration, th_max, dth_max, ddth_max)
    unmet = tube_conditions(trajectory, duration, th_max, dth_max, lam, eps, e0v)
    if state_set == "tube":
        tab.check("tube conditions (proof of Theorem 6.1)", not unmet, "; ".join(unmet) if unmet else
                  "e(0) and s(0) inside the tube, the tube inside Omega_p x Omega_d")  # fmt: skip

    # --- both readings side by side
    rd = Readings(state_set)
    given_g = overrides.get("g_max")
    rd.add("g_max computed (6.28)", **{ss: g["value"] for ss, g in gms.items()})
    gam = {ss: _gamma(rho, alpha, beta, given_g if given_g is not None else g["value"], k)[0] for ss, g in gms.items()}
    rd.add("gamma (6.29)", **gam)
    if given_g is not None:
        rd.notes.append("gamma with the given g_max (design.overrides) in both readings")
    rd.add("eps_min = gamma / lam", **{ss: v / lam for ss, v in gam.items()})
    rd.add("(6.44) eps lam > gamma", **{ss: bool(eps * lam > v) for ss, v in gam.items()})
    rd.add("tube conditions", mechanical="not needed", tube="met" if not unmet else "NOT met")
    tab.readings = rd

    # --- what the checks mean
    tab.theorem = "Theorem 6.1"
    tab.target = f"eps = {eps:g}"
    tab.guarantee = f"||e(t)|| < eps = {eps:g} and ||de/dt|| < 2 lam eps = {2.0 * lam * eps:g} for all t >= 0"
    if T_high is None:
        tab.scope = (f"Theorem 6.1 assumes a continuous lower loop and this single-rate loop is sampled at "
                     f"T = {T * 1e3:g} ms")  # fmt: skip
        tab.in_scope = False
    else:
        tab.scope = f"with the lower loop at T_high = {T_high * 1e3:g} ms taken as continuous, as the theorem assumes"
    return tab


def _gamma(rho: float, alpha: float, beta: float, g_max: float, k: float) -> tuple[float, str]:
    """(6.29), with the degenerate cases spelled out."""
    if rho == 0.0:
        return 0.0, "rho = 0: gamma = 0 for any k"
    if k > 0.0:
        return rho * (1.0 + beta / alpha) * (1.0 + g_max / k), ""
    return math.inf, "k = 0 with rho > 0: (6.29) is unbounded"


def tube_conditions(
    trajectory: Any,
    duration: float,
    th_max: np.ndarray,
    dth_max: np.ndarray,
    lam: float,
    eps: float,
    e0: np.ndarray,
    points: int = 2001,
) -> list[str]:
    """Conditions 1 and 3 of the module docstring that the configuration does not meet (empty: all
    met): the initial state inside the tube, and the tube inside the mechanical box."""
    n = len(th_max)
    e, de = np.asarray(e0[:n], dtype=float), np.asarray(e0[n:], dtype=float)
    unmet = []
    ne, ns = float(np.linalg.norm(e)), float(np.linalg.norm(de + lam * e))
    if not ne < eps:
        unmet.append(f"initial error ||e(0)|| = {ne:.4g} is not < eps = {eps:.4g} (outside the tube)")
    if not ns < lam * eps:
        unmet.append(f"||s(0)|| = ||de(0) + lam e(0)|| = {ns:.4g} is not < lam eps = {lam * eps:.4g} (6.41)")
    ts = np.linspace(0.0, duration, points)
    q, dq, _ = wc.trajectory_samples(trajectory, ts)
    mq = np.max(np.abs(q), axis=0) + eps
    mdq = np.max(np.abs(dq), axis=0) + 2.0 * lam * eps
    if not np.all(mq <= th_max):
        unmet.append(f"tube leaves Omega_p: max |theta_d| + eps = {_vec(mq)} > theta_max = {_vec(th_max)}")
    if not np.all(mdq <= dth_max):
        unmet.append(f"tube leaves Omega_d: max |dtheta_d| + 2 lam eps = {_vec(mdq)} > dtheta_max = {_vec(dth_max)}")
    return unmet


def _vec(a: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in a) + "]"


def _worst_alpha_beta_a(
    model: Any, box: wc.ParamBox, th_max: np.ndarray, dth_max: np.ndarray, T: float, samples: int, seed: int
) -> dict[str, Any]:
    n = model.n
    rng = np.random.default_rng(seed)
    phi_hat = box.phi_hat(model)
    E_hat = np.asarray(model.E(phi_hat), dtype=float)
    blocks = list(model.blocks)
    L = wc.Layout()
    L.add("theta", n)
    L.add("xi", n)
    L.add("phi", len(box.names))

    def init(rng: np.random.Generator, N: int) -> np.ndarray:
        z = wc.box_offsets(rng, (N, L.dim))
        L.set(z, "phi", box.unit_sample(rng, N))
        return z

    def evaluate(z: np.ndarray) -> dict[str, np.ndarray]:
        q = th_max * L.get(z, "theta")
        xi = q + 2.0 * dth_max * T * L.get(z, "xi")
        phi = box.phis(model, box.from_unit(L.get(z, "phi")))
        Mhat = wc.mass_matrices(model, phi_hat, q)
        A = np.linalg.solve(wc.mass_matrices(model, phi, xi), Mhat)
        out = {"alpha": wc.sym_min_eig(A), "beta": wc.spectral_norm(A)}
        Minv = np.linalg.inv(wc.mass_matrices(model, phi, q))
        dE = wc.E_matrices(model, phi) - E_hat
        for kk, (lo, hi) in enumerate(blocks):
            out[f"a_{kk}"] = wc.spectral_norm(Minv @ dE[:, :, lo:hi])
        return out

    objectives = {"alpha": -1, "beta": 1}
    objectives.update({f"a_{kk}": 1 for kk in range(len(blocks))})
    ext = wc.search(evaluate, init, objectives, samples=int(samples), rng=rng)

    def where(name: str) -> dict[str, Any]:
        zb = ext[name].z[None, :]
        return wc.describe(box, box.from_unit(L.get(zb, "phi"))[0], theta=th_max * L.get(zb, "theta")[0])

    return {
        "alpha": ext["alpha"].value,
        "beta": ext["beta"].value,
        "a": [ext[f"a_{kk}"].value for kk in range(len(blocks))],
        "where": {"alpha": where("alpha"), "beta": where("beta")},
    }


def _desired(trajectory: Any, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    _, dq, ddq = wc.trajectory_samples(trajectory, ts)
    return dq, ddq


def _worst_a_last(
    model: Any,
    box: wc.ParamBox,
    th_max: np.ndarray,
    dth_max: np.ndarray,
    ddth_max: np.ndarray,
    T: float,
    lam: float,
    trajectory: Any,
    duration: float,
    samples: int,
    seed: int,
) -> dict[str, Any]:
    n = model.n
    rng = np.random.default_rng(seed)
    L = wc.Layout()
    L.add("theta", n)
    L.add("dtheta", n)
    L.add("d_theta", n)
    L.add("d_dtheta", n)
    L.add("t")
    L.add("tau")
    L.add("phi", len(box.names))

    def init(rng: np.random.Generator, N: int) -> np.ndarray:
        z = wc.box_offsets(rng, (N, L.dim))
        L.set(z, "t", 2.0 * wc.stratified(rng, N, 0.0, 1.0) - 1.0)
        L.set(z, "phi", box.unit_sample(rng, N))
        # Delta y is near-affine in the 2T offsets and the norm convex: the sup sits at a vertex
        L.set(z, "d_theta", wc.box_offsets(rng, (N, n), 1.0))
        L.set(z, "d_dtheta", wc.box_offsets(rng, (N, n), 1.0))
        return z

    def parts(z: np.ndarray) -> dict[str, np.ndarray]:
        q0 = th_max * L.get(z, "theta")
        dq0 = dth_max * L.get(z, "dtheta")
        t_up = 0.5 * (L.get(z, "t") + 1.0) * duration
        t_now = t_up + 0.5 * (L.get(z, "tau") + 1.0) * T
        return {
            "q0": q0,
            "dq0": dq0,
            "q1": q0 + 2.0 * dth_max * T * L.get(z, "d_theta"),
            "dq1": dq0 + 2.0 * ddth_max * T * L.get(z, "d_dtheta"),
            "t_up": t_up,
            "t_now": t_now,
            "X": box.from_unit(L.get(z, "phi")),
        }

    def evaluate(z: np.ndarray) -> dict[str, np.ndarray]:
        s = parts(z)
        dqd_up, ddqd_up = _desired(trajectory, s["t_up"])
        dqd_now, ddqd_now = _desired(trajectory, s["t_now"])
        r_prev = ddqd_up - lam * (s["dq0"] - dqd_up)  # (6.16)
        r_now = ddqd_now - lam * (s["dq1"] - dqd_now)  # (6.18)
        dy = wc.regressors(model, s["q1"], s["dq1"], r_now) - wc.regressors(model, s["q0"], s["dq0"], r_prev)
        phi = box.phis(model, s["X"])
        Ey = wc.matvec(wc.E_matrices(model, phi), dy)
        x = np.linalg.solve(wc.mass_matrices(model, phi, s["q1"]), Ey[..., None])[..., 0]
        return {"a_last": np.linalg.norm(x, axis=1)}

    ext = wc.search(evaluate, init, {"a_last": 1}, samples=int(samples), rng=rng, frozen=L.mask("d_theta", "d_dtheta"),
                    polish_starts=6)  # fmt: skip
    zb = ext["a_last"].z[None, :]
    s = parts(zb)
    where = wc.describe(box, s["X"][0], theta=s["q0"][0], dtheta=s["dq0"][0])
    where["t"] = round(float(s["t_up"][0]), 6)
    return {"value": ext["a_last"].value, "where": where}


def _worst_g(
    model: Any,
    th_max: np.ndarray,
    dth_max: np.ndarray,
    lam: float,
    trajectory: Any,
    duration: float,
    a: Sequence[float],
    samples: int,
    seed: int,
    *,
    state_set: str = "mechanical",
    T: float = 0.0,
    eps: float = 0.0,
) -> dict[str, Any]:
    """g_max (6.28): sup of g(y^_{i-1}) (6.53) over the samples of `state_set` (module docstring;
    the tube needs the upper period T and eps) and iT over [0, duration]."""
    n = model.n
    rng = np.random.default_rng(seed)
    blocks = list(model.blocks)
    a_blocks, a_last = np.asarray(a[: len(blocks)], dtype=float), float(a[len(blocks)])
    L = wc.Layout()
    L.add("theta", n)
    L.add("dtheta", n)
    L.add("t")

    def init(rng: np.random.Generator, N: int) -> np.ndarray:
        z = wc.box_offsets(rng, (N, L.dim))
        L.set(z, "t", 2.0 * wc.stratified(rng, N, 0.0, 1.0) - 1.0)
        return z

    def sample(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t_up = 0.5 * (L.get(z, "t") + 1.0) * duration
        if state_set == "mechanical":
            return th_max * L.get(z, "theta"), dth_max * L.get(z, "dtheta"), t_up
        q_s, dq_s, _ = wc.trajectory_samples(trajectory, np.maximum(t_up - T, 0.0))
        return (q_s + eps * ball(L.get(z, "theta")), dq_s + 2.0 * lam * eps * ball(L.get(z, "dtheta")), t_up)

    def evaluate(z: np.ndarray) -> dict[str, np.ndarray]:
        q0, dq0, t_up = sample(z)
        dqd, ddqd = _desired(trajectory, t_up)
        y = wc.regressors(model, q0, dq0, ddqd - lam * (dq0 - dqd))  # (6.15)-(6.16)
        norms = np.stack([np.linalg.norm(y[:, lo:hi], axis=1) for lo, hi in blocks], axis=1)
        return {"g": norms @ a_blocks + a_last}

    ext = wc.search(evaluate, init, {"g": 1}, samples=int(samples), rng=rng)
    q0, dq0, t_up = sample(ext["g"].z[None, :])
    where = {
        "theta": [round(float(v), 6) for v in q0[0]],
        "dtheta": [round(float(v), 6) for v in dq0[0]],
        "t": round(float(t_up[0]), 6),
    }
    return {"value": ext["g"].value, "where": where}


def ball(z: np.ndarray) -> np.ndarray:
    """Rows of the cube [-1, 1]^n onto the closed unit ball: z / max(1, ||z||) (the corners and
    faces of the cube land on the sphere, where the extrema of these maps tend to sit)."""
    norm = np.linalg.norm(z, axis=-1, keepdims=True)
    return z / np.maximum(1.0, norm)


def _trajectory_checks(
    tab: DesignTable,
    traj: Any,
    duration: float,
    th_max: np.ndarray,
    dth_max: np.ndarray,
    ddth_max: np.ndarray,
) -> None:
    """The desired trajectory must be realizable (end of 6.4)."""
    ts = np.linspace(0.0, duration, 2001)
    q, dq, ddq = wc.trajectory_samples(traj, ts)
    for name, v, lim, eq in (("|theta_d|", q, th_max, "(6.3)"), ("|dtheta_d|", dq, dth_max, "(6.4)"),
                             ("|ddtheta_d|", ddq, ddth_max, "6.2")):  # fmt: skip
        m = np.max(np.abs(v), axis=0)
        tab.check(f"{name} <= limit", bool(np.all(m <= lim)),
                  f"max {name} = [{', '.join(f'{x:.4g}' for x in m)}], limit = [{', '.join(f'{x:.4g}' for x in lim)}]",
                  eq)  # fmt: skip
