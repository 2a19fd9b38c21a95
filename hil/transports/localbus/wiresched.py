"""The wire-accurate local bus: the hub runs the CAN wire model online and delivers each frame at its
modelled end of frame.

    sched = WireScheduler(bitrate=1_000_000, data_bitrate=None)     # hub: Hub(channel, wire=sched)
    sched.submit(node_number, pkt)          # a FRAME packet read from a node, at clock() (its send instant)
    sched.next_ns()                         # when the next frame ends on the wire (None: nothing queued)
    for pkt, src, t_eof in sched.due():     # frames whose end of frame has come, in wire order
        ... fan the packet out ...
    sched.stats()                           # bus load, queueing delay and hub lateness (summary.json)

The model is `hil.timing.canbus.CanBusModel` (exact bit lengths with stuffing, CAN FD phases at their two
rates, arbitration by identifier whenever the bus goes idle, one transmit queue per sending node,
"fifo" by default), fed with real CLOCK_MONOTONIC nanoseconds: a frame enters its sender's queue at the
instant the hub reads it (the send instant as far as the hub can know it: the socket hop from the sender
is in it, ~10-100 us on a loaded host), arbitrates when the bus is idle, and is handed to every receiver
no earlier than its end of EOF. The hub sleeps until shortly before that instant and spins to it
(`Hub.serve`); a frame read meanwhile joins the next arbitration. Frames are delivered in wire order:
the hub's total order (``seq``) is the order of the ends of frame.

`clock` is injectable so the scheduler can be driven by a virtual clock (the tests compare it with the
offline model on the same send instants: same order, same instants). What the hub cannot model: error
frames (delivered at once, counted as `unmodelled`), and two nodes starting frames with the same
arbitration field at one instant (a bit error on a real bus): here the earlier submission wins (counted
as `arbitration_ties`).
"""

from __future__ import annotations

import time
from array import array
from collections.abc import Callable, Hashable
from typing import Any

import can
import numpy as np

from ...errors import HilError
from ...timing.canbus import CanBusModel, frame_times_ns
from . import wire

#: the hub sleeps until `spin_ns` before a frame's end of frame, then spins; spin_ns starts here and follows
#: twice the mean wake-up delay of the hub's sleeps (select() wakes ~20 us late for a SCHED_FIFO hub on the
#: loaded development VM, ~70 us for SCHED_OTHER: the 50 us timer slack), within [SPIN_MIN_NS, SPIN_MAX_NS]
SPIN_NS = 50_000
SPIN_MIN_NS, SPIN_MAX_NS = 10_000, 500_000
LOAD_WINDOW_NS = 100_000_000  # the peak load is taken over windows this long (the whole-life load includes bring-up)
#: per-frame samples kept for the percentiles (8 bytes each, four series: 32 MiB at most); a 1 Mbit/s bus
#: carries ~8000 frames/s, so a run longer than ~2 min has percentiles of its first 2^20 frames
#: (`stats()["sampled_frames"]`); the frame count, the load and the backlog cover every frame
_STATS_CAP = 1 << 20


class _OnlineBus(CanBusModel):
    """The offline model, except that an arbitration tie (same arbitration field from two nodes at one
    instant) goes to the earlier submission instead of raising: a real-time hub must not stop."""

    ties = 0
    _last_tie: tuple[int, int] | None = None

    def _winner(self, t: int) -> tuple[Hashable, int]:
        try:
            return super()._winner(t)
        except HilError:
            offers = []
            for node, q in self._queues.items():
                i = self._offer(q, t)
                if i is not None:
                    offers.append((q[i].key, q[i].seq, node, i))
            offers.sort(key=lambda o: (o[0], o[1]))
            tie = (t, offers[0][1])
            if tie != self._last_tie:  # next_delivery_ns and run_until both ask about the same arbitration
                self._last_tie = tie
                self.ties += 1
            return offers[0][2], offers[0][3]


def message_of(pkt: bytes) -> can.Message:
    """The can.Message of a node -> hub FRAME packet (what the wire model measures)."""
    _kind, arb, flags, dlc, data, _seq, _aux = wire.unpack_frame(pkt)
    return can.Message(arbitration_id=arb, is_extended_id=bool(flags & wire.F_EXT), is_fd=bool(flags & wire.F_FD),
                       bitrate_switch=bool(flags & wire.F_BRS), error_state_indicator=bool(flags & wire.F_ESI),
                       is_remote_frame=bool(flags & wire.F_RTR), is_error_frame=bool(flags & wire.F_ERR),
                       dlc=dlc, data=data, check=False)  # fmt: skip


