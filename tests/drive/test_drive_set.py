"""DriveSet, as the plant node will hold it: an enabled drive chain passes commands and samples through unchanged."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sdo_client import LAYOUT

from hil.drive import DriveSet, scaling_values
from hil.drive.master import check_sdo_response, configure_requests, enable_requests, sdo_read
from hil.errors import ConfigError
from hil.protocol import NMT_START, Scaling

MS = 1_000_000
I16 = st.integers(-32767, 32767)
I32 = st.integers(-(1 << 31), (1 << 31) - 1)


def _enabled_set(**config) -> DriveSet:
    ds = DriveSet(LAYOUT)
    ds.power_on(0)
    for d in ds.drives:
        for req in configure_requests(LAYOUT, d.node, **config):
            check_sdo_response(d.on_frame(MS, req)[0], req)
    ds.on_frame(2 * MS, LAYOUT.encode_nmt(NMT_START))
    for d in ds.drives:
        for req in enable_requests(LAYOUT, d.node):
            check_sdo_response(d.on_frame(2 * MS, req)[0], req)
    return ds


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.lists(I32, min_size=3, max_size=3), st.lists(I32, min_size=3, max_size=3),
                          st.lists(I16, min_size=3, max_size=3)), min_size=1, max_size=20))
def test_enabled_chain_is_the_identity_on_counts(ticks):
    """Per tick: sample -> SYNC -> TPDOs carry exactly the sample; RPDOs -> the applied torque is exactly the command."""
    ds = _enabled_set()
    t = 3 * MS
    for pos, vel, tq in ticks:
        t += MS
        ds.set_actuals(pos, vel, ds.target_torque_counts)
        out = ds.on_frame(t, LAYOUT.encode_sync(0))
        assert LAYOUT.decode_feedback(out) == (tuple(pos), tuple(vel))
        for m in LAYOUT.encode_command(tq):
            assert ds.on_frame(t + 1, m) == []
        assert ds.target_torque_counts == tuple(tq)
        assert ds.torque_enabled == (True, True, True)


def test_next_sync_actuation_delays_the_command_by_one_sync():
    ds = _enabled_set(rpdo_synchronous=True)
    seen = []
    for k, tq in enumerate([(1, 2, 3), (4, 5, 6), (7, 8, 9)]):
        ds.on_frame((10 + k) * MS, LAYOUT.encode_sync(k))
        seen.append(ds.target_torque_counts)
        for m in LAYOUT.encode_command(tq):
            ds.on_frame((10 + k) * MS + 1, m)
    assert seen == [(0, 0, 0), (1, 2, 3), (4, 5, 6)]


def test_scaling_values_tell_a_master_the_plant_boundary():
    sc = Scaling((1 << 24, 1 << 17, 4096), (1e-5, 0.02, 0.05))
    values = [scaling_values(sc, j) for j in range(3)]
    ds = DriveSet(LAYOUT, values)
    ds.power_on(0)
    for j, d in enumerate(ds.drives):
        rated = check_sdo_response(d.on_frame(1, r := sdo_read(LAYOUT, d.node, 0x6076))[0], r)
        inc = check_sdo_response(d.on_frame(1, r := sdo_read(LAYOUT, d.node, 0x608F, 1))[0], r)
        # one torque count = 1/1000 of the rated torque (CiA 402), in N m
        assert rated / 1000 / 1000 == pytest.approx(sc.torque_unit_nm[j])
        assert inc == sc.counts_per_rev[j]
    with pytest.raises(ConfigError, match=r"^drive 1: rated torque 0x6076 \[mN m\] = 0 does not fit"):
        scaling_values(Scaling((4096,), (1e-7,)), 0)
    with pytest.raises(ConfigError, match=r"^drives: 2 value sets for 3 joints$"):
        DriveSet(LAYOUT, values[:2])
