"""Controllers of firmware_model.controllers: formulas against independent numpy computations, and short
closed loops on the thesis setups (sec 5.5, sec 6.6, sec 2.5) against a plant with the REAL parameters,
integrated here by RK4 at 0.1 ms with a zero-order hold on the torque."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from firmware_model.base import TELEMETRY_KEYS
from firmware_model.controllers import (
    SCHEMES,
    Ch2AdaptiveParams,
    Ch2AdaptiveRobust,
    Ch2Params,
    Ch2Robust,
    Ch5DigitalRobust,
    Ch5Params,
    Ch6Hierarchical,
    Ch6NonHierarchical,
    Ch6NonHierarchicalParams,
    Ch6Params,
)
from firmware_model.controllers.common import switching_function, weight_W, weight_z
from firmware_model.linear import ch5_linear
from firmware_model.trajectory import Cosine, TwoLinkCartesianCosine
from plant_sim.models import ThreeDof, TwoLinkPlanar

# ---------------------------------------------------------------- thesis setups

TWO = TwoLinkPlanar()
_TWO_KNOWN = dict(m1=5.0, I1=0.104, l1=0.5, lg1=0.25, l2=0.5, lg2=0.25)  # Table 5.2
PHI2_REAL = TWO.phi_from_physical({**_TWO_KNOWN, "m2": 5.0, "I2": 0.104})  # Table 5.1, real
PHI2_NOM = TWO.phi_from_physical({**_TWO_KNOWN, "m2": 6.0, "I2": 0.125})  # Table 5.1, nominal
TRAJ_5_118 = Cosine((0.0, -1.0), (-0.5, -0.5), math.pi / 3.0)

THREE = ThreeDof()
_THREE_KNOWN = dict(I1z=0.4, m2=8.0, I2x=0.4, I2y=0.4, I2z=0.4, lg2=0.25, la=0.5, lg3=0.25)  # Table 6.4
PHI3_REAL = THREE.phi_from_physical({**_THREE_KNOWN, "m3": 6.0, "I3x": 0.3, "I3y": 0.3, "I3z": 0.3})
PHI3_NOM = THREE.phi_from_physical({**_THREE_KNOWN, "m3": 9.0, "I3x": 0.6, "I3y": 0.6, "I3z": 0.6})
TRAJ_6_54 = Cosine((-1.0, 0.0, -1.0), (0.5, -0.5, -0.5), math.pi / 3.0)
A_6_5 = (1.518, 0.794, 0.478, 3.399, 3.569, 1.700, 1.194)  # Table 6.5

MS = 1_000_000


def ch5_params(w=0.992, zeta=0.0, kappa=0.0, period_ns=MS):
    # sec 5.5: T = 1 ms, lam = 1, k1 = k2 = -1, q1 = q3 = 0.01, q2 = 0, alpha_m = 1.032, g_bar = 0.47
    return Ch5Params(period_ns, 1.0, -1.0, -1.0, 0.01, 0.0, 0.01, 1.032, 0.47, w, zeta, kappa)


def ch6_case(case: str):
    if case == "i":  # non-hierarchical, T = 5 ms, p = 1, eps = 0.0295, a7 = 0, k = 0
        p = Ch6NonHierarchicalParams(5 * MS, 1.0, 0.58, A_6_5[:6] + (0.0,), 0.0, 0.0295, 0.0, 1)
        return Ch6NonHierarchical(THREE, PHI3_NOM, TRAJ_6_54, p)
    p_exp, eps = {"ii": (1, 0.0045), "iii": (3, 0.002)}[case]
    p = Ch6Params(MS // 2, 16, 1.0, 0.58, A_6_5, 0.3, eps, 8e-6, p_exp)  # T_low 8 ms, T_high 0.5 ms
    return Ch6Hierarchical(THREE, PHI3_NOM, TRAJ_6_54, p)


# ---------------------------------------------------------------- plant loop (independent of the runner)


def rk4_step(model, phi, q, dq, u, h):
    n = len(q)
    a1 = model.accel(phi, q, dq, u)
    q2 = [q[j] + 0.5 * h * dq[j] for j in range(n)]
    d2 = [dq[j] + 0.5 * h * a1[j] for j in range(n)]
    a2 = model.accel(phi, q2, d2, u)
    q3 = [q[j] + 0.5 * h * d2[j] for j in range(n)]
    d3 = [dq[j] + 0.5 * h * a2[j] for j in range(n)]
    a3 = model.accel(phi, q3, d3, u)
    q4 = [q[j] + h * d3[j] for j in range(n)]
    d4 = [dq[j] + h * a3[j] for j in range(n)]
    a4 = model.accel(phi, q4, d4, u)
    return (
        [q[j] + h / 6.0 * (dq[j] + 2.0 * d2[j] + 2.0 * d3[j] + d4[j]) for j in range(n)],
        [dq[j] + h / 6.0 * (a1[j] + 2.0 * a2[j] + 2.0 * a3[j] + a4[j]) for j in range(n)],
    )


def closed_loop(ctl, model, phi, q0, dq0, t_end, sub_ns=100_000, probe=None):
    """Contract order per tick: update_upper (every upper_ratio ticks), update_lower, hold u for one
    lower period; probe(t_ns, q, dq, telemetry) sees every integration node."""
    P, R = ctl.lower_period_ns, ctl.upper_ratio
    assert P % sub_ns == 0
    h = sub_ns * 1e-9
    q, dq = list(q0), list(dq0)
    for k in range(int(round(t_end * 1e9 / P))):
        t_ns = k * P
        if k % R == 0:
            ctl.update_upper(k // R, t_ns, q, dq)
        u = ctl.update_lower(k, t_ns, q, dq)
        tel = ctl.telemetry()
        for m in range(P // sub_ns):
            if probe is not None:
                probe(t_ns + m * sub_ns, q, dq, tel)
            q, dq = rk4_step(model, phi, q, dq, u, h)
    return q, dq


def nrm(v):
    return math.hypot(*v)


# ---------------------------------------------------------------- registry and contract


def test_registry_and_contract():
    assert set(SCHEMES) == {
        "ch5_digital_robust",
        "ch6_hierarchical",
        "ch6_nonhierarchical",
        "ch2_robust",
        "ch2_adaptive_robust",
    }
    ctls = all_controllers()
    assert {c.scheme for c in ctls} == set(SCHEMES)
    for c in ctls:
        assert SCHEMES[c.scheme] is type(c)
        assert isinstance(c.lower_period_ns, int) and isinstance(c.upper_ratio, int)
        tel = c.telemetry()
        assert set(TELEMETRY_KEYS) <= set(tel)


def all_controllers():
    ad = Ch2AdaptiveParams(MS, 0.03, 0.6, 0.0299, 0.35, 0.01, 0.0)
    return [
        Ch5DigitalRobust(TWO, PHI2_NOM, TRAJ_5_118, ch5_params(zeta=0.0229, kappa=3.0)),
        ch6_case("ii"),
        ch6_case("i"),
        Ch2Robust(TWO, PHI2_NOM, TRAJ_5_118, Ch2Params(MS, 0.03, 0.6, 1.8)),
        Ch2AdaptiveRobust(TWO, PHI2_NOM, TRAJ_5_118, ad),
    ]


def test_deterministic_and_reset():
    """Same inputs -> bit-identical outputs; reset() restores the initial state."""
    rng = np.random.default_rng(7)
    for ctl in all_controllers():
        n = ctl.n
        seq = [(rng.normal(size=n).tolist(), rng.normal(size=n).tolist()) for _ in range(40)]

        def play(c, seq=seq):
            out = []
            for k, (q, dq) in enumerate(seq):
                t_ns = k * c.lower_period_ns
                if k % c.upper_ratio == 0:
                    c.update_upper(k // c.upper_ratio, t_ns, q, dq)
                out.append((c.update_lower(k, t_ns, q, dq), c.telemetry()))
            return out

        first = play(ctl)
        ctl.reset()
        assert play(ctl) == first, ctl.scheme
        for u, tel in first:
            assert all(isinstance(x, float) for x in u)
            assert tel["u"] == u
            assert [
                a + b for a, b in zip(tel["u_linearizing"], tel["u_robust"], strict=True)
            ] == pytest.approx(u, abs=1e-12)


# ---------------------------------------------------------------- switching function and weights


@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=6))
@example([5e-324, 5e-324])  # subnormal: found by this test (s/||s|| was [1.0, 1.0] before scaling)
@example([1e-310, -3e-320, 0.0])
def test_switching_function(s):
    psi = switching_function(s)
    if nrm(s) == 0.0:
        assert psi == [0.0] * len(s)
    else:
        assert nrm(psi) == pytest.approx(1.0, rel=1e-12)
        assert all(a * b >= 0.0 for a, b in zip(psi, s, strict=True))


def test_switching_function_zero_vector():
    assert switching_function([0.0, 0.0, 0.0]) == [0.0, 0.0, 0.0]


def test_weight_z_boundaries():
    zeta = 0.0229
    assert weight_z(zeta, zeta, 3.0) == 1.0  # ||e|| >= zeta is the outer branch (5.107)
    assert weight_z(2 * zeta, zeta, 3.0) == 1.0
    assert weight_z(0.5 * zeta, zeta, 3.0) == pytest.approx(0.125)
    assert weight_z(0.0, zeta, 3.0) == 0.0
    assert weight_z(0.0, zeta, 0.0) == 1.0  # kappa = 0 is (5.45)
    assert weight_z(0.3 * zeta, zeta, 0.0) == 1.0
    below = math.nextafter(zeta, 0.0)
    assert weight_z(below, zeta, 3.0) == pytest.approx(1.0, abs=1e-12)  # continuous at zeta


def test_weight_W_boundaries():
    delta = 0.0045
    assert weight_W(delta, delta, 1.0) == 1.0  # ||s~|| <= delta is the inner branch, (1)^p = 1
    assert weight_W(delta, delta, 3.0) == 1.0
    assert weight_W(math.nextafter(delta, 1.0), delta, 3.0) == 1.0
    assert weight_W(0.5 * delta, delta, 1.0) == pytest.approx(0.5)
    assert weight_W(0.5 * delta, delta, 3.0) == pytest.approx(0.125)
    assert weight_W(0.0, delta, 1.0) == 0.0
    assert weight_W(0.5 * delta, delta, 0.0) == 1.0  # p = 0: discontinuous law


@given(st.floats(0.0, 1.0), st.floats(1e-4, 1.0), st.floats(0.0, 5.0))
def test_weights_in_unit_interval(x, b, p):
    assert 0.0 <= weight_z(x, b, p) <= 1.0
    assert 0.0 <= weight_W(x, b, p) <= 1.0


# ---------------------------------------------------------------- Ch.5


def _ch5_numpy(T=1e-3):
    return ch5_linear(2, T, 1.0, -1.0, -1.0, 0.01, 0.0, 0.01)


def test_ch5_extended_error_and_laws_against_numpy():
    """s_i = B^T P A_M e_i (5.39), u_L = h^ + M^ (u_M + K x) (5.38), u_R = -(z w g/alpha_m) M^ psi (5.106)."""
    lin = _ch5_numpy()
    rng = np.random.default_rng(1)
    ctl = Ch5DigitalRobust(TWO, PHI2_NOM, TRAJ_5_118, ch5_params(zeta=0.0229, kappa=3.0))
    for k in range(6):
        qd, dqd, _ = TRAJ_5_118.eval(k * 1e-3)
        q = (np.array(qd) + rng.normal(scale=0.01, size=2)).tolist()
        dq = (np.array(dqd) + rng.normal(scale=0.01, size=2)).tolist()
        u = ctl.update_lower(k, k * MS, q, dq)
        tel = ctl.telemetry()
        e_state = np.concatenate([np.subtract(q, tel["theta_M"]), 1.0 * np.subtract(dq, tel["dtheta_M"])])
        assert tel["e"] == pytest.approx(e_state[:2], abs=1e-15)
        assert tel["de"] == pytest.approx(e_state[2:], abs=1e-15)
        s = lin.B.T @ lin.P @ lin.A_M @ e_state
        assert tel["s"] == pytest.approx(s, rel=1e-10, abs=1e-18)
        M = np.array(TWO.mass_matrix(PHI2_NOM, q))
        h = np.array(TWO.bias(PHI2_NOM, q, dq))
        x = np.concatenate([q, dq])
        u_L = h + M @ (np.array(tel["u_M"]) + lin.K @ x)
        assert tel["u_linearizing"] == pytest.approx(u_L, rel=1e-12)
        z = weight_z(float(np.linalg.norm(e_state)), 0.0229, 3.0)
        assert tel["weight"] == z
        assert tel["switching_gain"] == pytest.approx(z * 0.992 * 0.47, rel=1e-15)
        u_R = -(z * 0.992 * 0.47 / 1.032) * M @ (s / np.linalg.norm(s))
        assert tel["u_robust"] == pytest.approx(u_R, rel=1e-9)
        assert u == pytest.approx(u_L + u_R, rel=1e-9)


def test_ch5_reference_input_is_least_squares_and_model_propagates():
    """u_M,i = argmin ||B u - (x_d,i+1 - A_M x_d,i)|| (np.linalg.lstsq); x_M,0 = x_d(0); (5.32)."""
    T = 1e-3
    lin = _ch5_numpy(T)
    ctl = Ch5DigitalRobust(TWO, PHI2_NOM, TRAJ_5_118, ch5_params())

    def x_d(t):
        qd, dqd, _ = TRAJ_5_118.eval(t)
        return np.array(qd + [1.0 * v for v in dqd])

    q, dq = [0.1, -1.2], [0.0, 0.3]
    x_M = x_d(0.0)
    for i in range(5):
        ctl.update_lower(i, i * MS, q, dq)
        tel = ctl.telemetry()
        assert tel["theta_M"] == pytest.approx(x_M[:2], abs=1e-15)
        assert tel["dtheta_M"] == pytest.approx(x_M[2:], abs=1e-14)
        u_M = np.linalg.lstsq(lin.B, x_d((i + 1) * T) - lin.A_M @ x_d(i * T), rcond=None)[0]
        assert tel["u_M"] == pytest.approx(u_M, rel=1e-9, abs=1e-12)
        x_M = lin.A_M @ x_M + lin.B @ u_M


def test_ch5_exact_model_no_robust_term_reproduces_reference_model():
    """phi_hat = phi_real, w = 0, e_0 = 0: the loop follows x_M up to the zero-order-hold error.

    That error is O(T^2) per sample (the acceleration drifts within a held interval) and
    accumulates through A_M into O(T): halving T halves it."""
    peaks = []
    for period_ns in (MS, MS // 2):
        ctl = Ch5DigitalRobust(TWO, PHI2_REAL, TRAJ_5_118, ch5_params(w=0.0, period_ns=period_ns))
        qd, dqd, _ = TRAJ_5_118.eval(0.0)
        peak = [0.0]

        def probe(t_ns, q, dq, tel, peak=peak):
            peak[0] = max(peak[0], nrm(tel["e"] + tel["de"]))
            assert tel["u_robust"] == [0.0, 0.0]

        closed_loop(ctl, TWO, PHI2_REAL, qd, dqd, 3.0, probe=probe)
        peaks.append(peak[0])
    assert peaks[0] < 1e-3
    assert 1.8 < peaks[0] / peaks[1] < 2.2


@pytest.mark.parametrize("kappa,zeta", [(0.0, 0.0), (3.0, 0.0229)])
def test_ch5_closed_loop_sec_5_5_within_omega(kappa, zeta):
    """Sec 5.5 with the real plant (m2 = 5, I2 = 0.104) and nominal phi_hat (6, 0.125), e1(0) = 0.02:
    ||[theta - theta_M; lam (dtheta - dtheta_M)]|| < omega = 0.065 over 0..6 s."""
    ctl = Ch5DigitalRobust(TWO, PHI2_NOM, TRAJ_5_118, ch5_params(zeta=zeta, kappa=kappa))
    qd, dqd, _ = TRAJ_5_118.eval(0.0)
    stats = {"e_i": 0.0, "e_t": 0.0, "gain": 0.0, "n": 0, "tv": 0.0, "prev": None}

    def probe(t_ns, q, dq, tel):
        if t_ns % MS == 0:  # the sampled error the theory bounds, against x_M,i
            stats["e_i"] = max(stats["e_i"], nrm(tel["e"] + tel["de"]))
            stats["gain"] += tel["switching_gain"]
            stats["n"] += 1
            if stats["prev"] is not None:
                stats["tv"] += sum(abs(a - b) for a, b in zip(tel["u"], stats["prev"], strict=True))
            stats["prev"] = tel["u"]
        # between samples x_M is not defined; x_d(t) (which x_M tracks to ~1e-7) stands in (Lemma 5.3)
        qd_, dqd_, _ = TRAJ_5_118.eval(t_ns * 1e-9)
        stats["e_t"] = max(stats["e_t"], nrm([a - b for a, b in zip(q + dq, qd_ + dqd_, strict=True)]))

    closed_loop(ctl, TWO, PHI2_REAL, [qd[0] + 0.02, qd[1]], dqd, 6.0, probe=probe)
    assert stats["e_i"] < 0.065
    assert stats["e_t"] < 0.065
    # total variation of u over 6 s: ~1.1e4 N*m with kappa = 0 (bang-bang at every sample), ~660 with 3
    if kappa == 0.0:
        assert stats["gain"] / stats["n"] == pytest.approx(0.992 * 0.47)
        assert stats["tv"] > 5000.0
    else:  # the weighting function lowers the switching gain (Fig. 5.6) and the chattering (Fig. 5.5)
        assert stats["gain"] / stats["n"] < 0.6 * 0.992 * 0.47
        assert stats["tv"] < 2000.0


def test_ch5_without_robust_term_violates_the_bound():
    """The same setup with w = 0 leaves the modelling error uncompensated: the bound is the robust term's doing."""
    ctl = Ch5DigitalRobust(TWO, PHI2_NOM, TRAJ_5_118, ch5_params(w=0.0))
    qd, dqd, _ = TRAJ_5_118.eval(0.0)
    peak = [0.0]

    def probe(t_ns, q, dq, tel):
        peak[0] = max(peak[0], nrm(tel["e"] + tel["de"]))

    closed_loop(ctl, TWO, PHI2_REAL, [qd[0] + 0.02, qd[1]], dqd, 3.0, probe=probe)
    assert peak[0] > 0.065


