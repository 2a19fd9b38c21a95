"""`LocalBus`: python-can interface plugin ``hil_local`` for the embedded local bus.

    bus = can.Bus(interface="hil_local", channel="hil0")      # via the can.interface entry point
    python -m can.logger -i hil_local -c hil0                 # python-can's tools work too

Every node is one AF_UNIX SOCK_SEQPACKET connection to the channel's hub (`hil.transports.localbus.hub`),
which delivers every frame to every *other* node in one total order, like a real bus (own frames come
back only with ``receive_own_messages=True``, marked ``is_rx=False``, as with python-can's socketcan).

Each receiver has its own bounded queue in the hub, ``rx_queue`` frames (chosen here, sent in the
HELLO; the default never fills in a normal control run). When a node does not read and its queue is
full, the hub drops frames *for that node only* and counts them, like the kernel does for a SocketCAN
socket (SO_RXQ_OVFL): the senders and the other nodes never notice. The count reaches the node in the
header of the next frame it gets (`rx_dropped`), and ``channel_nodes(channel)`` asks the hub for every
node's counts. ``rx_queue=0`` receives nothing (a send-only node; nothing is counted as dropped).

`send` never waits for another node. It waits only while the hub itself has not read this node's
previous frames yet (the socket is full: a busy or stopped hub); meanwhile it keeps reading frames
addressed to this node into a local queue. ``send(msg, timeout=None)`` waits indefinitely; with a
timeout it raises CanOperationError when the hub has not taken the frame within it. `shutdown` tells
the hub (BYE) so that every frame sent before it is delivered.

Received messages are `LocalMessage` (a `can.Message` subclass) with ``timestamp`` = the kernel's
SO_TIMESTAMPNS stamp (CLOCK_REALTIME, float seconds, as python-can's socketcan; it is the moment the
hub queued the frame to this node) and the raw ``timestamp_ns`` (int), plus ``seq``, the hub's
total-order sequence number (1, 2, ... per hub lifetime; a gap is a frame this node did not get: its
own, FD frames on a bus opened with ``fd=False``, or frames dropped because its queue was full).

``send_burst(msgs)`` (an extension of the python-can API) sends frames back to back in one packet: one
send, one hub wake-up, one read per receiver; each frame is numbered, filtered and counted as if sent
alone, and arrives with the same kernel stamp as the rest of its burst (the lockstep nodes send a tick's
frames this way; `hil.runtime.common.send_all` falls back to `send` on other buses).

Bulk mode (``bulk=True``; a recorder): the hub holds this node's frames for up to
``wire.BULK_WINDOW_NS`` (or a burst's worth) and sends them as one burst, each frame with the hub's own
CLOCK_REALTIME stamp of when it queued it (what the kernel stamp says otherwise); order, ``seq``, drops
and credits as usual. ``recv_raw(timeout, max_frames)`` (an extension of the python-can API, only where
``raw_receive``: not direct, no software filters) returns the waiting frames as (id, wire flags, data,
stamp ns) tuples without building a can.Message per frame (the recorder's bus reader).

Filters: python-can's software filtering (BusABC), `_recv_internal` returns ``filtered=False``.
``fileno()`` is the socket: readable when a frame waits in the socket; frames queued locally during a
waiting send are not signalled on it, so with select-based readers call ``recv(0)`` until None.

The bytes on the socket: `hil.transports.localbus.wire`. A bus object exists only once the hub has
registered it, so no frame sent after its constructor returned can be missed.

Direct mode (``direct=True``; what vcan does inside the kernel): the node also listens on an abstract
AF_UNIX address and gets a SOCK_SEQPACKET connection to every other direct node (the hub keeps the
membership and tells a joining node who is there). `send` writes the frame to each direct peer's
connection itself (one hop: sender -> receiver, no hub process in between), then to the hub, which
forwards it only to the nodes the sender does not reach itself (the recorder, non-direct nodes), with
the total-order ``seq``. A frame a direct receiver got from its sender carries ``seq`` 0: among direct
nodes each sender's frames arrive in the order sent (also while a node joins: a receiver holds a
sender's direct frames until the hub has handed it everything that sender sent it through the hub),
but there is no order across senders (as on SocketCAN, where the bus order is lost between sockets).
Per-receiver queues stay per receiver: a direct receiver's queue from each sender is its connection's
socket buffer (sized for ``rx_queue`` frames as far as the kernel allows, SO_SNDBUFFORCE where
permitted); when it is full that sender drops the frame for that receiver alone and counts it, and the
count reaches the receiver in the next frame (``rx_dropped`` = the hub's count + every sender's).
Delivery on close holds: what a sender wrote is read before its connection ends. ``fileno()`` raises
NotImplementedError in direct mode (frames arrive on several sockets: use ``recv``).
"""

