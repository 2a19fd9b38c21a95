"""SocketCAN on vcan: the missing-device error here; real vcan0 frames inside the VM (marker `vcan`).

Run the vcan tests on a machine without SocketCAN with
    /work/shared/tools/vcan-vm/vcan-vm run -t 600 -C . -e HIL_TEST_VCAN=1 -- .venv/bin/python -m pytest -m vcan
With HIL_TEST_VCAN=1 a missing vcan0 fails the vcan tests instead of skipping them.
"""

from __future__ import annotations

import os

import can
import pytest
from transport_testlib import Nodes

from hil.protocol import Layout
from hil.transports import TransportError
from hil.transports.select import describe, open_bus, resolve
from hil.transports.socketcan import (
    open_socketcan,
    require_vcan,
    vcan_available,
    vcan_missing_message,
    vcan_status,
)

VCAN = vcan_available("vcan0")
if os.environ.get("HIL_TEST_VCAN") == "1" and not VCAN:
    _why = vcan_status("vcan0")[1]
    needs_vcan = pytest.mark.xfail(reason=f"HIL_TEST_VCAN=1 but vcan0 is not usable: {_why}", strict=True, run=False)
else:
    needs_vcan = pytest.mark.skipif(not VCAN, reason=f"no usable vcan0 ({vcan_status('vcan0')[1]}); "
                                                     f"run inside /work/shared/tools/vcan-vm")


def test_missing_vcan_error_is_one_line_with_the_three_commands():
    with pytest.raises(TransportError) as exc:
        require_vcan("vcan9")  # absent here and inside the VM (which has vcan0 and vcan1)
    text = str(exc.value)
    assert "\n" not in text and text.startswith("SocketCAN channel 'vcan9' is not available (")
    for cmd in ("sudo modprobe vcan", "sudo ip link add dev vcan9 type vcan", "sudo ip link set up vcan9"):
        assert cmd in text
    with pytest.raises(TransportError, match="sudo ip link add dev vcan9 type vcan"):
        open_bus("socketcan", "vcan9")
    with pytest.raises(TransportError, match="sudo modprobe vcan"):
        open_socketcan("vcan9")
    assert vcan_missing_message("vcan0", "why").count("vcan0") >= 3


def test_non_can_devices_and_bad_names_are_not_vcan():
    if os.path.exists("/sys/class/net/lo"):
        assert not vcan_available("lo") and "not a CAN device" in vcan_status("lo")[1]
    assert not vcan_available("no-such-dev0")
    assert not vcan_available("../etc") and not vcan_available("")


@pytest.mark.skipif(VCAN, reason="this machine has vcan0")
def test_without_vcan_auto_is_the_local_bus_and_socketcan_fails_clearly():
    c = resolve("auto")
    assert (c.transport, c.channel) == ("local", "hil0") and "vcan0 not usable" in c.reason
    assert "\n" not in describe("auto") and "local bus 'hil0'" in describe("auto")
    with pytest.raises(TransportError, match="sudo modprobe vcan && sudo ip link add dev vcan0 type vcan"):
        open_bus("socketcan")


# --- real vcan0 (inside the VM) -------------------------------------------------------------------------


@pytest.fixture
def vcan_pair():
    a = open_bus("socketcan", "vcan0")
    b = open_bus("socketcan", "vcan0")
    yield a, b
    a.shutdown()
    b.shutdown()


def _ping(tx, rx, msg):
    tx.send(msg, timeout=5)
    r = rx.recv(10)
    assert r is not None, f"frame 0x{msg.arbitration_id:X} not received"
    return r


@pytest.mark.vcan
@needs_vcan
def test_auto_picks_socketcan_when_vcan0_exists():
    c = resolve("auto")
    assert (c.transport, c.channel) == ("socketcan", "vcan0")
    assert describe("auto").startswith("socketcan on vcan0") and "\n" not in describe("auto")
    ok, why = vcan_status("vcan0", fd=True)
    assert ok, why
    with open_bus("auto") as bus:
        assert bus.__class__.__name__ == "SocketcanBus"


@pytest.mark.vcan
@needs_vcan
@pytest.mark.parametrize("layout", ["cia402", "packed", "fd"])
def test_two_socketcan_buses_exchange_codec_frames(vcan_pair, layout):
    tx, rx = vcan_pair
    kw = {"pos_bits": 20, "vel_bits": 21, "torque_bits": 11} if layout == "packed" else {}
    lo = Layout.build(3, layout, **kw)
    pos, vel, tq = [1000, -2000, 3000], [-5, 6, -7], [100, -200, 300]
    got = [_ping(tx, rx, m) for m in [lo.encode_sync(3), lo.encode_time(123_456_789_000)]]
    assert [lo.decode(m).values for m in got] == [{"counter": 3}, {"t_ns": 123_456_789_000}]
    fb = [_ping(tx, rx, m) for m in lo.encode_feedback(pos, vel)]
    assert all(m.is_fd == (layout == "fd") for m in fb)
    assert lo.decode_feedback(fb) == (tuple(pos), tuple(vel))
    cmd = [_ping(rx, tx, m) for m in lo.encode_command(tq)]
    assert lo.decode_command(cmd) == tuple(tq)
    assert tx.recv(0) is None and rx.recv(0) is None  # nobody got its own frames


@pytest.mark.vcan
@needs_vcan
def test_fd_and_extended_frames_on_vcan(vcan_pair):
    tx, rx = vcan_pair
    for m in (can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02\x03"),
              can.Message(arbitration_id=0x181, is_extended_id=False, is_fd=True, bitrate_switch=True,
                          data=bytes(range(64))),
              can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, is_fd=True, bitrate_switch=False,
                          data=bytes(range(12)))):
        r = _ping(tx, rx, m)
        assert (r.arbitration_id, r.is_extended_id, r.is_fd, r.bitrate_switch, bytes(r.data)) == (
            m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch, bytes(m.data))


@pytest.mark.vcan
@needs_vcan
def test_kernel_filters_on_vcan():
    with open_bus("socketcan", "vcan0") as tx, \
            open_bus("socketcan", "vcan0", can_filters=[{"can_id": 0x180, "can_mask": 0x780, "extended": False}]) as rx:
        for arb in (0x080, 0x181, 0x201):
            tx.send(can.Message(arbitration_id=arb, is_extended_id=False, data=b"\x00"), timeout=5)
        assert rx.recv(10).arbitration_id == 0x181
        assert rx.recv(0.5) is None


@pytest.mark.vcan
@needs_vcan
def test_two_processes_on_vcan():
    n = 300
    procs = Nodes()
    try:
        procs.start("--transport", "socketcan", "--channel", "vcan0", "--count", "0", "--expect", str(n))
        procs.start("--transport", "socketcan", "--channel", "vcan0", "--id", "0x181", "--count", str(n),
                    "--expect", "0", "--fd")
        rx, _tx = procs.go(guard_s=300)
    finally:
        procs.kill()
    assert [c for _, arb, c in rx["got"] if arb == 0x181] == list(range(n))
