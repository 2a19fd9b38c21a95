"""Interoperability: the stock python `canopen` master drives the multi-axis drive of a packed layout
(classic CAN; canopen does not do CAN FD PDOs) on a python-can virtual bus, from the EDS `write_eds` writes.

Like test_canopen_master.py: one process, loopback only; a pump thread feeds every frame to the `Drive`
with CLOCK_MONOTONIC time and integrates a unit inertia per axis from the torques it applies. The
RPDO is bit-packed (three 12-bit torques in 5 bytes): canopen encodes it from the EDS's mapping, the
drive decodes it with the codec's packer. No timing thresholds: waits are on frames, generous timeouts.
"""

from __future__ import annotations

import time
import uuid

import can
import canopen
import pytest
from test_canopen_master import WAIT_S, Pump, map_status_tpdo

from hil.drive import Drive, write_eds
from hil.protocol import Layout

N = 3
LAYOUT = Layout.build(N, "packed", pos_bits=32, vel_bits=32, torque_bits=12)


class MultiAxisPump(Pump):
    """The pump of test_canopen_master with one drive carrying every axis."""

    def __init__(self, channel: str, drive: Drive) -> None:
        super().__init__(channel, [drive], n_joints=N)
        self.drive = drive

    def _step(self, t: int, msg: can.Message | None) -> list[can.Message]:
        d = self.drive
        tq = list(d.target_torques)
        self.plant.advance(t, tq)
        counts = [self.plant.counts(j) for j in range(N)]
        d.set_axes_actuals([c[0] for c in counts], [c[1] for c in counts], tq)
        out = d.on_time(t) if msg is None else d.on_frame(t, msg)
        if msg is not None and msg.arbitration_id == 0x080:
            self.sync_truth.append(tuple(c[0] for c in counts))
            self.applied.append(tuple(d.target_torques))
        return out


def test_stock_master_drives_the_packed_multi_axis_drive(tmp_path):
    eds = write_eds(LAYOUT, tmp_path / "hil_drive_packed.eds")
    channel = f"hil-mad-{uuid.uuid4().hex[:8]}"
    drive = Drive(1, layout=LAYOUT)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    node = network.add_node(canopen.BaseNode402(1, str(eds)))
    pump = MultiAxisPump(channel, drive)
    pump.start()
    try:
        node.nmt.wait_for_heartbeat(timeout=WAIT_S)
        assert node.nmt.state == "PRE-OPERATIONAL"
        assert node.sdo[0x1000].raw == 0x00020192
        assert node.sdo[0x1018][2].raw == 0x402 and node.sdo[0x1018][4].raw == 0x48490000 + 1
        node.tpdo.read()
        node.rpdo.read()
        # the master reads the layout's frames out of the drive: TPDO k = axis k's position + velocity,
        # RPDO1 = three 12-bit torques (0x6071, 0x6871, 0x7071)
        for k in range(N):
            assert node.tpdo[k + 1].cob_id == [0x181, 0x281, 0x381][k] and node.tpdo[k + 1].enabled
            assert [(v.index, v.length) for v in node.tpdo[k + 1].map] == [(0x6064 + 0x800 * k, 32),
                                                                           (0x606C + 0x800 * k, 32)]
        assert [(v.index, v.length, v.offset) for v in node.rpdo[1].map] == [
            (0x6071, 12, 0), (0x6871, 12, 12), (0x7071, 12, 24)]
        # remap the free TPDO4 to axis 1's statusword + mode display (what BaseNode402 tracks)
        assert not node.tpdo[4].enabled
        map_status_tpdo(node, 4)
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"
        network.sync.start(0.002)
        node.tpdo[4].wait_for_reception(timeout=WAIT_S)
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"  # axis 1 through the 402 helpers
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        for a in (1, 2):  # axes 2 and 3 over SDO: their objects at 0x6000 + 0x800 * a
            node.sdo[0x6060 + 0x800 * a].raw = 10
            for cw in (0x06, 0x07, 0x0F):
                node.sdo[0x6040 + 0x800 * a].raw = cw
            assert node.sdo[0x6041 + 0x800 * a].raw & 0x6F == 0x27
        torques = (400, -250, 0)
        for k, tq in enumerate(torques):
            node.rpdo[1][k].raw = tq
        node.rpdo[1].transmit()
        seen: list[list[int]] = [[] for _ in range(N)]
        deadline = time.monotonic() + WAIT_S
        while min(len(s) for s in seen) < 60 and time.monotonic() < deadline:
            for k in range(N):
                if node.tpdo[k + 1].wait_for_reception(timeout=0.5) is not None:
                    seen[k].append(node.tpdo[k + 1][0].raw)
        network.sync.stop()
        assert min(len(s) for s in seen) >= 60, "TPDOs stopped arriving"
        with pump.lock:
            applied = list(pump.applied)
            truth = list(pump.sync_truth)
    finally:
        network.sync.stop()
        network.disconnect()
        pump.stop()
    assert applied[-1] == torques  # the bit-packed torques reached their axes
    up, down, still = seen
    assert up[-1] > up[0] and all(b >= a for a, b in zip(up, up[1:]))
    assert down[-1] < down[0] and all(b <= a for a, b in zip(down, down[1:]))
    assert set(still) == {0}
    truth_cols = [set(col) for col in zip(*truth)]
    for j in range(N):
        assert set(seen[j]) <= truth_cols[j]  # TPDOs sample at SYNC
    last = truth[-1]
    assert last[0] / -last[1] == pytest.approx(400 / 250, rel=0.1)
