"""The firmware process (`hil firmware CONFIG`): SYNC producer and the sampled controller.

Per lower-loop tick k (fixed phase order read -> update -> write):
  lockstep:  TIME(t_k) + SYNC -> wait for every TPDO -> upper loop (shared ticks) + lower loop ->
             TIME(t_k + computation delay) + RPDOs. The firmware is the time master; nothing waits
             on a wall clock, so the run is deterministic and equals `hil simulate`.
  realtime:  wake at the absolute deadline start + k T (sleep, then spin), SYNC -> wait for the
             TPDOs until a timeout -> update -> RPDOs. Late wake-ups that miss whole periods skip
             them (counted as overruns, never replayed).
Before the first tick the firmware waits for every drive's heartbeat (an explicit handshake: a
slow-starting plant must not miss the first SYNC). At the end it sends NMT stop.
"""

from __future__ import annotations

import time
from array import array
from pathlib import Path

import can

from .. import compose
from ..config import RunConfig
from ..errors import HilError
from ..protocol.layout import Collector
from . import common


class FirmwareNode:
    def __init__(self, cfg: RunConfig, bus: can.BusABC, mode: str, out: Path) -> None:
        self.cfg = cfg
        self.bus = bus
        self.mode = mode
        self.out = out
        self.layout = common.layout_of(cfg)
        self.design = compose.design_of(cfg)
        self.core = compose.firmware_of(cfg, self.design)
        self.fb = Collector(self.layout, "feedback")
        self.fb_ids = {f.cob_id for f in self.layout.feedback_frames}
        self.stop_requested = False
        n = compose.ticks(cfg)
        self.n_ticks = n
        self.sync_tx = array("q")  # monotonic ns at SYNC send, per executed tick
        self.tick_k = array("q")
        self.lateness = array("q")
        self.compute_lower = array("q")
        self.compute_upper = array("q")
        self.computed_k = array("q")  # ticks whose update ran (a real-time tick may miss its feedback)
        self.missed_feedback = 0
        # TPDOs owed by the plant, per frame: one of each per SYNC sent. After a feedback timeout the
        # late frames of that SYNC still arrive (lossless bus) and must be dropped, or later samples
        # would mix in measurements of the period before (TPDOs carry no SYNC counter). Counted per
        # frame, not per set: a timeout can fall between two frames of one set.
        self.owed = dict.fromkeys(self.fb_ids, 0)
        self.stale_feedback = 0  # frames dropped
        self.overruns = 0
        self.foreign_frames = 0

    def wait_for_drives(self, timeout_s: float) -> None:
        want = {0x700 + node for node in self.layout.nodes}
        seen: set[int] = set()
        deadline = time.monotonic() + timeout_s
        while seen != want:
            left = deadline - time.monotonic()
            if left <= 0 or self.stop_requested:
                missing = ", ".join(f"0x{c:03X}" for c in sorted(want - seen))
                raise HilError(f"no heartbeat from the plant's drives ({missing}) within {timeout_s:g} s: is `hil plant` running on this bus?")
            msg = self.bus.recv(min(left, 0.5))
            if msg is not None and msg.arbitration_id in want:
                seen.add(msg.arbitration_id)

    def _collect(self, timeout_ns: int | None) -> bool:
        """Read frames until the TPDO set is complete; False on timeout (real time only)."""
        fb = self.fb
        fb.reset()
        ids = self.fb_ids
        recv = self.bus.recv
        end = None if timeout_ns is None else time.monotonic_ns() + timeout_ns
        while True:
            if end is None:
                msg = recv(1.0)
                if msg is None:
                    if self.stop_requested:
                        return False
                    continue
            else:
                left = end - time.monotonic_ns()
                if left <= 0:
                    return False
                msg = recv(left * 1e-9)
                if msg is None:
                    return False
            cid = msg.arbitration_id
            if cid in ids and not msg.is_extended_id:
                owed = self.owed[cid] - 1
                self.owed[cid] = owed
                if owed > 0:  # the late answer to an earlier SYNC
                    self.stale_feedback += 1
                    continue
                if fb.add(msg):
                    return True
            else:
                self.foreign_frames += 1

    def _owe(self) -> None:
        for cid in self.owed:
            self.owed[cid] += 1

    def _send(self, msgs) -> None:
        for m in msgs:
            self.bus.send(m)

    def _update(self, k: int, t: int) -> list[int]:
        """Upper loop (on the ticks it shares) then lower loop, each timed."""
        core = self.core
        c0 = time.perf_counter_ns()
        if k % core.ratio == 0:
            core.update_upper(k, t, self.fb.pos, self.fb.vel)
            c1 = time.perf_counter_ns()
            self.compute_upper.append(c1 - c0)
            c0 = c1
        cmd = core.update_lower(k, t, self.fb.pos, self.fb.vel)
        self.compute_lower.append(time.perf_counter_ns() - c0)
        self.computed_k.append(k)
        return cmd

    def run_lockstep(self) -> None:
        lay, T, d = self.layout, self.cfg.lower_period_ns, self.cfg.computation_delay_ns
        for k in range(self.n_ticks):
            if self.stop_requested:
                break
            t = k * T
            self.bus.send(lay.encode_time(t))
            self.sync_tx.append(time.monotonic_ns())
            self.tick_k.append(k)
            self.bus.send(lay.encode_sync(k & 0xFF))
            self._owe()
            if not self._collect(None):
                break
            cmd = self._update(k, t)
            self.bus.send(lay.encode_time(t + d))
            self._send(lay.encode_command(cmd))

    def run_realtime(self, spin_ns: int, timeout_fraction: float) -> None:
        from ..clock import RealtimeTicker

        lay, T = self.layout, self.cfg.lower_period_ns
        start = time.monotonic_ns() + 20 * T  # time for the TIME frame to reach the plant
        self.bus.send(lay.encode_time(start))  # real time: the shared CLOCK_MONOTONIC origin
        ticker = RealtimeTicker(T, start, spin_ns=spin_ns)
        timeout = int(T * timeout_fraction)
        while not self.stop_requested:
            k, deadline, woke, skipped = _next(ticker)
            if k >= self.n_ticks:
                break
            self.overruns += skipped
            self.tick_k.append(k)
            self.lateness.append(woke - deadline)
            t = k * T
            self.sync_tx.append(time.monotonic_ns())
            self.bus.send(lay.encode_sync(k & 0xFF))
            self._owe()
            if not self._collect(timeout):
                self.missed_feedback += 1
                continue
            cmd = self._update(k, t)
            self._send(lay.encode_command(cmd))

    def run(self, handshake_s: float = 60.0) -> None:
        """Handshake, the run in this node's mode, then NMT stop."""
        self.wait_for_drives(handshake_s)
        if self.mode == "lockstep":
            self.run_lockstep()
        else:
            r = self.cfg.raw["run"]
            self.run_realtime(int(r["spin_us"] * 1000), r["feedback_timeout_fraction"])
        self.stop_plant()

    def stop_plant(self) -> None:
        self.bus.send(can.Message(arbitration_id=common.NMT_COB, data=[common.NMT_STOP, 0], is_extended_id=False))

    def save(self) -> None:
        c = self.core
        common.save(
            self.out / "firmware.pkl",
            {
                "log_t": c.log_t, "log_pos": c.log_pos, "log_vel": c.log_vel, "log_cmd": c.log_cmd,
                "log_telemetry": c.log_telemetry, "sync_tx_mono": list(self.sync_tx), "tick_k": list(self.tick_k),
                "lateness_ns": list(self.lateness), "compute_lower_ns": list(self.compute_lower),
                "compute_upper_ns": list(self.compute_upper), "computed_k": list(self.computed_k), "missed_feedback": self.missed_feedback, "stale_feedback": self.stale_feedback,
                "overruns": self.overruns, "foreign_frames": self.foreign_frames, "ticks_planned": self.n_ticks,
            },
        )  # fmt: skip


def _next(ticker) -> tuple[int, int, int, int]:
    k, deadline, woke = ticker.next()
    return k, deadline, woke, ticker.last_skipped


def main(cfg: RunConfig, transport: str, channel: str, mode: str, out: Path, ready_fd: int | None,
         cpu: int | None = None, fifo: int | None = None, handshake_s: float = 60.0) -> int:  # fmt: skip
    def stop(node):
        node.stop_requested = True

    node, bus = common.start_node("firmware", cfg, transport, channel, mode, out,
                                  lambda bus: FirmwareNode(cfg, bus, mode, out), ready_fd, cpu, fifo, stop)  # fmt: skip
    try:
        node.run(handshake_s)
    finally:
        node.save()
        bus.shutdown()
    return 0