from __future__ import annotations

import collections
import contextlib
import errno
import os
import select
import socket
import struct
import sys
import threading
import time
from typing import Any

import can
from can.bus import CanProtocol

from .. import DEFAULT_LOCAL_CHANNEL, TransportError, check_channel, list_channels, socket_path
from . import wire
from .wire import F_BRS, F_ECHO, F_ERR, F_ESI, F_EXT, F_FD, F_RTR, NodeInfo

#: frames a receiver may have unread in the hub before it loses frames: several seconds of a control
#: run's traffic (about 10 frames per 1 ms tick), ~100 bytes each in the hub
DEFAULT_RX_QUEUE = 2**16
#: what a recorder should ask for: deep (an MCAP chunk flush or a CPU-starved recorder must not lose
#: frames), and bounded: the hub holds ~85 bytes per queued frame (measured: 2**20 frames were ~87 MiB
#: of hub RSS for a stopped recorder, this ~11 MiB); beyond it the hub drops for the recorder alone, counted
RECORDER_RX_QUEUE = 2**17
_CREDIT_STEPS = 8  # a node reports what it has read every rx_queue / _CREDIT_STEPS frames ...
_MAX_CREDIT_STEP = 1024  # ... at most every this many frames

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)
_CONNECT_TIMEOUT_S = 60.0
_QUERY_TIMEOUT_S = 10.0
_QUERY_MAX = 1 << 20  # bytes of a node list answer
_DIRECT_BACKLOG = 64
_DIRECT_BATCH = 64  # packets read from one socket per service pass (fairness)
_TRUESIZE = 1024  # kernel bytes charged per queued small packet (skb + data), to size a direct queue
SO_SNDBUFFORCE = getattr(socket, "SO_SNDBUFFORCE", 32)


def _direct_socket_setup(sock: socket.socket, rx_queue: int) -> None:
    """Timestamps on, and a send buffer sized for about rx_queue packets (the receiver's; forced where
    permitted): what we send it and it has not read is charged to this buffer."""
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    want = max(1, min(rx_queue, DEFAULT_RX_QUEUE)) * _TRUESIZE
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_SNDBUFFORCE, want)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, want)  # capped by net.core.wmem_max


def _truthy(v: Any) -> bool:
    return v if isinstance(v, bool) else str(v).strip().lower() in ("1", "true", "yes", "on")


class _Peer:
    """A direct connection to another direct node (made by us, or accepted)."""

    __slots__ = ("sock", "fd", "number", "fd_ok", "target", "dropped", "their_drops", "talks")

    def __init__(self, sock: socket.socket, number: int | None, fd_ok: bool) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.number = number  # None until its LINK packet (accepted connections)
        self.fd_ok = fd_ok
        self.target = False  # we deliver our frames to it over this connection
        self.dropped = 0  # frames we dropped for it (its queue from us was full)
        self.their_drops = 0  # frames it dropped for us (the aux of its last frame)
        self.talks = False  # it has sent us a frame: a node we exchange with, not only a listener


def no_hub_message(channel: str, path: os.PathLike | str, detail: str = "") -> str:
    why = f" ({detail})" if detail else ""
    return (
        f"no local bus hub on channel '{channel}' ({path}{why}): start one with `hil bus {channel}`, "
        f"or use `hil run`, which starts it"
    )


def program_name() -> str:
    """The default node name: the module of ``python -m MODULE``, else the script's file name."""
    argv = getattr(sys, "orig_argv", None) or []
    if "-m" in argv[:-1]:
        return argv[argv.index("-m") + 1]
    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python"


