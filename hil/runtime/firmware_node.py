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
slow-starting plant must not miss the first SYNC); where the plant has drives it then brings them up as
a CANopen master does (`bring_up`: SDO configuration (and the PDO mapping of a multi-axis drive), NMT
start, 402 enable of every axis, statusword check). During
the run it produces its own heartbeat (node 127) and watches the drives': an EMCY with which a drive
enters FAULT, a drive heartbeat missing for `faults.watchdogs.heartbeat_timeout_ms`, or (lockstep) no
complete TPDO set within `run.lockstep_timeout_s` stop it with one line naming the drive and why (exit
status 1; the launcher puts it in the summary's run.failure). At the end it sends NMT stop.
Injected faults (hil.faults) act here: lost / doubled / corrupted frames on its receive path, and in
lockstep a killed, stalled or bus-off firmware or a SYNC loss becomes ticks without SYNC while TIME
frames T/4 apart keep the run's clock going (so the drives' watchdogs act on exact bus time).

Frames that do not belong (foreign ids, wrong lengths, extended ids on a PDO slot, a second answer
with one TPDO id in one SYNC period, NMT commands this firmware did not send) never crash the node:
they are ignored and counted by kind (`FirmwareLog.anomalies`), the first few also as events.
"""

from __future__ import annotations

import contextlib
import math
import time
from array import array
from pathlib import Path

import can

from .. import compose
from ..config import RunConfig
from ..errors import HilError
from ..faults import FrameFaults, NodeFaultEvents
from ..protocol.codec import COB_EMCY_BASE, COB_NMT, NMT_STOP, NMT_STOPPED
from ..protocol.layout import Collector
from ..results import FirmwareLog
from ..schedule import LockstepFrames, Schedule
from ..schemes import Design
from . import common

# real time: the start instant is this many periods after the TIME frame announcing it, so the frame
# reaches the plant (and the recorder) before the first SYNC
START_OFFSET_PERIODS = 20
POLL_S = 0.2  # longest blocking read while waiting on a flag
RESYNC_PERIODS = 3  # periods of late-only answers of one TPDO id after which its oldest owed answer is written off


class DriveStopped(HilError):
    """A drive stopped (NMT) in the middle of the run."""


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
        self.signalled = False  # stopped by a signal (the launcher), not by a drive
        self.drive_stopped: str | None = None  # why, if a drive stopped in the middle of the run
        self.n_ticks = self.schedule.n_ticks
        self.sync_tx = array("q")  # monotonic ns at SYNC send, per executed tick
        self.tick_k = array("q")
        self.lateness = array("q")
        self.compute_lower = array("q")
        self.compute_upper = array("q")
        self.upper_ran = False  # the upper loop has had a sample (the lower loop needs its reference)
        self.computed_k = array("q")  # ticks whose update ran (a real-time tick may miss its feedback)
        self.missed_feedback = 0
        # TPDOs owed by the plant, per frame: one of each per SYNC sent. After a feedback timeout the
        # late frames of that SYNC still arrive and must be dropped, or later samples would mix in
        # measurements of the period before (TPDOs carry no SYNC counter). Counted per frame, not per
        # set: a timeout can fall between two frames of one set.
        self.owed = dict.fromkeys(self.fb_ids, 0)
        self.stale_feedback = 0  # frames dropped
        # ... but an answer that never comes (a TPDO lost on the way: a receive queue full, a plant that
        # skipped a SYNC) would leave its id owed forever, and every later answer of it would look late.
        # A lost answer and a late one are told apart by where the "late" frame falls: the plant sends a
        # SYNC's TPDOs in one burst in id order, so a "late" frame read right after an on-time frame of an
        # earlier id, or right before one of a later id, is in this SYNC's burst: its own answer, counted
        # as late only because an earlier answer never came (a genuinely late frame comes before the
        # burst). With a single TPDO there is no order: a "late" frame that arrived after this period's
        # SYNC was sent (the bus's receive stamp) is the evidence, which a lag above one period also gives
        # (then the master uses the latest data, as a CANopen master does; no set can mix). After
        # RESYNC_PERIODS periods of evidence in a row the oldest owed answer is written off
        # (`unanswered_sync`): a lost frame costs a few samples, not the rest of the run.
        self.fb_order = {cid: i for i, cid in enumerate(sorted(self.fb_ids))}  # the plant's burst order
        self.fb_evidence: set[int] = set()  # ids with evidence of a lost answer in this period
        self.fb_prev: tuple[int, bool] | None = None  # (id, on time) of the last TPDO read in this period
        self.late_run = dict.fromkeys(self.fb_ids, 0)
        self.sync_wall_s = 0.0  # CLOCK_REALTIME of the last SYNC sent (the buses' receive stamps' clock)
        self.overruns = 0
        self.anomalies = common.Anomalies()
        self.t_bus = 0  # the schedule time of the current tick (anomaly events)
        # the CANopen master: bring-up of the CiA 402 drives, heartbeats both ways, fault reactions
        self.drives = common.has_drives(cfg)
        self.wd = cfg.faults.watchdogs
        self.emcy_ids = {COB_EMCY_BASE + n: n for n in self.layout.nodes}
        self.hb_next = 0  # schedule time of the master's next heartbeat
        # built once: building it in the tick (an import and a can.Message) took 30-55 us of cold code every
        # 100th tick in real time, just before that tick's SYNC (measured in the firmware's loop, ch5_fig5_4)
        from ..protocol import NMT_OPERATIONAL, encode_master_heartbeat

        self._master_heartbeat = encode_master_heartbeat(NMT_OPERATIONAL)
        self.drive_hb: dict[int, int] = {}  # node -> schedule time of its last heartbeat
        self.faults = FrameFaults(cfg.faults, "firmware")
        self.fb_lost = 0  # TPDOs of this SYNC lost (injected): the set cannot complete
        self._inbox: list[can.Message] = []
        self.delayed: dict[int, int] = {}  # TPDOs held back by an injected delay, per id (stale when they come)
        self.kill = cfg.faults.node_fault("firmware", "kill")
        self.bus_off = cfg.faults.node_fault("firmware", "bus_off")
        self.quiet = [(f.at_ns[0], f.at_ns[0] + f.for_ns, f.kind) for f in cfg.faults.sync_losses()]
        self.skipped_by_fault = 0
        self.fault_events = NodeFaultEvents(cfg.faults, "firmware")  # each node fault / SYNC loss: one event
        d, lim = cfg.drives, cfg.arm.limits
        # plausibility: the largest encoder step per period the joint's speed limit allows (4x, as the layout's)
        self.jump_counts = [math.ceil(4.0 * v * c / (2 * math.pi) * self.schedule.period_ns * 1e-9) + 2
                            for v, c in zip(lim.dtheta_max, d.counts_per_rev)]  # fmt: skip
        self.last_pos: tuple[int, tuple[int, ...]] | None = None
        self.spin = False  # real time under SCHED_FIFO: poll for the TPDOs right after the SYNC
        self.timeline = None  # lockstep with timing models: the hil.schedule.Timeline of the run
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

    # --- the CANopen master: bring-up, heartbeats, fault reactions -----------------------------------------

    def bring_up(self, timeout_s: float) -> bool:
        """Configure and enable every drive as a CANopen master does (hil.drive.master): SDO writes of the
        heartbeats, SYNC watchdog, RPDO mode and timeout, cyclic synchronous torque mode in pre-operational;
        NMT start; the 402 state machine to OPERATION ENABLED (checked in the statusword). On the bus, so in
        the trace. It happens before the run's time origin: at drive time 0 (hil.runtime.plant_node)."""
        from ..drive import master
        from ..protocol import NMT_START

        if not self.wait_for_drives(timeout_s):
            return False
        lay, wd, T = self.layout, self.wd, self.schedule.period_ns
        deadline = time.monotonic() + timeout_s
        # packed / fd: one multi-axis drive (axis a at 0x6000 + 0x800 * a), its PDO mapping written first
        multi = lay.name != "cia402"
        axes = lay.n_joints if multi else 1
        for node in lay.nodes:
            reqs = master.configure_requests(
                lay, node, master_id=common.MASTER_NODE_ID if wd.heartbeat_timeout_ms else None,
                heartbeat_ms=wd.heartbeat_timeout_ms, sync_period_us=round(T / 1000),
                sync_watchdog_periods=wd.sync_watchdog_periods, rpdo_synchronous=self.schedule.at_next_sync,
                rpdo_timeout_ms=wd.rpdo_timeout_ms, producer_heartbeat_ms=wd.heartbeat_ms, axes=axes,
                rpdos=sum(f.node == node for f in lay.command_frames))  # fmt: skip
            for req in (master.mapping_requests(lay, node) if multi else []) + reqs:
                self._sdo(req, deadline)
        self.bus.send(lay.encode_nmt(NMT_START))
        for node in lay.nodes:
            for req in master.enable_requests(lay, node, axes):
                self._sdo(req, deadline)
            for a in range(axes):
                sw = self._sdo(master.sdo_read(lay, node, 0x6041 + 0x800 * a), deadline)
                if sw is None or sw & 0x6F != 0x27:
                    where = f"drive {node}" + (f" axis {a + 1}" if multi else "")
                    raise HilError(f"{where}: not in OPERATION ENABLED after the enable sequence (statusword 0x{sw or 0:04X})")
        self.drive_hb = dict.fromkeys(lay.nodes, 0)
        return True

    def _sdo(self, req: can.Message, deadline: float) -> int | None:
        from ..drive import master
        from ..protocol.codec import COB_SDO_TX_BASE

        self.bus.send(req)
        want = COB_SDO_TX_BASE + (req.arbitration_id & 0x7F)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or self.stop_requested:
                raise HilError(f"drive {req.arbitration_id & 0x7F}: no SDO response (0x{want:03X}) during the bring-up: "
                               f"is `hil plant` running on this bus?")  # fmt: skip
            msg = self.bus.recv(min(left, POLL_S))
            if msg is None:
                continue
            if msg.arbitration_id == want and not msg.is_extended_id:
                return master.check_sdo_response(msg, req)
            self._foreign(msg)

    def _housekeeping(self, t: int, out: list | None = None) -> None:
        """Per tick, at its schedule time t: the master's heartbeat when due (sent, or appended to out: the
        tick's burst), the drives' heartbeats checked."""
        if not self.drives:
            return
        hb = self.wd.heartbeat_ms * 1_000_000
        if t >= self.hb_next:
            m = self._master_heartbeat
            if out is None:
                self.bus.send(m)
            else:
                out.append(m)
            self.hb_next = t - t % hb + hb
        timeout = self.wd.heartbeat_timeout_ms * 1_000_000
        if timeout:
            for node, last in self.drive_hb.items():
                if t - last > timeout:
                    raise HilError(f"drive {node}: no heartbeat for more than {self.wd.heartbeat_timeout_ms} ms "
                                   f"(last at t = {last * 1e-9:.6f} s, now {t * 1e-9:.6f} s): the firmware stopped "
                                   f"commanding and sent NMT stop")  # fmt: skip

    def _emcy(self, msg: can.Message) -> None:
        node = self.emcy_ids[msg.arbitration_id]
        data = bytes(msg.data)
        code = int.from_bytes(data[0:2], "little") if len(data) >= 2 else -1
        if code in common.FAULT_EMCY:
            raise HilError(f"drive {node}: EMCY 0x{code:04X} ({common.FAULT_EMCY[code]}) at t = {self.t_bus * 1e-9:.6f} s: "
                           f"the firmware stopped commanding and sent NMT stop")  # fmt: skip
        self.anomalies.add("emcy" if code == 0 else f"emcy_0x{code & 0xFFFF:04X}", msg.arbitration_id, self.t_bus)

    def _recv(self, timeout_s: float) -> can.Message | None:
        """One frame as this node reads it: injected receive faults applied (a lost TPDO is counted in
        fb_lost, so a lockstep run knows its set will not complete)."""
        inbox = self._inbox
        while not inbox:
            msg = self.bus.recv(timeout_s)
            if msg is None:
                return None
            got = list(self.faults.on_receive(self.t_bus, msg))
            if self.faults.events:
                for e in self.faults.take_events():
                    self.stream.event(e)
            late, got = got[:self.faults.late], got[self.faults.late:]
            for m in late:  # a delayed frame released now: a TPDO's SYNC is gone (it missed its tick, as lost)
                if m.arbitration_id in self.fb_ids and self.delayed.get(m.arbitration_id, 0) > 0:
                    self.delayed[m.arbitration_id] -= 1
                    self.stale_feedback += 1
                else:
                    inbox.append(m)
            lost = not got
            if lost and msg.arbitration_id in self.fb_ids and self.owed.get(msg.arbitration_id, 0) > 0:
                self.owed[msg.arbitration_id] -= 1
                self.fb_lost += 1
                if any(h[2] is msg for h in self.faults.held):  # delayed, not dropped: it comes later
                    self.delayed[msg.arbitration_id] = self.delayed.get(msg.arbitration_id, 0) + 1
            inbox.extend(got)
            if lost and not inbox:
                return _LOST
        return inbox.pop(0)

    def _collect(self, timeout_ns: int | None, lockstep_timeout_s: float | None = None) -> bool | None:
        """Read frames until the TPDO set is complete; False on timeout (real time) or a lost TPDO (an
        injected fault), None on a stop request. Lockstep (timeout_ns None): HilError after
        lockstep_timeout_s without the set."""
        fb = self.fb
        fb.reset()
        self.fb_lost = 0
        ids = self.fb_ids
        recv = self._recv if self.faults else self.bus.recv
        end = None if timeout_ns is None else time.monotonic_ns() + timeout_ns
        spin_end = 0 if end is None or not self.spin else end - timeout_ns + common.FEEDBACK_SPIN_NS
        give_up = None if lockstep_timeout_s is None else time.monotonic() + lockstep_timeout_s
        while True:
            if self.fb_lost and not any(self.owed.values()):
                return False  # every answer of this SYNC is in or lost (injected): the set cannot complete
            if end is None:
                msg = recv(POLL_S)
                if msg is _LOST:
                    continue
                if msg is None:
                    if self.stop_requested:
                        return None
                    if give_up is not None and time.monotonic() > give_up:
                        missing = fb.missing()
                        nodes = sorted({f.node for f in self.layout.feedback_frames if f.name in missing and f.node})
                        who = f"drive{'s' if len(nodes) > 1 else ''} {', '.join(map(str, nodes))}" if nodes else "the plant"
                        raise HilError(f"lockstep: no complete TPDO set from the drives within {lockstep_timeout_s:g} s "
                                       f"(missing {', '.join(missing)}): {who} did not answer the SYNC at t = "
                                       f"{self.t_bus * 1e-9:.6f} s (the plant stopped, stalled or died); the firmware "
                                       f"stopped commanding and sent NMT stop")  # fmt: skip
                    continue
            else:
                if end - time.monotonic_ns() <= 0:
                    return False
                msg = common.recv_window(recv, spin_end, end)  # polls only inside the window
                if msg is None:
                    return False
                if msg is _LOST:
                    continue
            cid = msg.arbitration_id
            length = ids.get(cid)
            if length is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                self._foreign(msg)
                if self.drive_stopped is not None:
                    return False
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
            on_time = owed == 0
            self._lost_answer_evidence(cid, on_time, msg)
            if not on_time:  # the late answer to an earlier SYNC
                self.stale_feedback += 1
                continue
            if fb.add(msg):
                if self.fb_lost:  # the set mixes this SYNC's answers with a lost one: not a sample
                    return False
                self._plausible(fb.pos)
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
            node = cid - common.heartbeat_id(0)
            if node in self.drive_hb:
                self.drive_hb[node] = self.t_bus
            if len(msg.data) >= 1 and msg.data[0] == NMT_STOPPED and self.drive_stopped is None:
                # a drive left the operational state while the run needs it (an NMT stop this firmware did
                # not send, obeyed as on real CANopen, or the plant was stopped): the run cannot go on. End the
                # loop now (not after a timeout); main() saves the log, then fails with this line
                self.anomalies.add("drive_stopped", cid, self.t_bus)
                self.drive_stopped = (f"drive 0x{cid:03X} reported NMT state stopped at t = {self.t_bus * 1e-9:.6f} s "
                                      f"(an NMT stop this firmware did not send: another node on the bus?)")  # fmt: skip
                self.stop_requested = True
            return  # the drives' own heartbeats
        elif cid in self.emcy_ids and not msg.is_remote_frame:
            self._emcy(msg)
            return
        else:
            kind = "unknown_id"
        self.anomalies.add(kind, cid, self.t_bus)

    def _plausible(self, pos) -> None:
        """An encoder step larger than the joint's speed limit allows in one period: counted (a spoofed or
        corrupted TPDO; CAN has no sender address, so a plausibility check is all a master can do)."""
        last = self.last_pos
        k = self.t_bus // self.schedule.period_ns
        if last is not None and k > last[0]:
            periods = k - last[0]
            for j, (p, q) in enumerate(zip(pos, last[1])):
                if abs(p - q) > self.jump_counts[j] * periods:
                    self.anomalies.add("encoder_jump", self.layout.feedback_frames[0].cob_id + j, self.t_bus)
        self.last_pos = (k, tuple(pos))

    def _quiet(self, t: int) -> str | None:
        """The injected fault that keeps the firmware from commanding at t (kill, stall, SYNC loss), or None;
        a fault starting now is an event of the trace (sent at once: a killed process sends nothing later)."""
        if self.fault_events.pending and self.fault_events.pending[0][0] <= t:
            for e in self.fault_events.due(t):
                self.stream.event(e)
            self.stream.send_events(flush=True)
        if self.kill is not None and t >= self.kill.at_ns[0]:
            return "kill"
        if self.bus_off is not None and t >= self.bus_off.at_ns[0]:
            return "bus_off"
        for a, b, kind in self.quiet:
            if a <= t < b:
                return kind
        return None

    def _quiet_tick(self, t: int, kind: str) -> None:
        """Lockstep: a tick without SYNC / RPDO (the firmware is dead, stalled, or its SYNC is lost) while the
        run's clock goes on: TIME frames T/4 apart, so the drives' watchdogs act on exact bus time."""
        self.skipped_by_fault += 1
        self.anomalies.add(f"{kind}_ticks_skipped", 0, t)
        if kind == "sync_loss":
            self._housekeeping(t)  # alive: it still produces its heartbeat
        step = max(1, self.schedule.period_ns // 4)
        for i in range(4):
            self.bus.send(self.layout.encode_time(t + i * step))

    def _lost_answer_evidence(self, cid: int, on_time: bool, msg: can.Message) -> None:
        prev, self.fb_prev = self.fb_prev, (cid, on_time)
        if len(self.fb_order) == 1:
            if not on_time and (msg.timestamp or self.sync_wall_s) >= self.sync_wall_s:
                self.fb_evidence.add(cid)  # (a stamp-less frame counts as arrived after the SYNC)
            return
        if prev is None or prev[1] == on_time:
            return
        order = self.fb_order
        if order[prev[0]] < order[cid]:  # the two are in one burst: the late-looking one is this SYNC's
            self.fb_evidence.add(prev[0] if on_time else cid)

    def _owe(self) -> None:
        self.sync_wall_s = time.time()
        owed, evidence, run = self.owed, self.fb_evidence, self.late_run
        for cid in owed:
            if cid in evidence:
                run[cid] += 1
                if run[cid] >= RESYNC_PERIODS and owed[cid] > 0:
                    owed[cid] -= 1  # the oldest owed answer never came
                    run[cid] = 0
                    self.anomalies.add("unanswered_sync", cid, self.t_bus)
            else:
                run[cid] = 0
            owed[cid] += 1
        evidence.clear()
        self.fb_prev = None

    def _send(self, msgs) -> None:
        for m in msgs:
            self.bus.send(m)

    def _step(self, k: int, t: int) -> list[int]:
        cmd, timing = self.core.step(k, t, self.fb.pos, self.fb.vel)
        if timing.upper_ns is not None:
            self.upper_ran = True
            self.compute_upper.append(timing.upper_ns)
        self.compute_lower.append(timing.lower_ns)
        self.computed_k.append(k)
        return cmd

    def run_lockstep(self, timeout_s: float) -> None:
        from .clock import VirtualTicker

        s = self.schedule
        if not s.is_identity:
            self.run_lockstep_timeline(timeout_s)
            return
        ticker = VirtualTicker(s.period_ns, policy=lambda k, nominal: s.sample_instant(k))
        # a tick's TIME(release) + RPDOs leave with the next tick's TIME + SYNC, in that order, as one burst:
        # nothing happens on the bus between them (the plant reads them in order, on the bus time they carry),
        # and the plant and the hub wake once per tick for both. `carry` holds them until then (sent before
        # anything else this node sends, and at the end)
        carry: list = []
        try:
            for _ in range(self.n_ticks):
                if self.stop_requested:
                    break
                k, t, _woke = ticker.next()
                self.t_bus = t
                if (quiet := self._quiet(t)) is not None:
                    carry = self._send_now(carry)
                    self._quiet_tick(t, quiet)
                    continue
                _t, msgs = self.frames.sync(k)
                carry.append(msgs[0])  # TIME(t_k), the heartbeat when due, SYNC
                self._housekeeping(t, carry)
                carry.append(msgs[1])
                self.sync_tx.append(time.monotonic_ns())
                self.tick_k.append(k)
                carry = self._send_now(carry)
                self._owe()
                got = self._collect(None, timeout_s)
                if got is None:
                    break
                if not got:  # a TPDO of this SYNC was lost (injected): no sample, no command this tick
                    self.missed_feedback += 1
                    continue
                cmd = self._step(k, t)
                _t_release, carry = self.frames.release(k, cmd)  # TIME(release) + RPDOs
                self.stream.maybe_flush(t)
        except BaseException:
            with contextlib.suppress(can.CanError):  # what is due before anything else (TIME before a failure)
                self._send_now(carry)
            raise
        self._send_now(carry)  # the last command

    def _send_now(self, msgs: list) -> list:
        """Send msgs as one burst (where the bus takes one); a new empty list."""
        if msgs:
            common.send_all(self.bus, msgs)
        return []

    def run_lockstep_timeline(self, timeout_s: float) -> None:
        """Lockstep with the timing models: `hil.schedule.Timeline` decides every instant (the same
        discrete-event run as `hil simulate`); the plant acts at the TIME frames it is sent (the drives'
        sample instants, the RPDO sets' delivery instants). Frames the model loses are not used: TPDOs of
        a tick whose set the model did not deliver are read and ignored, lost RPDO sets are not sent."""
        from ..schedule import Timeline

        s, lay = self.schedule, self.layout
        self.timeline = tl = Timeline(s, lay)

        class _Stop(Exception):
            pass

        def sample(k: int, t: int):
            if self.stop_requested:
                raise _Stop
            self.t_bus = t
            self.sync_tx.append(time.monotonic_ns())
            self.tick_k.append(k)
            common.send_all(self.bus, [lay.encode_time(t), lay.encode_sync(s.sync_counter(k))])
            self._owe()
            if not self._collect(None, timeout_s):
                raise _Stop
            return list(self.fb.pos), list(self.fb.vel)

        def step(k: int, t: int, pos, vel):
            cmd, timing = self.core.step(k, t, pos, vel)
            if timing.upper_ns is not None:
                self.compute_upper.append(timing.upper_ns)
            self.compute_lower.append(timing.lower_ns)
            self.computed_k.append(k)
            return cmd

        def command(k: int, t: int, counts) -> None:
            self.t_bus = t
            common.send_all(self.bus, [lay.encode_time(t), *lay.encode_command(counts)])

        try:
            tl.run(sample, step, command)
        except _Stop:
            pass
        t = tl.summary()["lower"]
        self.overruns, self.missed_feedback = t["overruns"], t["missed_feedback"]

    def run_realtime(self, spin_ns: int, timeout_fraction: float) -> None:
        from .clock import RealtimeTicker

        s, lay = self.schedule, self.layout
        start = time.monotonic_ns() + START_OFFSET_PERIODS * s.period_ns
        self.bus.send(lay.encode_time(start))  # real time: the shared CLOCK_MONOTONIC origin

        def due_mono(k: int) -> int:  # CLOCK_MONOTONIC of tick k's sample instant: its deadline
            return start + s.sample_instant(k)

        ticker = RealtimeTicker(s.period_ns, start, spin_ns=spin_ns, policy=lambda k, nominal: due_mono(k))
        timeout = int(s.period_ns * timeout_fraction)
        self.spin = common.spin_allowed()
        self.stream.flush()  # empty: declares the log's fields before the loop (a file and a header write each)
        while not self.stop_requested:
            k, deadline, woke = ticker.next()
            if k >= self.n_ticks:
                break
            self.overruns += ticker.last_skipped
            self.tick_k.append(k)
            self.lateness.append(woke - deadline)
            t = s.sample_instant(k)
            self.t_bus = t
            if (quiet := self._quiet(t)) is not None:
                self._realtime_fault(t, quiet)
                continue
            # the master's heartbeat when due goes after this tick's command, in the tick's slack, not before
            # its SYNC (every 100th SYNC waited for its send to each direct peer); on a CAN bus SYNC's lower id
            # wins the arbitration against it anyway. Lockstep keeps it in the tick's burst (no timing there).
            housekeeping: list = []
            self._housekeeping(t, housekeeping)
            self.sync_tx.append(time.monotonic_ns())
            self.bus.send(lay.encode_sync(s.sync_counter(k)))
            self._owe()
            if not self._collect(timeout) or (k % self.core.ratio and not self.upper_ran):
                # (a lower-loop tick before any upper-loop sample, e.g. tick 0's feedback missed: the lower
                # loop has no reference yet, so this tick's feedback is as good as missed)
                self.missed_feedback += 1
                self._send_now(housekeeping)
                continue
            cmd = self._step(k, t)
            ticker.clock.advance_to(start + s.release_instant(k, t))  # the modelled computation delay, if any
            self._send(lay.encode_command(cmd))
            self._send_now(housekeeping)
            # the log's flush in this tick's slack: done by the ticker's spin margin before the next deadline,
            # less FLUSH_MARGIN_NS (the rest on the next ticks)
            self.stream.maybe_flush(t, due_mono(k + 1) - spin_ns - common.FLUSH_MARGIN_NS)

    def _realtime_fault(self, t: int, kind: str) -> None:
        """Real time, best effort: kill = SIGKILL now; stall = sleep its length; SYNC loss = no SYNC this tick."""
        self.skipped_by_fault += 1
        self.anomalies.add(f"{kind}_ticks_skipped", 0, t)
        if kind == "kill":
            import os
            import signal

            os.kill(os.getpid(), signal.SIGKILL)
        if kind == "stall":
            for a, b, k in self.quiet:
                if k == "stall" and a <= t < b:
                    time.sleep((b - t) * 1e-9)
                    self.quiet.remove((a, b, k))
                    break
        elif kind == "sync_loss":
            self._housekeeping(t)  # bus_off: nothing leaves this node any more

    def run(self) -> None:
        """Handshake (the drives' bring-up where the plant has drives), the run in this node's mode, then NMT stop."""
        r = self.cfg.run
        try:
            if self.drives:
                if not self.bring_up(r.handshake_timeout_s):
                    return
            elif not self.wait_for_drives(r.handshake_timeout_s):
                return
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
        """The log's fields that are not spooled: counts, anomalies (with injected faults) and their events,
        and the modelled schedule of a lockstep run with timing models."""
        out = {"ticks_planned": self.n_ticks, "overruns": self.overruns, "missed_feedback": self.missed_feedback,
               "stale_feedback": self.stale_feedback,
               "anomalies": {**self.anomalies.counts(self.bus), **self.faults.anomaly_counts()},
               **self.anomalies.arrays()}  # fmt: skip
        if self.timeline is not None:
            out.update(schedule=self.timeline.records.arrays(), timing_model=self.timeline.facts())
        return out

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


_LOST = object()  # _recv: a frame this node lost (injected)


def _i64(a):
    import numpy as np

    return np.frombuffer(a, dtype=np.int64).copy() if len(a) else np.zeros(0, np.int64)


def main(cfg: RunConfig, transport: str, channel: str, mode: str, out: Path, ready_fd: int | None,
         cpu: int | None = None, fifo: int | None = None, design: Design | None = None) -> int:  # fmt: skip
    def stop(node):
        node.signalled = True
        node.stop_requested = True

    node, bus = common.start_node("firmware", cfg, transport, channel, mode, out,
                                  lambda bus: FirmwareNode(cfg, bus, mode, out, design), ready_fd, cpu, fifo, stop)  # fmt: skip
    try:
        node.run()
    finally:
        node.save_log(out / common.FIRMWARE_LOG)
        bus.shutdown()
    if node.drive_stopped and not node.signalled:
        raise DriveStopped(node.drive_stopped)
    return 0
