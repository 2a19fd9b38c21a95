"""What both bus nodes share: the layout and bus of a config, node start-up, the log file names,
and the bookkeeping of frames a node ignored."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

from ..config import RunConfig
from ..errors import HilError
from ..protocol.codec import (
    COB_HEARTBEAT_BASE,
    MASTER_NODE_ID,  # noqa: F401 - the firmware's own node id (heartbeat 0x77F), re-exported
)
from ..protocol.from_config import layout_of  # noqa: F401 - the nodes' layout rule, re-exported

PLANT_LOG = "plant.log.npz"
FIRMWARE_LOG = "firmware.log.npz"

RX_DROPPED = "rx_dropped"  # Anomalies key: frames this node's receive queue lost (the local bus counts them)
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

    def counts(self, bus=None) -> dict[str, int]:
        """The counts, with the receive-queue drops of `bus` where it counts them."""
        out = dict(self._counts)
        dropped = int(getattr(bus, "rx_dropped", 0) or 0)
        if dropped:
            out[RX_DROPPED] = dropped
        return out

    def arrays(self) -> dict:
        """The kept events as the logs' arrays (`event_t_ns`, `event_kind`, `event_cob_id`)."""
        import numpy as np

        return {"event_t_ns": np.asarray([e[0] for e in self.events], dtype=np.int64),
                "event_kind": np.asarray([e[1] for e in self.events], dtype=np.str_),
                "event_cob_id": np.asarray([e[2] for e in self.events], dtype=np.int64)}  # fmt: skip

    def __bool__(self) -> bool:
        return bool(self._counts)


RUN_ID_ENV = "HIL_RUN_ID"  # set by `hil run` for its children: the local bus hub lists each node's run


def open_bus(transport: str, channel: str, cfg: RunConfig, fd: bool, *, name: str | None = None, **extra):
    """The node's bus; on the local bus it says who it is (name, this run's id) and gets its own receive
    queue (transports that have none ignore these)."""
    from ..transports import TransportError
    from ..transports.select import open_bus as _open

    ident = {"name": name, "run_id": os.environ.get(RUN_ID_ENV)} if name else {}
    try:
        return _open(transport, channel, fd=fd, **cfg.bus.options, **ident, **extra)
    except TransportError as e:
        raise HilError(str(e)) from None


def send_all(bus, msgs) -> None:
    """Send frames that leave together, in order: as one burst where the bus takes them at once (the local
    bus: one send, one hub wake-up, one read per receiver), else one by one (python-can's standard API)."""
    burst = getattr(bus, "send_burst", None)
    if burst is not None:
        burst(msgs)
        return
    for m in msgs:
        bus.send(m)


def direct_option(mode: str, cfg: RunConfig) -> dict[str, bool]:
    """The control nodes' delivery on the local bus: direct (sender -> receiver, one hop) in real time, the
    hub's total order in lockstep (where the wall clock does not matter) and on the wire-accurate bus (the
    hub delivers every frame at its modelled end of frame); `bus.options.direct` overrides."""
    return {} if "direct" in cfg.bus.options else {"direct": mode == "realtime" and not cfg.bus.wire_accurate}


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
    bus = open_bus(transport, channel, cfg, fd=cfg.bus.fd, name=role, **direct_option(mode, cfg))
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
    if mode == "lockstep":
        lockstep_setup()
        return []
    if mode != "realtime":
        return []
    from . import rt

    # cpu_latency_us=0: keep idle CPUs out of deep halt; waking a halted vCPU costs 20-65 us here
    return list(rt.configure(cpu=cpu, fifo_priority=fifo, cpu_latency_us=0).warnings)


def lockstep_setup() -> None:
    """Lockstep: keep idle CPUs out of deep halt for the node's life where permitted (root), silently
    otherwise. A lockstep tick is a chain of process wake-ups (firmware -> hub -> plant -> hub -> firmware)
    with the CPUs idle in between, and on a VM waking a halted vCPU costs 20-65 us each time (the real-time
    nodes hold the same request). Wall-clock speed only: what the run computes does not change."""
    from . import rt

    try:
        rt.hold_cpu_latency(0)
    except OSError:
        pass


# --- the CiA 402 drives of a run (hil.drive: per joint, or one multi-axis drive), the master's side ---------


#: EMCY codes with which a drive enters FAULT (hil.drive): the master stops the run on them; other EMCYs
#: (0x8210 / 0x8220: a PDO of the wrong length, ignored by the drive) are counted as bus anomalies
FAULT_EMCY = {0x8100: "SYNC watchdog", 0x8130: "heartbeat of the master lost", 0x8250: "RPDO timeout"}


