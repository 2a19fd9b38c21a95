"""Design procedure of the digital robust controller, thesis section 5.3.4 (Theorems 5.1, 5.2),
Lemma 5.4 (threshold zeta of the weighting function) and the Appendix (g_max).

Sampling of the worst-case constants (seeded; each can be overridden by a given value):

* state: t uniform (stratified) over [0, duration] and the state over one of two readings of
  the state sets (`state_set`, below);
* mean-value points: row k of every true-dynamics quantity (N~, f~ of (5.24)-(5.25)) at its own
  (theta~^k, dtheta~^k) in Pi_p(theta) x Pi_v(dtheta), (5.5)-(5.6); for v_j, v~_j of the Appendix too
  (the acceleration within the period, not only at the sampling instant);
* parameters: the physical box, all vertices plus half vertices, half uniform;
* g_bar (5.49), nu (5.46): desired acceleration a = u_M + K x over the box |a_j| <= ddtheta_jmax,
  the widest reading of u_M in Omega_M (5.93) (`accel_set="box"`, default), or along the reference
  as for g_max (`accel_set="trajectory"`);
* g_max (5.A5): a = u_M(t) + K x along the reference, u_M + K x_M = B^+ (x_M(t+T) - A x_M(t)),
  x - x_M the tube offset: the Appendix bounds v_j "for a given desired trajectory" (with the
  whole box, v_jmax >= ddtheta_jmax and g_max <= 0);
* nu: Delta ddtheta~ = difference of the row-wise mean-value accelerations at two independent
  points of Pi_p x Pi_v, under one constant input u = M(phi, theta) a + h(phi, theta, dtheta):
  every input the closed loop can apply keeps the acceleration in Omega_a (Lemma 5.5), so with a
  over the box this set of inputs contains the controller's;
* row-separable quantities (g_bar, nu, v_j, v~_j: row k depends on row k's point only) take their
  sup over Pi_p x Pi_v to first order in T (`worst_case.row_box_sup`) instead of sampling it;
  alpha_m, alpha_M (N~ M^ mixes rows) sample the row points.

Two readings of the state sets of the worst cases (`design.state_set`; both are computed and
shown side by side, the chain and its checks use the one in force):

* `mechanical`: Omega_p x Omega_v of the mechanical performance, |theta_j| <= theta_jmax,
  |dtheta_j| <= dtheta_jmax (sec. 5.2); no condition, but conservative (sec. 5.4.2 says so). The
  reference part of the desired acceleration (v_j of the Appendix) keeps x_M(t) and takes
  e = x - x_M(t) over the whole box, which makes g_max (5.A12) negative for sec. 5.5.
* `tube`: (5.115)-(5.116) read as a tube of radius omega_0 around the reference,
  theta = theta_M(t) + d, |d_j| <= omega_0, dtheta = dtheta_M(t) + d', |d'_j| <= omega_0 / lam
  (it contains the ball ||e|| <= omega_0 of the error e = [theta - theta_M; lam (dtheta - dtheta_M)]):
  the thesis's own choice for sec. 5.5.

The tube reading is circular (the bound keeps the state in the tube only if the worst cases over
the tube hold) and the proof of Theorem 5.2 (induction over the samples i, Theorem 5.1 and Lemma
5.2) closes the circle only if
1. the initial state is inside: eps_0 + eps_t <= omega_0 (5.96);
2. the bound stays inside: ||e(t)|| < max(eps(w), eps_0) + eps_t <= omega_0 (5.72), (5.97)-(5.98),
   so that every sample e_i, and every state within a period, is in the tube the worst cases
   were taken over, and the step i -> i+1 can use them (first exit: the first sample outside the
   tube would need a step from a sample inside, which the bound forbids);
3. the tube is inside the mechanical box, (5.90)-(5.91), because the mean-value points of
   Pi_p x Pi_v (5.5)-(5.6) are built on dtheta_max, ddtheta_max;
4. every sample that enters the controller is taken at t >= 0 (the firmware starts from the first
   measurement, with the reference model started at it).
1-3 are checked on the given configuration (`tube conditions`); 4 is a property of the controller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..linear import Ch5Linear, ch5_linear
from . import worst_case as wc
from .table import STATE_SETS, DesignError, DesignTable, Readings

OVERRIDABLE = ("alpha_m", "alpha_M", "nu", "T_p", "g_bar", "g_max")


def eps_t(T: float, lam: float, dtheta_max: Sequence[float], ddtheta_max: Sequence[float]) -> float:
    """(5.66): how far e(t) can move within one sampling period."""
    d = np.asarray(dtheta_max, dtype=float)
    a = np.asarray(ddtheta_max, dtype=float)
    return float(T * math.sqrt(float(np.sum(d * d + lam * lam * a * a))))


def T_p_of(T: float, lam: float, p1: float, p2: float, p3: float) -> float:
    """(5.47); equals the diagonal of B^T P B (5.48)."""
    return T**4 * p1 / 4.0 + lam * T**3 * p2 + lam**2 * T**2 * p3


@dataclass(frozen=True)
class Ch5Bound:
    """delta(w) of (5.50) and its inverses (5.88)-(5.89), for fixed worst-case constants."""

    lam_m_Q: float
    T_p: float
    g_bar: float
    nu: float
    sigma_BtPAM: float  # lambda_M(B^T P A_M) of (5.51): largest singular value
    alpha_m: float
    alpha_M: float
    c: float  # (5.74)
    lam_m_P: float
    lam_M_P: float

    def beta(self, w: float) -> float:
        """(5.51)"""
        if w < 1.0:
            return self.sigma_BtPAM * self.g_bar * (1.0 - w) + self.nu
        return self.nu

    def gamma(self, w: float) -> float:
        """(5.52)"""
        r = self.alpha_M / self.alpha_m
        return 1.0 + r if w < 1.0 else 1.0 + r * w

    def delta(self, w: float) -> float:
        """(5.50): the positive root of -lam_m(Q) d^2 + 2 beta d + T_p gamma^2 g_bar^2 = 0 (5.82)."""
        b = self.beta(w)
        g = self.gamma(w)
        return (b + math.sqrt(b * b + self.lam_m_Q * self.T_p * g * g * self.g_bar**2)) / self.lam_m_Q

    def eps(self, w: float) -> float:
        """(5.73)"""
        return self.delta(w) / self.c

    def w1(self, eps: float) -> float:
        """(5.88): w >= 1 with eps(w) = eps; nan where no such w exists."""
        ce = self.c * eps
        rad = (self.lam_m_Q * ce - 2.0 * self.nu) * ce / (self.T_p * self.g_bar**2)
        if rad < 0.0:
            return math.nan
        return (math.sqrt(rad) - 1.0) * self.alpha_m / self.alpha_M

    def w2(self, eps: float) -> float:
        """(5.89): w < 1 with eps(w) = eps (beta linear in w there, gamma constant)."""
        d1, b0, b1 = self.delta(1.0), self.beta(0.0), self.beta(1.0)
        ce = self.c * eps
        if b0 <= b1:
            # g_bar sigma = 0: delta is flat on [0, 1), every w there gives eps(1)
            return 0.0 if ce >= d1 else math.nan
        return (self.lam_m_Q * (d1 + ce) - 2.0 * b1) * (d1 - ce) / (2.0 * (b0 - b1) * ce) + 1.0

    def zeta_bound(self, w: float) -> float:
        """(5.108) at delta = delta(w); nan when no positive threshold satisfies (5.113)."""
        b0 = self.beta(0.0)
        d = self.delta(w)
        g = self.gamma(w)
        r = b0 / self.lam_M_P
        rad = r * r + (self.lam_m_P * d * d - self.T_p * g * g * self.g_bar**2) / self.lam_M_P
        if rad < 0.0:
            return math.nan
        z = -r + math.sqrt(rad)
        return z if z > 0.0 else math.nan

    def lemma54_lhs(self, zeta: float, w: float) -> float:
        """lambda_M(P) zeta^2 + 2 beta(0) zeta + T_p gamma^2 g_bar^2 of (5.113), for tests/inspection."""
        g = self.gamma(w)
        return self.lam_M_P * zeta**2 + 2.0 * self.beta(0.0) * zeta + self.T_p * g * g * self.g_bar**2


def c_of(P: np.ndarray, Q: np.ndarray) -> float:
    """(5.74)"""
    ev_P = np.linalg.eigvalsh(P)
    return math.sqrt(ev_P[0] / (ev_P[-1] + np.linalg.eigvalsh(Q)[0]))


@dataclass
class Ch5WorstCase:
    alpha_m: float
    alpha_M: float
    delta_ddtheta_sup: float  # sup ||Delta ddtheta~|| of (5.46)
    g_bar: float
    v_max: list[float]  # (5.A5)
    v_tilde: list[float]  # (5.A6)
    where: dict[str, Any]
    samples: int


def worst_case_ch5(
    model: Any,
    box: wc.ParamBox,
    lin: Ch5Linear,
    *,
    dtheta_max: np.ndarray,
    ddtheta_max: np.ndarray,
    omega_0: float,
    trajectory: Any,
    duration: float,
    samples: int = 20000,
    seed: int = 0,
    accel_set: str = "box",
    state_set: str = "tube",
    theta_max: np.ndarray | None = None,
) -> Ch5WorstCase:
    """Sampled alpha_m (5.11), alpha_M (5.12), sup ||Delta ddtheta~|| of (5.46), g_bar (5.49) and the
    v_jmax, v~_j of (5.A5)-(5.A6); the sampling is described in the module docstring.
    `state_set` = "mechanical" needs `theta_max`."""
    if accel_set not in ("box", "trajectory"):
        raise ValueError(f"accel_set must be 'box' or 'trajectory', got {accel_set!r}")
    if state_set not in STATE_SETS:
        raise ValueError(f"state_set must be one of {list(STATE_SETS)}, got {state_set!r}")
    if state_set == "mechanical" and theta_max is None:
        raise ValueError("the mechanical state set needs theta_max")
    n, T, lam = lin.n, lin.T, lin.lam
    rng = np.random.default_rng(seed)
    phi_hat = box.phi_hat(model)
    B_pinv = np.linalg.pinv(lin.B)

    L = wc.Layout()
    L.add("t")
    L.add("d_q", n)
    L.add("d_dq", n)
    L.add("phi", len(box.names))
    L.add("xi", n, n)  # row-wise mean-value points of N~ (5.24)
    L.add("a", n)

    def init(rng: np.random.Generator, N: int) -> np.ndarray:
        z = wc.box_offsets(rng, (N, L.dim))
        L.set(z, "t", 2.0 * wc.stratified(rng, N, 0.0, 1.0) - 1.0)
        L.set(z, "phi", box.unit_sample(rng, N))
        # (5.44) and Delta ddtheta~ are affine in a, their norms convex: the sup is at a vertex
        L.set(z, "a", wc.box_offsets(rng, (N, n), 1.0))
        return z

    def states(z: np.ndarray) -> dict[str, np.ndarray]:
        ts = 0.5 * (L.get(z, "t") + 1.0) * duration
        qM, dqM, _ = wc.trajectory_samples(trajectory, ts)
        qM1, dqM1, _ = wc.trajectory_samples(trajectory, ts + T)
        if state_set == "tube":
            d_q = omega_0 * L.get(z, "d_q")
            d_dq = (omega_0 / lam) * L.get(z, "d_dq")
        else:  # the whole box, as offsets from the reference
            d_q = theta_max * L.get(z, "d_q") - qM
            d_dq = dtheta_max * L.get(z, "d_dq") - dqM
        # (5.32)-(5.35): B (u_M + K x_M) = x_M(i+1) - A x_M(i); the tube offset is e = x - x_M
        xM = np.hstack([qM, lam * dqM])
        xM1 = np.hstack([qM1, lam * dqM1])
        e = np.hstack([d_q, lam * d_dq])
        a_traj = (xM1 - xM @ lin.A.T) @ B_pinv.T + e @ lin.K.T
        X = box.from_unit(L.get(z, "phi"))
        return {"t": ts, "q": qM + d_q, "dq": dqM + d_dq, "a_traj": a_traj, "X": X}

    def evaluate(z: np.ndarray) -> dict[str, np.ndarray]:
        st = states(z)
        q, dq = st["q"], st["dq"]
        phi = box.phis(model, st["X"])
        a_des = ddtheta_max * L.get(z, "a") if accel_set == "box" else st["a_traj"]
        a_traj = st["a_traj"]
        rq, rdq = dtheta_max * T, ddtheta_max * T
        Mhat = wc.mass_matrices(model, phi_hat, q)
        hhat = wc.biases(model, phi_hat, q, dq)
        out = {}
        # alpha_m, alpha_M: N~ M^ mixes rows from different points; sampled
        N1, _ = wc.rowwise_dynamics(model, phi, q[:, None, :] + rq * L.get(z, "xi"))
        NM = N1 @ Mhat
        out["alpha_m"] = wc.sym_min_eig(NM)
        out["alpha_M"] = wc.spectral_norm(NM)
        # the rest is row-separable: first-order sup over Pi_p x Pi_v (row_box_sup)
        pts = wc.row_box_points(model, phi, q, dq, rq, rdq)
        u = wc.matvec(wc.mass_matrices(model, phi, q), a_des) + wc.biases(model, phi, q, dq)
        # (5.44): N~ M^ f^ - f~ + (N~ M^ - I) a, with M^ f^ = h^
        g_sup, _ = wc.row_box_sup([wc.matvec(Mi, wc.matvec(Mhat, a_des) + hhat - h) - a_des for Mi, h in pts])
        out["g_bar"] = np.linalg.norm(g_sup, axis=1)
        _, acc_span = wc.row_box_sup([wc.matvec(Mi, u - h) for Mi, h in pts])
        out["delta_ddtheta"] = np.linalg.norm(acc_span, axis=1)
        v_sup, _ = wc.row_box_sup([wc.matvec(Mi, wc.matvec(Mhat, a_traj) + hhat - h) for Mi, h in pts])
        vt_sup, _ = wc.row_box_sup([np.sum(np.abs(Mi @ Mhat), axis=2) for Mi, _ in pts])
        for j in range(n):
            out[f"v_{j}"] = v_sup[:, j]
            out[f"vt_{j}"] = vt_sup[:, j]
        return out

    objectives = {"alpha_m": -1, "alpha_M": 1, "g_bar": 1, "delta_ddtheta": 1}
    objectives.update({f"v_{j}": 1 for j in range(n)})
    objectives.update({f"vt_{j}": 1 for j in range(n)})
    frozen = L.mask("a") if accel_set == "box" else None
    ext = wc.search(evaluate, init, objectives, samples=int(samples), rng=rng, frozen=frozen)

    def where(name: str) -> dict[str, Any]:
        zb = ext[name].z[None, :]
        st = states(zb)
        d = {"t": round(float(st["t"][0]), 6)}
        d.update(wc.describe(box, st["X"][0], theta=st["q"][0], dtheta=st["dq"][0]))
        if name in ("g_bar", "delta_ddtheta") and accel_set == "box":
            d["a"] = [round(float(x), 6) for x in ddtheta_max * L.get(zb, "a")[0]]
        return d

    return Ch5WorstCase(
        alpha_m=ext["alpha_m"].value,
        alpha_M=ext["alpha_M"].value,
        delta_ddtheta_sup=ext["delta_ddtheta"].value,
        g_bar=ext["g_bar"].value,
        v_max=[ext[f"v_{j}"].value for j in range(n)],
        v_tilde=[ext[f"vt_{j}"].value for j in range(n)],
        where={
            "alpha_m": where("alpha_m"),
            "alpha_M": where("alpha_M"),
            "g_bar": where("g_bar"),
            "nu": where("delta_ddtheta"),
        },
        samples=int(samples),
    )


def g_max_of(
    alpha_m: float, ddtheta_max: Sequence[float], v_max: Sequence[float], v_tilde: Sequence[float]
) -> float:
    """(5.A12)"""
    return min(alpha_m * (a - v) / vt for a, v, vt in zip(ddtheta_max, v_max, v_tilde))


def design_ch5(
    model: Any,
    nominal: Mapping[str, float],
    ranges: Mapping[str, Sequence[float]],
    *,
    T: float,
    lam: float,
    k1: float,
    k2: float,
    q1: float,
    q2: float,
    q3: float,
    theta_max: float | Sequence[float],
    dtheta_max: float | Sequence[float],
    ddtheta_max: float | Sequence[float],
    omega_d: float,
    omega_0: float,
    e0: Sequence[float],
    trajectory: Any,
    duration: float,
    w: float | None = None,
    kappa: float | None = None,
    zeta: float | None = None,
    overrides: Mapping[str, float] | None = None,
    printed: Mapping[str, Any] | None = None,
    samples: int = 20000,
    seed: int = 0,
    accel_set: str = "box",
    state_set: str = "mechanical",
) -> DesignTable:
    """Theorem 5.2: the allowable window [w_under, w_bar] of the gain w for the specified precision
    omega_d, with every constant of the chain (5.47)-(5.108).

    `nominal` holds every physical parameter (the uncertain ones at their nominal value phi_hat),
    `ranges` the [min, max] of the uncertain ones; the real values do not enter the design.
    `overrides` replaces computed worst cases (keys in OVERRIDABLE); `printed` holds the thesis's
    printed values (by entry name) to compare against. Raises DesignError when omega_d is below
    the feasible precision eps_min + eps_t; the partial table rides on the exception.
    `state_set` ("mechanical" or "tube", see the module docstring) is the reading of the state sets
    the worst cases, the chain and its checks are held to; both are computed and shown.
    """
    n = model.n
    overrides = dict(overrides or {})
    printed = dict(printed or {})
    bad = sorted(set(overrides) - set(OVERRIDABLE))
    if bad:
        raise ValueError(f"cannot override {bad}: overridable are {list(OVERRIDABLE)}")
    if T <= 0.0 or lam <= 0.0 or omega_0 <= 0.0 or omega_d <= 0.0 or duration <= 0.0:
        raise ValueError("T, lam, omega_0, omega_d and duration must be positive")
    th_max = wc.joint_vector(theta_max, n, "theta_max")
    dth_max = wc.joint_vector(dtheta_max, n, "dtheta_max")
    ddth_max = wc.joint_vector(ddtheta_max, n, "ddtheta_max")
    e0v = np.asarray(e0, dtype=float)
    if e0v.shape != (2 * n,):
        raise ValueError(f"e0 must have 2n = {2 * n} elements [theta error; lam dtheta error]")
    if trajectory.n != n:
        raise ValueError(f"trajectory has {trajectory.n} joints, the arm has {n}")
    box = wc.ParamBox.build(model, nominal, ranges)
    lin = ch5_linear(n, T, lam, k1, k2, q1, q2, q3)

    tab = DesignTable(f"Ch.5 digital robust control design ({model.name}, T = {T * 1e3:g} ms)")
    tab.info.update(
        {
            "model": model.name,
            "uncertain": {k: [float(lo), float(hi)] for k, lo, hi in zip(box.names, box.lo, box.hi)},
            "samples": int(samples),
            "seed": int(seed),
            "state_sets": "mechanical: |theta_j| <= theta_jmax, |dtheta_j| <= dtheta_jmax; tube (5.115)-(5.116): "
            "|theta - theta_M(t)| <= omega_0, |dtheta - dtheta_M(t)| <= omega_0/lam",
            "state_set": state_set,
            "accel_set": accel_set,
        }
    )

    def pr(name: str) -> Any:
        return printed.get(name)

    # --- linear part
    et = eps_t(T, lam, dth_max, ddth_max)
    tab.add("eps_t", "eps_t", "(5.66)", et, printed=pr("eps_t"))
    p1, p2, p3 = lin.p
    tab.add("P", "P", "(5.40)", [p1, p2, p3], note="(p1, p2, p3) of (5.42)", printed=pr("P"))
    Tp_c = T_p_of(T, lam, p1, p2, p3)
    BPB = lin.B.T @ lin.P @ lin.B
    tp = tab.add("T_p", "T_p", "(5.47)", Tp_c, given=overrides.get("T_p"), printed=pr("T_p"))
    tab.check(
        "T_p equals B^T P B",
        bool(np.allclose(BPB, Tp_c * np.eye(n), rtol=1e-9, atol=0.0)),
        f"(5.47) {Tp_c:.6g}, (B^T P B)[0,0] = {BPB[0, 0]:.6g}",
        "(5.48)",
    )
    ev_P = np.linalg.eigvalsh(lin.P)
    lmQ = float(np.linalg.eigvalsh(lin.Q)[0])
    c = c_of(lin.P, lin.Q)
    tab.add("lambda_m_Q", "lambda_m(Q)", "(5.59)", lmQ)
    tab.add("lambda_m_P", "lambda_m(P)", "(5.74)", float(ev_P[0]))
    tab.add("lambda_M_P", "lambda_M(P)", "(5.74)", float(ev_P[-1]))
    tab.add("c", "c", "(5.74)", c, printed=pr("c"))
    s_BPA = float(np.linalg.norm(lin.B.T @ lin.P @ lin.A_M, 2))
    s_APBt = float(np.linalg.norm(lin.A_M.T @ lin.P @ lin.B_tilde, 2))
    tab.add("sigma_BtPAM", "lambda_M(B^T P A_M)", "(5.51)", s_BPA, note="largest singular value")
    tab.add("sigma_AMtPBt", "lambda_M(A_M^T P B~)", "(5.46)", s_APBt, note="largest singular value")

    # --- worst cases, both readings
    if state_set not in STATE_SETS:
        raise ValueError(f"state_set must be one of {list(STATE_SETS)}, got {state_set!r}")
    wcs = {
        ss: worst_case_ch5(
            model, box, lin, dtheta_max=dth_max, ddtheta_max=ddth_max, omega_0=omega_0,
            trajectory=trajectory, duration=duration, samples=samples, seed=seed, accel_set=accel_set,
            state_set=ss, theta_max=th_max,
        )  # fmt: skip
        for ss in STATE_SETS
    }
    wcr = wcs[state_set]
    tab.info["worst_case_at"] = wcr.where
    tab.info["worst_case_at_by_state_set"] = {ss: w.where for ss, w in wcs.items()}
    tab.theorem = "Theorem 5.2"
    tab.target = f"omega_d = {omega_d:g}"
    not_reach = (
        "the printed value is not reachable: the sets contain phi = phi_hat, theta~ = theta, where N~ M^ = I"
    )
    am_note = not_reach + ", so alpha_m <= 1" if (pr("alpha_m") or 0) > 1.0 and box.nominal_inside else ""
    aM_note = not_reach + ", so alpha_M >= 1" if 0 < (pr("alpha_M") or 2) < 1.0 and box.nominal_inside else ""
    a_m = tab.add("alpha_m", "alpha_m", "(5.11)", wcr.alpha_m, given=overrides.get("alpha_m"),
                  printed=pr("alpha_m"), note=am_note, worst_case=True).value  # fmt: skip
    a_M = tab.add("alpha_M", "alpha_M", "(5.12)", wcr.alpha_M, given=overrides.get("alpha_M"),
                  printed=pr("alpha_M"), note=aM_note, worst_case=True).value  # fmt: skip
    a_note = {"box": "desired acceleration over the box |a_j| <= ddtheta_jmax",
              "trajectory": "desired acceleration u_M + K x along the reference"}[accel_set]  # fmt: skip
    tab.add("delta_ddtheta_sup", "sup ||Delta ddtheta~||", "(5.46)", wcr.delta_ddtheta_sup,
            note="two mean-value points of Pi_p x Pi_v under one input; " + a_note)  # fmt: skip
    nu = tab.add("nu", "nu", "(5.46)", s_APBt * wcr.delta_ddtheta_sup, given=overrides.get("nu"),
                 printed=pr("nu"), worst_case=True).value  # fmt: skip
    g_bar = tab.add("g_bar", "g_bar", "(5.49)", wcr.g_bar, given=overrides.get("g_bar"),
                    printed=pr("g_bar"), worst_case=True, note=a_note).value  # fmt: skip
    tab.add("v_max", "v_jmax", "(5.A5)", wcr.v_max, note="along the reference trajectory")
    tab.add("v_tilde", "v~_j", "(5.A6)", wcr.v_tilde)
    gm_c = g_max_of(a_m, ddth_max, wcr.v_max, wcr.v_tilde)
    src = "given" if "alpha_m" in overrides else "computed"
    g_max = tab.add("g_max", "g_max", "(5.A12)", gm_c, given=overrides.get("g_max"), printed=pr("g_max"),
                    worst_case=True, note=f"with the {src} alpha_m = {a_m:.4g}").value  # fmt: skip
    tab.check("alpha_m > 0", a_m > 0.0, f"alpha_m = {a_m:.4g}", "Assumption 5.5, (5.11)")
    if a_m <= 0.0:
        raise DesignError(f"Assumption 5.5 fails: alpha_m = {a_m:.4g} <= 0 over the parameter box", tab)
    bound = Ch5Bound(lmQ, tp.value, g_bar, nu, s_BPA, a_m, a_M, c, float(ev_P[0]), float(ev_P[-1]))
    V0 = float(e0v @ lin.P @ e0v)
    eps0 = math.sqrt(V0 / ev_P[0])
    rd = Readings(state_set)
    tab.readings = rd
    inf = {ss: _in_force(w, overrides, s_APBt, ddth_max) for ss, w in wcs.items()}
    for name, label in (("alpha_m", "alpha_m (5.11)"), ("alpha_M", "alpha_M (5.12)"), ("g_bar", "g_bar (5.49)"),
                        ("nu", "nu (5.46)"), ("g_max", "g_max (5.A12)")):  # fmt: skip
        rd.add(label + " computed", **{ss: v["computed"][name] for ss, v in inf.items()})
    chain = {}
    for ss, v in inf.items():
        f = v["in_force"]
        b = Ch5Bound(lmQ, tp.value, f["g_bar"], f["nu"], s_BPA, f["alpha_m"], f["alpha_M"], c, float(ev_P[0]),
                     float(ev_P[-1]))  # fmt: skip
        wm = f["g_max"] / f["g_bar"] if f["g_bar"] > 0.0 else math.inf
        em = math.nan if not wm > 0.0 else (b.eps(1.0) if wm >= 1.0 else b.eps(wm))
        chain[ss] = em + et
    given = sorted(k for k in ("alpha_m", "alpha_M", "g_bar", "nu", "g_max", "T_p") if k in overrides)
    rd.add("eps_min + eps_t (5.95)", **chain)
    if given:
        rd.notes.append(f"eps_min + eps_t with the given {', '.join(given)} (design.overrides) in both readings")
    rd.add("(5.98) eps_min + eps_t <= omega_d", **{ss: bool(v <= omega_d) for ss, v in chain.items()})

    # --- Theorem 5.2 chain
    w_max = tab.add("w_max", "w_max", "(5.94)", g_max / g_bar, printed=pr("w_max")).value
    tab.check("w_max > 0", w_max > 0.0, f"w_max = {w_max:.4g}", "(5.94), (5.A12)")
    if w_max <= 0.0:
        raise DesignError(f"g_max = {g_max:.4g} <= 0: the linearizing input alone exceeds ddtheta_max", tab)
    e_min = bound.eps(1.0) if w_max >= 1.0 else bound.eps(w_max)
    tab.add("delta_1", "delta(1)", "(5.50)", bound.delta(1.0))
    tab.add("beta_0", "beta(0)", "(5.51)", bound.beta(0.0))
    tab.add("eps_min", "eps_min", "(5.95)", e_min, printed=pr("eps_min"))
    tab.add("eps_min_plus_eps_t", "eps_min + eps_t", "(5.95)", e_min + et, printed=pr("eps_min_plus_eps_t"))
    tab.add("eps_0", "eps_0", "(5.75)", eps0, printed=pr("eps_0"))
    tab.check("omega_0 >= eps_0 + eps_t", omega_0 >= eps0 + et,
              f"omega_0 = {omega_0:.4g}, eps_0 + eps_t = {eps0 + et:.4g}", "(5.96)")  # fmt: skip
    tab.check("eps_min + eps_t <= omega_0", e_min + et <= omega_0,
              f"eps_min + eps_t = {e_min + et:.5g}, omega_0 = {omega_0:.4g}", "(5.97)")  # fmt: skip
    tab.check("eps_min + eps_t <= omega_d <= omega_0", e_min + et <= omega_d <= omega_0,
              f"{e_min + et:.5g} <= {omega_d:.4g} <= {omega_0:.4g}", "(5.98)")  # fmt: skip
    _trajectory_checks(tab, trajectory, duration, th_max, dth_max, ddth_max, omega_0, lam)
    unmet = tube_conditions(trajectory, duration, th_max, dth_max, omega_0, lam, eps0 + et)
    rd.add("tube conditions", mechanical="not needed", tube="met" if not unmet else "NOT met")
    if state_set == "tube" and unmet:  # condition 2 needs the bound: completed below if the chain gets there
        _tube_check(tab, unmet)
    if omega_d < e_min + et:
        raise DesignError(
            f"specified precision below eps_min: omega_d = {omega_d:.4g} < eps_min + eps_t = {e_min + et:.4g} (5.98)",
            tab,
        )

    eps_spec = omega_d - et
    w1 = bound.w1(eps_spec)
    w2 = bound.w2(eps_spec)
    tab.add("w_1", "w_1(omega_d - eps_t)", "(5.88)", w1)
    tab.add("w_2", "w_2(omega_d - eps_t)", "(5.89)", w2)
    w_bar = tab.add("w_bar", "w_bar", "(5.99)", min(w1, w_max), printed=pr("w_bar")).value
    w_under = tab.add("w_under", "w_under", "(5.100)", max(w2, 0.0), printed=pr("w_under")).value
    tab.add("omega", "omega", "(5.102)", max(omega_d, eps0 + et), printed=pr("omega"))

    w_note = "computed value: w_under, the smallest allowable gain (the choice of sec. 5.5)"
    w_val = tab.add("w", "w", "(5.45)", w_under, given=w, note=w_note).value
    tab.check("w_under <= w <= w_bar", w_under - 1e-12 <= w_val <= w_bar + 1e-12,
              f"{w_under:.5g} <= {w_val:.5g} <= {w_bar:.5g}", "(5.99)-(5.100)")  # fmt: skip
    d_w = bound.delta(w_val)
    tab.add("beta_w", "beta(w)", "(5.51)", bound.beta(w_val))
    tab.add("gamma_w", "gamma(w)", "(5.52)", bound.gamma(w_val))
    tab.add("delta_w", "delta(w)", "(5.50)", d_w)
    tab.add("eps_w", "eps(w)", "(5.73)", d_w / c)
    err_b = tab.add("error_bound", "max(eps, eps_0) + eps_t", "(5.72)", max(d_w / c, eps0) + et).value
    omega = tab.value("omega")
    tab.guarantee = f"||e(t)|| < omega = {omega:.4g} for all t >= 0 (5.101)"
    if err_b > omega_0:
        unmet.append(f"the bound max(eps(w), eps_0) + eps_t = {err_b:.4g} leaves the tube omega_0 = {omega_0:.4g}")
        rd.set("tube conditions", tube="NOT met")
    if state_set == "tube":
        _tube_check(tab, unmet)
    z_b = bound.zeta_bound(w_val)
    tab.add("zeta_bound", "zeta_max", "(5.108)", z_b, printed=pr("zeta_bound"),
            note="threshold of z (5.107) at delta = delta(w)")  # fmt: skip
    tab.check(
        "zeta bound < delta(w)", bool(z_b < d_w), f"zeta_max = {z_b:.4g}, delta(w) = {d_w:.4g}", "Lemma 5.4"
    )
    if kappa is not None:
        tab.add("kappa", "kappa", "(5.107)", float(kappa), given=float(kappa))
    if zeta is not None:
        tab.add("zeta", "zeta", "(5.107)", float(zeta), given=float(zeta))
        tab.check(
            "zeta <= zeta_max", bool(0.0 < zeta <= z_b), f"zeta = {zeta:.4g}, zeta_max = {z_b:.4g}", "(5.108)"
        )
        tab.check(
            "zeta < delta(w)", bool(zeta < d_w), f"zeta = {zeta:.4g}, delta(w) = {d_w:.4g}", "Lemma 5.4"
        )
    return tab


_TUBE_CHECK = "tube conditions (proof of Theorem 5.2)"


def _tube_check(tab: DesignTable, unmet: list[str]) -> None:
    """Add or update the check of the tube reading's conditions."""
    detail = "; ".join(unmet) or "e(0) inside (5.96), the bound (5.72) inside the tube, the tube inside the box (5.90)-(5.91)"
    for ch in tab.checks:
        if ch.name == _TUBE_CHECK:
            ch.holds, ch.detail = not unmet, detail
            return
    tab.check(_TUBE_CHECK, not unmet, detail)


