"""The firmware node pairs each sample with the answer to its own SYNC."""

from __future__ import annotations

import can

from hil import config
from hil.runtime import common
from hil.runtime.firmware_node import FirmwareNode


def test_late_feedback_of_a_timed_out_sync_is_discarded(tmp_path):
    cfg = config.load("ch5_fig5_4")
    fw_bus = can.Bus(interface="virtual", channel="fwnode-test")
    plant_bus = can.Bus(interface="virtual", channel="fwnode-test")
    try:
        node = FirmwareNode(cfg, fw_bus, "realtime", tmp_path)
        lay = common.layout_of(cfg)
        node._owe()  # SYNC k-1 sent ...
        late = lay.encode_feedback([111, 112], [0, 0])
        plant_bus.send(late[0])  # ... only its first TPDO came in time
        assert node._collect(20_000_000) is False
        node._owe()  # SYNC k sent
        plant_bus.send(late[1])  # the rest of the late answer to SYNC k-1
        for m in lay.encode_feedback([211, 212], [5, 6]):  # the answer to SYNC k
            plant_bus.send(m)
        assert node._collect(None) is True
        assert node.fb.pos == (211, 212) and node.fb.vel == (5, 6)
        assert node.stale_feedback == 1 and set(node.owed.values()) == {0}
    finally:
        fw_bus.shutdown()
        plant_bus.shutdown()
