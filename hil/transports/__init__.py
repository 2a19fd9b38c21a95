"""Frame transports, all through python-can: SocketCAN (vcan), the embedded local bus, python-can virtual.

Transports carry `can.Message` frames only (never decoded signals); `hil.transports.select.open_bus`
picks one. The local bus is a python-can interface plugin (`interface="hil_local"`, see
`hil.transports.localbus`) talking to a hub process (`hil.transports.localbus.hub`, CLI `hil bus CHANNEL`)
over an AF_UNIX SOCK_SEQPACKET socket whose path is derived from the channel name:

    $HIL_BUS_DIR/<channel>.sock                 if HIL_BUS_DIR is set (tests, several checkouts)
    $XDG_RUNTIME_DIR/hil-bus/<channel>.sock     else, if XDG_RUNTIME_DIR is set
    /tmp/hil-bus-<uid>/<channel>.sock           otherwise

Channels are plain names such as "hil0" (letters, digits, "_", ".", "-"; at most 64 characters). The
directory is created with mode 0700; the hub also keeps a `<channel>.lock` file there (flock held while
it runs), which is how `hub_running()` tells a live hub from a stale socket file. `unique_channel()`
makes a fresh private channel name (one run's own bus).
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import secrets
from pathlib import Path

import can

DEFAULT_LOCAL_CHANNEL = "hil0"
DEFAULT_VCAN_CHANNEL = "vcan0"

_CHANNEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_SUN_PATH_MAX = 107  # sizeof(sockaddr_un.sun_path) - 1 on Linux


class TransportError(can.CanInitializationError):
    """A transport cannot be opened (environment or input mistake); the message is one line for the user."""


def check_channel(channel: object) -> str:
    """The channel name, or TransportError if it is not a plain name."""
    if not isinstance(channel, str) or not _CHANNEL_RE.match(channel):
        raise TransportError(
            f"local bus channel {channel!r} is not a plain name like 'hil0' (letters, digits, '_', '.', '-', "
            f"at most 64 characters)"
        )
    return channel


def unique_channel(prefix: str = "run") -> str:
    """A fresh channel name nobody else uses: ``<prefix>-<pid>-<random>``, valid for `check_channel` and for
    the socket path length in the current runtime directory (TransportError, one line, if not)."""
    if not isinstance(prefix, str) or len(prefix) > 40:
        raise TransportError(f"channel prefix {prefix!r}: expected a plain name of at most 40 characters")
    name = check_channel(f"{prefix}-{os.getpid()}-{secrets.token_hex(4)}")
    socket_path(name)  # the path length check
    return name


def runtime_dir(create: bool = False) -> Path:
    """Directory holding the local bus sockets (see the module docstring)."""
    if os.environ.get("HIL_BUS_DIR"):
        d = Path(os.environ["HIL_BUS_DIR"])
    elif os.environ.get("XDG_RUNTIME_DIR"):
        d = Path(os.environ["XDG_RUNTIME_DIR"]) / "hil-bus"
    else:
        d = Path(f"/tmp/hil-bus-{os.getuid()}")
    if create:
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as e:
            raise TransportError(f"cannot create the local bus directory {d}: {e.strerror}") from None
        st = d.stat()
        if st.st_uid != os.getuid():
            raise TransportError(
                f"the local bus directory {d} belongs to uid {st.st_uid}, not to you (uid {os.getuid()}); "
                f"set HIL_BUS_DIR to a directory of your own"
            )
    return d


def socket_path(channel: str, create_dir: bool = False) -> Path:
    """Socket path of a local bus channel."""
    path = runtime_dir(create_dir) / f"{check_channel(channel)}.sock"
    if len(os.fsencode(path)) > _SUN_PATH_MAX:
        raise TransportError(
            f"local bus socket path {path} is longer than {_SUN_PATH_MAX} bytes; set HIL_BUS_DIR to a shorter directory"
        )
    return path


def lock_path(channel: str) -> Path:
    return socket_path(channel).with_suffix(".lock")


def hub_running(channel: str) -> bool:
    """True if a hub process holds the channel's lock (without connecting to it)."""
    try:
        fd = os.open(lock_path(channel), os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as e:
        return e.errno in (errno.EWOULDBLOCK, errno.EAGAIN)
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def list_channels() -> list[str]:
    """Channels with a live hub in the runtime directory."""
    d = runtime_dir()
    if not d.is_dir():
        return []
    return sorted(p.stem for p in d.glob("*.sock") if _CHANNEL_RE.match(p.stem) and hub_running(p.stem))


__all__ = [
    "DEFAULT_LOCAL_CHANNEL",
    "DEFAULT_VCAN_CHANNEL",
    "TransportError",
    "check_channel",
    "hub_running",
    "list_channels",
    "lock_path",
    "runtime_dir",
    "socket_path",
    "unique_channel",
]