class WireScheduler:
    """The CAN wire model run online on a clock (default CLOCK_MONOTONIC ns). See the module docstring."""

    def __init__(self, bitrate: int = 1_000_000, data_bitrate: int | None = None, *, queue: str = "fifo",
                 clock: Callable[[], int] = time.monotonic_ns) -> None:  # fmt: skip
        self.model = _OnlineBus(bitrate, data_bitrate, queue=queue)
        self.clock = clock
        self.spin_ns = SPIN_NS
        self._wake_mean = SPIN_NS / 2
        self._payload: dict[int, tuple[bytes, Any, int]] = {}  # id(model's snapshot) -> (pkt, src, submit_ns)
        self.first_ns: int | None = None
        self.last_end_ns = 0
        self.busy_ns = 0  # SOF .. end of IFS of every frame delivered
        self.frames = 0
        self.unmodelled = 0
        self.max_backlog = 0  # frames submitted and not yet delivered, at most
        self._window: dict[int, int] = {}  # busy ns per LOAD_WINDOW_NS of the clock (by start of frame)
        self._total: dict[int, int] = {}  # id(model's snapshot) -> SOF .. end of IFS
        self._durations: dict[tuple[int, int], int] = {}  # (nominal bits, data-phase bits) -> SOF .. end of IFS
        self._queue_ns = array("q")  # per frame: submit -> SOF (waiting for the bus: queueing delay)
        self._wire_ns = array("q")  # per frame: submit -> end of frame (queueing + transmission)
        self._late_ns = array("q")  # per frame: hub delivery instant - modelled end of frame
        self._per_id: dict[int, array] = {}  # arbitration id -> queueing delays

    def describe(self) -> dict[str, Any]:
        return {"bitrate": self.model.bitrate, "data_bitrate": self.model.data_bitrate, "queue": self.model.queue}

    # --- input

    def submit(self, src: Any, pkt: bytes, t_ns: int | None = None) -> bool:
        """Queue a FRAME packet from node `src` at t_ns (default: now). False if the model cannot carry it
        (an error frame, a malformed frame): the caller delivers it at once."""
        t = self.clock() if t_ns is None else t_ns
        try:
            msg = message_of(pkt)
            # the model may already be run a little ahead (to the end of the frame on the wire, which nothing
            # can preempt): a frame read meanwhile is queued there, the same arbitration as on a bus
            fb = self.model.submit(max(t, self.model.now_ns), src, msg)
        except (HilError, ValueError, TypeError, wire.WireError):
            self.unmodelled += 1
            return False
        if self.first_ns is None:
            self.first_ns = t
        key = id(self.model.last_submitted)
        self._payload[key] = (pkt, src, t)
        k = (fb.arbitration_bits, fb.data_phase_bits)
        total = self._durations.get(k)
        if total is None:
            total = self._durations[k] = frame_times_ns(fb, self.model.bitrate, self.model.data_bitrate)[1]
        self._total[key] = total
        backlog = len(self._payload)
        if backlog > self.max_backlog:
            self.max_backlog = backlog
        return True

    # --- the bus

    def next_ns(self) -> int | None:
        """The modelled end of frame of the next frame to complete if nothing else is submitted."""
        return self.model.next_delivery_ns() if self._payload else None

    def due(self, now_ns: int | None = None) -> list[tuple[bytes, Any, int]]:
        """(packet, sender, modelled end of frame) of every frame completed on the wire by now, in wire order."""
        now = self.clock() if now_ns is None else now_ns
        now = max(now, self.model.now_ns)
        out = []
        for d in self.model.run_until(now):
            pkt, src, t_submit = self._payload.pop(id(d.msg))
            out.append((pkt, src, d.delivery_ns))
            self.frames += 1
            total = self._total.pop(id(d.msg))
            self.busy_ns += total
            b = d.start_ns // LOAD_WINDOW_NS
            self._window[b] = self._window.get(b, 0) + total
            self.last_end_ns = max(self.last_end_ns, d.start_ns + total)
            self._record(d.msg.arbitration_id, t_submit, d.start_ns, d.delivery_ns)
        if out:
            self.model.forget_until(now)  # bounded memory: the model keeps only what is still on the wire
        return out

    def _record(self, ident: int, t_submit: int, t_sof: int, t_eof: int) -> None:
        if len(self._queue_ns) < _STATS_CAP:
            self._queue_ns.append(t_sof - t_submit)
            self._wire_ns.append(t_eof - t_submit)
            q = self._per_id.get(ident)
            if q is None:
                q = self._per_id[ident] = array("q")
            q.append(t_sof - t_submit)

    def overslept(self, late_ns: int) -> None:
        """A sleep of the hub ended late_ns after its target: adapt the spin window (2 x the running mean)."""
        self._wake_mean += (max(0, late_ns) - self._wake_mean) / 32
        self.spin_ns = int(min(SPIN_MAX_NS, max(SPIN_MIN_NS, 2 * self._wake_mean)))

    def delivered_at(self, t_eof: int, t_hub: int) -> None:
        """The hub handed a frame with modelled end of frame t_eof to its receivers at t_hub."""
        if len(self._late_ns) < _STATS_CAP:
            self._late_ns.append(t_hub - t_eof)

    # --- output

    def stats(self) -> dict[str, Any]:
        """Bus load over the frames delivered so far, per-frame queueing delay (submit -> start of frame,
        overall and per identifier), submit -> end of frame, and how late the hub delivered."""
        span = self.last_end_ns - self.first_ns if self.first_ns is not None else 0
        return {
            **self.describe(),
            "frames": self.frames,
            "sampled_frames": len(self._queue_ns),
            "busy_ns": self.busy_ns,
            "bus_load_percent": 100.0 * self.busy_ns / span if span > 0 else None,
            "bus_load_percent_peak_100ms": 100.0 * max(self._window.values()) / LOAD_WINDOW_NS if self._window else None,
            "queueing_delay_us": _pct(self._queue_ns),
            "submit_to_end_of_frame_us": _pct(self._wire_ns),
            "hub_delivery_late_us": _pct(self._late_ns),
            "queueing_delay_us_per_id": {f"0x{i:03X}": _pct(v) for i, v in sorted(self._per_id.items())},
            "max_backlog_frames": self.max_backlog,
            "spin_window_us": self.spin_ns / 1e3,
            "queued_at_end": len(self._payload),
            "arbitration_ties": self.model.ties,
            "unmodelled_frames": self.unmodelled,
            "note": ("wire-accurate local bus: each frame enters its sender's transmit queue when the hub reads it, "
                     "arbitrates by identifier when the bus is idle, and is delivered at its modelled end of frame "
                     "(hil.timing.canbus); queueing delay = submit -> start of frame"),  # fmt: skip
        }


def _pct(v) -> dict[str, Any]:
    if not len(v):
        return {"count": 0}
    a = np.asarray(v, dtype=float) / 1e3
    return {"count": int(a.size), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}  # fmt: skip
