"""Pick and open a transport: ``open_bus(transport, channel, **kw) -> can.BusABC``.

transport:
    "auto"       SocketCAN if the vcan device exists and works (vcan0, or the given channel if it names a
                 CAN device), else the local bus (channel "hil0", or the given one)
    "socketcan"  python-can socketcan on "vcan0" (or channel), CAN FD on; a missing device is a one-line
                 TransportError with the modprobe / ip link commands
    "local"      the embedded local bus (python-can plugin "hil_local", also accepted), channel "hil0";
                 a missing hub is a one-line TransportError saying to start `hil bus CHANNEL`
    "virtual"    python-can's in-process virtual bus (only where both nodes share one process)
    other        any python-can interface name, passed through to can.Bus(interface=..., channel=...)

``describe(transport, channel)`` returns one line saying what would be chosen and why.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import can

from . import (
    DEFAULT_LOCAL_CHANNEL,
    DEFAULT_VCAN_CHANNEL,
    TransportError,
    check_channel,
    hub_running,
    socket_path,
)
from .socketcan import open_socketcan, vcan_missing_message, vcan_status

TRANSPORTS = ("auto", "socketcan", "local", "virtual")
_NETDEV_NAME = re.compile(r"^v?can\d+$")


@dataclass(frozen=True)
class Choice:
    transport: str  # "socketcan" | "local" | "virtual" | a python-can interface name
    channel: str | None
    reason: str


def resolve(transport: str = "auto", channel: str | None = None) -> Choice:
    """Which transport and channel `open_bus` would use, and why (does not open anything)."""
    if not isinstance(transport, str) or not transport:
        raise TransportError(f"transport {transport!r}: expected one of {', '.join(TRANSPORTS)} or a python-can interface")
    t = transport.lower()
    if t == "auto":
        vch = channel if channel is not None and _NETDEV_NAME.match(channel) else DEFAULT_VCAN_CHANNEL
        ok, why = vcan_status(vch)
        if ok:
            return Choice("socketcan", vch, f"auto: {why}")
        if channel is not None and _NETDEV_NAME.match(channel):
            raise TransportError(vcan_missing_message(channel, why))
        ch = channel or DEFAULT_LOCAL_CHANNEL
        return Choice("local", ch, f"auto: SocketCAN {vch} not usable ({why})")
    if t == "socketcan":
        return Choice("socketcan", channel or DEFAULT_VCAN_CHANNEL, "requested")
    if t in ("local", "hil_local"):
        return Choice("local", channel or DEFAULT_LOCAL_CHANNEL, "requested")
    if t == "virtual":
        return Choice("virtual", channel or DEFAULT_LOCAL_CHANNEL, "requested (in-process only)")
    if t not in can.VALID_INTERFACES:
        raise TransportError(
            f"unknown transport {transport!r}: use one of {', '.join(TRANSPORTS)} or a python-can interface "
            f"({', '.join(sorted(can.VALID_INTERFACES))})"
        )
    return Choice(t, channel, "requested (python-can interface)")


def open_bus(transport: str = "auto", channel: str | None = None, **kw: Any) -> can.BusABC:
    """Open the chosen transport; environment problems become a one-line TransportError."""
    choice = resolve(transport, channel)
    if choice.transport == "socketcan":
        kw.setdefault("fd", True)
        return open_socketcan(choice.channel, **kw)
    if choice.transport == "local":
        from .localbus import LocalBus  # noqa: PLC0415

        return LocalBus(choice.channel, **kw)
    try:
        return can.Bus(interface=choice.transport, channel=choice.channel, **kw)
    except TransportError:
        raise
    except (can.CanError, OSError, ImportError, ValueError) as e:
        text = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise TransportError(f"cannot open python-can interface '{choice.transport}' channel {choice.channel!r}: {text}") from None


def describe(transport: str = "auto", channel: str | None = None) -> str:
    """One line: what `open_bus(transport, channel)` would open and why."""
    try:
        c = resolve(transport, channel)
    except TransportError as e:
        return f"{transport}: error: {e}"
    if c.transport == "socketcan":
        ok, why = vcan_status(c.channel)
        state = why if ok else f"NOT usable ({why})"
        return f"socketcan on {c.channel} [{c.reason}]: {state}"
    if c.transport == "local":
        try:
            check_channel(c.channel)
            path = socket_path(c.channel)
            state = "hub running" if hub_running(c.channel) else f"no hub yet (start `hil bus {c.channel}` or use `hil run`)"
            return f"local bus '{c.channel}' via {path} [{c.reason}]: {state}"
        except TransportError as e:
            return f"local bus: error: {e}"
    return f"python-can {c.transport} channel {c.channel!r} [{c.reason}]"