def _connect(channel: str, hello: bytes, timeout: float) -> tuple[socket.socket, int, int]:
    """A connected socket after a successful handshake, its node number and the hub's last seq."""
    path = socket_path(channel)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        try:
            sock.connect(os.fspath(path))
        except (FileNotFoundError, ConnectionRefusedError) as e:
            raise TransportError(no_hub_message(channel, path, e.strerror.lower())) from None
        except OSError as e:
            raise TransportError(f"cannot connect to the local bus hub {path}: {e.strerror}") from None
        sock.settimeout(timeout)
        try:
            sock.send(hello)
            ack = sock.recv(64)
        except TimeoutError:
            raise TransportError(f"the local bus hub on '{channel}' ({path}) did not answer within {timeout:g} s") from None
        except OSError as e:
            raise TransportError(no_hub_message(channel, path, e.strerror.lower())) from None
        try:
            version, status, number, seq = wire.unpack_ack(ack)
        except wire.WireError as e:
            raise TransportError(f"{path}: {e}") from None
        if version != wire.VERSION or status == wire.ST_VERSION:
            raise TransportError(f"local bus hub {path} speaks version {version}, this node version {wire.VERSION}: "
                                 f"restart the hub (`hil bus {channel}`) with this installation")
        if status != wire.ST_OK:
            raise TransportError(f"local bus hub {path} refused the handshake (status {status})")
    except BaseException:
        sock.close()
        raise
    return sock, number, seq


def channel_nodes(channel: str, timeout: float = _QUERY_TIMEOUT_S) -> list[NodeInfo]:
    """The nodes connected to the hub of `channel`, in joining order (a control request: no frame on the bus).

    TransportError (one line) if no hub runs on the channel.
    """
    name = check_channel(channel)
    sock, _, _ = _connect(name, wire.pack_hello(wire.H_QUERY, os.getpid(), 0, program_name()[:64], ""), timeout)
    try:
        try:
            pkt = sock.recv(_QUERY_MAX)
        except TimeoutError:
            raise TransportError(f"the local bus hub on '{name}' sent no node list within {timeout:g} s") from None
        except OSError as e:
            raise TransportError(f"the local bus hub on '{name}': {e.strerror}") from None
        try:
            return wire.unpack_nodes(pkt)
        except wire.WireError as e:
            raise TransportError(f"the local bus hub on '{name}': {e}") from None
    finally:
        sock.close()


def _flags_of(msg: can.Message) -> int:
    """The wire flags of a received message (`LocalBus.recv_raw`'s form of it)."""
    return ((F_EXT if msg.is_extended_id else 0) | (F_FD if msg.is_fd else 0) | (F_BRS if msg.bitrate_switch else 0)
            | (F_ESI if msg.error_state_indicator else 0) | (F_ERR if msg.is_error_frame else 0)
            | (F_RTR if msg.is_remote_frame else 0) | (0 if msg.is_rx else F_ECHO))  # fmt: skip


def raw_message(arb: int, flags: int, data: bytes, ts_ns: int = 0) -> can.Message:
    """The can.Message of a `LocalBus.recv_raw` frame (arbitration id, wire flags, data, stamp ns): what
    `recv` gives for it, the reverse of `_flags_of` (stamp in float seconds, as a bus gives it)."""
    return can.Message(timestamp=ts_ns / 1e9, arbitration_id=arb, is_extended_id=bool(flags & F_EXT),
                       is_remote_frame=bool(flags & F_RTR), is_error_frame=bool(flags & F_ERR),
                       is_fd=bool(flags & F_FD), bitrate_switch=bool(flags & F_BRS),
                       error_state_indicator=bool(flags & F_ESI), is_rx=not flags & F_ECHO, dlc=len(data),
                       data=data, check=False)  # fmt: skip


class LocalMessage(can.Message):
    """A received local-bus frame: can.Message plus the raw kernel stamp and the hub's sequence number."""

    __slots__ = ("timestamp_ns", "seq")


