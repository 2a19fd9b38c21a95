"""The local bus hub: one process per channel that delivers every frame to every other node, in one order.

    hil bus hil0                                  # standalone (the CLI calls main(["hil0"]))
    python -m hil.transports.hub hil0 [-v]        # the same without the CLI
    with HubProcess("hil0") as hub: ...           # from a launcher: starts, waits for "ready", stops

Semantics (see also `hil.transports.localbus`):
- one total order: the hub reads one frame at a time and hands it to every other node before it reads
  the next, so all nodes see the same sequence; each frame gets the next sequence number ``seq``;
- never drops: forwarding blocks on a node whose receive queue is full (back-pressure: the hub then
  stops reading, so the senders' sends block); a node that disconnects is removed;
- own frames go back to the sender only if it asked for them (receive_own_messages), flagged as echo;
  FD frames are not delivered to nodes opened with fd=False (like a CAN_RAW socket without FD frames);
- readiness is explicit: ``run_hub(channel, ready_fd)`` writes ``READY <socket path>\\n`` to ready_fd once
  the socket is listening; nothing here sleeps;
- SIGTERM / SIGINT (or a byte on ``stop_fd``): close every socket, unlink the socket path, return 0.

A second hub on the same channel fails with a one-line error (the channel's lock file is held);
a stale socket file left by a killed hub is replaced.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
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

from . import TransportError, check_channel, hub_running, lock_path, runtime_dir, socket_path
from .localbus import (
    F_ECHO,
    F_FD,
    H_FD,
    H_RECV_OWN,
    HEADER_SIZE,
    HELLO,
    HELLO_ACK,
    MAGIC,
    MAX_PACKET,
    VERSION,
)

_BATCH = 64  # frames read from one node before looking at the others (fairness)
_START_TIMEOUT_S = 60.0  # the VM is slow to import python-can; this bounds a broken start, it is not a sleep


class _Stop(Exception):
    pass


def _raise_stop(signum, frame):  # noqa: ARG001
    raise _Stop


class _Node:
    __slots__ = ("sock", "fd", "number", "own", "fd_ok", "pid")

    def __init__(self, sock: socket.socket, number: int, own: bool, fd_ok: bool, pid: int) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.number = number
        self.own = own
        self.fd_ok = fd_ok
        self.pid = pid


class Hub:
    """The hub's state and loop; `run_hub` is the usual entry point."""

    def __init__(self, channel: str, *, verbose: bool = False) -> None:
        self.channel = check_channel(channel)
        self.verbose = verbose
        self.path = socket_path(channel, create_dir=True)
        self.seq = 0
        self.nodes: dict[int, _Node] = {}  # by fd
        self.pending: dict[int, socket.socket] = {}  # connected, HELLO not yet read
        self._count = 0
        self._lock_fd = -1
        self._srv: socket.socket | None = None
        self._stop_fd: int | None = None
        self._ino: int | None = None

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
            node.sock.close()
        self.nodes.clear()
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

    # --- loop ---------------------------------------------------------------------------------------------

    def serve(self, stop_fd: int | None = None) -> None:
        assert self._srv is not None
        self._stop_fd = stop_fd
        srv_fd = self._srv.fileno()
        poller = select.poll()
        poller.register(srv_fd, select.POLLIN)
        if stop_fd is not None:
            poller.register(stop_fd, select.POLLIN)
        self._poller = poller
        while True:
            for fd, ev in poller.poll():
                if fd == stop_fd:
                    return
                if fd == srv_fd:
                    self._accept()
                elif fd in self.pending:
                    self._hello(fd)
                elif fd in self.nodes:
                    if ev & select.POLLIN:
                        self._pump(self.nodes[fd])
                    elif ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
                        self._drop(self.nodes[fd], "hung up")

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
            pkt = s.recv(64)
        except BlockingIOError:
            self.pending[fd] = s
            return
        except OSError:
            pkt = b""
        if len(pkt) != HELLO.size or not pkt.startswith(MAGIC):
            self._poller.unregister(fd)
            s.close()  # a probe or a foreign client
            return
        _, version, flags, pid = HELLO.unpack(pkt)
        self._count += 1
        status = 0 if version == VERSION else 1
        try:
            s.setblocking(True)
            s.send(HELLO_ACK.pack(MAGIC, VERSION, status, self._count, self.seq))
            s.setblocking(False)
        except OSError:
            status = 1
        if status:
            self._poller.unregister(fd)
            s.close()
            return
        node = _Node(s, self._count, bool(flags & H_RECV_OWN), bool(flags & H_FD), pid)
        self.nodes[fd] = node
        self.log(f"node {node.number} (pid {pid}) joined, {len(self.nodes)} connected")

    def _drop(self, node: _Node, why: str) -> None:
        if self.nodes.pop(node.fd, None) is None:
            return
        with contextlib.suppress(KeyError, ValueError):
            self._poller.unregister(node.fd)
        node.sock.close()
        self.log(f"node {node.number} (pid {node.pid}) {why}, {len(self.nodes)} connected")

    def _pump(self, src: _Node) -> None:
        """Forward up to _BATCH frames from src, one at a time, to every other node."""
        recv = src.sock.recv
        for _ in range(_BATCH):
            try:
                pkt = recv(MAX_PACKET)
            except BlockingIOError:
                return
            except OSError:
                pkt = b""
            if len(pkt) < HEADER_SIZE:
                self._drop(src, "left" if not pkt else "sent a short packet")
                return
            self.seq += 1
            seq = self.seq.to_bytes(8, "little")
            out = pkt[:8] + seq + pkt[16:]
            is_fd = pkt[4] & F_FD
            for node in list(self.nodes.values()):
                if node is src:
                    if node.own:
                        self._deliver(node, out[:4] + bytes([out[4] | F_ECHO]) + out[5:])
                    continue
                if is_fd and not node.fd_ok:
                    continue
                self._deliver(node, out)
            if src.fd not in self.nodes:
                return

    def _deliver(self, node: _Node, pkt: bytes) -> None:
        """Send one packet to node, blocking while its queue is full (never drops)."""
        try:
            node.sock.send(pkt)
            return
        except BlockingIOError:
            pass
        except OSError:
            self._drop(node, "left")
            return
        p = select.poll()
        p.register(node.fd, select.POLLOUT)
        if self._stop_fd is not None:
            p.register(self._stop_fd, select.POLLIN)
        while True:
            events = p.poll()
            if any(fd == self._stop_fd for fd, _ in events):
                raise _Stop
            try:
                node.sock.send(pkt)
                return
            except BlockingIOError:
                continue
            except OSError:
                self._drop(node, "left")
                return


