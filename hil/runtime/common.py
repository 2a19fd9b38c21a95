"""What both bus nodes share: the layout and bus of a config, node start-up, the log file names,
and the bookkeeping of frames a node ignored."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

from ..config import RunConfig
from ..errors import HilError
from ..protocol.codec import COB_HEARTBEAT_BASE
from ..protocol.from_config import layout_of  # noqa: F401 - the nodes' layout rule, re-exported

PLANT_LOG = "plant.log.npz"
FIRMWARE_LOG = "firmware.log.npz"

MAX_ANOMALY_EVENTS = 200  # the first ones are kept with their time; every one is counted


def heartbeat_id(node: int) -> int:
    return COB_HEARTBEAT_BASE + node


class Anomalies:
    """Frames a node ignored, counted by kind ("wrong_length", "unknown_id", "duplicate_pdo", ...);
    the first MAX_ANOMALY_EVENTS with their schedule time and id, for the trace's events."""

    __slots__ = ("_counts", "events")

    def __init__(self) -> None:
        self._counts: Counter[str] = Counter()
        self.events: list[tuple[int, str, int]] = []

    def add(self, kind: str, cob_id: int, t_ns: int) -> None:
        self._counts[kind] += 1
        if len(self.events) < MAX_ANOMALY_EVENTS:
            self.events.append((t_ns, kind, cob_id))

    def counts(self) -> dict[str, int]:
        return dict(self._counts)

    def arrays(self) -> dict:
        """The kept events as the logs' arrays (`event_t_ns`, `event_kind`, `event_cob_id`)."""
        import numpy as np

        return {"event_t_ns": np.asarray([e[0] for e in self.events], dtype=np.int64),
                "event_kind": np.asarray([e[1] for e in self.events], dtype=np.str_),
                "event_cob_id": np.asarray([e[2] for e in self.events], dtype=np.int64)}  # fmt: skip

    def __bool__(self) -> bool:
        return bool(self._counts)


def open_bus(transport: str, channel: str, cfg: RunConfig, fd: bool, **extra):
    from ..transports import TransportError
    from ..transports.select import open_bus as _open

    try:
        return _open(transport, channel, fd=fd, **cfg.bus.options, **extra)
    except TransportError as e:
        raise HilError(str(e)) from None


def start_node(role: str, cfg: RunConfig, transport: str, channel: str, mode: str, out: Path, make,
               ready_fd: int | None, cpu: int | None, fifo: int | None, on_signal):  # fmt: skip
    """Open the bus, build the node, then (real time) the RT set-up, signals and the ready byte.

    The RT set-up comes after the node is built: its design computation must not run under
    SCHED_FIFO on one pinned CPU (BLAS worker threads spin-waiting at RT priority there starve each
    other until RT throttling). Warnings (no SCHED_FIFO permission, ...) go to stderr, one line each.
    """
    import signal
    import sys

    out.mkdir(parents=True, exist_ok=True)
    bus = open_bus(transport, channel, cfg, fd=cfg.bus.fd)
    try:
        node = make(bus)
        for w in realtime_setup(mode, cpu, fifo):
            print(f"hil {role}: warning: {w}", file=sys.stderr, flush=True)
    except BaseException:
        bus.shutdown()
        raise
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda signum, frame: on_signal(node))
    if ready_fd is not None:
        os.write(ready_fd, b"R")
        os.close(ready_fd)
    return node, bus


def realtime_setup(mode: str, cpu: int | None, fifo: int | None) -> list[str]:
    if mode != "realtime":
        return []
    from . import rt

    # cpu_latency_us=0: keep idle CPUs out of deep halt; waking a halted vCPU costs 20-65 us here
    return list(rt.configure(cpu=cpu, fifo_priority=fifo, cpu_latency_us=0).warnings)