class LocalBus(can.BusABC):
    """python-can bus on a local hub channel (see the module docstring).

    rx_queue: frames this node may have unread in the hub before it loses frames (0: receive nothing);
    name: shown by `channel_nodes` and the hub's log (default: the program name); run_id: an optional
    string identifying the run this node belongs to (e.g. so a launcher can tell its nodes from others).
    """

    def __init__(
        self,
        channel: Any = DEFAULT_LOCAL_CHANNEL,
        can_filters: can.typechecking.CanFilters | None = None,
        receive_own_messages: bool = False,
        fd: bool = True,
        connect_timeout: float = _CONNECT_TIMEOUT_S,
        rx_queue: int = DEFAULT_RX_QUEUE,
        name: str | None = None,
        run_id: str = "",
        direct: Any = False,
        bulk: Any = False,
        **kwargs: Any,
    ) -> None:
        ch = check_channel(DEFAULT_LOCAL_CHANNEL if channel is None else channel)
        try:
            rx_queue = int(rx_queue)  # python-can's config files and --bus-kwargs give strings
        except (TypeError, ValueError):
            rx_queue = -1
        if not 0 <= rx_queue <= wire.MAX_RX_QUEUE:
            raise TransportError(f"local bus rx_queue {rx_queue!r}: expected a frame count 0..{wire.MAX_RX_QUEUE}")
        self.channel = ch
        self.path = socket_path(ch)
        self.fd = bool(fd)
        self.receive_own_messages = bool(receive_own_messages)
        self.rx_queue = rx_queue
        self.name = program_name()[:64] if name is None else str(name)
        self.run_id = str(run_id)
        #: frames the hub dropped for this node (its queue was full) before the last frame it read
        self.rx_dropped = 0
        #: number of sends that found the hub's side of the socket full and had to wait for the hub
        self.blocked_sends = 0
        self._hub_dropped = 0
        self._peer_drops = 0  # direct mode: the sum of what the direct senders dropped for us
        self._read = 0  # frames read from the socket
        self._credited = 0  # last count reported to the hub
        self._credit_step = max(1, min(_MAX_CREDIT_STEP, rx_queue // _CREDIT_STEPS))
        self._pending: collections.deque[LocalMessage] = collections.deque()
        self._rlock = threading.RLock()
        #: direct mode (see the module docstring); a node that receives nothing is never direct
        self.direct = _truthy(direct) and rx_queue > 0
        #: bulk mode (a recorder): the hub holds our frames up to wire.BULK_WINDOW_NS and sends them in
        #: bursts, each frame with the hub's stamp (never with direct: a direct node wants its frames now)
        self.bulk = _truthy(bulk) and not self.direct
        flags = ((wire.H_RECV_OWN if self.receive_own_messages else 0) | (wire.H_FD if self.fd else 0)
                 | (wire.H_BULK if self.bulk else 0))  # fmt: skip
        self._listen: socket.socket | None = None
        self._peers: dict[int, _Peer] = {}  # by fd
        self._targets: list[_Peer] = []
        self._released: set[int] = set()  # senders whose LINK the hub handed us: their direct frames flow
        self._held: dict[int, collections.deque[LocalMessage]] = {}  # direct frames of the others, by sender
        address = b""
        if self.direct:
            flags |= wire.H_DIRECT
            self._listen = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            self._listen.bind(b"\0hil-" + os.urandom(8).hex().encode())  # abstract: nothing to clean up
            self._listen.listen(_DIRECT_BACKLOG)
            self._listen.setblocking(False)
            address = self._listen.getsockname()
        try:
            hello = wire.pack_hello(flags, os.getpid(), rx_queue, self.name, self.run_id, address=address)
        except wire.WireError as e:
            self._close_direct()
            raise TransportError(f"local bus node on '{ch}': {e}") from None
        try:
            sock, self.node_id, _seq = _connect(ch, hello, connect_timeout)
        except BaseException:
            self._close_direct()
            raise
        self._sock = sock
        self._rpoll = select.poll()
        self._rpoll.register(sock.fileno(), select.POLLIN)
        if self.direct:
            self._rpoll.register(self._listen.fileno(), select.POLLIN)
            try:
                self._join_peers(ch, connect_timeout)
            except BaseException:
                self._close_direct()
                sock.close()
                raise
        sock.setblocking(False)
        self._wpoll = select.poll()
        self._wpoll.register(sock.fileno(), select.POLLIN | select.POLLOUT)
        self.channel_info = f"hil local bus '{ch}' ({self.path}), node {self.node_id}"
        self._can_protocol = CanProtocol.CAN_FD if self.fd else CanProtocol.CAN_20
        kwargs.pop("single_handle", None)  # python-can's CLI tools pass this
        super().__init__(channel=ch, can_filters=can_filters, **kwargs)

    # --- receiving ------------------------------------------------------------------------------------

    def _recv_packet(self) -> tuple[bytes, list]:
        """One packet from the hub's socket and its ancillary data; raises BlockingIOError if none waits,
        CanOperationError if the hub is gone. Call with self._rlock held."""
        try:
            pkt, anc, _flags, _addr = self._sock.recvmsg(wire.MAX_BURST_PACKET, _ANC_SIZE)
        except (ConnectionResetError, BrokenPipeError):
            pkt, anc = b"", []
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                raise
            raise can.CanOperationError(f"{self.channel_info}: receive failed: {e.strerror}", e.errno) from None
        if not pkt:
            raise can.CanOperationError(f"{self.channel_info}: the hub closed the connection (hub stopped)")
        return pkt, anc

    def _account(self, n: int, dropped: int) -> None:
        """n frames read from the hub, the last with the hub's drop count `dropped`: counts and credit."""
        self._read += n
        self._hub_dropped = dropped
        self.rx_dropped = dropped + self._peer_drops
        if self._read - self._credited >= self._credit_step:
            self._credit()

    def _read_packet(self) -> list[LocalMessage]:
        """The frames of one packet from the socket (one, or a burst's; none for a LINK); raises
        BlockingIOError if none waits. Call with self._rlock held."""
        pkt, anc = self._recv_packet()
        try:
            parts = wire.split_burst(pkt)
            out = []
            for part in parts:
                kind, arb, fl, dlc, data, seq, dropped = wire.unpack_frame(part)
                if kind == wire.LINK and self.direct and len(parts) == 1:
                    self._release(dropped)  # aux: the sender whose hub-forwarded frames to us end here
                    return out
                if kind == wire.FRAME_AT:  # a bulk node's frame: the hub's stamp of it, not the burst's
                    out.append(self._message(arb, fl, dlc, data, seq, (), wire.stamp_of(part)))
                    continue
                if kind != wire.FRAME:
                    raise can.CanOperationError(f"{self.channel_info}: unexpected packet kind {kind} from the hub")
                out.append(self._message(arb, fl, dlc, data, seq, anc))
        except wire.WireError as e:
            raise can.CanOperationError(f"{self.channel_info}: {e} from the hub") from None
        self._account(len(out), dropped)
        return out

    @property
    def raw_receive(self) -> bool:
        """Whether `recv_raw` may be used: a hub node (not direct) with no software filters."""
        return not self.direct and not self._filters

    def recv_raw(self, timeout: float | None, max_frames: int = wire.MAX_BURST) -> list[tuple[int, int, bytes, int]]:
        """A recorder's bulk receive (a local-bus extension; only where `raw_receive`): the frames waiting
        (at least one packet's, waiting up to `timeout` s for it; at most about `max_frames`: whole packets
        are taken) as (arbitration id, wire flags, data, kernel stamp ns) tuples, without building a
        can.Message per frame; [] if none came. Frames are counted and credited as `recv` does; the wire
        flags are `wire.F_*` (F_ECHO on own frames)."""
        out: list[tuple[int, int, bytes, int]] = []
        with self._rlock:
            pending = self._pending  # frames a waiting send queued (a recorder never sends: rare)
            while pending and len(out) < max_frames:
                m = pending.popleft()
                out.append((m.arbitration_id, _flags_of(m), bytes(m.data), m.timestamp_ns))
            waited = bool(out) or (timeout is not None and timeout <= 0)
            unpack, hs, frame, frame_at, stamp_of = wire.HEADER.unpack_from, wire.HEADER_SIZE, wire.FRAME, wire.FRAME_AT, wire.stamp_of
            while len(out) < max_frames:
                try:
                    pkt, anc = self._recv_packet()
                except BlockingIOError:
                    if waited:
                        break
                    waited = True
                    try:
                        events = self._rpoll.poll(None if timeout is None else timeout * 1000.0)
                    except OSError as e:
                        raise can.CanOperationError(f"{self.channel_info}: poll failed: {e.strerror}", e.errno) from None
                    if not events:
                        break
                    continue
                waited = True
                ts_ns = 0
                for level, kind_, cdata in anc:
                    if level == socket.SOL_SOCKET and kind_ == SO_TIMESTAMPNS:
                        sec, nsec = _TIMESPEC.unpack_from(cdata)
                        ts_ns = sec * 1_000_000_000 + nsec
                try:
                    parts = wire.split_burst(pkt)
                    for part in parts:
                        if len(part) < hs:
                            raise wire.WireError(f"short packet of {len(part)} bytes")
                        arb, fl, _dlc, length, kind, _seq, dropped = unpack(part)
                        if kind == frame_at:  # a bulk node's frame: the hub's stamp of it
                            out.append((arb, fl, part[hs:hs + length], stamp_of(part)))
                            continue
                        if kind != frame:
                            raise can.CanOperationError(f"{self.channel_info}: unexpected packet kind {kind} from the hub")
                        out.append((arb, fl, part[hs:hs + length], ts_ns))
                except wire.WireError as e:
                    raise can.CanOperationError(f"{self.channel_info}: {e} from the hub") from None
                self._account(len(parts), dropped)
        return out

    def _message(self, arb: int, fl: int, dlc: int, data: bytes, seq: int, anc, ts_ns: int = 0) -> LocalMessage:
        for level, kind_, cdata in anc:
            if level == socket.SOL_SOCKET and kind_ == SO_TIMESTAMPNS:
                sec, nsec = _TIMESPEC.unpack_from(cdata)
                ts_ns = sec * 1_000_000_000 + nsec
        msg = LocalMessage(
            timestamp=ts_ns / 1e9,
            arbitration_id=arb,
            is_extended_id=bool(fl & F_EXT),
            is_remote_frame=bool(fl & F_RTR),
            is_error_frame=bool(fl & F_ERR),
            channel=self.channel,
            dlc=dlc,
            data=data,
            is_fd=bool(fl & F_FD),
            is_rx=not fl & F_ECHO,
            bitrate_switch=bool(fl & F_BRS),
            error_state_indicator=bool(fl & F_ESI),
        )
        msg.timestamp_ns = ts_ns
        msg.seq = seq
        return msg

    def _credit(self) -> None:
        """Tell the hub how many frames this node has read (cumulative; if the socket is full, next time)."""
        try:
            self._sock.send(wire.pack_control(wire.CREDIT, self._read))
        except OSError:
            return  # full (the hub is busy: the next read retries) or closed (the next call says so)
        self._credited = self._read

    def _drain(self) -> None:
        """Move every frame waiting in the socket to the local queue (used while a send waits)."""
        if self.direct:
            self._service(self._rpoll.poll(0))
            return
        with self._rlock:
            while True:
                try:
                    self._pending.extend(self._read_packet())
                except BlockingIOError:
                    return

    def _take(self) -> can.Message | None:
        """A frame queued during a waiting send, else one from the socket, else None (no waiting)."""
        with self._rlock:
            pending = self._pending
            if pending:
                return pending.popleft()
            try:
                msgs = self._read_packet()
            except BlockingIOError:
                return None
            if len(msgs) == 1:
                return msgs[0]
            pending.extend(msgs)
            return pending.popleft() if pending else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.direct:
            return self._recv_direct(timeout), False
        msg = self._take()
        if msg is not None or (timeout is not None and timeout <= 0):
            return msg, False
        try:
            events = self._rpoll.poll(None if timeout is None else timeout * 1000.0)
        except OSError as e:
            raise can.CanOperationError(f"{self.channel_info}: poll failed: {e.strerror}", e.errno) from None
        return (self._take() if events else None), False

    # --- sending --------------------------------------------------------------------------------------

    def _pack(self, msg: can.Message) -> bytes:
        """The node -> hub packet of a frame; ValueError / CanOperationError if it cannot be sent."""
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
        return wire.pack_frame(msg.arbitration_id, flags, msg.dlc if msg.dlc <= 64 else n, bytes(data))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pkt = self._pack(msg)
        if self._targets:
            self._send_direct(pkt, msg.is_fd)
        self._send_hub(pkt, timeout)

    def send_burst(self, msgs, timeout: float | None = None) -> None:
        """Send frames back to back as one packet (up to wire.MAX_BURST frames each): one send and one hub
        wake-up for all of them, and every receiver gets them in this order, in one read. Each frame is
        delivered, numbered and counted as if sent with `send` one after the other (what a lockstep tick
        sends at once: TIME + SYNC, a drive's TPDOs, TIME + RPDOs). A local-bus extension: with any other
        python-can bus, send the frames one by one (`hil.runtime.common.send_all` does either)."""
        msgs = list(msgs)
        for i in range(0, len(msgs), wire.MAX_BURST):
            chunk = msgs[i:i + wire.MAX_BURST]
            if len(chunk) == 1:
                self.send(chunk[0], timeout)
                continue
            pkts = [self._pack(m) for m in chunk]  # all checked before any is sent
            if self._targets:
                self._send_direct_burst(pkts, [m.is_fd for m in chunk])
            self._send_hub(b"".join(pkts), timeout)

    def _send_blocked(self, pkt: bytes, timeout: float | None) -> None:
        self.blocked_sends += 1
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait_ms = None if deadline is None else max(0.0, (deadline - time.monotonic()) * 1000.0)
            events = self._wpoll.poll(wait_ms)
            if not events and deadline is not None and time.monotonic() >= deadline:
                raise can.CanOperationError(
                    f"{self.channel_info}: send timed out after {timeout:g} s: the hub is not reading "
                    f"(stopped or overloaded)"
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
        if self.direct:
            raise NotImplementedError("a direct-mode local bus node receives on several sockets: use recv()")
        return self._sock.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        # BYE: the hub stops delivering to this node once it has forwarded everything sent before it.
        # If the socket is full (a stopped hub) it is skipped: the hub still drains what was sent.
        try:
            self._sock.send(wire.pack_control(wire.BYE))
        except OSError:
            pass
        self._sock.close()
        self._close_direct()

    # --- direct mode --------------------------------------------------------------------------------

    @property
    def direct_peers(self) -> list[int]:
        """Node numbers this node delivers its frames to itself (direct mode; the hub forwards to the rest)."""
        return sorted(p.number for p in self._targets)

    @property
    def direct_drops(self) -> dict[int, int]:
        """Direct mode: frames this node dropped per receiver (its queue from us was full), by node number."""
        return {p.number: p.dropped for p in self._peers.values() if p.number is not None and p.dropped}

    def _join_peers(self, channel: str, timeout: float) -> None:
        """After the ACK: the hub's list of direct peers; connect to each and LINK it (hub socket blocking)."""
        try:
            pkt = self._sock.recv(_QUERY_MAX)
            peers = wire.unpack_peers(pkt)
        except TimeoutError:
            raise TransportError(f"the local bus hub on '{channel}' sent no peer list within {timeout:g} s") from None
        except OSError as e:
            raise TransportError(f"the local bus hub on '{channel}': {e.strerror}") from None
        except wire.WireError as e:
            raise TransportError(f"the local bus hub on '{channel}': {e}") from None
        for number, address, fd_ok, cap in peers:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            s.setblocking(False)
            try:
                s.connect(address)
                _direct_socket_setup(s, cap)
                s.send(wire.pack_link(self.node_id, self.fd, self.rx_queue))
            except OSError:
                s.close()  # gone, or its backlog is full: the hub keeps forwarding to it
                continue
            peer = _Peer(s, number, fd_ok)
            self._add_peer(peer)
            self._link(peer)

    def _add_peer(self, peer: _Peer) -> None:
        self._peers[peer.fd] = peer
        self._rpoll.register(peer.fd, select.POLLIN)

    def _link(self, peer: _Peer) -> None:
        """Deliver to peer ourselves from now on: LINK to the hub first (its place in our stream)."""
        self._send_hub(wire.pack_control(wire.LINK, peer.number))
        peer.target = True
        self._targets.append(peer)

    def _send_hub(self, pkt: bytes, timeout: float | None = None) -> None:
        try:
            self._sock.send(pkt)
            return
        except BlockingIOError:
            pass
        except OSError as e:
            self._send_failed(e)
        self._send_blocked(pkt, timeout)

    def _send_direct(self, pkt: bytes, is_fd: bool) -> None:
        gone = None
        for peer in self._targets:
            if is_fd and not peer.fd_ok:
                continue
            try:
                peer.sock.send(wire.direct_copy(pkt, peer.dropped))
            except BlockingIOError:
                peer.dropped += 1  # its queue from us is full: lost for it alone, and it will know
            except OSError:
                gone = (gone or []) + [peer]  # it closed: nothing more to deliver to it
        for peer in gone or ():
            peer.target = False
            self._targets.remove(peer)

    def _send_direct_burst(self, pkts: list[bytes], fds: list[bool]) -> None:
        gone = None
        for peer in self._targets:
            parts = [p for p, fd in zip(pkts, fds) if peer.fd_ok or not fd]
            if not parts:
                continue
            try:
                peer.sock.send(b"".join(wire.direct_copy(p, peer.dropped) for p in parts))
            except BlockingIOError:
                peer.dropped += len(parts)  # its queue from us is full: lost for it alone, and it will know
            except OSError:
                gone = (gone or []) + [peer]
        for peer in gone or ():
            peer.target = False
            self._targets.remove(peer)

    def _release(self, sender: int) -> None:
        self._released.add(sender)
        held = self._held.pop(sender, None)
        if held:
            self._pending.extend(held)

    def _recv_direct(self, timeout: float | None) -> LocalMessage | None:
        pending = self._pending
        if pending:
            return pending.popleft()
        poll = self._rpoll.poll
        for _ in range(4):  # accept -> the peer's LINK -> its frames: what is already there, in one call
            events = poll(0)
            if not events:
                break
            self._service(events)
            if pending:
                return pending.popleft()
        if timeout is not None and timeout <= 0:
            return None
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait_ms = None if deadline is None else max(0.0, (deadline - time.monotonic()) * 1000.0)
            try:
                events = poll(wait_ms)
            except OSError as e:
                raise can.CanOperationError(f"{self.channel_info}: poll failed: {e.strerror}", e.errno) from None
            self._service(events)
            if pending:
                return pending.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _service(self, events) -> None:
        """Read what the readable sockets hold (a batch each) into the local queue; accept new peers."""
        with self._rlock:
            hub_fd = self._sock.fileno()
            listen_fd = self._listen.fileno() if self._listen is not None else -1
            for fd, _ev in events:
                if fd == hub_fd:
                    for _ in range(_DIRECT_BATCH):
                        try:
                            self._pending.extend(self._read_packet())
                        except BlockingIOError:
                            break
                elif fd == listen_fd:
                    self._accept()
                elif (peer := self._peers.get(fd)) is not None:
                    self._read_peer(peer)

    def _accept(self) -> None:
        while True:
            try:
                s, _ = self._listen.accept()
            except BlockingIOError:
                return
            except OSError:
                return
            s.setblocking(False)
            self._add_peer(_Peer(s, None, False))  # sized once its LINK says its queue

    def _read_peer(self, peer: _Peer) -> None:
        recvmsg = peer.sock.recvmsg
        for _ in range(_DIRECT_BATCH):
            try:
                pkt, anc, _flags, _addr = recvmsg(wire.MAX_BURST_PACKET, _ANC_SIZE)
            except BlockingIOError:
                return
            except ConnectionResetError:
                continue  # we closed nothing; it closed with our frames unread: what it sent is still there
            except OSError:
                pkt = b""
            if not pkt:
                self._drop_peer(peer)
                return
            try:
                parts = wire.split_burst(pkt)
                if len(parts) == 1:
                    kind, arb, fl, dlc, data, _seq, aux = wire.unpack_frame(pkt)
                    if kind == wire.LINK:
                        if peer.number is None and len(data) == 4:  # the first packet of an accepted connection
                            peer.number, peer.fd_ok = aux, bool(fl & wire.F_FD)
                            _direct_socket_setup(peer.sock, int.from_bytes(data, "little"))
                            self._link(peer)
                        continue
                    if kind != wire.FRAME:
                        continue
                    frames = [(arb, fl, dlc, data, aux)]
                else:
                    frames = []
                    for part in parts:
                        _kind, arb, fl, dlc, data, _seq, aux = wire.unpack_frame(part)
                        frames.append((arb, fl, dlc, data, aux))
            except wire.WireError:
                self._drop_peer(peer)
                return
            if peer.number is None:
                continue
            if not peer.talks:
                self._talker_first(peer)
            aux = frames[-1][4]
            self._peer_drops += aux - peer.their_drops
            peer.their_drops = aux
            self.rx_dropped = self._hub_dropped + self._peer_drops
            msgs = [self._message(arb, fl, dlc, data, 0, anc) for arb, fl, dlc, data, _aux in frames]
            if peer.number in self._released:
                self._pending.extend(msgs)
            else:
                self._held.setdefault(peer.number, collections.deque()).extend(msgs)

    def _talker_first(self, peer: _Peer) -> None:
        """peer sent us its first frame: deliver to it before the peers that only listen. Direct sends go
        to one peer after the other (vcan's kernel reaches every socket in one call), so a listener that
        joined first would otherwise delay every frame to the node that answers it. A new list, not an
        in-place move: a send in another thread keeps iterating the old one."""
        peer.talks = True
        if peer.target:
            rest = [p for p in self._targets if p is not peer]
            n = sum(1 for p in rest if p.talks)
            self._targets = rest[:n] + [peer] + rest[n:]

    @property
    def delivery_order(self) -> list[int]:
        """Direct mode: the node numbers this node sends each frame to, in the order it sends it (the nodes
        that have sent it frames first, in the order they first did; then the listeners)."""
        return [p.number for p in self._targets]

    def _drop_peer(self, peer: _Peer) -> None:
        self._peers.pop(peer.fd, None)
        with contextlib.suppress(KeyError, ValueError):
            self._rpoll.unregister(peer.fd)
        if peer.target:
            peer.target = False
            self._targets.remove(peer)
        peer.sock.close()

    def _close_direct(self) -> None:
        for peer in list(self._peers.values()):
            peer.sock.close()
        self._peers.clear()
        self._targets.clear()
        if self._listen is not None:
            self._listen.close()
            self._listen = None

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        try:
            return [{"interface": "hil_local", "channel": ch} for ch in list_channels()]
        except TransportError:
            return []
