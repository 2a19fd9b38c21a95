"""What both bus nodes derive from the config: the frame layout, the bus, and run-file locations."""

from __future__ import annotations

import math
import os
import pickle
from pathlib import Path
from typing import Any

from ..config import RunConfig
from ..errors import HilError
from ..protocol.layout import Layout, pick_widths

NMT_COB = 0x000
NMT_START = 0x01
NMT_STOP = 0x02
NMT_STATE_OPERATIONAL = 0x05
NMT_STATE_STOPPED = 0x04


def max_counts(cfg: RunConfig) -> tuple[int, int, int]:
    """Largest |counts| a run can put on the bus: position over twice the joint range (a tracking error
    beyond the limits still has to be representable), velocity with a 4x margin over dtheta_max."""
    th = cfg.per_joint("arm.limits.theta_max")
    dth = cfg.per_joint("arm.limits.dtheta_max")
    pos = max(math.ceil(2.0 * t * c / (2 * math.pi)) + 1 for t, c in zip(th, cfg.counts_per_rev))
    vel = max(math.ceil(4.0 * v * c / (2 * math.pi)) + 1 for v, c in zip(dth, cfg.counts_per_rev))
    return pos, vel, max(cfg.max_torque_counts)


def layout_of(cfg: RunConfig, reuse: bool = False) -> Layout:
    name = cfg.bus["layout"]
    widths = pick_widths(*max_counts(cfg), layout=name)
    return Layout.build(cfg.n, name, reuse=reuse, **widths)


def channel_of(cfg: RunConfig, transport: str) -> str:
    if cfg.bus["channel"]:
        return cfg.bus["channel"]
    from ..transports import DEFAULT_LOCAL_CHANNEL, DEFAULT_VCAN_CHANNEL

    return DEFAULT_VCAN_CHANNEL if transport == "socketcan" else DEFAULT_LOCAL_CHANNEL


def open_bus(transport: str, channel: str, cfg: RunConfig, fd: bool):
    from ..transports import TransportError
    from ..transports.select import open_bus as _open

    try:
        return _open(transport, channel, fd=fd, **cfg.bus["options"])
    except TransportError as e:
        raise HilError(str(e)) from None


def save(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


def load(path: Path) -> Any:
    with path.open("rb") as f:
        return pickle.load(f)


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
    bus = open_bus(transport, channel, cfg, fd=cfg.bus["layout"] == "fd")
    try:
        node = make(bus)
        for w in realtime_setup(mode, cpu, fifo):
            print(f"hil {role}: warning: {w}", file=sys.stderr, flush=True)
    except BaseException:
        bus.shutdown()
        raise
    signal.signal(signal.SIGTERM, lambda signum, frame: on_signal(node))
    signal.signal(signal.SIGINT, lambda signum, frame: on_signal(node))
    if ready_fd is not None:
        os.write(ready_fd, b"R")
        os.close(ready_fd)
    return node, bus


def realtime_setup(mode: str, cpu: int | None, fifo: int | None) -> list[str]:
    if mode != "realtime":
        return []
    from .. import rt

    # cpu_latency_us=0: keep idle CPUs out of deep halt; waking a halted vCPU costs 20-65 us here
    return list(rt.configure(cpu=cpu, fifo_priority=fifo, cpu_latency_us=0).warnings)
