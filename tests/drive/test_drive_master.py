"""The bring-up frames our firmware will send (hil.drive.master) configure and enable the emulated drives."""

from __future__ import annotations

import pytest
from sdo_client import LAYOUT

from hil.drive import OPERATION_ENABLED, Drive
from hil.drive.master import check_sdo_response, configure_requests, enable_requests, sdo_read, sdo_write
from hil.errors import HilError
from hil.protocol import NMT_START

MS = 1_000_000


def _exchange(drive: Drive, t: int, req):
    (resp,) = [m for m in drive.on_frame(t, req) if m.arbitration_id == 0x580 + drive.node]
    return check_sdo_response(resp, req)


def test_bring_up_sequence_enables_every_drive():
    drives = [Drive(n, layout=LAYOUT) for n in (1, 2, 3)]
    for d in drives:
        d.power_on(0)
        for req in configure_requests(LAYOUT, d.node, master_id=0x7F, heartbeat_ms=20, sync_period_us=1000,
                                      sync_watchdog_periods=2, rpdo_synchronous=True, rpdo_timeout_ms=5):
            assert _exchange(d, MS, req) is None
    for d in drives:
        d.on_frame(2 * MS, LAYOUT.encode_nmt(NMT_START))  # all nodes
        for req in enable_requests(LAYOUT, d.node):
            _exchange(d, 2 * MS, req)
        assert d.state == OPERATION_ENABLED and d.nmt_state == 0x05
        assert _exchange(d, 2 * MS, sdo_read(LAYOUT, d.node, 0x6041)) & 0x6F == 0x27
        assert _exchange(d, 2 * MS, sdo_read(LAYOUT, d.node, 0x1016, 1)) == 0x7F << 16 | 20
        assert d.pdo_mapping(rx=True)[2] == 1  # synchronous RPDO
        assert d.value(0x1400, 5) == 5 and d.value(0x1006) == 1000 and d.value(0x2002) == 2
    # the torque of a synchronous RPDO takes effect at the next SYNC
    for m in LAYOUT.encode_command([10, -20, 30]):
        for d in drives:
            d.on_frame(3 * MS, m)
    assert [d.target_torque_counts for d in drives] == [0, 0, 0]
    for d in drives:
        d.on_frame(3 * MS + 1, LAYOUT.encode_sync(0))
    assert [d.target_torque_counts for d in drives] == [10, -20, 30]


def test_aborts_and_wrong_answers_are_one_line_errors():
    d = Drive(2, layout=LAYOUT)
    d.power_on(0)
    req = sdo_write(LAYOUT, 2, 0x6041, 0, 1, 2)
    with pytest.raises(HilError, match=r"^drive 2: SDO write of 0x6041:0: aborted with 0x06010002 "
                                       r"\(attempt to write a read-only object\)$"):
        _exchange(d, 1, req)
    other = d.on_frame(1, sdo_read(LAYOUT, 2, 0x1000))[0]
    with pytest.raises(HilError, match=r"^drive 2: SDO read of 0x1017:0: the response is for 0x1000:0$"):
        check_sdo_response(other, sdo_read(LAYOUT, 2, 0x1017))
    with pytest.raises(HilError, match=r"^drive 3: SDO read of 0x1000:0: got frame 0x582"):
        check_sdo_response(other, sdo_read(LAYOUT, 3, 0x1000))
    with pytest.raises(HilError, match=r"size 3 is not 1, 2 or 4"):
        sdo_write(LAYOUT, 2, 0x1006, 0, 1, 3)
