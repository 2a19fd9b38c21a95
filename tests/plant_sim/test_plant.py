"""Plant: split-step semantics of torque updates, integer-ns grid bookkeeping, boundary models."""

from __future__ import annotations

import numpy as np
import pytest
from plant_testlib import MODEL_NAMES, REAL, solve_piecewise

from plant_sim import Encoder, Plant, TorqueActuator, euler_step, get_model, rk4_step

MS = 1_000_000


def make_plant(name="three_dof", **kw):
    model = get_model(name)
    phi = model.phi_from_physical(REAL[name])
    kw.setdefault("substep_ns", MS)
    kw.setdefault("q0", [0.3, -0.5, 0.9][: model.n])
    kw.setdefault("dq0", [0.4, 1.0, -0.6][: model.n])
    return Plant(model, phi, **kw)


U1 = {2: [3.0, -1.0], 3: [2.0, -6.0, 1.5]}
U2 = {2: [-4.0, 2.5], 3: [-3.0, 8.0, -2.0]}


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_torque_change_inside_a_step_splits_it(name):
    p = make_plant(name)
    n = p.n
    p.apply_torque(U1[n])
    p.advance_to(2_300_000)
    p.apply_torque(U2[n])
    p.advance_to(5_000_000)
    # by hand: two full steps, [2.0, 2.3] ms with the old torque, [2.3, 3.0] with the new, two full
    model, phi = p.model, p.phi
    q, dq = [0.3, -0.5, 0.9][:n], [0.4, 1.0, -0.6][:n]
    for u, dt_ns in ((U1[n], MS), (U1[n], MS), (U1[n], 300_000), (U2[n], 700_000), (U2[n], MS), (U2[n], MS)):
        q, dq = rk4_step(model, phi, q, dq, u, dt_ns * 1e-9)
    assert p.q == q and p.dq == dq  # same arithmetic, so bit-identical
    assert p.t_ns == 5_000_000


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_off_grid_torque_updates_match_dop853_with_discontinuities(name):
    p = make_plant(name, substep_ns=100_000)  # 0.1 ms
    n = p.n
    q0, dq0 = p.q, p.dq
    schedule = [(0, U1[n]), (123_456_789, U2[n]), (250_000_001, [0.0] * n), (377_777_777, U1[n])]
    t_end = 500_000_000
    for t, u in schedule:
        p.advance_to(t)
        p.apply_torque(u)
    p.advance_to(t_end)
    bounds = [t for t, _ in schedule[1:]] + [t_end]
    segs = [(ta * 1e-9, tb * 1e-9, u) for (ta, u), tb in zip(schedule, bounds, strict=True)]
    ref = solve_piecewise(p.model, p.phi, q0, dq0, segs)
    got = np.array(p.q + p.dq)
    assert np.abs(got - ref).max() < 1e-8
    # the test can tell: applying each update at the start of its enclosing sub-step instead is
    # far off, so the agreement above depends on the step really being split
    late = make_plant(name, substep_ns=100_000)
    for t, u in schedule:
        late.advance_to(t - t % 100_000)
        late.apply_torque(u)
    late.advance_to(t_end)
    assert np.abs(np.array(late.q + late.dq) - ref).max() > 1e-6


def test_integer_ns_grid_bookkeeping():
    t0 = 10**18 + 7  # far beyond float precision: a float clock would have left the grid long ago
    sub = 333_333
    log = []
    p = make_plant(substep_ns=sub, t0_ns=t0, on_substep=lambda t, q, dq, u: log.append(t))
    assert p.t_ns == t0
    rng = np.random.default_rng(5)
    targets = sorted({t0 + int(x) for x in rng.integers(0, 20 * sub, 25)} | {t0 + 7 * sub, t0 + 20 * sub})
    for t in targets:
        p.advance_to(t)
        assert p.t_ns == t and type(p.t_ns) is int
    assert log == sorted(set(log))  # strictly increasing, no zero-length steps
    grid = {t0 + j * sub for j in range(1, 21)}
    assert set(log) == grid | (set(targets) - {t0})  # exactly grid points and requested instants
    assert p.t_ns == t0 + 20 * sub


def test_on_grid_chunks_equal_one_call_exactly():
    a = make_plant()
    a.apply_torque([1.0, 2.0, 3.0])
    a.advance_to(50 * MS)
    b = make_plant()
    b.apply_torque([1.0, 2.0, 3.0])
    for k in range(1, 11):
        b.advance_to(5 * k * MS)
    assert a.q == b.q and a.dq == b.dq


def test_off_grid_chunks_agree_to_integration_accuracy():
    a = make_plant(substep_ns=100_000)
    a.apply_torque([1.0, 2.0, 3.0])
    a.advance_to(50 * MS)
    b = make_plant(substep_ns=100_000)
    b.apply_torque([1.0, 2.0, 3.0])
    for t in range(1_234_567, 50 * MS, 3_333_331):
        b.advance_to(t)
    b.advance_to(50 * MS)
    assert b.q == pytest.approx(a.q, abs=1e-11) and b.dq == pytest.approx(a.dq, abs=1e-11)


def test_advance_to_same_time_is_a_no_op():
    log = []
    p = make_plant(on_substep=lambda *a: log.append(a))
    p.advance_to(3_500_000)
    q, dq, count = p.q, p.dq, len(log)
    p.advance_to(3_500_000)
    p.advance_to(3_500_000)
    assert p.q == q and p.dq == dq and len(log) == count and p.t_ns == 3_500_000


def test_never_integrates_backwards():
    p = make_plant()
    p.advance_to(2 * MS)
    q = p.q
    with pytest.raises(ValueError, match="backwards"):
        p.advance_to(2 * MS - 1)
    assert p.q == q and p.t_ns == 2 * MS


