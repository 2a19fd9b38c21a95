"""The models' batched M and h (used by the design's worst-case searches) equal the scalar forms bit for
bit: the designs, and through them every torque of a run, must not depend on which one was used."""

from __future__ import annotations

import numpy as np
import pytest

from plant_sim.models import MODELS, ArmModel


def _samples(model, rng, count):
    q = rng.uniform(-4.0, 4.0, (count, model.n))
    dq = rng.uniform(-3.0, 3.0, (count, model.n))
    q[:5] = 0.0  # exact zeros and a few special angles
    q[5:9, :] = np.pi / 2
    return q, dq


def _phis(model, rng, count):
    base = np.abs(rng.uniform(0.05, 2.0, len(model.phi_names)))
    per_sample = base * rng.uniform(0.5, 1.5, (count, len(model.phi_names)))
    return base, per_sample


@pytest.mark.parametrize("name", sorted(MODELS))
def test_batched_mass_matrices_and_biases_are_the_scalar_ones_bit_for_bit(name):
    model = MODELS[name]()
    rng = np.random.default_rng(11)
    q, dq = _samples(model, rng, 3000)
    for phi in _phis(model, rng, len(q)):
        rows = [phi] * len(q) if phi.ndim == 1 else list(phi)
        M = np.array([model.mass_matrix(tuple(p), tuple(x)) for p, x in zip(rows, q)])
        h = np.array([model.bias(tuple(p), tuple(x), tuple(v)) for p, x, v in zip(rows, q, dq)])
        Mb, hb = model.mass_matrices(phi, q), model.biases(phi, q, dq)
        assert Mb.shape == M.shape and hb.shape == h.shape
        assert Mb.tobytes() == M.tobytes() and hb.tobytes() == h.tobytes()
        # phi given as a plain tuple (as the design passes phi_hat) gives the same
        if phi.ndim == 1:
            assert model.mass_matrices(tuple(phi.tolist()), q).tobytes() == M.tobytes()


@pytest.mark.parametrize("name", sorted(MODELS))
def test_the_generic_batched_forms_are_the_scalar_loop(name):
    """ArmModel's own mass_matrices / biases (for a model without array forms) are the per-sample loop."""
    model = MODELS[name]()
    rng = np.random.default_rng(3)
    q, dq = _samples(model, rng, 50)
    phi = _phis(model, rng, len(q))[1]
    assert ArmModel.mass_matrices(model, phi, q).tobytes() == model.mass_matrices(phi, q).tobytes()
    assert ArmModel.biases(model, phi, q, dq).tobytes() == model.biases(phi, q, dq).tobytes()
