"""Transport selection: auto rules, defaults, pass-through, one-line errors."""

from __future__ import annotations

import can
import pytest

from hil.transports import TransportError
from hil.transports import select as sel
from hil.transports.localbus import LocalBus


def _fake_vcan(monkeypatch, ok: bool):
    monkeypatch.setattr(sel, "vcan_status", lambda ch, fd=False: (ok, f"{ch} is up" if ok else f"no network device {ch}"))


def test_auto_prefers_vcan0_when_present(monkeypatch):
    _fake_vcan(monkeypatch, True)
    assert sel.resolve("auto") == sel.Choice("socketcan", "vcan0", "auto: vcan0 is up")
    assert sel.resolve("auto", "vcan1").channel == "vcan1"


def test_auto_falls_back_to_the_local_bus(monkeypatch):
    _fake_vcan(monkeypatch, False)
    c = sel.resolve("auto")
    assert (c.transport, c.channel) == ("local", "hil0") and "no network device vcan0" in c.reason
    assert sel.resolve("auto", "hil7").channel == "hil7"
    with pytest.raises(TransportError, match="sudo ip link add dev vcan1 type vcan"):
        sel.resolve("auto", "vcan1")  # an explicit SocketCAN channel is not silently replaced


def test_defaults_and_aliases():
    assert sel.resolve("socketcan").channel == "vcan0"
    assert sel.resolve("local") == sel.resolve("hil_local") == sel.Choice("local", "hil0", "requested")
    assert sel.resolve("virtual").channel == "hil0"
    assert sel.resolve("pcan", "PCAN_USBBUS1").transport == "pcan"


@pytest.mark.parametrize("bad", ["nonsense", "", None])
def test_unknown_transport_is_one_line(bad):
    with pytest.raises(TransportError) as exc:
        sel.open_bus(bad)
    assert "\n" not in str(exc.value) and "auto, socketcan, local, virtual" in str(exc.value)


def test_virtual_in_process():
    with sel.open_bus("virtual", "selftest") as a, sel.open_bus("virtual", "selftest") as b:
        a.send(can.Message(arbitration_id=0x80, is_extended_id=False, data=b"\x01"))
        assert b.recv(5).arbitration_id == 0x80


def test_local_bus_options_pass_through_every_transport(hub, channel):
    """A launcher may pass rx_queue / name / run_id whatever the transport: the local bus uses them,
    python-can's other buses ignore them."""
    kw = {"rx_queue": 5, "name": "plant", "run_id": "r1"}
    with sel.open_bus("local", channel, **kw) as a, sel.open_bus("virtual", "selftest2", **kw) as v:
        assert (a.rx_queue, a.name, a.run_id) == (5, "plant", "r1")
        v.send(can.Message(arbitration_id=0x80, is_extended_id=False, data=b""))


def test_local_through_open_bus(hub, channel):
    with sel.open_bus("local", channel) as a, sel.open_bus("auto" if not sel.vcan_status("vcan0")[0] else "local",
                                                          channel) as b:
        assert isinstance(a, LocalBus) and isinstance(b, LocalBus)
        a.send(can.Message(arbitration_id=1, is_extended_id=False, data=b"\x02"))
        assert bytes(b.recv(5).data) == b"\x02"
    assert "hub running" in sel.describe("local", channel)


def test_local_without_hub_is_one_line(channel):
    with pytest.raises(TransportError) as exc:
        sel.open_bus("local", channel)
    assert "\n" not in str(exc.value) and f"hil bus {channel}" in str(exc.value)
    assert "no hub yet" in sel.describe("local", channel)


def test_passthrough_errors_are_one_line():
    with pytest.raises(TransportError) as exc:
        sel.open_bus("slcan", "/nonexistent/tty")
    assert "\n" not in str(exc.value) and "slcan" in str(exc.value)


def test_describe_is_one_line_for_everything():
    for t in ("auto", "socketcan", "local", "virtual", "pcan", "bogus"):
        assert "\n" not in sel.describe(t)
