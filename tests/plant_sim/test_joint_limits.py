"""Mechanical hard stops (Plant.set_joint_limits): an inelastic stop at +-theta_max per joint."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from plant_testlib import REAL

from plant_sim import Plant, get_model

SUB = 100_000  # 0.1 ms


def plant(name="two_link_planar", limits=None, q0=None, dq0=None):
    model = get_model(name)
    p = Plant(model, model.phi_from_physical(REAL[name]), integrator="rk4", substep_ns=SUB, q0=q0, dq0=dq0)
    seen = []
    p.on_substep = lambda t, q, dq, u: seen.append((t, list(q), list(dq)))
    if limits is not None:
        p.set_joint_limits(limits)
    return p, seen


def test_driven_into_the_stop_it_arrives_there_with_zero_velocity():
    lim = [0.3, math.pi]
    free, _ = plant()
    free.apply_torque([20.0, 0.0])
    free.advance_to(200_000_000)
    assert free.q[0] > lim[0] + 0.1  # without a stop the joint goes past 0.3 rad
    p, seen = plant(limits=lim)
    p.apply_torque([20.0, 0.0])
    p.advance_to(200_000_000)
    assert max(q[0] for _t, q, _dq in seen) == lim[0]  # never past the stop, and it got there
    first = next(i for i, (_t, q, _dq) in enumerate(seen) if q[0] == lim[0])
    assert seen[first - 1][2][0] > 0.5 and seen[first][2][0] == 0.0  # moving fast, then at rest on the stop
    assert p.stop_events[0] >= 1 and p.stop_events[1] == 0


def test_the_stop_is_inelastic_and_releases_away_from_it():
    lim = [0.3, 0.3]
    p, _ = plant(limits=lim, q0=[0.29, 0.0], dq0=[1.0, 0.0])
    e0 = p.kinetic_energy()
    p.advance_to(20_000_000)  # 20 ms: reaches the stop at about 10 ms
    assert p.q[0] == 0.3 and p.dq[0] == 0.0 and p.kinetic_energy() < 0.5 * e0
    p.apply_torque([-5.0, 0.0])  # pull back: the stop does not hold it
    p.advance_to(60_000_000)
    assert p.q[0] < 0.3 and p.dq[0] < 0.0
    assert p.stop_events == [1, 0]


def test_negative_stop_and_bad_limits():
    p, seen = plant(limits=[math.pi, 0.2])
    p.apply_torque([0.0, -10.0])
    p.advance_to(300_000_000)
    assert min(q[1] for _t, q, _dq in seen) == -0.2 and p.dq[1] == 0.0 and p.stop_events == [0, 1]
    with pytest.raises(ValueError, match="joint limits"):
        p.set_joint_limits([1.0])
    with pytest.raises(ValueError, match="joint limits"):
        p.set_joint_limits([1.0, -1.0])
    p.set_joint_limits(None)  # removed: free motion again
    p.apply_torque([0.0, -10.0])
    p.advance_to(600_000_000)
    assert p.q[1] < -0.2


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3), st.lists(st.floats(0.05, 1.0), min_size=3, max_size=3))
def test_no_torque_sequence_drives_a_joint_past_its_stop(torque, lim):
    p, seen = plant("three_dof", limits=lim)
    for k in range(4):
        p.apply_torque([x * (-1) ** k for x in torque])
        p.advance_to((k + 1) * 50_000_000)
    for _t, q, _dq in seen:
        assert all(abs(x) <= m for x, m in zip(q, lim))


class _BatchHook:
    def __init__(self):
        self.seen = []

    def __call__(self, t, q, dq, u):
        self.seen.append((list(q), list(dq)))

    def on_substeps(self, t0, sub, qs, dqs, u):
        self.seen.extend((list(q), list(dq)) for q, dq in zip(qs, dqs, strict=True))


def _reference_run(name, lim, q0, dq0, u, n_steps):
    """The stop rule written out on its own (the plain per-joint loop over make_stepper's free step)."""
    from plant_sim import make_stepper

    model = get_model(name)
    free = make_stepper("rk4", model, model.phi_from_physical(REAL[name]))
    q, dq, events, out = list(q0), list(dq0), [0] * model.n, []
    for _ in range(n_steps):
        q1, dq1 = free(q, dq, u, SUB * 1e-9)
        q1, dq1 = list(q1), list(dq1)
        for j, hi in enumerate(lim):
            if q1[j] > hi or q1[j] < -hi:
                stop = hi if q1[j] > 0 else -hi
                events[j] += q[j] != stop
                q1[j] = stop
                if dq1[j] * stop > 0:
                    dq1[j] = 0.0
        q, dq = q1, dq1
        out.append((q, dq))
    return out, events


@pytest.mark.parametrize("name", ["two_link_planar", "three_dof"])
def test_the_unrolled_inside_check_equals_the_plain_stop_rule(name):
    import numpy as np

    rng = np.random.default_rng(7)
    n = get_model(name).n
    cases_with_stops = 0
    for _ in range(30):
        lim = rng.uniform(0.05, 1.0, n).tolist()
        q0 = (rng.uniform(-0.99, 0.99, n) * lim).tolist()
        dq0 = rng.uniform(-20.0, 20.0, n).tolist()
        u = rng.uniform(-30.0, 30.0, n).tolist()
        p, seen = plant(name, limits=lim, q0=q0, dq0=dq0)  # one hook call per step: the per-step stepper
        batched, seen_b = plant(name, limits=lim, q0=q0, dq0=dq0)
        batched.on_substep = _BatchHook()  # runs of steps: the fused RK4 (plant_sim.integrators.make_multistep)
        quiet, _ = plant(name, limits=lim, q0=q0, dq0=dq0)
        quiet.on_substep = None  # the fused RK4 without recording
        for x in (p, batched, quiet):
            x.apply_torque(u)
            x.advance_to(100 * SUB)
        want, events = _reference_run(name, lim, q0, dq0, p.u, 100)
        assert [(q, dq) for _t, q, dq in seen] == want
        assert batched.on_substep.seen == want
        assert (quiet.q, quiet.dq) == want[-1]
        assert p.stop_events == batched.stop_events == quiet.stop_events == events
        cases_with_stops += sum(events) > 0
    assert cases_with_stops >= 5  # the stop rule is exercised, not only the inside check
