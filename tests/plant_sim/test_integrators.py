"""Fixed-step integrators against scipy's DOP853 at tight tolerances, and their convergence orders."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plant_testlib import MODEL_NAMES, REAL, random_cases, random_physical, solve_piecewise

from plant_sim.integrators import INTEGRATORS, euler_step, make_stepper, rk4_step
from plant_sim.models import get_model

# torque switches at 0.1, 0.25 and 0.4 s: on the grid of every step size used below
SEGMENTS = {
    2: [(0.0, 0.1, [4.0, -2.0]), (0.1, 0.25, [-6.0, 3.0]), (0.25, 0.4, [0.0, 0.0]), (0.4, 0.5, [2.5, 1.0])],
    3: [
        (0.0, 0.1, [4.0, -8.0, 2.0]),
        (0.1, 0.25, [-3.0, 10.0, -4.0]),
        (0.25, 0.4, [0.0, 0.0, 0.0]),
        (0.4, 0.5, [2.0, 5.0, 1.0]),
    ],
}
Q0 = {2: [0.2, -1.0], 3: [-1.0, 0.4, -1.2]}
DQ0 = {2: [0.6, -0.4], 3: [1.0, -0.8, 1.5]}


def _setup(name):
    model = get_model(name)
    return model, model.phi_from_physical(REAL[name]), SEGMENTS[model.n], Q0[model.n], DQ0[model.n]


def integrate_fixed(step, q, dq, segments, h):
    for ta, tb, u in segments:
        steps = round((tb - ta) / h)
        assert abs(steps * h - (tb - ta)) < 1e-12
        for _ in range(steps):
            q, dq = step(q, dq, u, h)
    return np.array(list(q) + list(dq))


def _error(model, phi, name, h, q0, dq0, segs, ref, friction=None):
    step = make_stepper(name, model, phi, friction)
    return np.abs(integrate_fixed(step, q0, dq0, segs, h) - ref).max()


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_rk4_matches_dop853(name):
    model, phi, segs, q0, dq0 = _setup(name)
    ref = solve_piecewise(model, phi, q0, dq0, segs)
    # the torque pattern moved the arm well away from its start
    assert np.abs(ref - np.array(q0 + dq0)).max() > 0.5
    assert _error(model, phi, "rk4", 1e-4, q0, dq0, segs, ref) < 1e-8


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_rk4_with_friction_matches_dop853(name):
    model, phi, segs, q0, dq0 = _setup(name)
    b = [0.8, 1.5, 0.3][: model.n]
    ref = solve_piecewise(model, phi, q0, dq0, segs, friction=b)
    assert np.abs(ref - solve_piecewise(model, phi, q0, dq0, segs)).max() > 1e-2  # friction matters
    assert _error(model, phi, "rk4", 1e-4, q0, dq0, segs, ref, friction=b) < 1e-8


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_euler_converges_with_order_one(name):
    model, phi, segs, q0, dq0 = _setup(name)
    ref = solve_piecewise(model, phi, q0, dq0, segs)
    errs = [_error(model, phi, "euler", h, q0, dq0, segs, ref) for h in (1e-3, 5e-4, 2.5e-4)]
    for coarse, fine in zip(errs, errs[1:], strict=False):
        assert 1.7 < coarse / fine < 2.3, errs


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_rk4_converges_with_order_four(name):
    model, phi, segs, q0, dq0 = _setup(name)
    ref = solve_piecewise(model, phi, q0, dq0, segs)
    errs = [_error(model, phi, "rk4", h, q0, dq0, segs, ref) for h in (2.5e-2, 1.25e-2, 6.25e-3)]
    for coarse, fine in zip(errs, errs[1:], strict=False):
        assert 14.0 < coarse / fine < 18.0, errs


@pytest.mark.parametrize("name", MODEL_NAMES)
@pytest.mark.parametrize("integrator", sorted(INTEGRATORS))
@pytest.mark.parametrize("with_friction", [False, True])
def test_bound_stepper_is_bit_identical_to_reference_function(name, integrator, with_friction):
    fn = INTEGRATORS[integrator]
    for model, phi, q, dq, _ddq, u in random_cases(name, 50, seed=11):
        b = [0.5, 0.25, 2.0][: model.n] if with_friction else None
        step = make_stepper(integrator, model, phi, b)
        for h in (1e-4, 3.7e-4, 1e-3):
            assert step(q, dq, u, h) == fn(model, phi, q, dq, u, h, b)


def test_registry():
    assert INTEGRATORS == {"rk4": rk4_step, "euler": euler_step}
    with pytest.raises(KeyError, match="unknown integrator"):
        make_stepper("rk45", get_model("three_dof"), [1.0] * 10)


def test_friction_validation():
    model = get_model("two_link_planar")
    phi = model.phi_from_physical(REAL["two_link_planar"])
    with pytest.raises(ValueError, match="entries"):
        make_stepper("rk4", model, phi, [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match=">= 0"):
        make_stepper("rk4", model, phi, [0.1, -0.2])


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_zero_step_is_identity(name):
    for model, phi, q, dq, _ddq, u in random_cases(name, 5, seed=12):
        for integrator in INTEGRATORS:
            assert make_stepper(integrator, model, phi)(q, dq, u, 0.0) == (q, dq)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_friction_dissipates_energy(name):
    """With u = 0, dKE/dt = -sum b_j dq_j^2 < 0: KE decreases monotonically, and the lost energy
    equals the friction work integrated along the trajectory (trapezoid rule, fine step)."""
    model = get_model(name)
    phi = model.phi_from_physical(REAL[name])
    b = [0.4, 0.7, 0.2][: model.n]
    step = make_stepper("rk4", model, phi, b)
    q, dq = Q0[model.n], DQ0[model.n]
    u = [0.0] * model.n
    h = 1e-4
    ke = [model.kinetic_energy(phi, q, dq)]
    loss = [sum(bj * v * v for bj, v in zip(b, dq, strict=True))]
    for _ in range(5000):
        q, dq = step(q, dq, u, h)
        ke.append(model.kinetic_energy(phi, q, dq))
        loss.append(sum(bj * v * v for bj, v in zip(b, dq, strict=True)))
    assert all(k1 < k0 for k0, k1 in zip(ke, ke[1:], strict=False))
    dissipated = h * (sum(loss) - 0.5 * (loss[0] + loss[-1]))
    assert ke[0] - ke[-1] == pytest.approx(dissipated, rel=1e-6)
    assert ke[-1] < 0.9 * ke[0]


def test_two_link_rigid_spin_is_uniform_rotation():
    # analytic solution: a rigid spin (dq2 = 0, ddq = 0) needs u = h = (0, phi2 S2 dq1^2), the
    # elbow torque that holds the centrifugal load; with it held, q1 = w t and q2 stays put
    model = get_model("two_link_planar")
    phi = model.phi_from_physical(REAL["two_link_planar"])
    q2, w = 0.7, 1.3
    u = [0.0, phi[1] * math.sin(q2) * w * w]
    step = make_stepper("rk4", model, phi)
    q, dq = [0.0, q2], [w, 0.0]
    for _ in range(1000):
        q, dq = step(q, dq, u, 1e-3)
    assert q == pytest.approx([w * 1.0, q2], abs=1e-12)
    assert dq == pytest.approx([w, 0.0], abs=1e-12)


# --- the models' bound accel kernels (the Plant's hot path) -----------------------------------------

_angle = st.floats(-10.0, 10.0, allow_nan=False)
_rate = st.floats(-50.0, 50.0, allow_nan=False)
_torque = st.floats(-200.0, 200.0, allow_nan=False)


@pytest.mark.parametrize("name", MODEL_NAMES)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_accel_kernel_is_bit_identical_to_accel(name, data):
    model = get_model(name)
    n = model.n
    seed = data.draw(st.integers(0, 2**32 - 1))
    phi = model.phi_from_physical(random_physical(name, np.random.default_rng(seed)))
    q = data.draw(st.lists(_angle, min_size=n, max_size=n))
    dq = data.draw(st.lists(_rate, min_size=n, max_size=n))
    u = data.draw(st.lists(_torque, min_size=n, max_size=n))
    acc = model.accel_kernel(phi)
    got = acc(*q[1:], *dq, *u)
    # the arm's dynamics do not depend on the base angle q0: any q0 gives the same result
    want = model.accel(phi, [data.draw(_angle)] + q[1:], dq, u)
    assert list(got) == want  # exact: same operations in the same order


def _draw_step_case(name: str, data) -> tuple:
    """A model, random physical parameters, a state, a torque and a step size, drawn for a stepper test."""
    model = get_model(name)
    n = model.n
    phi = model.phi_from_physical(random_physical(name, np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))))
    q = data.draw(st.lists(_angle, min_size=n, max_size=n))
    dq = data.draw(st.lists(_rate, min_size=n, max_size=n))
    u = data.draw(st.lists(_torque, min_size=n, max_size=n))
    h = data.draw(st.sampled_from([1e-5, 4e-5, 1e-4, 3.7e-4, 1e-3]))
    return model, phi, q, dq, u, h


@pytest.mark.parametrize("name", MODEL_NAMES)
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_kernel_stepper_is_bit_identical_to_rk4_step(name, data):
    model, phi, q, dq, u, h = _draw_step_case(name, data)
    step = make_stepper("rk4", model, phi)
    assert step.__qualname__.startswith(("_rk4_three_dof", "_rk4_two_link"))  # the kernel path is the one tested
    assert step(q, dq, u, h) == rk4_step(model, phi, q, dq, u, h)


@pytest.mark.parametrize("name", MODEL_NAMES)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_fused_multistep_is_bit_identical_to_the_kernel_stepper(name, data):
    from plant_sim.integrators import make_multistep

    model, phi, q, dq, u, h = _draw_step_case(name, data)
    steps = data.draw(st.integers(1, 12))
    step = make_stepper("rk4", model, phi)
    want, a, b = [], q, dq
    for _ in range(steps):
        a, b = step(a, b, u, h)
        want.append((tuple(a), tuple(b)))  # the fused RK4's states are tuples, the stepper's lists
    multi = make_multistep("rk4", model, phi)
    qs, dqs = [], []
    assert multi(q, dq, u, h, steps, None, None, qs.append, dqs.append) == want[-1]
    assert list(zip(qs, dqs, strict=True)) == want
    assert multi(q, dq, u, h, steps) == want[-1]  # without recording
    assert multi(q, dq, u, h, 0) == (q, dq)  # no step: the state given


def test_fused_multistep_only_for_what_it_covers():
    from plant_sim.integrators import make_multistep

    model = get_model("three_dof")
    phi = [1.0] * 10
    assert make_multistep("euler", model, phi) is None
    assert make_multistep("rk4", model, phi, [0.1, 0.0, 0.0]) is None  # friction: the plain stepper
    assert make_multistep("rk4", model, phi, [0.0, 0.0, 0.0]) is not None  # zero friction is none
    assert "sin(" in make_multistep("rk4", model, phi).source
