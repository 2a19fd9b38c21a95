"""`LocalBus`: python-can interface plugin ``hil_local`` for the embedded local bus.

    bus = can.Bus(interface="hil_local", channel="hil0")      # via the can.interface entry point
    python -m can.logger -i hil_local -c hil0                 # python-can's tools work too

Every node is one AF_UNIX SOCK_SEQPACKET connection to the channel's hub (`hil.transports.hub`), which
delivers every frame to every *other* node in one total order, like a real bus (own frames come back
only with ``receive_own_messages=True``, marked ``is_rx=False``, as with python-can's socketcan).

Lossless with back-pressure: nothing is dropped anywhere. `send` blocks while the hub cannot take the
frame (the hub in turn blocks on the slowest receiver); while blocked, `send` keeps reading frames
addressed to this node into a local queue, so two nodes that both send bursts cannot deadlock.
``send(msg, timeout=None)`` blocks indefinitely; with a timeout it raises CanOperationError when the bus
stays blocked that long.

Received messages are `LocalMessage` (a `can.Message` subclass) with ``timestamp`` = the kernel's
SO_TIMESTAMPNS stamp (CLOCK_REALTIME, float seconds, as python-can's socketcan; it is the moment the
hub queued the frame to this node) and the raw ``timestamp_ns`` (int), plus ``seq``, the hub's
total-order sequence number (1, 2, ... per hub lifetime; a gap is a frame this node did not get:
its own, or FD frames on a bus opened with ``fd=False``).

Filters: python-can's software filtering (BusABC), `_recv_internal` returns ``filtered=False``.
``fileno()`` is the socket: readable when a frame waits in the socket; frames queued locally during a
blocked send are not signalled on it, so with select-based readers call ``recv(0)`` until None.

Wire format, one SEQPACKET message per frame, both directions (little endian):
    u32 arbitration id | u8 flags | u8 dlc | u8 data length | u8 0 | u64 seq (hub -> node) | data
    flags: 0x01 extended id, 0x02 FD, 0x04 BRS, 0x08 ESI, 0x10 error frame, 0x20 remote frame,
           0x40 echo of the receiver's own frame (set by the hub)
Handshake: the node sends HELLO (b"HILB", u16 version, u16 flags: 1 receive own, 2 FD; u32 pid), the
hub answers (b"HILB", u16 version, u16 status 0, u32 node number, u64 last seq). A bus object exists
only once the hub has registered it, so no frame sent after its constructor returned can be missed.
"""

from __future__ import annotations

import collections
import errno
import os
import select
import socket
import struct
import threading
import time
from typing import Any

import can
from can.bus import CanProtocol

from . import DEFAULT_LOCAL_CHANNEL, TransportError, check_channel, list_channels, socket_path

# --- wire format (shared with the hub) ---------------------------------------------------------------

HEADER = struct.Struct("<IBBBxQ")
HEADER_SIZE = HEADER.size  # 16
MAX_PACKET = HEADER_SIZE + 64
F_EXT, F_FD, F_BRS, F_ESI, F_ERR, F_RTR, F_ECHO = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40

MAGIC = b"HILB"
VERSION = 1
HELLO = struct.Struct("<4sHHI")
HELLO_ACK = struct.Struct("<4sHHIQ")
H_RECV_OWN, H_FD = 0x01, 0x02

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)
_CONNECT_TIMEOUT_S = 60.0


def no_hub_message(channel: str, path: os.PathLike | str, detail: str = "") -> str:
    why = f" ({detail})" if detail else ""
    return (
        f"no local bus hub on channel '{channel}' ({path}{why}): start one with `hil bus {channel}`, "
        f"or use `hil run`, which starts it"
    )


class LocalMessage(can.Message):
    """A received local-bus frame: can.Message plus the raw kernel stamp and the hub's sequence number."""

    __slots__ = ("timestamp_ns", "seq")