def _in_force(w: Ch5WorstCase, overrides: Mapping[str, float], s_APBt: float, ddth_max: np.ndarray) -> dict:
    """The worst cases of one reading: computed, and in force (given where overridden)."""
    comp = {"alpha_m": w.alpha_m, "alpha_M": w.alpha_M, "g_bar": w.g_bar, "nu": s_APBt * w.delta_ddtheta_sup}
    force = {k: float(overrides.get(k, v)) for k, v in comp.items()}
    comp["g_max"] = g_max_of(comp["alpha_m"], ddth_max, w.v_max, w.v_tilde)
    force["g_max"] = float(overrides.get("g_max", g_max_of(force["alpha_m"], ddth_max, w.v_max, w.v_tilde)))
    return {"computed": comp, "in_force": force}


def tube_conditions(
    traj: Any,
    duration: float,
    th_max: np.ndarray,
    dth_max: np.ndarray,
    omega_0: float,
    lam: float,
    eps0_plus_eps_t: float,
    points: int = 2001,
) -> list[str]:
    """Conditions 1 and 3 of the module docstring that the configuration does not meet (empty: all
    met); condition 2 needs the chain's bound and is checked in `design_ch5`."""
    unmet = []
    if eps0_plus_eps_t > omega_0:
        unmet.append(f"initial error outside the tube: eps_0 + eps_t = {eps0_plus_eps_t:.4g} > omega_0 = {omega_0:.4g}")
    ts = np.linspace(0.0, duration, points)
    q, dq, _ = wc.trajectory_samples(traj, ts)
    mq, mdq = np.max(np.abs(q), 0) + omega_0, np.max(np.abs(dq), 0) + omega_0 / lam
    if not np.all(mq <= th_max):
        unmet.append(f"tube leaves the box: max |theta_M| + omega_0 = {_v(mq)} > theta_max = {_v(th_max)}")
    if not np.all(mdq <= dth_max):
        unmet.append(f"tube leaves the box: max |dtheta_M| + omega_0/lam = {_v(mdq)} > dtheta_max = {_v(dth_max)}")
    return unmet


