"""Interoperability: the stock python `canopen` master drives the emulated drives on a python-can virtual bus.

One process, loopback only: the master (canopen.Network + BaseNode402 from the shipped EDS) on one
virtual-bus handle; a pump thread on another handle of the same channel feeds every frame to the
`Drive` objects with CLOCK_MONOTONIC time and sends their responses; a toy plant in the pump integrates
a unit inertia per joint from the torque each drive applies, so the positions the TPDOs report move.
No timing thresholds: waits are on events (frames, EMCYs) with generous timeouts.
"""

from __future__ import annotations

import math
import threading
import time
import uuid

import can
import canopen
import pytest

from hil.drive import EDS_PATH, FAULT, Drive
from hil.protocol import Layout

N = 3
MASTER_ID = 0x7F
CPR = 1 << 20  # encoder increments per revolution
TORQUE_UNIT_NM = 1e-3  # one torque count = 1 mN m
WAIT_S = 5.0


class ToyPlant:
    """Unit inertia per joint (q'' = tau), integrated exactly for the piecewise-constant applied torque."""

    def __init__(self, n: int) -> None:
        self.q = [0.0] * n
        self.dq = [0.0] * n
        self.t_ns: int | None = None

    def advance(self, t_ns: int, torque_counts: list[int]) -> None:
        if self.t_ns is not None and t_ns > self.t_ns:
            dt = (t_ns - self.t_ns) * 1e-9
            for j, tq in enumerate(torque_counts):
                a = tq * TORQUE_UNIT_NM
                self.q[j] += self.dq[j] * dt + 0.5 * a * dt * dt
                self.dq[j] += a * dt
        self.t_ns = t_ns

    def counts(self, j: int) -> tuple[int, int]:
        k = CPR / (2 * math.pi)
        return round(self.q[j] * k), round(self.dq[j] * k)


class Pump(threading.Thread):
    """Feeds bus frames to the drives (the plant node's job), sends their answers. `_step` is the one
    place a frame meets the drives (the multi-axis test overrides it)."""

    def __init__(self, channel: str, drives: list[Drive], n_joints: int | None = None) -> None:
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.drives = drives
        self.plant = ToyPlant(n_joints if n_joints is not None else len(drives))
        self.lock = threading.Lock()
        self.halt = threading.Event()
        self.sync_truth: list[tuple[int, ...]] = []  # positions (counts) sampled at each SYNC
        self.applied: list[tuple[int, ...]] = []  # torques applied after each SYNC
        self.error: BaseException | None = None

    def _step(self, t: int, msg: can.Message | None) -> list[can.Message]:
        out: list[can.Message] = []
        self.plant.advance(t, [d.target_torque_counts for d in self.drives])
        for j, d in enumerate(self.drives):
            pos, vel = self.plant.counts(j)
            d.set_actuals(pos, vel, d.target_torque_counts)
            out += d.on_time(t) if msg is None else d.on_frame(t, msg)
        if msg is not None and msg.arbitration_id == 0x080:
            self.sync_truth.append(tuple(self.plant.counts(j)[0] for j in range(len(self.drives))))
            self.applied.append(tuple(d.target_torque_counts for d in self.drives))
        return out

    def run(self) -> None:
        try:
            while not self.halt.is_set():
                msg = self.bus.recv(timeout=0.002)
                t = time.monotonic_ns()
                with self.lock:
                    out = self._step(t, msg)
                for m in out:
                    self.bus.send(m)
        except BaseException as e:  # noqa: BLE001  (reported by the test)
            self.error = e

    def stop(self) -> None:
        self.halt.set()
        self.join(timeout=WAIT_S)
        self.bus.shutdown()
        if self.error is not None:
            raise self.error


@pytest.fixture
def bench():
    channel = f"hil-drive-{uuid.uuid4().hex[:8]}"
    layout = Layout.build(N)
    drives = [Drive(n, layout=layout) for n in range(1, N + 1)]
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    nodes = [network.add_node(canopen.BaseNode402(n, str(EDS_PATH))) for n in range(1, N + 1)]
    pump = Pump(channel, drives)
    pump.start()
    try:
        yield network, nodes, drives, pump
    finally:
        network.sync.stop()
        network.disconnect()
        pump.stop()


def _wait_emcy(node, code: int) -> None:
    """Until node's EMCY `code` is in the master's log (canopen's emcy.wait only sees EMCYs after the call)."""
    deadline = time.monotonic() + WAIT_S
    while not any(e.code == code for e in node.emcy.log):
        assert time.monotonic() < deadline, f"no EMCY 0x{code:04X} from node {node.id}"
        node.emcy.wait(timeout=0.05)


def map_status_tpdo(node, n: int) -> None:
    """Remap the node's TPDO n to statusword + modes of operation display at every SYNC and save it (what a
    master does for canopen's BaseNode402, which tracks the state through them)."""
    tp = node.tpdo[n]
    tp.clear()
    tp.add_variable(0x6041)  # statusword
    tp.add_variable(0x6061)  # modes of operation display
    tp.trans_type = 1
    tp.enabled = True
    node.tpdo.save()