class LocalBus(can.BusABC):
    """python-can bus on a local hub channel (see the module docstring)."""

    def __init__(
        self,
        channel: Any = DEFAULT_LOCAL_CHANNEL,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        fd: bool = True,
        connect_timeout: float = _CONNECT_TIMEOUT_S,
        **kwargs: Any,
    ) -> None:
        name = check_channel(DEFAULT_LOCAL_CHANNEL if channel is None else channel)
        path = socket_path(name)
        self.channel = name
        self.path = path
        self.fd = bool(fd)
        self.receive_own_messages = bool(receive_own_messages)
        #: number of sends that found the hub busy and had to wait (back-pressure happened)
        self.blocked_sends = 0
        self._pending: collections.deque[LocalMessage] = collections.deque()
        self._rlock = threading.Lock()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            try:
                sock.connect(os.fspath(path))
            except (FileNotFoundError, ConnectionRefusedError) as e:
                raise TransportError(no_hub_message(name, path, e.strerror.lower())) from None
            except OSError as e:
                raise TransportError(f"cannot connect to the local bus hub {path}: {e.strerror}") from None
            flags = (H_RECV_OWN if self.receive_own_messages else 0) | (H_FD if self.fd else 0)
            sock.settimeout(connect_timeout)
            try:
                sock.send(HELLO.pack(MAGIC, VERSION, flags, os.getpid()))
                ack = sock.recv(64)
            except TimeoutError:
                raise TransportError(
                    f"the local bus hub on '{name}' ({path}) did not answer within {connect_timeout:g} s "
                    f"(is it stuck on a receiver that does not read?)"
                ) from None
            except OSError as e:
                raise TransportError(no_hub_message(name, path, e.strerror.lower())) from None
            if len(ack) != HELLO_ACK.size or not ack.startswith(MAGIC):
                raise TransportError(f"{path} is not a hil local bus hub (bad handshake)")
            _, version, status, node_id, _seq = HELLO_ACK.unpack(ack)
            if version != VERSION or status != 0:
                raise TransportError(f"local bus hub {path} speaks version {version} (status {status}), "
                                     f"this node version {VERSION}")
            sock.setblocking(False)
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self.node_id = node_id
        self._rpoll = select.poll()
        self._rpoll.register(sock.fileno(), select.POLLIN)
        self._wpoll = select.poll()
        self._wpoll.register(sock.fileno(), select.POLLIN | select.POLLOUT)
        self.channel_info = f"hil local bus '{name}' ({path}), node {node_id}"
        self._can_protocol = CanProtocol.CAN_FD if self.fd else CanProtocol.CAN_20
        kwargs.pop("single_handle", None)  # python-can's CLI tools pass this
        super().__init__(channel=name, can_filters=can_filters, **kwargs)

    # --- receiving ------------------------------------------------------------------------------------

    def _read_one(self) -> LocalMessage:
        """One frame from the socket (raises BlockingIOError if none). Call with self._rlock held."""
        try:
            pkt, anc, _flags, _addr = self._sock.recvmsg(MAX_PACKET, _ANC_SIZE)
        except (ConnectionResetError, BrokenPipeError):
            pkt, anc = b"", []
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                raise
            raise can.CanOperationError(f"{self.channel_info}: receive failed: {e.strerror}", e.errno) from None
        if len(pkt) < HEADER_SIZE:
            if not pkt:
                raise can.CanOperationError(f"{self.channel_info}: the hub closed the connection (hub stopped)")
            raise can.CanOperationError(f"{self.channel_info}: short packet of {len(pkt)} bytes from the hub")
        arb, fl, dlc, length, seq = HEADER.unpack_from(pkt)
        ts_ns = 0
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack_from(data)
                ts_ns = sec * 1_000_000_000 + nsec
        msg = LocalMessage(
            timestamp=ts_ns / 1e9,
            arbitration_id=arb,
            is_extended_id=bool(fl & F_EXT),
            is_remote_frame=bool(fl & F_RTR),
            is_error_frame=bool(fl & F_ERR),
            channel=self.channel,
            dlc=dlc,
            data=pkt[HEADER_SIZE:HEADER_SIZE + length],
            is_fd=bool(fl & F_FD),
            is_rx=not fl & F_ECHO,
            bitrate_switch=bool(fl & F_BRS),
            error_state_indicator=bool(fl & F_ESI),
        )
        msg.timestamp_ns = ts_ns
        msg.seq = seq
        return msg

    def _drain(self) -> None:
        """Move every frame waiting in the socket to the local queue (used while a send is blocked)."""
        with self._rlock:
            while True:
                try:
                    self._pending.append(self._read_one())
                except BlockingIOError:
                    return

    def _take(self) -> can.Message | None:
        """A frame queued during a blocked send, else one from the socket, else None (no waiting)."""
        with self._rlock:
            if self._pending:
                return self._pending.popleft()
            try:
                return self._read_one()
            except BlockingIOError:
                return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        msg = self._take()
        if msg is not None or (timeout is not None and timeout <= 0):
            return msg, False
        try:
            events = self._rpoll.poll(None if timeout is None else timeout * 1000.0)
        except OSError as e:
            raise can.CanOperationError(f"{self.channel_info}: poll failed: {e.strerror}", e.errno) from None
        return (self._take() if events else None), False

    # --- sending --------------------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        data = msg.data
        n = len(data)
        fd = msg.is_fd
        if n > (64 if fd else 8) or (msg.arbitration_id >> (29 if msg.is_extended_id else 11)):
            raise ValueError(f"{self.channel_info}: invalid frame for sending: {msg}")
        if fd and not self.fd:
            raise can.CanOperationError(f"{self.channel_info}: CAN FD frame on a bus opened with fd=False")
        flags = (
            (F_EXT if msg.is_extended_id else 0)
            | (F_FD | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0) if fd else 0)
            | (F_ERR if msg.is_error_frame else 0)
            | (F_RTR if msg.is_remote_frame else 0)
        )
        pkt = HEADER.pack(msg.arbitration_id, flags, msg.dlc if msg.dlc <= 64 else n, n, 0) + bytes(data)
        try:
            self._sock.send(pkt)
            return
        except BlockingIOError:
            pass
        except OSError as e:
            self._send_failed(e)
        self._send_blocked(pkt, timeout)

    def _send_blocked(self, pkt: bytes, timeout: float | None) -> None:
        self.blocked_sends += 1
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait_ms = None if deadline is None else max(0.0, (deadline - time.monotonic()) * 1000.0)
            events = self._wpoll.poll(wait_ms)
            if not events and deadline is not None and time.monotonic() >= deadline:
                raise can.CanOperationError(
                    f"{self.channel_info}: send timed out after {timeout:g} s, the bus is blocked "
                    f"(a receiver is not reading)"
                )
            mask = 0
            for _fd, ev in events:
                mask |= ev
            if mask & select.POLLIN:
                self._drain()
            if mask & (select.POLLOUT | select.POLLHUP | select.POLLERR):
                try:
                    self._sock.send(pkt)
                    return
                except BlockingIOError:
                    continue
                except OSError as e:
                    self._send_failed(e)

    def _send_failed(self, e: OSError) -> None:
        if e.errno in (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN):
            raise can.CanOperationError(f"{self.channel_info}: the hub closed the connection (hub stopped)") from None
        raise can.CanOperationError(f"{self.channel_info}: send failed: {e.strerror}", e.errno) from None

    # --- misc -----------------------------------------------------------------------------------------

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        try:
            return [{"interface": "hil_local", "channel": ch} for ch in list_channels()]
        except TransportError:
            return []
