"""The local bus hub: one process per channel that delivers every frame to every other node, in one order.

    hil bus hil0 [-v]                             # standalone (the CLI calls run_cli)
    python -m hil.transports.localbus hil0 [-v]   # the same without the CLI
    with HubProcess("hil0") as hub: ...           # from a launcher: starts, waits for "ready", stops

Semantics (see also `hil.transports.localbus.bus`; the bytes: `hil.transports.localbus.wire`):
- one total order: the hub reads one frame at a time and hands it to every other node before it reads
  the next, so all nodes see the same sequence; each frame gets the next sequence number ``seq``;
- no back-pressure across receivers: each node has its own queue of at most ``rx_queue`` frames (its
  HELLO says how many): the frames in its socket plus a deque here, flushed when the socket is writable.
  A frame for a node whose queue is full is dropped for that node alone and counted (`NodeInfo.dropped`,
  and in the header of the next frame it gets); the hub never waits for a node, so it keeps reading
  every sender and no sender ever waits for another node. A node reports how many frames it has read
  (CREDIT packets), which is how the hub knows what is still queued in the socket;
- delivery on close: a node leaves when the hub has read everything it sent (its BYE, or the end of
  its socket): a reset (the node closed with unread frames) is not taken as the end;
- bursts (`LocalBus.send_burst`: several frames in one packet): each frame gets its seq, its place in
  the order, its FD filtering and its queue check as if sent alone; each receiver gets the frames it
  takes in one packet (one wake-up per burst instead of per frame);
- bulk nodes (HELLO flag, a recorder): their frames are held up to wire.BULK_WINDOW_NS (or a burst's
  worth) and sent as one burst, each frame stamped with when it was queued (FRAME_AT); the hub's poll
  wakes for that window, nothing else waits for it;
- own frames go back to the sender only if it asked for them (receive_own_messages), flagged as echo;
  FD frames are not delivered to nodes opened with fd=False (like a CAN_RAW socket without FD frames);
- a query connection (HELLO flag) gets the list of nodes (`channel_nodes`) and is closed: no frame;
- direct mode (`LocalBus(direct=True)`, as vcan fans out inside the kernel): the hub keeps the
  membership; a direct node gets the addresses of the other direct nodes (PEERS) right after its ACK,
  connects to them and from then on sends each frame to them itself. It says so per peer (a LINK
  packet, in its place in its stream): the hub forwards its later frames only to the nodes it does not
  reach itself (the recorder, any non-direct node), still in one total order with seq, and hands the
  LINK on to the peer, which holds the sender's direct frames until that LINK arrives, so each
  sender's frames reach every receiver in the order sent even while a node joins;
- readiness is explicit: ``run_hub(channel, ready_fd)`` writes ``READY <socket path>\\n`` to ready_fd once
  the socket is listening; nothing here sleeps;
- SIGTERM / SIGINT (or a byte on ``stop_fd``): close every socket, unlink the socket path, return 0.
  With ``verbose``, one line per node joining and one stats line per node leaving (also for the nodes
  still connected at the stop).

A second hub on the same channel fails with a one-line error (the channel's lock file is held);
a stale socket file left by a killed hub is replaced.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import fcntl
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from ...errors import HilError
from .. import TransportError, check_channel, hub_running, lock_path, runtime_dir, socket_path
from . import wire

_BATCH = 64  # frames read from one node before looking at the others (fairness)
_START_TIMEOUT_S = 60.0  # the VM is slow to import python-can; this bounds a broken start, it is not a sleep
_IN, _INOUT = select.POLLIN, select.POLLIN | select.POLLOUT
_GONE = select.POLLHUP | select.POLLERR | select.POLLNVAL


class _Stop(Exception):
    pass


def _raise_stop(signum, frame):  # noqa: ARG001
    raise _Stop


class _Node:
    __slots__ = ("sock", "fd", "number", "own", "fd_ok", "pid", "name", "run_id", "cap", "out", "sent",
                 "delivered", "credited", "dropped", "closing", "address", "links", "bulk", "held", "held_bytes",
                 "held_since")

    def __init__(self, sock: socket.socket, number: int, flags: int, pid: int, cap: int, name: str,
                 run_id: str, address: bytes = b"") -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.number = number
        self.own = bool(flags & wire.H_RECV_OWN)
        self.fd_ok = bool(flags & wire.H_FD)
        self.pid = pid
        self.name = name
        self.run_id = run_id
        self.cap = cap  # rx_queue: frames delivered and not yet read, at most
        self.out: collections.deque[bytes] = collections.deque()  # accepted, not yet in the socket
        self.sent = 0  # frames this node sent
        self.delivered = 0  # frames accepted into its queue
        self.credited = 0  # frames it said it has read
        self.dropped = 0  # frames dropped for it (queue full)
        self.closing = False  # it closed its end: deliver nothing more, read what it sent
        self.address = address  # direct mode: where the other direct nodes reach it (else b"")
        self.links: set[int] = set()  # direct mode: node numbers it delivers its frames to itself
        self.bulk = bool(flags & wire.H_BULK) and not address  # frames held and sent in bursts (a recorder)
        self.held: list[bytes] = []  # bulk: FRAME_AT packets accepted, not yet sent
        self.held_bytes = 0
        self.held_since = 0  # bulk: CLOCK_MONOTONIC ns of the oldest held frame

    def info(self) -> wire.NodeInfo:
        return wire.NodeInfo(self.number, self.pid, self.name, self.run_id, self.cap, self.sent, self.delivered,
                             self.dropped, self.delivered - self.credited)

    def label(self) -> str:
        run = f", run {self.run_id}" if self.run_id else ""
        return f"node {self.number} '{self.name}' (pid {self.pid}{run})"


class Hub:
    """The hub's state and loop; `run_hub` is the usual entry point."""

    def __init__(self, channel: str, *, verbose: bool = False, wire_model=None) -> None:
        self.channel = check_channel(channel)
        #: the wire-accurate local bus (a `wiresched.WireScheduler`): frames leave at their modelled end of frame
        self.wire = wire_model
        self.report_fd: int | None = None  # readable: call on_report (a signal handler wrote a byte)
        self.on_report = lambda: None
        self.verbose = verbose
        self.path = socket_path(channel, create_dir=True)
        self.seq = 0
        self.nodes: dict[int, _Node] = {}  # by fd, in joining order
        self.by_number: dict[int, _Node] = {}
        self.pending: dict[int, socket.socket] = {}  # connected, HELLO not yet read
        self._count = 0
        self._lock_fd = -1
        self._srv: socket.socket | None = None
        self._ino: int | None = None
        self._poller = select.poll()
        #: the receivers in the order a frame is handed out: the nodes that send frames first, the pure
        #: listeners (recorder, frame counters, loggers) after them, each group in joining order. Every
        #: receiver gets the same sequence either way; this only wakes a lockstep tick's next node before
        #: the listeners' writes. None: to be rebuilt (a node joined, left, or sent its first frame)
        self._fan: list[_Node] | None = None
        self._held: set[_Node] = set()  # bulk nodes with held frames

    def log(self, text: str) -> None:
        if self.verbose:
            print(f"hil bus {self.channel}: {text}", file=sys.stderr, flush=True)

    # --- setup / teardown -------------------------------------------------------------------------------

    def open(self) -> None:
        lp = lock_path(self.channel)
        self._lock_fd = os.open(lp, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(self._lock_fd)
            self._lock_fd = -1
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise TransportError(f"a hub is already running on channel '{self.channel}' ({self.path})") from None
            raise TransportError(f"cannot lock {lp}: {e.strerror}") from None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()  # stale socket of a hub that was killed
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            srv.bind(os.fspath(self.path))
            srv.listen(128)
        except OSError as e:
            srv.close()
            raise TransportError(f"cannot listen on {self.path}: {e.strerror}") from None
        srv.setblocking(False)
        self._ino = os.stat(self.path).st_ino
        self._srv = srv
        self.log(f"listening on {self.path}")

    def close(self) -> None:
        for node in list(self.nodes.values()):
            self.log(f"{node.label()} still connected at stop: {self._stats(node)}")
            node.sock.close()
        self.nodes.clear()
        self.by_number.clear()
        for s in self.pending.values():
            s.close()
        self.pending.clear()
        if self._srv is not None:
            self._srv.close()
            self._srv = None
            with contextlib.suppress(OSError):
                if os.stat(self.path).st_ino == self._ino:  # only our own socket file
                    self.path.unlink()
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1
        self.log("stopped")

    def node_infos(self) -> list[wire.NodeInfo]:
        return [n.info() for n in self.nodes.values()]

    @staticmethod
    def _stats(node: _Node) -> str:
        return (f"sent {node.sent}, delivered {node.delivered}, dropped {node.dropped} "
                f"(rx_queue {node.cap}), unread {node.delivered - node.credited}")

    # --- loop ---------------------------------------------------------------------------------------------

    def serve(self, stop_fd: int | None = None) -> None:
        assert self._srv is not None
        srv_fd = self._srv.fileno()
        poller = self._poller
        poller.register(srv_fd, select.POLLIN)
        if stop_fd is not None:
            poller.register(stop_fd, select.POLLIN)
        if self.report_fd is not None:
            poller.register(self.report_fd, select.POLLIN)
        nodes = self.nodes
        timeout = None
        while True:
            if self.wire is not None:
                timeout = self._wire_step(srv_fd, stop_fd)
            wait = timeout
            if self._held:  # a bulk node's frames go out at the latest BULK_WINDOW_NS after the first
                left = (min(n.held_since for n in self._held) + wire.BULK_WINDOW_NS - time.monotonic_ns()) / 1e6
                wait = max(0.0, left) if wait is None else min(wait, max(0.0, left))
            events = poller.poll(wait)
            if self._held:
                self._release_due()
            for fd, ev in events:
                if fd == stop_fd:
                    return
                if fd == srv_fd:
                    self._accept()
                elif fd == self.report_fd:
                    os.read(fd, 64)
                    self.on_report()  # between two frames' deliveries: the statistics of whole frames
                elif fd in self.pending:
                    self._hello(fd)
                elif (node := nodes.get(fd)) is not None:
                    if ev & select.POLLOUT:
                        self._flush(node)
                    if ev & (select.POLLIN | select.POLLERR):
                        self._pump(node)
                    elif ev & _GONE:
                        self._remove(node, "hung up")

    def _release_due(self) -> None:
        now = time.monotonic_ns()
        for node in [n for n in self._held if now - n.held_since >= wire.BULK_WINDOW_NS]:
            self._release(node)

    def _hold(self, node: _Node, pkt: bytes, seq: int, t_ns: int, echo: bool = False) -> None:
        """A frame for a bulk node (the queue check of _deliver): held, stamped, sent with the next burst."""
        if node.delivered - node.credited >= node.cap:
            node.dropped += 1
            return
        node.delivered += 1
        p = wire.restamp_at(pkt, seq, node.dropped, t_ns, echo=echo)
        if node.held_bytes + len(p) > wire.MAX_BURST_PACKET:
            self._release(node)
        if not node.held:
            node.held_since = time.monotonic_ns()
            self._held.add(node)
        node.held.append(p)
        node.held_bytes += len(p)
        if len(node.held) >= wire.MAX_BURST:
            self._release(node)

    def _release(self, node: _Node) -> None:
        """Send a bulk node's held frames as one burst (in its place among its packets)."""
        self._held.discard(node)
        if node.held:
            pkt = b"".join(node.held)
            node.held, node.held_bytes = [], 0
            self._control(node, pkt)

    def _wire_step(self, srv_fd: int, stop_fd: int | None) -> int | None:
        """Wire-accurate bus: hand out the frames whose modelled end of frame has come, sleep until shortly
        before the next one (select: microsecond timeouts, woken by any input) and return the poll timeout:
        0 (spin to the instant) while a frame is on the wire, None (block) when nothing is queued."""
        sched, clock = self.wire, self.wire.clock
        self._wire_deliver()
        nxt = sched.next_ns()
        if nxt is None:
            return None
        left = nxt - clock()
        if left > sched.spin_ns:
            fds = [srv_fd, *self.nodes, *self.pending] + ([stop_fd] if stop_fd is not None else [])
            target = nxt - sched.spin_ns
            if not select.select(fds, [], [], (left - sched.spin_ns) * 1e-9)[0]:
                sched.overslept(clock() - target)  # the spin window follows the host's wake-up delays
            return 0  # input (read it: it may win the next arbitration) or the spin window
        # the frame ending at nxt is on the wire until then: nothing else can start before it ends, so the
        # model can be run to nxt now (a frame read meanwhile joins the arbitration after it, as on a bus)
        ready = sched.due(nxt)
        while clock() < nxt:
            pass  # the last few microseconds
        self._wire_deliver(ready)
        return 0

    def _wire_deliver(self, ready=None) -> None:
        sched, clock = self.wire, self.wire.clock
        for pkt, src, t_eof in sched.due() if ready is None else ready:
            self._fanout(src, pkt)
            sched.delivered_at(t_eof, clock())

    def _accept(self) -> None:
        while True:
            try:
                s, _ = self._srv.accept()
            except BlockingIOError:
                return
            except OSError as e:
                self.log(f"accept failed: {e.strerror}")
                return
            s.setblocking(False)
            self.pending[s.fileno()] = s
            self._poller.register(s.fileno(), select.POLLIN)

    def _hello(self, fd: int) -> None:
        s = self.pending.pop(fd)
        try:
            pkt = s.recv(wire.MAX_HELLO + 1)
        except BlockingIOError:
            self.pending[fd] = s
            return
        except OSError:
            pkt = b""
        version = wire.hello_version(pkt)
        if version is None:
            self._poller.unregister(fd)
            s.close()  # a probe or a foreign client
            return
        try:
            flags, pid, cap, name, run_id, address = wire.unpack_hello(pkt)
            status = wire.ST_OK
        except wire.WireError:
            status = wire.ST_VERSION if version != wire.VERSION else wire.ST_MALFORMED
        query = status == wire.ST_OK and bool(flags & wire.H_QUERY)
        if status == wire.ST_OK and not query:
            self._count += 1
        try:
            s.send(wire.pack_ack(status, 0 if query else self._count, self.seq))
            if query:
                s.send(wire.pack_nodes(self.node_infos()))
            elif status == wire.ST_OK and address:
                # wire-accurate: no direct peers (every frame goes through the wire model, in one order)
                s.send(wire.pack_peers([(n.number, n.address, n.fd_ok, n.cap) for n in self.nodes.values()
                                        if n.address and n.cap > 0 and not n.closing and self.wire is None]))
        except OSError:
            status = wire.ST_MALFORMED  # gone already, or a node list too long for its socket
        if status != wire.ST_OK or query:
            if status == wire.ST_VERSION:
                self.log(f"refused a node speaking wire version {version} (this hub: {wire.VERSION})")
            self._poller.unregister(fd)
            s.close()
            return
        node = _Node(s, self._count, flags, pid, cap, name, run_id, address)
        self.nodes[fd] = node
        self._fan = None
        self.by_number[node.number] = node
        self.log(f"{node.label()} joined (rx_queue {cap}), {len(self.nodes)} connected")

    def _remove(self, node: _Node, why: str) -> None:
        if self.nodes.pop(node.fd, None) is None:
            return
        self._held.discard(node)
        self._fan = None
        self.by_number.pop(node.number, None)
        with contextlib.suppress(KeyError, ValueError):
            self._poller.unregister(node.fd)
        node.sock.close()
        self.log(f"{node.label()} {why}: {self._stats(node)}; {len(self.nodes)} connected")

    def _closing(self, node: _Node) -> None:
        """node's end is closed: deliver nothing more to it, keep reading what it sent."""
        if not node.closing:
            node.closing = True
            node.out.clear()
            node.held.clear()
            node.held_bytes = 0
            self._held.discard(node)
            with contextlib.suppress(KeyError, ValueError):
                self._poller.modify(node.fd, _IN)

    def _pump(self, src: _Node) -> None:
        """Forward up to _BATCH packets from src, one at a time, to every other node."""
        recv = src.sock.recv
        for _ in range(_BATCH):
            try:
                pkt = recv(wire.MAX_BURST_PACKET)
            except BlockingIOError:
                return
            except ConnectionResetError:
                # it closed with frames unread in its own queue: the error comes before what it sent last
                self._closing(src)
                continue
            except OSError:
                pkt = b""
            if not pkt:
                self._remove(src, "left")
                return
            try:
                kind, flags, aux = wire.peek(pkt)
            except wire.WireError:
                self._remove(src, "sent a short packet")
                return
            if kind == wire.CREDIT:
                src.credited = min(max(src.credited, aux), src.delivered)
                continue
            if kind == wire.BYE:
                self._remove(src, "left")
                return
            if kind == wire.LINK:
                src.links.add(aux)
                peer = self.by_number.get(aux)
                if peer is not None and not peer.closing:
                    self._control(peer, wire.pack_control(wire.LINK, src.number))
                continue
            if kind != wire.FRAME:
                continue  # a later version's control packet: nothing to forward
            try:
                frames = wire.split_burst(pkt)
            except wire.WireError:
                self._remove(src, "sent a malformed burst")
                return
            if not src.sent:
                self._fan = None  # a sender now: it goes before the listeners
            if len(frames) > 1:
                src.sent += len(frames)
                if self.wire is not None:
                    for f in frames:  # the wire model sends frame by frame
                        if not self.wire.submit(src, f):
                            self._fanout(src, f)
                else:
                    self._fanout_burst(src, frames)
                continue
            src.sent += 1
            if self.wire is not None and self.wire.submit(src, pkt):
                continue  # delivered at its end of frame (_wire_step)
            self._fanout(src, pkt, flags)

    def _receivers(self) -> list[_Node]:
        fan = self._fan
        if fan is None:
            nodes = list(self.nodes.values())
            fan = self._fan = [n for n in nodes if n.sent] + [n for n in nodes if not n.sent]
        return fan

    def _fanout(self, src: _Node, pkt: bytes, flags: int | None = None) -> None:
        """Hand one frame of src to every other node (its next seq), to src itself if it asked for echoes."""
        self.seq += 1
        seq = self.seq
        is_fd = (wire.peek(pkt)[1] if flags is None else flags) & wire.F_FD
        links = src.links
        t_ns = 0
        for node in self._receivers():
            if node is src:
                if node.own and not node.closing:
                    if node.bulk:
                        self._hold(node, pkt, seq, t_ns or time.time_ns(), echo=True)
                    else:
                        self._deliver(node, wire.restamp(pkt, seq, node.dropped, echo=True))
                continue
            if node.closing or (is_fd and not node.fd_ok) or node.cap == 0 or node.number in links:
                continue
            if node.bulk:
                t_ns = t_ns or time.time_ns()
                self._hold(node, pkt, seq, t_ns)
            else:
                self._deliver(node, wire.restamp(pkt, seq, node.dropped))

    def _fanout_burst(self, src: _Node, frames: list[bytes]) -> None:
        """A burst of src: each frame its next seq, as _fanout; one packet per receiver of the frames it gets."""
        seq0 = self.seq + 1
        self.seq += len(frames)
        fds = [wire.peek(f)[1] & wire.F_FD for f in frames]
        links = src.links
        t_ns = 0  # one stamp for the burst at every bulk node, as _fanout: taken once, when the first needs it
        for node in self._receivers():
            echo = node is src
            if echo:
                if not node.own or node.closing:
                    continue
            elif node.closing or node.cap == 0 or node.number in links:
                continue
            if node.bulk:
                t_ns = t_ns or time.time_ns()
                for i, f in enumerate(frames):
                    if not fds[i] or node.fd_ok or echo:
                        self._hold(node, f, seq0 + i, t_ns, echo=echo)
                continue
            parts = []
            for i, f in enumerate(frames):
                if fds[i] and not node.fd_ok and not echo:
                    continue
                if node.delivered - node.credited >= node.cap:
                    node.dropped += 1
                    continue
                node.delivered += 1
                parts.append(wire.restamp(f, seq0 + i, node.dropped, echo=echo))
            if parts:
                self._control(node, parts[0] if len(parts) == 1 else b"".join(parts))

    def _deliver(self, node: _Node, pkt: bytes) -> None:
        """Queue one packet for node, or drop it for node alone if its queue is full; never waits."""
        if node.delivered - node.credited >= node.cap:
            node.dropped += 1
            return
        node.delivered += 1
        self._control(node, pkt)

    def _control(self, node: _Node, pkt: bytes) -> None:
        """Queue a packet for node in its place among its frames (a control packet directly: never dropped,
        not counted)."""
        if node.out:
            node.out.append(pkt)
            return
        try:
            node.sock.send(pkt)
        except BlockingIOError:
            node.out.append(pkt)
            self._poller.modify(node.fd, _INOUT)
        except OSError:
            self._closing(node)

    def _flush(self, node: _Node) -> None:
        """Move node's deque into its socket while the socket takes packets."""
        out, send = node.out, node.sock.send
        while out:
            try:
                send(out[0])
            except BlockingIOError:
                return
            except OSError:
                self._closing(node)
                return
            out.popleft()
        self._poller.modify(node.fd, _IN)


def run_hub(channel: str, ready_fd: int | None = None, *, stop_fd: int | None = None, verbose: bool = False,
            wire_accurate: dict | None = None, stats_fd: int | None = None) -> int:  # fmt: skip
    """Run the hub of `channel` until SIGTERM/SIGINT (main thread) or a byte on stop_fd. Returns 0.

    ready_fd: written with ``READY <path>\\n`` and closed once the socket listens.
    wire_accurate: the wire-accurate bus ({"bitrate": .., "data_bitrate": ..}, `wiresched.WireScheduler`);
    its statistics go to stats_fd as one JSON line on SIGUSR1 and at the stop (`HubProcess.wire_stats`).
    Raises TransportError (one line) if the hub cannot start.
    """
    model = None
    if wire_accurate is not None:
        from .wiresched import WireScheduler

        try:
            model = WireScheduler(**wire_accurate)
        except HilError as e:
            raise TransportError(f"wire-accurate bus: {e}") from None
    hub = Hub(channel, verbose=verbose, wire_model=model)
    main_thread = threading.current_thread() is threading.main_thread()
    old = {}

    def report(*_args) -> None:
        if model is not None and stats_fd is not None:
            with contextlib.suppress(OSError):
                os.write(stats_fd, (json.dumps(model.stats()) + "\n").encode())

    wake = None
    if main_thread:
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, _raise_stop)
        if model is not None:
            # SIGUSR1 -> a byte on a pipe -> the loop reports between deliveries (never in the middle of one)
            wake = os.pipe()
            os.set_blocking(wake[1], False)
            hub.report_fd, hub.on_report = wake[0], report

            def on_usr1(*_args) -> None:
                with contextlib.suppress(OSError):
                    os.write(wake[1], b"!")

            old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, on_usr1)
    try:
        hub.open()
        if ready_fd is not None:
            with contextlib.suppress(OSError):
                os.write(ready_fd, f"READY {hub.path}\n".encode())
            with contextlib.suppress(OSError):
                os.close(ready_fd)
        hub.serve(stop_fd)
    except (_Stop, KeyboardInterrupt):
        pass
    finally:
        # no signal may interrupt the cleanup
        if main_thread:
            for sig in old:
                signal.signal(sig, signal.SIG_IGN)
        hub.close()
        if model is not None:
            hub.log(f"wire-accurate bus: {json.dumps(model.stats())}")
            report()
        for fd in wake or ():
            os.close(fd)
        if main_thread:
            for sig, handler in old.items():
                signal.signal(sig, handler)
    return 0


