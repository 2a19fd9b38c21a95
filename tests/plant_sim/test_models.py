"""Arm models against independent identities: regressor form, Christoffel symbols of M, positive
definiteness, forward dynamics through numpy, energy and power, and the thesis parameter tables."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from plant_testlib import (
    MODEL_NAMES,
    REAL,
    THREE_DOF_NOMINAL,
    THREE_DOF_RANGES,
    THREE_DOF_REAL,
    TWO_LINK_NOMINAL,
    TWO_LINK_RANGES,
    TWO_LINK_REAL,
    christoffel_h,
    dM_dq,
    mass_matrix_np,
    random_cases,
)

from plant_sim.integrators import make_stepper, rk4_step
from plant_sim.models import ArmModel, ThreeDof, TwoLinkPlanar, get_model

N_CASES = 200


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_shapes_and_metadata(name):
    model = get_model(name)
    (_, phi, q, dq, ddq, _u) = next(random_cases(name, 1, seed=0))
    assert len(phi) == len(model.phi_names)
    assert len(model.regressor(q, dq, ddq)) == model.m
    E = model.E(phi)
    assert len(E) == model.n and all(len(row) == model.m for row in E)
    assert model.blocks[0][0] == 0 and model.blocks[-1][1] == model.m
    assert all(a[1] == b[0] for a, b in itertools.pairwise(model.blocks))


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_regressor_form(name):
    """E(phi) y(q, dq, ddq) == M(phi, q) ddq + h(phi, q, dq) (Feature 2.2 / 6.2)."""
    for model, phi, q, dq, ddq, _u in random_cases(name, N_CASES, seed=1):
        M = mass_matrix_np(model, phi, q)
        h = np.array(model.bias(phi, q, dq))
        rhs = M @ np.array(ddq) + h
        Ey = np.array(model.E(phi)) @ np.array(model.regressor(q, dq, ddq))
        scale = np.abs(M) @ np.abs(ddq) + np.abs(h)
        assert np.all(np.abs(Ey - rhs) <= 1e-12 * scale.max()), (Ey, rhs)
        np.testing.assert_allclose(model.E_times_y(phi, model.regressor(q, dq, ddq)), Ey, rtol=1e-13, atol=0)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_mass_matrix_symmetric_positive_definite(name):
    for model, phi, q, _dq, _ddq, _u in random_cases(name, N_CASES, seed=2):
        M = mass_matrix_np(model, phi, q)
        assert np.array_equal(M, M.T)
        eig = np.linalg.eigvalsh(M)
        assert eig.min() > 1e-9 * eig.max(), eig


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_mass_matrix_independent_of_first_joint(name):
    # joint 1 of both arms rotates the whole arm about a fixed axis: no configuration dependence
    for model, phi, q, _dq, _ddq, _u in random_cases(name, 20, seed=3):
        shifted = [q[0] + 1.234] + q[1:]
        assert mass_matrix_np(model, phi, q) == pytest.approx(mass_matrix_np(model, phi, shifted), abs=1e-15)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_bias_equals_christoffel_terms_of_mass_matrix(name):
    for model, phi, q, dq, _ddq, _u in random_cases(name, N_CASES, seed=4):
        h = np.array(model.bias(phi, q, dq))
        ref = christoffel_h(model, phi, q, dq)
        scale = max(1.0, np.abs(ref).max())
        np.testing.assert_allclose(h, ref, rtol=0, atol=1e-6 * scale)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_bias_is_quadratic_in_velocity(name):
    # no gravity, no friction: h(q, 0) = 0 and h(q, s dq) = s^2 h(q, dq)
    for model, phi, q, dq, _ddq, _u in random_cases(name, 50, seed=5):
        assert model.bias(phi, q, [0.0] * model.n) == [0.0] * model.n
        h = np.array(model.bias(phi, q, dq))
        h3 = np.array(model.bias(phi, q, [-3.0 * v for v in dq]))
        np.testing.assert_allclose(h3, 9.0 * h, rtol=1e-12, atol=1e-12 * np.abs(h).max())


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_accel_closed_form_matches_numpy_solve(name):
    for model, phi, q, dq, _ddq, u in random_cases(name, N_CASES, seed=6):
        M = mass_matrix_np(model, phi, q)
        h = np.array(model.bias(phi, q, dq))
        ref = np.linalg.solve(M, np.array(u) - h)
        got = model.accel(phi, q, dq, u)
        generic = ArmModel.accel(model, phi, q, dq, u)  # base-class path through solve()
        tol = 1e-11 * max(1.0, np.abs(ref).max())
        np.testing.assert_allclose(got, ref, rtol=0, atol=tol)
        np.testing.assert_allclose(generic, ref, rtol=0, atol=tol)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_kinetic_energy_is_quadratic_form(name):
    for model, phi, q, dq, _ddq, _u in random_cases(name, 50, seed=7):
        M = mass_matrix_np(model, phi, q)
        v = np.array(dq)
        assert model.kinetic_energy(phi, q, dq) == pytest.approx(0.5 * v @ M @ v, rel=1e-13)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_power_identity_pointwise(name):
    """dKE/dt = dq^T M ddq + 1/2 dq^T Mdot dq must equal dq^T u, i.e. dq^T (Mdot - 2C) dq = 0.
    Mdot comes from finite differences of M, ddq from the model's closed form."""
    for model, phi, q, dq, _ddq, u in random_cases(name, N_CASES, seed=8):
        v = np.array(dq)
        M = mass_matrix_np(model, phi, q)
        Mdot = np.einsum("ijk,k->ij", dM_dq(model, phi, q), v)
        a = np.array(model.accel(phi, q, dq, u))
        dKE = v @ M @ a + 0.5 * v @ Mdot @ v
        power = v @ np.array(u)
        scale = np.abs(v) @ np.abs(u) + np.abs(v) @ np.abs(Mdot) @ np.abs(v)
        assert abs(dKE - power) <= 1e-7 * scale


