"""The firmware process (`hil firmware CONFIG`): SYNC producer and the sampled controller.

The tick is `hil.schedule`'s (SAMPLE -> COMPUTE -> RELEASE -> ACTUATE); this node does its part of it
over the bus. Only where time comes from differs between the two modes:
  lockstep:  a virtual ticker; TIME(t_k) + SYNC -> wait for every TPDO -> FirmwareCore.step ->
             TIME(release instant) + RPDOs (`LockstepFrames`). The firmware is the time master; nothing
             waits on a wall clock, so the run is deterministic and equals `hil simulate`. Every wait has
             a timeout (`run.lockstep_timeout_s`): a dead plant ends the run with one line, never a hang.
  realtime:  a monotonic ticker on absolute deadlines start + t_k (sleep, then spin), SYNC -> wait for
             the TPDOs until a timeout -> step -> RPDOs at the release instant. Late wake-ups that miss
             whole periods skip them (counted as overruns, never replayed).
Before the first tick the firmware waits for every drive's heartbeat (an explicit handshake: a
slow-starting plant must not miss the first SYNC). At the end it sends NMT stop.

Frames that do not belong (foreign ids, wrong lengths, extended ids on a PDO slot, a second answer
with one TPDO id in one SYNC period, NMT commands this firmware did not send) never crash the node:
they are ignored and counted by kind (`FirmwareLog.anomalies`), the first few also as events.
"""

from __future__ import annotations

import time
from array import array
from pathlib import Path

import can

from .. import compose
from ..config import RunConfig
from ..errors import HilError
from ..protocol.codec import COB_NMT, NMT_STOP
from ..protocol.layout import Collector
from ..results import FirmwareLog
from ..schedule import LockstepFrames, Schedule
from ..schemes import Design
from . import common

# real time: the start instant is this many periods after the TIME frame announcing it, so the frame
# reaches the plant (and the recorder) before the first SYNC
START_OFFSET_PERIODS = 20
POLL_S = 0.2  # longest blocking read while waiting on a flag


