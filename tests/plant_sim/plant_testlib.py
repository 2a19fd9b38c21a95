"""Shared fixtures for the plant_sim tests: thesis parameter tables, random physical parameters,
and independent (numpy/scipy) reference computations."""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from plant_sim.models import get_model

# Thesis Table 5.1 / 5.2 (2-link planar arm): m2 and I2 unknown
TWO_LINK_KNOWN = {"m1": 5.0, "I1": 0.104, "l1": 0.5, "lg1": 0.25, "l2": 0.5, "lg2": 0.25}
TWO_LINK_REAL = {**TWO_LINK_KNOWN, "m2": 5.0, "I2": 0.104}
TWO_LINK_NOMINAL = {**TWO_LINK_KNOWN, "m2": 6.0, "I2": 0.125}
TWO_LINK_RANGES = {"m2": (5.0, 7.0), "I2": (0.104, 0.1456)}

# Thesis Table 6.3 / 6.4 (3-DOF arm): m3 and the inertia of link 3 unknown
THREE_DOF_KNOWN = {
    "I1z": 0.4,
    "m2": 8.0,
    "I2x": 0.4,
    "I2y": 0.4,
    "I2z": 0.4,
    "lg2": 0.25,
    "lg3": 0.25,
    "la": 0.5,
}
THREE_DOF_REAL = {**THREE_DOF_KNOWN, "m3": 6.0, "I3x": 0.3, "I3y": 0.3, "I3z": 0.3}
THREE_DOF_NOMINAL = {**THREE_DOF_KNOWN, "m3": 9.0, "I3x": 0.6, "I3y": 0.6, "I3z": 0.6}
THREE_DOF_RANGES = {"m3": (6.0, 12.0), "I3x": (0.3, 0.9), "I3y": (0.3, 0.9), "I3z": (0.3, 0.9)}

REAL = {"two_link_planar": TWO_LINK_REAL, "three_dof": THREE_DOF_REAL}
MODEL_NAMES = ("two_link_planar", "three_dof")


def _principal_inertia(rng: np.random.Generator, mass: float, size: float) -> tuple[float, float, float]:
    # from second moments of a mass distribution, so the triangle inequalities hold like for a real body
    a, b, c = mass * (size * rng.uniform(0.05, 0.5, 3)) ** 2
    return b + c, a + c, a + b


def random_physical(name: str, rng: np.random.Generator) -> dict[str, float]:
    """Physically valid parameters: positive masses, centres of mass on the links, real inertias."""
    if name == "two_link_planar":
        l1, l2 = rng.uniform(0.2, 1.0, 2)
        m1, m2 = rng.uniform(0.5, 10.0, 2)
        return {
            "m1": m1, "l1": l1, "lg1": l1 * rng.uniform(0.05, 0.95), "I1": m1 * l1**2 * rng.uniform(0.005, 0.2),
            "m2": m2, "l2": l2, "lg2": l2 * rng.uniform(0.05, 0.95), "I2": m2 * l2**2 * rng.uniform(0.005, 0.2),
        }  # fmt: skip
    if name == "three_dof":
        la = rng.uniform(0.2, 1.0)
        m2, m3 = rng.uniform(0.5, 15.0, 2)
        I2x, I2y, I2z = _principal_inertia(rng, m2, la)
        I3x, I3y, I3z = _principal_inertia(rng, m3, rng.uniform(0.2, 1.0))
        return {
            "I1z": rng.uniform(0.01, 1.0), "m2": m2, "I2x": I2x, "I2y": I2y, "I2z": I2z,
            "lg2": la * rng.uniform(0.05, 0.95), "la": la,
            "m3": m3, "I3x": I3x, "I3y": I3y, "I3z": I3z, "lg3": rng.uniform(0.05, 0.8),
        }  # fmt: skip
    raise KeyError(name)


def random_cases(name: str, count: int, seed: int):
    """(model, phi, q, dq, ddq, u) tuples with random parameters and states, fixed seed."""
    rng = np.random.default_rng(seed)
    model = get_model(name)
    for _ in range(count):
        phi = model.phi_from_physical(random_physical(name, rng))
        n = model.n
        yield (
            model,
            phi,
            list(rng.uniform(-math.pi, math.pi, n)),
            list(rng.uniform(-3.0, 3.0, n)),
            list(rng.uniform(-5.0, 5.0, n)),
            list(rng.uniform(-20.0, 20.0, n)),
        )


def mass_matrix_np(model, phi, q) -> np.ndarray:
    return np.array(model.mass_matrix(phi, list(q)), dtype=float)


def dM_dq(model, phi, q, eps: float = 1e-6) -> np.ndarray:
    """D[i, j, k] = d M_ij / d q_k by central differences of mass_matrix."""
    n = model.n
    D = np.zeros((n, n, n))
    for k in range(n):
        qp = np.array(q, dtype=float)
        qm = qp.copy()
        qp[k] += eps
        qm[k] -= eps
        D[:, :, k] = (mass_matrix_np(model, phi, qp) - mass_matrix_np(model, phi, qm)) / (2.0 * eps)
    return D


def christoffel_h(model, phi, q, dq) -> np.ndarray:
    """h_i = sum_jk c_ijk dq_j dq_k, c_ijk = 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i)."""
    D = dM_dq(model, phi, q)
    c = 0.5 * (D + D.transpose(0, 2, 1) - D.transpose(2, 0, 1))
    v = np.asarray(dq, dtype=float)
    return np.einsum("ijk,j,k->i", c, v, v)


def rhs_np(model, phi, friction=None):
    """Right-hand side for solve_ivp, through numpy.linalg.solve rather than model.accel."""
    n = model.n
    b = np.zeros(n) if friction is None else np.asarray(friction, dtype=float)

    def f(_t, x, u):
        q, dq = x[:n], x[n:]
        M = mass_matrix_np(model, phi, q)
        h = np.array(model.bias(phi, list(q), list(dq)))
        return np.concatenate([dq, np.linalg.solve(M, np.asarray(u) - h - b * dq)])

    return f


def solve_piecewise(model, phi, q0, dq0, segments, friction=None) -> np.ndarray:
    """Reference solution with the torque piecewise constant: segments = [(t_start, t_end, u), ...].
    The integration restarts at every discontinuity, so DOP853 never steps across one."""
    f = rhs_np(model, phi, friction)
    x = np.concatenate([np.asarray(q0, float), np.asarray(dq0, float)])
    for ta, tb, u in segments:
        sol = solve_ivp(f, (ta, tb), x, method="DOP853", rtol=1e-11, atol=1e-12, args=(list(u),))
        assert sol.success, sol.message
        x = sol.y[:, -1]
    return x