def _trajectory_checks(
    tab: DesignTable,
    traj: Any,
    duration: float,
    th_max: np.ndarray,
    dth_max: np.ndarray,
    ddth_max: np.ndarray,
    omega_0: float,
    lam: float,
) -> None:
    """The reference must belong to Q_M(omega_0), (5.90)-(5.92)."""
    ts = np.linspace(0.0, duration, 2001)
    q, dq, ddq = wc.trajectory_samples(traj, ts)
    mq, mdq, mddq = np.max(np.abs(q), 0), np.max(np.abs(dq), 0), np.max(np.abs(ddq), 0)
    tab.check("|theta_M| <= theta_max - omega_0", bool(np.all(mq <= th_max - omega_0)),
              f"max |theta_M| = {_v(mq)}, theta_max - omega_0 = {_v(th_max - omega_0)}", "(5.90)")  # fmt: skip
    tab.check("|dtheta_M| <= dtheta_max - omega_0/lam", bool(np.all(mdq <= dth_max - omega_0 / lam)),
              f"max |dtheta_M| = {_v(mdq)}, limit = {_v(dth_max - omega_0 / lam)}", "(5.91)")  # fmt: skip
    tab.check("|ddtheta_M| <= ddtheta_max", bool(np.all(mddq <= ddth_max)),
              f"max |ddtheta_M| = {_v(mddq)}, limit = {_v(ddth_max)}", "(5.92)")  # fmt: skip


def _v(a: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in a) + "]"