class FirmwareNode:
    def __init__(self, cfg: RunConfig, bus: can.BusABC, mode: str, out: Path, design: Design | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.mode = mode
        self.out = out
        self.layout = common.layout_of(cfg)
        self.schedule = Schedule.of(cfg)
        self.frames = LockstepFrames(self.schedule, self.layout)
        self.design = design if design is not None else compose.design_of(cfg)
        self.core = compose.firmware_of(cfg, self.design)
        self.fb = Collector(self.layout, "feedback")
        self.fb_ids = {f.cob_id: f.length for f in self.layout.feedback_frames}
        self.heartbeat_ids = {common.heartbeat_id(node) for node in self.layout.nodes}
        self.stop_requested = False
        self.n_ticks = self.schedule.n_ticks
        self.sync_tx = array("q")  # monotonic ns at SYNC send, per executed tick
        self.tick_k = array("q")
        self.lateness = array("q")
        self.compute_lower = array("q")
        self.compute_upper = array("q")
        self.computed_k = array("q")  # ticks whose update ran (a real-time tick may miss its feedback)
        self.missed_feedback = 0
        # TPDOs owed by the plant, per frame: one of each per SYNC sent. After a feedback timeout the
        # late frames of that SYNC still arrive and must be dropped, or later samples would mix in
        # measurements of the period before (TPDOs carry no SYNC counter). Counted per frame, not per
        # set: a timeout can fall between two frames of one set.
        self.owed = dict.fromkeys(self.fb_ids, 0)
        self.stale_feedback = 0  # frames dropped
        self.overruns = 0
        self.anomalies = common.Anomalies()
        self.t_bus = 0  # the schedule time of the current tick (anomaly events)
        # live: internals and timing to the recorder, the log's arrays to a spool as the run goes (flat memory)
        from ..recording.live import FIRMWARE_SPOOL, FirmwareStream, side_of

        self.stream = FirmwareStream(cfg, self, out / FIRMWARE_SPOOL, side_of("firmware"))

    def wait_for_drives(self, timeout_s: float) -> bool:
        """True once every drive's heartbeat was seen; False if stopped meanwhile (nothing to report)."""
        want = set(self.heartbeat_ids)
        seen: set[int] = set()
        deadline = time.monotonic() + timeout_s
        while seen != want:
            if self.stop_requested:
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                missing = ", ".join(f"0x{c:03X}" for c in sorted(want - seen))
                raise HilError(f"no heartbeat from the plant's drives ({missing}) within {timeout_s:g} s: is `hil plant` running on this bus?")
            msg = self.bus.recv(min(left, POLL_S))
            if msg is not None and msg.arbitration_id in want and not msg.is_extended_id:
                seen.add(msg.arbitration_id)
        return True

    def _collect(self, timeout_ns: int | None, lockstep_timeout_s: float | None = None) -> bool:
        """Read frames until the TPDO set is complete; False on timeout (real time) or stop request.
        Lockstep (timeout_ns None): HilError after lockstep_timeout_s without the set."""
        fb = self.fb
        fb.reset()
        ids = self.fb_ids
        recv = self.bus.recv
        end = None if timeout_ns is None else time.monotonic_ns() + timeout_ns
        give_up = None if lockstep_timeout_s is None else time.monotonic() + lockstep_timeout_s
        while True:
            if end is None:
                msg = recv(POLL_S)
                if msg is None:
                    if self.stop_requested:
                        return False
                    if give_up is not None and time.monotonic() > give_up:
                        raise HilError(f"lockstep: no complete TPDO set from the drives within {lockstep_timeout_s:g} s "
                                       f"(missing {', '.join(fb.missing())}): the plant stopped or died")  # fmt: skip
                    continue
            else:
                left = end - time.monotonic_ns()
                if left <= 0:
                    return False
                msg = recv(left * 1e-9)
                if msg is None:
                    return False
            cid = msg.arbitration_id
            length = ids.get(cid)
            if length is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                self._foreign(msg)
                continue
            if len(msg.data) != length:
                self.anomalies.add("wrong_length", cid, self.t_bus)
                continue
            owed = self.owed[cid] - 1
            if owed < 0:  # nobody asked for it: a second answer in this period (or a spoofed frame)
                self.owed[cid] = 0
                self.anomalies.add("duplicate_pdo", cid, self.t_bus)
                continue
            self.owed[cid] = owed
            if owed > 0:  # the late answer to an earlier SYNC
                self.stale_feedback += 1
                continue
            if fb.add(msg):
                return True

    def _foreign(self, msg: can.Message) -> None:
        cid = msg.arbitration_id
        if msg.is_error_frame:
            kind = "error_frame"
        elif msg.is_extended_id:
            kind = "extended_id"
        elif cid == COB_NMT:
            kind = "foreign_nmt"  # CAN has no sender address: the drives obey it; we can only report it
        elif cid in self.heartbeat_ids:
            return  # the drives' own heartbeats
        else:
            kind = "unknown_id"
        self.anomalies.add(kind, cid, self.t_bus)

    def _owe(self) -> None:
        for cid in self.owed:
            self.owed[cid] += 1

    def _send(self, msgs) -> None:
        for m in msgs:
            self.bus.send(m)

    def _step(self, k: int, t: int) -> list[int]:
        cmd, timing = self.core.step(k, t, self.fb.pos, self.fb.vel)
        if timing.upper_ns is not None:
            self.compute_upper.append(timing.upper_ns)
        self.compute_lower.append(timing.lower_ns)
        self.computed_k.append(k)
        return cmd

    def run_lockstep(self, timeout_s: float) -> None:
        from .clock import VirtualTicker

        s = self.schedule
        ticker = VirtualTicker(s.period_ns, policy=lambda k, nominal: s.sample_instant(k))
        for _ in range(self.n_ticks):
            if self.stop_requested:
                break
            k, t, _woke = ticker.next()
            self.t_bus = t
            _t, msgs = self.frames.sync(k)
            self.bus.send(msgs[0])  # TIME(t_k)
            self.sync_tx.append(time.monotonic_ns())
            self.tick_k.append(k)
            self.bus.send(msgs[1])  # SYNC
            self._owe()
            if not self._collect(None, timeout_s):
                break
            cmd = self._step(k, t)
            _t_release, msgs = self.frames.release(k, cmd)
            self._send(msgs)
            self.stream.maybe_flush(t)

    def run_realtime(self, spin_ns: int, timeout_fraction: float) -> None:
        from .clock import RealtimeTicker

        s, lay = self.schedule, self.layout
        start = time.monotonic_ns() + START_OFFSET_PERIODS * s.period_ns
        self.bus.send(lay.encode_time(start))  # real time: the shared CLOCK_MONOTONIC origin
        ticker = RealtimeTicker(s.period_ns, start, spin_ns=spin_ns, policy=lambda k, nominal: start + s.sample_instant(k))
        timeout = int(s.period_ns * timeout_fraction)
        while not self.stop_requested:
            k, deadline, woke = ticker.next()
            if k >= self.n_ticks:
                break
            self.overruns += ticker.last_skipped
            self.tick_k.append(k)
            self.lateness.append(woke - deadline)
            t = s.sample_instant(k)
            self.t_bus = t
            self.sync_tx.append(time.monotonic_ns())
            self.bus.send(lay.encode_sync(s.sync_counter(k)))
            self._owe()
            if not self._collect(timeout):
                self.missed_feedback += 1
                continue
            cmd = self._step(k, t)
            ticker.clock.advance_to(start + s.release_instant(k, t))  # the modelled computation delay, if any
            self._send(lay.encode_command(cmd))
            self.stream.maybe_flush(t)

    def run(self) -> None:
        """Handshake, the run in this node's mode, then NMT stop."""
        r = self.cfg.run
        if not self.wait_for_drives(r.handshake_timeout_s):
            return
        try:
            if self.mode == "lockstep":
                self.run_lockstep(r.lockstep_timeout_s)
            else:
                self.run_realtime(r.spin_ns, r.feedback_timeout_fraction)
        finally:
            self.stop_plant()

    def stop_plant(self) -> None:
        try:
            self.bus.send(self.layout.encode_nmt(NMT_STOP))
        except can.CanError:
            pass  # the bus is gone (hub stopped): nothing to stop

    def scalars(self) -> dict:
        return {"ticks_planned": self.n_ticks, "overruns": self.overruns, "missed_feedback": self.missed_feedback,
                "stale_feedback": self.stale_feedback, "anomalies": self.anomalies.counts(self.bus)}  # fmt: skip

    def log(self) -> FirmwareLog:
        """The whole log (read back from the spool after a final flush)."""
        self.stream.close()
        a = self.stream.arrays()
        tel = {k.split(".", 1)[1]: a.pop(k) for k in list(a) if k.startswith("telemetry.")}
        tel = {k: v for k, v in tel.items() if len(v) == len(a["k"])}  # as FirmwareLog.of: present in every sample
        return FirmwareLog(**a, telemetry=tel, **self.scalars())

    def save_log(self, path: Path) -> None:
        """Final flush, then the log's footer (the arrays stay in the spool)."""
        self.stream.save(path, FirmwareLog, self.scalars())


def _i64(a):
    import numpy as np

    return np.frombuffer(a, dtype=np.int64).copy() if len(a) else np.zeros(0, np.int64)


def main(cfg: RunConfig, transport: str, channel: str, mode: str, out: Path, ready_fd: int | None,
         cpu: int | None = None, fifo: int | None = None, design: Design | None = None) -> int:  # fmt: skip
    def stop(node):
        node.stop_requested = True

    node, bus = common.start_node("firmware", cfg, transport, channel, mode, out,
                                  lambda bus: FirmwareNode(cfg, bus, mode, out, design), ready_fd, cpu, fifo, stop)  # fmt: skip
    try:
        node.run()
    finally:
        node.save_log(out / common.FIRMWARE_LOG)
        bus.shutdown()
    return 0