def test_time_must_be_integer_ns():
    p = make_plant()
    with pytest.raises(TypeError):
        p.advance_to(1.5e6)
    p.advance_to(np.int64(2 * MS))
    assert p.t_ns == 2 * MS and type(p.t_ns) is int
    with pytest.raises(TypeError):
        make_plant(substep_ns=1e6)
    with pytest.raises(ValueError):
        make_plant(substep_ns=0)


def test_substep_hook_sees_state_and_held_torque():
    log = []
    p = make_plant(on_substep=lambda t, q, dq, u: log.append((t, q, dq, u)))
    p.apply_torque([1.0, 0.0, 0.0])
    p.advance_to(1_500_000)
    p.apply_torque([0.0, 2.0, 0.0])
    p.advance_to(3 * MS)
    assert [t for t, *_ in log] == [MS, 1_500_000, 2 * MS, 3 * MS]
    assert [u for *_, u in log] == [[1.0, 0.0, 0.0]] * 2 + [[0.0, 2.0, 0.0]] * 2
    # the lists handed out are never mutated afterwards: replaying the recorded torques by hand
    # reproduces every recorded state
    model, phi = p.model, p.phi
    q, dq, t_prev = [0.3, -0.5, 0.9], [0.4, 1.0, -0.6], 0
    for t, q_rec, dq_rec, u in log:
        q, dq = rk4_step(model, phi, q, dq, u, (t - t_prev) * 1e-9)
        assert (q, dq) == (q_rec, dq_rec)
        t_prev = t
    assert (q, dq) == (p.q, p.dq)


def test_hook_can_be_attached_later_and_removed():
    p = make_plant()
    p.advance_to(MS)
    log = []
    p.on_substep = lambda t, *_: log.append(t)
    p.advance_to(3 * MS)
    p.on_substep = None
    p.advance_to(5 * MS)
    assert log == [2 * MS, 3 * MS]


def test_friction_and_euler_are_wired_through():
    b = [0.5, 0.8, 0.1]
    p = make_plant(integrator="euler", friction=b)
    p.apply_torque([1.0, -1.0, 0.5])
    p.advance_to(3 * MS)
    q, dq = [0.3, -0.5, 0.9], [0.4, 1.0, -0.6]
    for _ in range(3):
        q, dq = euler_step(p.model, p.phi, q, dq, [1.0, -1.0, 0.5], MS * 1e-9, b)
    assert (p.q, p.dq) == (q, dq)
    with pytest.raises(KeyError):
        make_plant(integrator="rk45")


def test_ground_truth_properties_are_copies():
    p = make_plant()
    p.q[0] = 99.0
    p.dq[0] = 99.0
    p.u[0] = 99.0
    assert p.q[0] == 0.3 and p.dq[0] == 0.4 and p.u[0] == 0.0
    assert p.kinetic_energy() == pytest.approx(p.model.kinetic_energy(p.phi, p.q, p.dq))


def test_actuator_commands_and_saturation():
    acts = [
        TorqueActuator(10.0, max_counts=1500),
        TorqueActuator(5.0, max_counts=1000),
        TorqueActuator(2.0, max_counts=500),
    ]
    p = make_plant(actuators=acts)
    p.apply_torque_counts([1234, -2000, 499])
    assert p.u == pytest.approx([12.34, -5.0, 0.998])
    assert p.command_counts == [1234, -2000, 499]
    p.apply_torque([30.0, -1.0, -7.0])  # float torques are clipped to the drive range too
    assert p.u == pytest.approx([15.0, -1.0, -1.0])
    assert p.command_counts is None
    with pytest.raises(ValueError):
        p.apply_torque_counts([1, 2])
    with pytest.raises(TypeError):
        p.apply_torque_counts([1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        p.apply_torque([float("nan"), 0.0, 0.0])
    with pytest.raises(RuntimeError):
        make_plant().apply_torque_counts([0, 0, 0])


def test_torque_command_takes_effect_at_current_time():
    act = TorqueActuator(10.0, max_counts=1000)
    a = make_plant(actuators=act)
    a.advance_to(1_700_000)
    a.apply_torque_counts([100, -200, 300])
    a.advance_to(4 * MS)
    b = make_plant()
    b.advance_to(1_700_000)
    b.apply_torque([1.0, -2.0, 3.0])
    b.advance_to(4 * MS)
    assert a.q == pytest.approx(b.q, abs=1e-15) and a.dq == pytest.approx(b.dq, abs=1e-15)


def test_sample_goes_through_the_encoders():
    encs = [Encoder(4096), Encoder(10_000), Encoder(1 << 17)]
    p = make_plant(encoders=encs, q0=[-0.3, 2.0, -4.0], dq0=[0.01, -1.5, 3.0])
    pos, vel = p.sample()
    assert pos == [e.rad_to_counts(x) for e, x in zip(encs, p.q, strict=True)]
    assert vel == [e.rad_s_to_counts_s(v) for e, v in zip(encs, p.dq, strict=True)]
    assert pos[0] == -196 and all(type(c) is int for c in pos + vel)  # -195.6 increments floor to -196
    single = make_plant(encoders=Encoder(4096))
    assert len(single.sample()[0]) == 3
    with pytest.raises(RuntimeError):
        make_plant().sample()
    with pytest.raises(ValueError):
        make_plant(encoders=encs[:2])


def test_initial_state_validation():
    with pytest.raises(ValueError):
        make_plant(q0=[0.0, 0.0])
    p = make_plant("two_link_planar", q0=None, dq0=None)
    assert p.q == [0.0, 0.0] and p.dq == [0.0, 0.0] and p.n == 2