def run_hub(channel: str, ready_fd: int | None = None, *, stop_fd: int | None = None, verbose: bool = False) -> int:
    """Run the hub of `channel` until SIGTERM/SIGINT (main thread) or a byte on stop_fd. Returns 0.

    ready_fd: written with ``READY <path>\\n`` and closed once the socket listens.
    Raises TransportError (one line) if the hub cannot start.
    """
    hub = Hub(channel, verbose=verbose)
    main_thread = threading.current_thread() is threading.main_thread()
    old = {}
    if main_thread:
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, _raise_stop)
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
        if main_thread:
            for sig, handler in old.items():
                signal.signal(sig, handler)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`hil bus CHANNEL`: run a local bus hub in the foreground until Ctrl-C / SIGTERM."""
    p = argparse.ArgumentParser(prog="hil bus", description="run the local CAN bus hub of a channel")
    p.add_argument("channel", nargs="?", default="hil0", help="channel name (default hil0)")
    p.add_argument("--ready-fd", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="store_true", help="log nodes joining and leaving")
    a = p.parse_args(argv)
    try:
        if a.ready_fd is None and sys.stderr.isatty():
            print(f"hil bus: hub on channel '{a.channel}' at {socket_path(a.channel)} (Ctrl-C to stop)",
                  file=sys.stderr)
        return run_hub(a.channel, a.ready_fd, verbose=a.verbose)
    except TransportError as e:
        print(f"hil bus: error: {e}", file=sys.stderr)
        return 1


class HubProcess:
    """A hub in a subprocess: ``start()`` returns once it listens (explicit READY handshake), ``stop()``
    sends SIGTERM and waits; usable as a context manager."""

    def __init__(self, channel: str = "hil0", *, start_timeout: float = _START_TIMEOUT_S, verbose: bool = False,
                 python: str = sys.executable) -> None:
        self.channel = check_channel(channel)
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
        pkg_root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        cmd = [self.python, "-m", "hil.transports.hub", self.channel, "--ready-fd", str(w)]
        if self.verbose:
            cmd.append("-v")
        try:
            self.proc = subprocess.Popen(cmd, pass_fds=(w,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=err, env=env, start_new_session=True)
        finally:
            os.close(w)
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


if __name__ == "__main__":
    raise SystemExit(main())
