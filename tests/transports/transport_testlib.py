"""Helpers of the transport tests (a module of its own: `from conftest import ...` depends on which
conftest pytest imported first)."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

BUSNODE = Path(__file__).with_name("busnode.py")


class LineReader:
    """Lines from a subprocess pipe with a hang guard (select on the raw fd, own buffer: no stdio read-ahead)."""

    def __init__(self, stream) -> None:
        self.fd = stream if isinstance(stream, int) else stream.fileno()
        self.buf = b""

    def line(self, timeout: float) -> str:
        """The next line, or '' at EOF or if none came within `timeout` (a hang guard, not a measure)."""
        deadline = time.monotonic() + timeout
        while b"\n" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.fd], [], [], left)[0]:
                return ""
            chunk = os.read(self.fd, 65536)
            if not chunk:
                return ""
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return line.decode() + "\n"


class Nodes:
    """busnode.py processes started together: all READY, then GO to all, then their JSON results."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, str(BUSNODE), *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        return p

    def go(self, guard_s: float = 120.0) -> list[dict]:
        for p in self.procs:
            line = LineReader(p.stdout).line(guard_s)
            assert line.strip() == "READY", f"node did not start: {line!r} {p.stderr.read() if p.poll() is not None else ''}"
        for p in self.procs:
            p.stdin.write("GO\n")
            p.stdin.flush()
        results = []
        for p in self.procs:
            try:
                out, err = p.communicate(timeout=guard_s)
            except subprocess.TimeoutExpired:
                self.kill()
                pytest.fail("a node process hung (deadlock?)")
            assert p.returncode == 0, err
            results.append(json.loads(out.strip().splitlines()[-1]))
        return results

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def numbered_frame(i: int, arb: int = 0x181) -> can.Message:
    """Frame number i on id arb (its counter in the first 4 data bytes, the id in the last 4)."""
    return can.Message(arbitration_id=arb, is_extended_id=False, data=i.to_bytes(4, "little") + arb.to_bytes(4, "little"))


def counter_of(m: can.Message) -> int:
    return int.from_bytes(m.data[:4], "little")


def recv_n(bus, n: int) -> list[can.Message]:
    """n frames from bus (30 s bound each: a hang guard, not a timing check)."""
    out = []
    for _ in range(n):
        m = bus.recv(30)
        assert m is not None, f"got {len(out)} of {n} frames"
        out.append(m)
    return out