def _run(model, phi, q, dq, u, h, steps):
    step = make_stepper("rk4", model, phi)
    for _ in range(steps):
        q, dq = step(q, dq, u, h)
    return q, dq


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_energy_conserved_without_torque(name):
    model = get_model(name)
    phi = model.phi_from_physical(REAL[name])
    q0 = [0.3, -0.7, 1.1][: model.n]
    dq0 = [1.5, -2.0, 2.5][: model.n]
    ke0 = model.kinetic_energy(phi, q0, dq0)
    q, dq = _run(model, phi, q0, dq0, [0.0] * model.n, 1e-5, 100_000)
    ke1 = model.kinetic_energy(phi, q, dq)
    assert abs(ke1 - ke0) <= 1e-8 * ke0
    # the motion was not trivial: the configuration-dependent joints moved a lot
    assert max(abs(a - b) for a, b in zip(q, q0, strict=True)) > 1.0


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_work_energy_with_constant_torque(name):
    """With u constant, KE(T) - KE(0) = integral dq^T u dt = u^T (q(T) - q(0)) exactly."""
    model = get_model(name)
    phi = model.phi_from_physical(REAL[name])
    q0 = [-0.4, 0.9, -1.3][: model.n]
    dq0 = [0.5, -1.0, 0.8][: model.n]
    u = [3.0, -1.5, 0.7][: model.n]
    q, dq = _run(model, phi, q0, dq0, u, 1e-4, 10_000)
    dke = model.kinetic_energy(phi, q, dq) - model.kinetic_energy(phi, q0, dq0)
    work = sum(ui * (a - b) for ui, a, b in zip(u, q, q0, strict=True))
    assert abs(work) > 1.0
    assert dke == pytest.approx(work, rel=1e-9)


def test_stepper_energy_agrees_with_reference_function():
    # the unrolled stepper used above is the same arithmetic as the plain rk4_step
    model = ThreeDof()
    phi = model.phi_from_physical(THREE_DOF_REAL)
    q, dq = [0.1, 0.2, 0.3], [1.0, -1.0, 0.5]
    a = make_stepper("rk4", model, phi)(q, dq, [1.0, 2.0, 3.0], 1e-3)
    b = rk4_step(model, phi, q, dq, [1.0, 2.0, 3.0], 1e-3)
    assert a == b


# --- thesis parameter tables (numbers worked out by hand from Tables 5.1/5.2 and 6.3/6.4)


def test_two_link_thesis_parameters():
    model = TwoLinkPlanar()
    # phi1 = m1 lg1^2 + I1 + m2 l1^2, phi2 = m2 l1 lg2, phi3 = m2 lg2^2 + I2
    assert model.phi_from_physical(TWO_LINK_REAL) == pytest.approx((1.6665, 0.625, 0.4165), abs=1e-15)
    assert model.phi_from_physical(TWO_LINK_NOMINAL) == pytest.approx((1.9165, 0.75, 0.5), abs=1e-15)
    p = TWO_LINK_REAL
    for m2 in TWO_LINK_RANGES["m2"]:
        for I2 in TWO_LINK_RANGES["I2"]:
            phi = model.phi_from_physical({**p, "m2": m2, "I2": I2})
            assert phi[0] == pytest.approx(p["m1"] * p["lg1"] ** 2 + p["I1"] + m2 * p["l1"] ** 2)
            assert phi[1] == pytest.approx(m2 * p["l1"] * p["lg2"])
            assert phi[2] == pytest.approx(m2 * p["lg2"] ** 2 + I2)
    # the real values lie in the stated ranges, and so does the nominal estimate
    for key, (lo, hi) in TWO_LINK_RANGES.items():
        assert lo <= TWO_LINK_REAL[key] <= hi and lo <= TWO_LINK_NOMINAL[key] <= hi


def test_three_dof_thesis_parameters():
    model = ThreeDof()
    # order (I1z, I2x, I3x, P0y, P0z, P1y, P1z, P2, P3, P4)
    real = (0.4, 0.4, 0.3, 2.4, 2.4, 0.675, 0.675, 0.75, 2.0, 0.375)
    nominal = (0.4, 0.4, 0.6, 3.15, 3.15, 1.1625, 1.1625, 1.125, 2.75, 0.5625)
    assert model.phi_from_physical(THREE_DOF_REAL) == pytest.approx(real, abs=1e-15)
    assert model.phi_from_physical(THREE_DOF_NOMINAL) == pytest.approx(nominal, abs=1e-15)
    for key, (lo, hi) in THREE_DOF_RANGES.items():
        assert lo <= THREE_DOF_REAL[key] <= hi and lo <= THREE_DOF_NOMINAL[key] <= hi


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_thesis_parameters_give_positive_definite_mass_matrix(name):
    model = get_model(name)
    phi = model.phi_from_physical(REAL[name])
    for q2 in np.linspace(-math.pi, math.pi, 37):
        for q3 in np.linspace(-math.pi, math.pi, 37 if model.n == 3 else 1):
            q = [0.0, q2, q3][: model.n]
            assert np.linalg.eigvalsh(mass_matrix_np(model, phi, q)).min() > 0.0