# ---------------------------------------------------------------- Ch.6


def _upper_expected(q, dq, t, lam=1.0):
    """u_L = E(phi_hat) y^, M^ and g for a sample (q, dq) and desired values at t, by numpy."""
    _, dqd, ddqd = TRAJ_6_54.eval(t)
    r = np.array(ddqd) - lam * (np.array(dq) - np.array(dqd))
    y = np.array(THREE.regressor(q, dq, r.tolist()))
    u_L = np.array(THREE.E(PHI3_NOM)) @ y
    g = (
        sum(a * np.linalg.norm(y[lo:hi]) for a, (lo, hi) in zip(A_6_5[:-1], THREE.blocks, strict=True))
        + A_6_5[-1]
    )
    return u_L, np.array(THREE.mass_matrix(PHI3_NOM, q)), g, r


def test_ch6_interpolated_desired_values():
    """(6.11)-(6.12): endpoints at the interval boundaries, linear in between, within T^2/8 max|ddtheta_d|."""
    ctl = ch6_case("ii")
    T_ns = ctl.upper_period_ns
    for i in (0, 1, 7):
        t0, t1 = i * T_ns, (i + 1) * T_ns
        ctl.update_upper(i, t0, [0.0] * 3, [0.0] * 3)
        q0, dq0, _ = TRAJ_6_54.eval(t0 * 1e-9)
        q1, dq1, _ = TRAJ_6_54.eval(t1 * 1e-9)
        a, da = ctl.desired_interpolated(t0)
        assert a == q0 and da == dq0  # exact at the start
        b, db = ctl.desired_interpolated(t1)
        assert b == pytest.approx(q1, abs=1e-15) and db == pytest.approx(dq1, abs=1e-15)
        mid, dmid = ctl.desired_interpolated(t0 + T_ns // 2)
        assert mid == pytest.approx(0.5 * (np.array(q0) + q1), abs=1e-15)
        assert dmid == pytest.approx(0.5 * (np.array(dq0) + dq1), abs=1e-15)
        T = T_ns * 1e-9
        bound = T * T / 8.0 * 0.5 * (math.pi / 3.0) ** 2
        for m in range(ctl.upper_ratio):
            t = t0 + m * ctl.lower_period_ns
            qi, _ = ctl.desired_interpolated(t)
            qt, _, _ = TRAJ_6_54.eval(t * 1e-9)
            assert max(abs(x - y) for x, y in zip(qi, qt, strict=True)) <= bound * (1 + 1e-9)


def test_ch6_on_desired_at_boundary_gives_zero_switching():
    """Measuring exactly theta_d(iT), dtheta_d(iT) at the interval start: s~ = 0 and psi(0) = 0 -> u_R = 0."""
    ctl = ch6_case("ii")
    T_ns = ctl.upper_period_ns
    qd, dqd, _ = TRAJ_6_54.eval(3 * T_ns * 1e-9)
    ctl.update_upper(3, 3 * T_ns, qd, dqd)
    u = ctl.update_lower(3 * ctl.upper_ratio, 3 * T_ns, qd, dqd)
    tel = ctl.telemetry()
    assert tel["s"] == [0.0, 0.0, 0.0]
    assert tel["u_robust"] == [0.0, 0.0, 0.0]
    assert tel["weight"] == 0.0 and tel["switching_gain"] == 0.0
    assert u == tel["u_linearizing"]
    assert tel["e"] == [0.0, 0.0, 0.0] and tel["de"] == [0.0, 0.0, 0.0]


def test_ch6_upper_outputs_lag_one_upper_sample():
    """Interval i uses u_L, M^, g computed from the sample at i-1 (interval 0 from sample 0 itself),
    with r from the desired values at the start of the interval (6.14)-(6.16)."""
    ctl = ch6_case("ii")
    R, T_ns, P = ctl.upper_ratio, ctl.upper_period_ns, ctl.lower_period_ns
    samples = [
        ([-0.4, 0.3, -1.3], [0.2, -0.1, 0.05]),
        ([-0.7, 0.1, -0.9], [-0.3, 0.4, 0.2]),
        ([-1.1, -0.2, -1.6], [0.1, 0.1, -0.4]),
    ]
    source = {0: (0, 0.0), 1: (0, T_ns * 1e-9), 2: (1, 2 * T_ns * 1e-9)}  # interval -> (sample, t of r)
    rng = np.random.default_rng(3)
    for i, (q, dq) in enumerate(samples):
        ctl.update_upper(i, i * T_ns, q, dq)
        j, t_r = source[i]
        u_L, M, g, r = _upper_expected(*samples[j], t_r)
        for m in (0, 5, R - 1):
            k = i * R + m
            # lower-loop measurements anywhere near the path: they do not move u_L
            ql = (np.array(TRAJ_6_54.eval(k * P * 1e-9)[0]) + rng.normal(scale=0.01, size=3)).tolist()
            dql = rng.normal(scale=0.05, size=3).tolist()
            ctl.update_lower(k, k * P, ql, dql)
            tel = ctl.telemetry()
            assert tel["u_linearizing"] == pytest.approx(u_L, rel=1e-12, abs=1e-14)
            # Feature 2.2: E(phi_hat) y(theta, dtheta, r) = M^ r + h^
            qj, dqj = samples[j]
            assert tel["u_linearizing"] == pytest.approx(
                M @ r + np.array(THREE.bias(PHI3_NOM, qj, dqj)), rel=1e-10, abs=1e-12
            )
            qt, dqt = ctl.desired_interpolated(k * P)
            s = (np.array(dql) - dqt) + 1.0 * (np.array(ql) - qt)
            assert tel["s"] == pytest.approx(s, abs=1e-15)
            W = weight_W(float(np.linalg.norm(s)), 0.0045 - 8e-6, 1.0)
            assert tel["weight"] == pytest.approx(W, rel=1e-12)
            assert tel["switching_gain"] == pytest.approx(W * (g + 0.3) / 0.58, rel=1e-12)
            u_R = -tel["switching_gain"] * M @ (s / np.linalg.norm(s))  # (6.23) with M^ of sample j
            assert tel["u_robust"] == pytest.approx(u_R, rel=1e-9, abs=1e-13)
            qd, dqd, _ = TRAJ_6_54.eval(k * P * 1e-9)
            assert tel["e"] == pytest.approx(np.subtract(ql, qd), abs=1e-15)  # true desired, not interpolated
            assert tel["de"] == pytest.approx(np.subtract(dql, dqd), abs=1e-15)


def test_ch6_lower_before_upper_is_an_error():
    with pytest.raises(RuntimeError):
        ch6_case("ii").update_lower(0, 0, [0.0] * 3, [0.0] * 3)


def test_ch6_parameter_validation():
    with pytest.raises(ValueError, match="len"):
        Ch6Hierarchical(
            THREE, PHI3_NOM, TRAJ_6_54, Ch6Params(MS // 2, 16, 1.0, 0.58, A_6_5[:6], 0.3, 0.0045, 8e-6, 1)
        )
    with pytest.raises(ValueError, match="delta"):
        Ch6Params(MS // 2, 16, 1.0, 0.58, A_6_5, 0.3, 1e-6, 8e-6, 1)


@pytest.mark.parametrize("lag", [False, True])
def test_ch6_nonhierarchical_computation_lag(lag):
    """computation_lag=False: u_L, M^, g from theta_i and the desired values at iT;
    True: from theta_{i-1} with the desired values at iT (theta_0 at i = 0); s always from the sample."""
    p = Ch6NonHierarchicalParams(5 * MS, 1.0, 0.58, A_6_5, 0.3, 0.0295, 0.0, 1, lag)
    ctl = Ch6NonHierarchical(THREE, PHI3_NOM, TRAJ_6_54, p)
    samples = [([-0.4, 0.3, -1.3], [0.2, -0.1, 0.05]), ([-0.7, 0.1, -0.9], [-0.3, 0.4, 0.2])]
    for i, (q, dq) in enumerate(samples):
        ctl.update_lower(i, i * 5 * MS, q, dq)
        tel = ctl.telemetry()
        src = samples[i - 1] if (lag and i > 0) else samples[i]
        u_L, M, g, _ = _upper_expected(*src, i * 5e-3)
        assert tel["u_linearizing"] == pytest.approx(u_L, rel=1e-12, abs=1e-14)
        qd, dqd, _ = TRAJ_6_54.eval(i * 5e-3)
        s = (np.array(dq) - dqd) + (np.array(q) - qd)
        assert tel["s"] == pytest.approx(s, abs=1e-15)
        assert tel["switching_gain"] == pytest.approx(
            weight_W(float(np.linalg.norm(s)), 0.0295, 1.0) * (g + 0.3) / 0.58
        )
        u_R = -tel["switching_gain"] * M @ (s / np.linalg.norm(s))
        assert tel["u_robust"] == pytest.approx(u_R, rel=1e-9)


@pytest.mark.parametrize("case", ["i", "ii", "iii"])
def test_ch6_closed_loop_sec_6_6_within_theorem_6_1(case):
    """Sec 6.6, Table 6.5, real plant (m3 = 6, I3 = 0.3) and nominal phi_hat (9, 0.6), e(0) = 0:
    ||e|| < eps and ||de|| < 2 lam eps (6.46)-(6.47) over 0..3 s, against the true theta_d(t)."""
    ctl = ch6_case(case)
    eps = ctl.params.eps
    qd, dqd, _ = TRAJ_6_54.eval(0.0)
    peak = {"e": 0.0, "de": 0.0}

    def probe(t_ns, q, dq, tel):
        qd_, dqd_, _ = TRAJ_6_54.eval(t_ns * 1e-9)
        peak["e"] = max(peak["e"], nrm([a - b for a, b in zip(q, qd_, strict=True)]))
        peak["de"] = max(peak["de"], nrm([a - b for a, b in zip(dq, dqd_, strict=True)]))

    closed_loop(ctl, THREE, PHI3_REAL, qd, dqd, 3.0, probe=probe)
    assert peak["e"] < eps
    assert peak["de"] < 2.0 * 1.0 * eps


# ---------------------------------------------------------------- Ch.2


def test_ch2_robust_gains_by_hand():
    """Exact model: lam = eps_V/(2 eps_P) (2.10), k = gamma ||y_d||/(lam eps_P) (2.11), u of (2.6)."""
    eps_P, eps_V, gamma = 0.03, 0.6, 1.8
    ctl = Ch2Robust(TWO, PHI2_REAL, TRAJ_5_118, Ch2Params(MS, eps_P, eps_V, gamma))
    lam = 10.0
    t = 0.123
    q, dq = [0.05, -1.3], [0.1, -0.2]
    u = ctl.update_lower(123, 123 * MS, q, dq)
    tel = ctl.telemetry()
    qd, dqd, ddqd = (np.array(v) for v in TRAJ_5_118.eval(t))
    e, de = np.array(q) - qd, np.array(dq) - dqd
    y_d = np.array(TWO.regressor(q, dq, (ddqd - lam * de).tolist()))
    k = gamma * np.linalg.norm(y_d) / (lam * eps_P)
    M = np.array(TWO.mass_matrix(PHI2_REAL, q))
    h = np.array(TWO.bias(PHI2_REAL, q, dq))
    assert tel["switching_gain"] == pytest.approx(k, rel=1e-12)
    assert tel["weight"] == 1.0
    assert tel["s"] == pytest.approx(de + lam * e, abs=1e-15)
    assert tel["u_linearizing"] == pytest.approx(M @ ddqd + h, rel=1e-12)
    assert u == pytest.approx(M @ (ddqd - (lam + k) * de - lam * k * e) + h, rel=1e-12)
    # and exact model: the commanded acceleration makes ds/dt = -k s (2.13) with eta = 0
    acc = np.array(TWO.accel(PHI2_REAL, q, dq, u))
    assert acc - ddqd + lam * de == pytest.approx(-k * (de + lam * e), rel=1e-9)


def _gamma_real():
    """gamma = beta/alpha (2.9) of (2.3)-(2.4) for the real phi, over the only angle M depends on."""
    alpha, beta = math.inf, 0.0
    dE = np.array(TWO.E(PHI2_NOM)) - np.array(TWO.E(PHI2_REAL))
    for th2 in np.linspace(-math.pi, math.pi, 361):
        Mr = np.array(TWO.mass_matrix(PHI2_REAL, [0.0, th2]))
        I_hat = np.linalg.solve(Mr, np.array(TWO.mass_matrix(PHI2_NOM, [0.0, th2])))
        alpha = min(alpha, float(np.linalg.eigvalsh(0.5 * (I_hat + I_hat.T)).min()))
        beta = max(beta, float(np.linalg.norm(np.linalg.solve(Mr, dE), 2)))
    return 1.01 * beta / alpha  # a margin for the grid


def test_ch2_robust_closed_loop_within_precision():
    """Theorem 2.1 sampled at 1 ms on the sec 5.5 arm: ||e|| < eps_P, ||de|| < eps_V."""
    eps_P, eps_V = 0.03, 0.6
    ctl = Ch2Robust(TWO, PHI2_NOM, TRAJ_5_118, Ch2Params(MS, eps_P, eps_V, _gamma_real()))
    qd, dqd, _ = TRAJ_5_118.eval(0.0)
    peak = {"e": 0.0, "de": 0.0, "s": 0.0}

    def probe(t_ns, q, dq, tel):
        qd_, dqd_, _ = TRAJ_5_118.eval(t_ns * 1e-9)
        peak["e"] = max(peak["e"], nrm([a - b for a, b in zip(q, qd_, strict=True)]))
        peak["de"] = max(peak["de"], nrm([a - b for a, b in zip(dq, dqd_, strict=True)]))
        peak["s"] = max(peak["s"], nrm(tel["s"]))

    closed_loop(ctl, TWO, PHI2_REAL, qd, dqd, 6.0, probe=probe)
    assert peak["s"] < 10.0 * eps_P  # (2.15)
    assert peak["e"] < eps_P and peak["de"] < eps_V


def test_ch2_adaptive_gamma_grows_only_outside_the_band():
    """gamma^ += T rho ||y_d+|| ||s|| iff ||s|| >= lam eps (2.21); k = gamma^ ||y_d+||/(lam eps) (2.20)."""
    p = Ch2AdaptiveParams(MS, 0.03, 0.6, 0.0299, 0.35, 0.01, gamma0=0.2)
    ctl = Ch2AdaptiveRobust(TWO, PHI2_NOM, TRAJ_5_118, p)
    lam = 10.0
    assert ctl.gamma_hat == 0.2 and ctl.telemetry()["gamma_hat"] == 0.2

    def step(k, offset):
        qd, dqd, ddqd = TRAJ_5_118.eval(k * 1e-3)
        q = [qd[0] + offset, qd[1]]
        before = ctl.gamma_hat
        ctl.update_lower(k, k * MS, q, dqd)
        tel = ctl.telemetry()
        de = np.subtract(dqd, dqd)
        y_norm = np.linalg.norm(TWO.regressor(q, dqd, (np.array(ddqd) - lam * de).tolist())) + 0.01
        assert tel["gamma_hat"] == before
        assert tel["switching_gain"] == pytest.approx(before * y_norm / (lam * 0.0299), rel=1e-12)
        return before, ctl.gamma_hat, float(np.linalg.norm(tel["s"])), y_norm

    # ||s|| = lam * 0.0298 < lam eps: no adaptation
    b, a, ns, _ = step(0, 0.0298)
    assert ns < lam * 0.0299 and a == b
    # ||s|| = lam * 0.05 >= lam eps: explicit Euler step over T
    b, a, ns, y_norm = step(1, 0.05)
    assert ns >= lam * 0.0299
    assert a == pytest.approx(b + 1e-3 * 0.35 * y_norm * ns, rel=1e-12)
    b2, a2, _, _ = step(2, 0.0)
    assert a2 == b2 == a
    ctl.reset()
    assert ctl.gamma_hat == 0.2


def test_ch2_adaptive_closed_loop_reaches_precision():
    """Experiment I parameters (eps_P = 0.03, eps_V = 0.6, eps = 0.0299, rho = 0.35, delta = 0.01,
    gamma^(0) = 0) on the sec 5.5 arm following the Cartesian path (2.33): gamma^ stops adapting
    within the first period (2 s) and afterwards ||e|| < eps_P, ||de|| < eps_V (Theorem 2.2)."""
    traj = TwoLinkCartesianCosine(0.5, 0.5, 0.0, 0.35, 0.35, 0.0, math.pi)
    ctl = Ch2AdaptiveRobust(TWO, PHI2_NOM, traj, Ch2AdaptiveParams(MS, 0.03, 0.6, 0.0299, 0.35, 0.01, 0.0))
    qd, dqd, _ = traj.eval(0.0)
    rec = {"e": 0.0, "de": 0.0, "gammas": []}

    def probe(t_ns, q, dq, tel):
        if t_ns % MS == 0:
            rec["gammas"].append(tel["gamma_hat"])
        if t_ns >= 2_000 * MS:
            qd_, dqd_, _ = traj.eval(t_ns * 1e-9)
            rec["e"] = max(rec["e"], nrm([a - b for a, b in zip(q, qd_, strict=True)]))
            rec["de"] = max(rec["de"], nrm([a - b for a, b in zip(dq, dqd_, strict=True)]))

    closed_loop(ctl, TWO, PHI2_REAL, qd, dqd, 6.0, probe=probe)
    g = rec["gammas"]
    assert all(b >= a for a, b in zip(g[:-1], g[1:], strict=True))  # never decreases
    assert g[-1] > 0.0 and g[2000] == g[-1]  # adapted, then constant from 2 s on
    assert rec["e"] < 0.03 and rec["de"] < 0.6
