"""hil.nodes fast paths against their plain forms: GroundTruth's batch hook records what one call per
sub-step records (decimation phase included), through the Plant, for every way advance_to splits a run."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.nodes import GroundTruth
from plant_sim import Plant, get_model

SUB = 100_000


def _plant(hook):
    model = get_model("three_dof")
    phi = model.phi_from_physical({"I1z": 0.4, "m2": 8.0, "I2x": 0.4, "I2y": 0.4, "I2z": 0.4, "lg2": 0.25,
                                   "lg3": 0.25, "la": 0.5, "m3": 6.0, "I3x": 0.3, "I3y": 0.3, "I3z": 0.3})  # fmt: skip
    return Plant(model, phi, integrator="rk4", substep_ns=SUB, q0=[0.1, 0.2, -0.3], dq0=[0.0, 0.5, 0.0],
                 on_substep=hook)  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.lists(st.integers(0, 7 * SUB), min_size=1, max_size=12), st.booleans())
def test_batch_hook_records_what_per_step_calls_record(decimation, gaps, drain_midway):
    batched = GroundTruth(decimation)
    plain = GroundTruth(decimation)
    a = _plant(batched)
    b = _plant(lambda t, q, dq, u: plain(t, q, dq, u))  # a plain callable: no on_substeps, one call per step
    got, want = [], []
    t = 0
    for i, gap in enumerate(gaps):
        t += gap
        for p in (a, b):
            p.apply_torque([0.5 * i, -1.0, 0.25])
            p.advance_to(t)
        if drain_midway and i == len(gaps) // 2:
            got.append(batched.drain())
            want.append(plain.drain())
    got.append(batched.drain())
    want.append(plain.drain())
    assert got == want
    times = [x for part in got for x in part[0]]
    assert times == sorted(set(times))
    if decimation == 1:  # every grid instant reached is a sample (the batch path covers the full steps)
        assert set(range(SUB, t + 1, SUB)) <= set(times)


@pytest.mark.parametrize("example", ["ch5_fig5_4", "ch6_case_ii"])
def test_compute_is_step_without_the_clock(example):
    """FirmwareCore.compute (hil simulate's tick) gives step's commands and logs, call for call."""
    from hil import compose, config

    cfg = config.load(example).with_overrides({"duration_s": 0.05})
    design = compose.design_of(cfg)
    runs = []
    for use_step in (True, False):
        plant, fw = compose.plant_of(cfg, GroundTruth()), compose.firmware_of(cfg, design)
        T, cmds = cfg.lower_period_ns, []
        for k in range(cfg.ticks):
            pos, vel = plant.on_sync(k * T)
            cmd = fw.step(k, k * T, pos, vel)[0] if use_step else fw.compute(k, k * T, pos, vel)
            plant.on_command(k * T, cmd)
            cmds.append(cmd)
        runs.append((cmds, fw.log_k, fw.log_t, fw.log_pos, fw.log_vel, fw.log_cmd, fw.log_telemetry, plant.truth.drain()))
    assert runs[0] == runs[1]
    assert len(runs[0][0]) == cfg.ticks > 10 and any(any(c) for c in runs[0][0])
