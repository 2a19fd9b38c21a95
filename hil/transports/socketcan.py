"""SocketCAN (vcan) through python-can's ``socketcan`` interface: availability check and a clear error.

    vcan_available("vcan0") -> bool             # device exists, is CAN, is up, and AF_CAN sockets work
    require_vcan("vcan0")                        # TransportError with the exact commands if not
    open_socketcan("vcan0", fd=True, **kw)       # a python-can SocketcanBus, or TransportError

On a machine without vcan0 the error is one line, e.g.

    SocketCAN channel 'vcan0' is not available (this kernel has no AF_CAN sockets: ...): create it with
    `sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0`, or use the
    local bus (transport 'local')

vcan devices carry CAN FD frames when their MTU is 72 (CANFD_MTU), which `ip link add ... type vcan`
gives on current kernels; an MTU of 16 (classic only) is reported with the `ip link set <ch> mtu 72` fix.
"""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import can

from . import DEFAULT_VCAN_CHANNEL, TransportError

ARPHRD_CAN = 280
IFF_UP = 0x1
CANFD_MTU = 72
_SYS_NET = Path("/sys/class/net")


def vcan_commands(channel: str = DEFAULT_VCAN_CHANNEL) -> str:
    return f"sudo modprobe vcan && sudo ip link add dev {channel} type vcan && sudo ip link set up {channel}"


def af_can_error() -> str | None:
    """None if AF_CAN raw sockets can be created here, else why not."""
    af = getattr(socket, "AF_CAN", None)
    if af is None:
        return "this Python has no AF_CAN support"
    try:
        s = socket.socket(af, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as e:
        return f"this kernel has no AF_CAN sockets: {e.strerror}"
    s.close()
    return None


def vcan_status(channel: str = DEFAULT_VCAN_CHANNEL, *, fd: bool = False) -> tuple[bool, str]:
    """(usable, reason): reason says what is missing, or describes the device when usable."""
    if not isinstance(channel, str) or not channel or "/" in channel or channel in (".", ".."):
        return False, f"{channel!r} is not a network interface name"
    dev = _SYS_NET / channel
    no_af = af_can_error()
    if not dev.exists():
        return False, no_af or f"no network device {channel}"
    try:
        kind = int((dev / "type").read_text())
        flags = int((dev / "flags").read_text(), 16)
        mtu = int((dev / "mtu").read_text())
    except (OSError, ValueError) as e:
        return False, f"cannot read {dev}: {e}"
    if kind != ARPHRD_CAN:
        return False, f"{channel} is not a CAN device (link type {kind})"
    if no_af:
        return False, no_af
    if not flags & IFF_UP:
        return False, f"{channel} is down"
    if fd and mtu < CANFD_MTU:
        return False, f"{channel} has MTU {mtu}, CAN FD needs {CANFD_MTU} (`sudo ip link set {channel} mtu 72`)"
    return True, f"{channel} is up (CAN, MTU {mtu}{', FD capable' if mtu >= CANFD_MTU else ''})"


def vcan_available(channel: str = DEFAULT_VCAN_CHANNEL) -> bool:
    """True if `channel` exists in /sys/class/net as an up CAN device and AF_CAN sockets can be created."""
    return vcan_status(channel)[0]


def vcan_missing_message(channel: str = DEFAULT_VCAN_CHANNEL, reason: str | None = None) -> str:
    reason = reason if reason is not None else vcan_status(channel)[1]
    return (
        f"SocketCAN channel '{channel}' is not available ({reason}): create it with `{vcan_commands(channel)}`, "
        f"or use the local bus (transport 'local')"
    )


def require_vcan(channel: str = DEFAULT_VCAN_CHANNEL, *, fd: bool = False) -> None:
    """Raise TransportError (one line, with the commands to create the device) unless `channel` is usable."""
    ok, reason = vcan_status(channel, fd=fd)
    if not ok:
        raise TransportError(vcan_missing_message(channel, reason))


def open_socketcan(channel: str = DEFAULT_VCAN_CHANNEL, *, fd: bool = True, **kwargs: Any) -> can.BusABC:
    """python-can's SocketcanBus on `channel` (CAN FD enabled by default), after checking the device."""
    require_vcan(channel, fd=fd)
    from can.interfaces.socketcan import SocketcanBus  # noqa: PLC0415

    try:
        return SocketcanBus(channel=channel, fd=fd, **kwargs)
    except OSError as e:
        raise TransportError(f"cannot open SocketCAN channel '{channel}': {e.strerror or e}") from None