def _bring_up(network, nodes, *, heartbeat_ms: int = 0):
    """What a master does: discover, read identity, remap TPDO2 to statusword + mode, NMT start, SYNC, 402."""
    hb_task = None
    for node in nodes:
        node.nmt.wait_for_heartbeat(timeout=WAIT_S)
        assert node.nmt.state == "PRE-OPERATIONAL"
        node.tpdo.read()
        node.rpdo.read()
        assert not node.tpdo[2].enabled and node.tpdo[2].cob_id == 0x280 + node.id
        map_status_tpdo(node, 2)
        if heartbeat_ms:
            node.sdo[0x1016][1].raw = MASTER_ID << 16 | heartbeat_ms
    if heartbeat_ms:
        hb_task = network.send_periodic(0x700 + MASTER_ID, [0x05], heartbeat_ms / 4000.0)
    for node in nodes:
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"
    network.sync.start(0.002)
    for node in nodes:
        node.tpdo[2].wait_for_reception(timeout=WAIT_S)
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
    return hb_task


def test_stock_master_discovers_remaps_enables_and_commands_torque(bench):
    network, nodes, drives, pump = bench
    for node in nodes:
        node.nmt.wait_for_heartbeat(timeout=WAIT_S)
        assert node.sdo[0x1000].raw == 0x00020192
        assert node.sdo[0x1018][2].raw == 0x402 and node.sdo[0x1018][4].raw == 0x48490000 + node.id
        assert node.sdo[0x1008].raw == "hil-emulator CiA 402 torque drive"  # segmented upload
    _bring_up(network, nodes)
    for node, d in zip(nodes, drives):
        # the drive's own configuration is what the master wrote
        assert d.pdo_mapping(rx=False, number=2) == (0x280 + node.id, True, 1, [(0x6041, 0, 16), (0x6061, 0, 8)])
        assert d.torque_enabled
    torques = (400, -250, 0)
    for node, tq in zip(nodes, torques):
        node.rpdo[1]["Target torque"].raw = tq
        node.rpdo[1].transmit()
    seen: list[list[int]] = [[] for _ in nodes]
    deadline = time.monotonic() + WAIT_S
    while min(len(s) for s in seen) < 60 and time.monotonic() < deadline:
        for node, s in zip(nodes, seen):
            if node.tpdo[1].wait_for_reception(timeout=0.5) is not None:
                s.append(node.tpdo[1]["Position actual value"].raw)
    network.sync.stop()
    assert min(len(s) for s in seen) >= 60, "TPDOs stopped arriving"
    with pump.lock:
        applied = list(pump.applied)
        truth = list(pump.sync_truth)
    # the drives applied exactly the commanded torques once they had them
    assert applied[-1] == torques
    # positions moved as the torques dictate: +torque accelerates forward, -torque backward, 0 stays put
    up, down, still = seen
    assert up[-1] > up[0] and all(b >= a for a, b in zip(up, up[1:]))
    assert down[-1] < down[0] and all(b <= a for a, b in zip(down, down[1:]))
    assert set(still) == {0}
    # convex in time (constant positive acceleration): the increments grow
    steps = [b - a for a, b in zip(up, up[1:])]
    assert steps[-1] > steps[0]
    # every position the master read is one the plant had at a SYNC (TPDOs sample at SYNC)
    truth_cols = [set(col) for col in zip(*truth)]
    for j in range(N):
        assert set(seen[j]) <= truth_cols[j]
    # and the ratio of the distances follows the ratio of the torques (same start, unit inertias)
    last = truth[-1]
    assert last[0] / -last[1] == pytest.approx(400 / 250, rel=0.1)


def test_killed_master_heartbeat_stops_torque_with_emcy_8130(bench):
    network, nodes, drives, pump = bench
    hb_task = _bring_up(network, nodes, heartbeat_ms=200)
    for node in nodes:
        node.rpdo[1]["Target torque"].raw = 300
        node.rpdo[1].transmit()
    for node in nodes:
        node.tpdo[1].wait_for_reception(timeout=WAIT_S)
    with pump.lock:
        assert [d.target_torque_counts for d in drives] == [300, 300, 300]
    hb_task.stop()  # the master "dies": no more heartbeats (SYNC still runs, so only the consumer fires)
    for node in nodes:
        _wait_emcy(node, 0x8130)
        assert node.emcy.active[-1].code == 0x8130
    with pump.lock:
        assert [d.target_torque_counts for d in drives] == [0, 0, 0]
        assert [d.state for d in drives] == [FAULT] * N
    for node in nodes:
        node.tpdo[2].wait_for_reception(timeout=WAIT_S)
        assert node.state == "FAULT"
        assert node.sdo[0x603F].raw == 0x8130


def test_sync_watchdog_and_wrong_length_rpdo(bench):
    network, nodes, drives, pump = bench
    for node in nodes:
        node.nmt.wait_for_heartbeat(timeout=WAIT_S)
        node.sdo[0x1006].raw = 2000  # us, the SYNC period below
        node.sdo[0x2002].raw = 250  # 0.5 s without SYNC: far above the jitter of canopen's SYNC thread
    _bring_up(network, nodes)
    for node in nodes:
        node.rpdo[1]["Target torque"].raw = 100
        node.rpdo[1].transmit()
    network.send_message(0x201, b"\x01")  # 1 byte for a 2-byte RPDO: ignored with EMCY 0x8210
    _wait_emcy(nodes[0], 0x8210)
    for node in nodes:
        node.tpdo[1].wait_for_reception(timeout=WAIT_S)
    with pump.lock:
        assert [(d.state, d.error_code) for d in drives] == [("OPERATION ENABLED", 0)] * N
        assert [d.target_torque_counts for d in drives] == [100, 100, 100]
        assert drives[0].state == "OPERATION ENABLED"
    network.sync.stop()  # the SYNC producer dies
    for node in nodes:
        _wait_emcy(node, 0x8100)
    with pump.lock:
        assert [d.target_torque_counts for d in drives] == [0, 0, 0]
        assert [d.state for d in drives] == [FAULT] * N