def run_cli(channel: str, ready_fd: int | None = None, verbose: bool = False, wire_accurate: dict | None = None,
            stats_fd: int | None = None) -> int:  # fmt: skip
    """`hil bus CHANNEL [-v]`: run a local bus hub in the foreground until Ctrl-C / SIGTERM; errors in one line."""
    try:
        if ready_fd is None and sys.stderr.isatty():
            print(f"hil bus: hub on channel '{channel}' at {socket_path(channel)} (Ctrl-C to stop)", file=sys.stderr)
        return run_hub(channel, ready_fd, verbose=verbose, wire_accurate=wire_accurate, stats_fd=stats_fd)
    except TransportError as e:
        print(f"hil bus: error: {e}", file=sys.stderr)
        return 1


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.transports.localbus CHANNEL [-v]``: the parser of `hil bus` (hil.cli.bus), then run_cli."""
    import argparse

    from ...cli.bus import add_arguments, wire_of

    p = argparse.ArgumentParser(prog="hil bus", description="run the local CAN bus hub of a channel")
    add_arguments(p)
    a = p.parse_args(argv)
    return run_cli(a.channel, a.ready_fd, a.verbose, wire_of(a), a.stats_fd)


class HubProcess:
    """A hub in a subprocess: ``start()`` returns once it listens (explicit READY handshake), ``stop()``
    sends SIGTERM and waits; usable as a context manager."""

    def __init__(self, channel: str = "hil0", *, start_timeout: float = _START_TIMEOUT_S, verbose: bool = False,
                 python: str = sys.executable, wire_accurate: dict | None = None) -> None:  # fmt: skip
        self.channel = check_channel(channel)
        self.wire_accurate = wire_accurate  # {"bitrate": .., "data_bitrate": ..}: the wire-accurate bus
        self._stats_r = -1
        self.path: Path = socket_path(channel)
        self.start_timeout = start_timeout
        self.verbose = verbose
        self.python = python
        self.proc: subprocess.Popen | None = None

    def start(self) -> HubProcess:
        if self.proc is not None:
            raise TransportError(f"hub for '{self.channel}' already started")
        runtime_dir(create=True)
        r, w = os.pipe()
        err = tempfile.TemporaryFile()
        env = dict(os.environ)
        pkg_root = str(Path(__file__).resolve().parents[3])
        env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        cmd = [self.python, "-m", "hil.transports.localbus", self.channel, "--ready-fd", str(w)]
        if self.verbose:
            cmd.append("-v")
        fds = [w]
        if self.wire_accurate is not None:
            self._stats_r, sw = os.pipe()
            fds.append(sw)
            cmd += ["--wire-accurate", "--bitrate", str(self.wire_accurate["bitrate"]), "--stats-fd", str(sw)]
            if self.wire_accurate.get("data_bitrate"):
                cmd += ["--data-bitrate", str(self.wire_accurate["data_bitrate"])]
        try:
            self.proc = subprocess.Popen(cmd, pass_fds=tuple(fds), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=err, env=env, start_new_session=True)
        finally:
            for fd in fds:
                os.close(fd)
        try:
            line = _read_line(r, self.start_timeout)
        finally:
            os.close(r)
        if line is None or not line.startswith(b"READY "):
            self._kill()
            err.seek(0)
            lines = [ln.strip() for ln in err.read().decode(errors="replace").splitlines() if ln.strip()]
            err.close()
            why = lines[-1] if lines else (
                "no ready signal within the start timeout" if line is None else "it exited without a ready signal")
            raise TransportError(f"the local bus hub for '{self.channel}' did not start: {why}")
        err.close()
        return self

    def wire_stats(self, timeout: float = 10.0) -> dict | None:
        """The wire-accurate bus's statistics now (SIGUSR1 -> one JSON line on the stats pipe); None if this
        hub has no wire model or does not answer within `timeout`."""
        if self._stats_r < 0 or self.proc is None or self.proc.poll() is not None:
            return None
        self.proc.send_signal(signal.SIGUSR1)
        line = _read_line(self._stats_r, timeout)
        try:
            return json.loads(line) if line else None
        except ValueError:
            return None

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, wait (SIGKILL after `timeout`), remove a leftover socket file. Returns the exit status."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.returncode != 0 and not hub_running(self.channel):
            with contextlib.suppress(OSError):
                self.path.unlink()
        if self._stats_r >= 0:
            os.close(self._stats_r)
            self._stats_r = -1
        return proc.returncode

    def _kill(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.kill()
        if proc is not None:
            proc.wait()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def __enter__(self) -> HubProcess:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _read_line(fd: int, timeout: float) -> bytes | None:
    """Bytes up to a newline from fd; b"" (or a partial line) at EOF; None if timeout passes first."""
    buf = b""
    deadline = time.monotonic() + timeout
    while not buf.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        ready, _, _ = select.select([fd], [], [], left)
        if not ready:
            return None
        chunk = os.read(fd, 256)
        if not chunk:
            return buf
        buf += chunk
    return buf
