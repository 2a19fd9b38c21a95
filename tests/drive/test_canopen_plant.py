"""Bring your own master: the stock python `canopen` master against a real `hil plant` process.

The hub (`hil bus CH`) and the plant (`hil plant CONFIG --transport local --channel CH --mode realtime`)
run as OS processes; the master is `canopen.Network` on the hil_local python-can interface of the same
channel with `BaseNode402` nodes from the shipped EDS. It discovers the drives, reads their identity,
remaps a TPDO, brings them to OPERATION ENABLED in cyclic synchronous torque, produces SYNC and
commands torque over RPDO1 while reading positions from TPDO1. Loopback only; no timing thresholds
(waits on frames, generous timeouts).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import canopen
import numpy as np
import pytest
import yaml
from test_canopen_master import map_status_tpdo

from hil import results
from hil.drive import EDS_PATH

REPO = Path(__file__).resolve().parents[2]
WAIT_S = 30.0
TORQUE = 100  # counts: per mille of the 20 N m rated torque = 2 N m on joint 1


@pytest.fixture
def plant(tmp_path, bus_dir):
    channel = f"byom-{uuid.uuid4().hex[:6]}"
    doc = yaml.safe_load((REPO / "hil" / "examples" / "ch5_fig5_4_realistic.yaml").read_text())
    doc["duration_s"] = 30.0  # the plant's clock runs from the first SYNC; the master ends it with NMT stop
    cfg = tmp_path / "plant.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    env = {**os.environ, "HIL_BUS_DIR": str(bus_dir)}
    hub = subprocess.Popen([sys.executable, "-m", "hil", "bus", channel], cwd=REPO, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    procs = [hub]
    try:
        bus = None
        deadline = time.monotonic() + WAIT_S
        while bus is None:  # the hub is up when a node can join its channel
            assert hub.poll() is None, hub.stderr.read().decode()
            try:
                bus = can.Bus(interface="hil_local", channel=channel)
            except Exception:  # noqa: BLE001
                assert time.monotonic() < deadline, "the hub did not come up"
                time.sleep(0.1)
        bus.shutdown()
        out = tmp_path / "plant"
        proc = subprocess.Popen([sys.executable, "-m", "hil", "plant", str(cfg), "--transport", "local", "--channel",
                                 channel, "--mode", "realtime", "--out", str(out)], cwd=REPO, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
        procs.append(proc)
        network = canopen.Network()
        network.connect(interface="hil_local", channel=channel)
        try:
            yield network, proc, out
        finally:
            network.sync.stop()
            network.disconnect()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def test_stock_canopen_master_brings_up_and_drives_the_plant_process(plant):
    network, proc, out = plant
    nodes = [network.add_node(canopen.BaseNode402(n, str(EDS_PATH))) for n in (1, 2)]
    for node in nodes:
        node.nmt.wait_for_heartbeat(timeout=WAIT_S)
        assert node.nmt.state == "PRE-OPERATIONAL"
        assert node.sdo[0x1000].raw == 0x00020192  # CiA 402 servo drive
        assert node.sdo[0x1018][4].raw == 0x48490000 + node.id
        assert node.sdo[0x6076].raw == 20_000  # the config's rated torque, mN m
        assert node.sdo[0x608F][1].raw == 131_072  # the config's encoder increments per revolution
        node.tpdo.read()
        node.rpdo.read()
        map_status_tpdo(node, 2)
        node.setup_402_state_machine(read_pdos=True)
        node.nmt.state = "OPERATIONAL"
    network.sync.start(0.002)
    for node in nodes:
        node.tpdo[2].wait_for_reception(timeout=WAIT_S)
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
    for node, tq in zip(nodes, (TORQUE, 0)):
        node.rpdo[1]["Target torque"].raw = tq
        node.rpdo[1].transmit()
    seen = []
    deadline = time.monotonic() + WAIT_S
    while len(seen) < 300 and time.monotonic() < deadline:
        if nodes[0].tpdo[1].wait_for_reception(timeout=1.0) is not None:
            seen.append(nodes[0].tpdo[1]["Position actual value"].raw)
    network.sync.stop()
    assert len(seen) >= 300, "TPDOs stopped arriving"
    network.nmt.state = "STOPPED"  # NMT stop (all nodes): the plant ends its run and saves its log
    assert proc.wait(timeout=WAIT_S) == 0, proc.stderr.read().decode()
    # the positions the master read move forward under the positive torque, faster and faster
    assert seen[-1] > seen[0]
    steps = np.diff(seen[len(seen) // 2:])
    assert np.all(steps >= 0) and steps[-20:].mean() > steps[:20].mean()
    # the plant applied exactly what was commanded: 100 per mille of 20 N m on joint 1, nothing on joint 2
    log = results.load(out / "plant.log.npz", results.PlantLog)
    applied = {tuple(np.round(row, 9)) for row in log.u}
    assert (2.0, 0.0) in applied and all(abs(a) in (0.0, 2.0) and b == 0.0 for a, b in applied)
