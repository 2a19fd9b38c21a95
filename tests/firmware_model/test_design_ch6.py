"""Ch.6 design check: rho of the interpolated desired values against its small-T asymptote,
alpha / beta / a_k on degenerate boxes, gamma and condition (6.44), overrides."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from firmware_model.design import worst_case as wc
from firmware_model.design.ch6 import _worst_alpha_beta_a, design_ch6, interpolation_rho, rho_small_T
from firmware_model.trajectory import Cosine
from plant_sim.models import ThreeDof

# Tables 6.3-6.5, (6.54)
NOMINAL = dict(I1z=0.4, m2=8.0, I2x=0.4, I2y=0.4, I2z=0.4, lg2=0.25, la=0.5, m3=9.0, I3x=0.6, I3y=0.6,
               I3z=0.6, lg3=0.25)  # fmt: skip
RANGES = dict(m3=(6.0, 12.0), I3x=(0.3, 0.9), I3y=(0.3, 0.9), I3z=(0.3, 0.9))
TRAJ = Cosine(offset=(-1.0, 0.0, -1.0), amplitude=(0.5, -0.5, -0.5), omega=math.pi / 3)
A_PRINTED = [1.518, 0.794, 0.478, 3.399, 3.569, 1.700, 1.194]
PRINTED = dict(alpha=0.58, beta=2.22, a=A_PRINTED, gamma=1.5e-3, rho=8.0e-6)
SETUP = dict(T=8e-3, T_high=0.5e-3, lam=1.0, k=0.3, p=3.0, theta_max=math.pi, dtheta_max=2.0, ddtheta_max=5.0,
             trajectory=TRAJ, duration=3.0)  # fmt: skip
FAST = dict(samples=1500, seed=0)


def design(**kw):
    args = dict(SETUP, eps=0.002, printed=PRINTED, **FAST)
    args.update(kw)
    return design_ch6(ThreeDof(), NOMINAL, RANGES, **args)


def analytic_rho_small_T(traj: Cosine, T: float, lam: float) -> float:
    """T^2/8 sup_t ||dddtheta_d + lam ddtheta_d||: all joints share the phase omega t, so
    dddtheta_j + lam ddtheta_j = a_j omega^2 (omega sin - lam cos) and the sup is closed-form."""
    w = traj.omega
    amp = math.sqrt(sum(a * a for a in traj.amplitude))
    return T * T / 8.0 * amp * w * w * math.sqrt(w * w + lam * lam)


# --- rho (6.27)


def test_rho_matches_small_T_asymptote():
    rhos = {}
    for T, T_high in ((16e-3, 1e-3), (8e-3, 0.5e-3)):
        r = interpolation_rho(TRAJ, T, T_high, 1.0, 3.0)
        # next term of the expansion is O(T^4 omega^2): relative 1e-5 here
        assert r["rho"] == pytest.approx(analytic_rho_small_T(TRAJ, T, 1.0), rel=1e-4)
        assert r["rho"] == max(r["rho_lower_grid"], r["rho_fine_grid"])
        rhos[T] = r["rho"]
    assert rhos[16e-3] / rhos[8e-3] == pytest.approx(4.0, rel=1e-4)
    assert rho_small_T(TRAJ, 8e-3, 1.0, 3.0) == pytest.approx(analytic_rho_small_T(TRAJ, 8e-3, 1.0), rel=1e-6)


def test_rho_parts_at_8ms():
    r = interpolation_rho(TRAJ, 8e-3, 0.5e-3, 1.0, 3.0)
    assert r["rho"] == pytest.approx(1.100e-5, rel=2e-3)
    assert r["rho_velocity"] == pytest.approx(7.96e-6, rel=2e-3)
    assert r["rho_position"] == pytest.approx(7.60e-6, rel=2e-3)


def test_rho_is_zero_on_the_upper_samples():
    # the lower grid includes t = iT where the interpolation is exact; one step per period gives 0
    r = interpolation_rho(TRAJ, 8e-3, 8e-3, 1.0, 3.0, subdivisions=1)
    assert r["rho_lower_grid"] < 1e-15


# --- alpha, beta, a_k


def test_degenerate_box_gives_identity_and_no_uncertainty():
    model = ThreeDof()
    box = wc.ParamBox.build(model, NOMINAL, {k: (NOMINAL[k], NOMINAL[k]) for k in RANGES})
    th = np.full(3, math.pi)
    r = _worst_alpha_beta_a(model, box, th, np.full(3, 2.0), 1e-9, 500, 0)
    assert r["alpha"] == pytest.approx(1.0, abs=1e-6)
    assert r["beta"] == pytest.approx(1.0, abs=1e-6)
    assert max(r["a"]) < 1e-12


def test_a_k_bound_a_direct_evaluation():
    # the sampled sup must dominate the value at any admissible point, e.g. a vertex of the box
    model = ThreeDof()
    box = wc.ParamBox.build(model, NOMINAL, RANGES)
    r = _worst_alpha_beta_a(model, box, np.full(3, math.pi), np.full(3, 2.0), 8e-3, 1500, 0)
    phi = model.phi_from_physical(dict(NOMINAL, m3=6.0, I3x=0.3, I3y=0.3, I3z=0.3))
    q = [0.3, 1.2, -0.7]
    Minv = np.linalg.inv(np.array(model.mass_matrix(phi, q)))
    dE = np.array(model.E(phi)) - np.array(model.E(box.phi_hat(model)))
    for k, (lo, hi) in enumerate(model.blocks):
        assert r["a"][k] >= np.linalg.norm(Minv @ dE[:, lo:hi], 2) - 1e-12
    A = np.linalg.solve(
        np.array(model.mass_matrix(phi, q)), np.array(model.mass_matrix(box.phi_hat(model), q))
    )
    assert r["alpha"] <= np.linalg.eigvalsh(0.5 * (A + A.T))[0] + 1e-12
    assert r["beta"] >= np.linalg.norm(A, 2) - 1e-12
    assert r["alpha"] < 0.58 < 1.0 < 2.22 < r["beta"]  # the sup/inf lie beyond Table 6.5's values


# --- gamma and (6.44)


@pytest.fixture(scope="module")
def with_printed():
    ov = dict(alpha=0.58, beta=2.22, a=A_PRINTED, rho=8.0e-6, g_max=11.35)
    return {eps: design(eps=eps, overrides=ov) for eps in (0.002, 0.0045, 0.001)}


def test_gamma_from_the_printed_constants(with_printed):
    tab = with_printed[0.002]
    gamma = 8.0e-6 * (1.0 + 2.22 / 0.58) * (1.0 + 11.35 / 0.3)  # (6.29)
    assert tab.value("gamma") == pytest.approx(gamma, rel=1e-12)
    assert tab.value("gamma") == pytest.approx(1.5e-3, rel=0.01)
    assert tab.value("delta") == pytest.approx(0.002 - 8.0e-6)  # (6.45)
    assert tab.get_check("eps lam > gamma").holds and tab.get_check("delta > gamma - rho").holds
    assert with_printed[0.0045].get_check("eps lam > gamma").holds
    assert not with_printed[0.001].get_check("eps lam > gamma").holds


def test_overrides_keep_computed_values(with_printed):
    tab = with_printed[0.002]
    for name in ("alpha", "beta", "a", "rho", "g_max"):
        e = tab[name]
        assert e.source == "given" and e.computed_value is not None
    assert tab["rho"].computed_value == pytest.approx(1.100e-5, rel=2e-3)
    assert "velocity part" in tab["rho"].note
    assert len(tab["a"].computed_value) == len(ThreeDof.blocks) + 1
    assert "imply g_max" in tab["g_max"].note
    json.dumps(tab.to_dict())
    assert "gamma" in tab.format_text()


def test_computed_chain_is_consistent():
    tab = design()
    v = tab.value
    assert v("gamma") == pytest.approx(
        v("rho") * (1 + v("beta") / v("alpha")) * (1 + v("g_max") / 0.3), rel=1e-12
    )
    assert all(
        e.source == "computed" for e in tab.entries if e.name in ("alpha", "beta", "a", "rho", "g_max")
    )
    # full mechanical state sets (6.3)-(6.4): g_max far above the value Table 6.5 implies
    assert v("g_max") > 11.35
    assert tab.get_check("eps lam > gamma").holds == (0.002 > v("gamma"))


def test_single_rate_has_no_interpolation_error():
    tab = design(T=5e-3, T_high=None, k=0.0, eps=0.0295, overrides=dict(a=A_PRINTED[:-1] + [0.0]))
    assert tab.value("rho") == 0.0
    assert tab.value("gamma") == 0.0
    assert tab.get_check("eps lam > gamma").holds


def test_bad_inputs():
    with pytest.raises(ValueError, match="K \\+ 1"):
        design(overrides=dict(a=[1.0, 2.0]))
    with pytest.raises(ValueError, match="cannot override"):
        design(overrides=dict(gamma=1.0))
    with pytest.raises(ValueError, match="T_high"):
        design(T_high=1e-2)