def has_drives(cfg: RunConfig) -> bool:
    """The plant runs emulated CiA 402 drives (`hil.drive.DriveSet`): one per joint in the cia402 layout,
    one multi-axis drive in the packed / fd layouts where one can carry them (`hil.drive.can_emulate`:
    at most 8 axes, PDOs on node 1, fields of <= 32 bits); other layouts keep the plain PDO exchange."""
    if cfg.bus.layout == "cia402":
        return True
    from ..drive import can_emulate

    return can_emulate(layout_of(cfg))


def drive_values(cfg: RunConfig) -> list[dict]:
    """Per joint, the object values that describe the plant boundary (rated torque, encoder resolution,
    max torque = the actuator's range) to a master; see `hil.drive.scaling_values`."""
    from ..drive import scaling_values
    from ..protocol import Scaling

    d = cfg.drives
    scaling = Scaling(tuple(float(c) for c in d.counts_per_rev), tuple(r * d.torque_unit for r in d.rated_torque_nm))
    return [{**scaling_values(scaling, j), 0x6072: min(m, 0xFFFF)} for j, m in enumerate(d.max_torque_counts)]


# --- busy-polling reception inside the window where a frame is due (real time only) --------------------
# A sleeping receiver's wake-up costs 50-150 us on these VMs (vCPU wake-up, a non-preemptible kernel
# finishing another task's system call first); a SCHED_FIFO receiver that polls its socket instead sees a
# frame a few us after it was sent. Polling only inside the window where a frame is due keeps the CPU
# cost to a fraction of the period (and far from RT throttling); outside it, and without SCHED_FIFO/RR
# (where spinning collapses under load), receivers block as before.
FEEDBACK_SPIN_NS = 300_000  # firmware: after its SYNC, poll this long for the TPDOs, then block
SYNC_SPIN_BEFORE_NS = 40_000  # plant: poll from this long before each SYNC is due ...
SYNC_SPIN_AFTER_NS = 450_000  # ... until the period's torque is applied, at most this long after it was due
#: real time: a node's log flush (in small steps, after its tick's actuation) stops this long before the
#: node must be ready for the next tick (the firmware: its ticker's spin; the plant: its polling window)
FLUSH_MARGIN_NS = 50_000


def spin_allowed() -> bool:
    """True under SCHED_FIFO / SCHED_RR on a machine with >= 2 CPUs (where polling neither starves the
    machine nor collapses under load)."""
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR) and (os.cpu_count() or 1) >= 2
    except (AttributeError, OSError):
        return False


def recv_window(recv, spin_until_ns: int, deadline_ns: int):
    """The next frame from recv (a bus's recv, or a node's receive path with its injected faults): polling
    (recv(0)) until spin_until_ns, then blocking until deadline_ns (CLOCK_MONOTONIC ns); None at the deadline."""
    import time

    now = time.monotonic_ns()
    while now < spin_until_ns and now < deadline_ns:
        msg = recv(0)
        if msg is not None:
            return msg
        now = time.monotonic_ns()
    left = deadline_ns - now
    return recv(left * 1e-9) if left > 0 else recv(0)


def plant_poll_ns(now_rel_ns: int, period_ns: int, start_mono: int, sync_rx, apply_mono) -> int:
    """Plant, real time: 0 if a frame is due now (poll), else how long until the next window opens.

    The window: from SYNC_SPIN_BEFORE_NS before each period boundary until the period's torque is applied,
    at most SYNC_SPIN_AFTER_NS past the boundary. sync_rx / apply_mono: the plant's monotonic logs of SYNC
    arrivals and torque applications (only their last entries are read)."""
    phase = now_rel_ns % period_ns
    if phase < period_ns - SYNC_SPIN_BEFORE_NS and phase <= SYNC_SPIN_AFTER_NS:
        window_start = start_mono + now_rel_ns - phase - SYNC_SPIN_BEFORE_NS
        if not sync_rx or sync_rx[-1] < window_start:
            return 0  # this period's SYNC has not come yet
        if not apply_mono or apply_mono[-1] < sync_rx[-1]:
            return 0  # SYNC seen, its torque not applied yet
    return sync_window_opens_ns(now_rel_ns, period_ns) - now_rel_ns


def sync_window_opens_ns(now_rel_ns: int, period_ns: int) -> int:
    """Plant, real time: the run time at which the polling window before the next SYNC opens
    (SYNC_SPIN_BEFORE_NS before the period boundary), or now if that window is open already."""
    phase = now_rel_ns % period_ns
    opens = period_ns - SYNC_SPIN_BEFORE_NS
    return now_rel_ns if phase >= opens else now_rel_ns - phase + opens
