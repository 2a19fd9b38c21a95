"""The plant process (`hil plant CONFIG`): every joint's drive in one process.

The tick is `hil.schedule`'s; the plant's part of it is `PlantCore.on_sync` (SAMPLE: apply a held
command in `next_sync` actuation, integrate, sample -> TPDOs) and `PlantCore.on_command` (ACTUATE, on a
complete RPDO set). Only where time comes from differs between the two modes:

Lockstep: time comes from the bus. TIME(t) sets the bus time; SYNC and RPDO sets act at it. The plant
never integrates on its own, so its calls into PlantCore are exactly those of `hil simulate`. Once the
run started, no frame for `run.lockstep_timeout_s` ends the node with one line (the firmware died).

Real time: t = CLOCK_MONOTONIC - start, where start comes in the first TIME frame. The plant keeps
its integration current while idle (it wakes at every sub-step boundary) and integrates up to the
actual arrival time of each frame (its kernel receive timestamp) before acting on it.

Drives: every joint is an emulated CiA 301 / 402 node (cia402 layout), or an axis of one multi-axis
node (packed / fd layouts, node 1; hil.drive.DriveSet): boot-up,
heartbeats, NMT, SDO server, 402 power state machine, watchdogs and EMCYs; the torque applied is always
the drives' decision (0 unless OPERATION ENABLED, the RPDO's value on receipt or at the next SYNC, zero
after a fault reaction; a second RPDO of one id in one SYNC period is counted as duplicate_pdo and
latched as CiA 301 does, the last one before the SYNC winning). Their time is the bus time (lockstep, from TIME frames: exactly deterministic)
or the run clock (real time: on_time at most T/8 apart while idle, every frame at its arrival time); 0
before the run's time origin. A plant started without our firmware (a master of the user's own, which
sends no TIME frame) takes its real-time origin from the first SYNC. A packed / fd layout that one
multi-axis drive cannot carry (`hil.drive.can_emulate`) keeps the plain PDO exchange below. Joints have hard stops at
+-theta_max (plant_sim), reported as `hard_stop_jointN` with the anomalies.

Both: phase order per event is read (frame) -> update (integrate, apply/sample) -> write (TPDOs).
An NMT stop ends the run: integrate to the duration, save the log, exit. Frames that do not belong
(wrong length, foreign or extended ids, a second RPDO of one kind before the set is complete, RPDOs
before the run's time origin) never crash the node: they are ignored and counted by kind.
"""

from __future__ import annotations

import time
from array import array
from pathlib import Path

import can

from .. import compose
from ..config import RunConfig
from ..drive import DriveSet
from ..errors import HilError
from ..faults import FrameFaults, NodeFaultEvents
from ..nodes import GroundTruth
from ..protocol.codec import (
    COB_EMCY_BASE,
    COB_NMT,
    COB_SDO_RX_BASE,
    COB_SYNC,
    COB_TIME,
    NMT_ALL_NODES,
    NMT_OPERATIONAL,
    NMT_STOP,
    NMT_STOPPED,
)
from ..protocol.layout import Collector
from ..results import PlantLog
from ..schedule import Schedule
from . import common

ANNOUNCE_S = 0.2  # heartbeat interval while waiting for the firmware


class PlantNode:
    def __init__(self, cfg: RunConfig, bus: can.BusABC, mode: str, out: Path) -> None:
        self.cfg = cfg
        self.bus = bus
        self.mode = mode
        self.out = out
        self.layout = common.layout_of(cfg, reuse=True)
        self.truth = GroundTruth(cfg.plant.record_decimation)
        self.core = compose.plant_of(cfg, self.truth)
        self.cmd = Collector(self.layout, "command")
        self.command_ids = {f.cob_id: f.length for f in self.layout.command_frames}
        self.cmd_seen: set[int] = set()
        sched = Schedule.of(cfg)
        self.last_sample_ns = sched.sample_instant(sched.n_ticks - 1)
        self.bus_time: int | None = None
        self.start_mono: int | None = None
        self.rt_offset = time.time_ns() - time.monotonic_ns()  # CLOCK_REALTIME - CLOCK_MONOTONIC
        # timing log (ns): SYNC arrivals, torque applications
        self.sync_rx = array("q")
        self.apply_wall = array("q")
        # plant time (ns since the run's origin) of every sample and torque application, and the order of
        # the two kinds of event (hil twin replays them in virtual time)
        self.sample_t = array("q")
        self.sample_seq = array("q")
        self.applied_t = array("q")
        self.applied_seq = array("q")
        self.seq = 0
        self.frames_in = 0
        self.anomalies = common.Anomalies()
        self.stopped = False
        self.announced_stopped = False
        self.interrupted = False  # stopped by a signal, not by an NMT stop
        # the emulated CiA 402 drives (one per joint, or one multi-axis drive): NMT, SDO, 402, watchdogs, EMCY
        self.drives = DriveSet(self.layout, common.drive_values(cfg)) if common.has_drives(cfg) else None
        self.applied = [0] * cfg.n  # the torque counts the plant applies now (the drives' decision)
        self.rpdo_held = False  # next_sync: a complete RPDO set waits in the drives for the next SYNC
        self.rpdo_period: set[int] = set()  # RPDO ids received since the last SYNC (a second one is counted)
        self.rpdo_again: set[int] = set()  # ... and those received a second time (counted as duplicate_pdo)
        self.master_hb = common.heartbeat_id(common.MASTER_NODE_ID)
        sched = Schedule.of(cfg)
        last = sched.n_ticks - 1
        self.last_release = sched.release_instant(last, sched.sample_instant(last))
        self.on_time_every = max(1, cfg.lower_period_ns // 8)  # real time: drives' on_time at most T/8 apart
        self.next_on_time = 0
        self.faults = FrameFaults(cfg.faults, "plant")
        self.bus_off_at = (f.at_ns[0] if (f := cfg.faults.node_fault("plant", "bus_off")) else None)
        self.kill_at = (f.at_ns[0] if (f := cfg.faults.node_fault("plant", "kill")) else None)
        self.dead = False  # bus off: neither sends nor receives
        self.fault_events = NodeFaultEvents(cfg.faults, "plant")
        f = cfg.faults.node_fault("plant", "stall")
        self.stall_window = (f.at_ns[0], f.at_ns[0] + f.for_ns) if f is not None else None
        self.stalled = False  # lockstep: inside the stall window (only TIME frames are read)
        if self.drives is None and any(cfg.faults.node_fault("plant", k) for k in ("stall", "kill", "bus_off")):
            raise HilError(f"{cfg.path}: faults.inject: stall, kill and bus_off of the plant act on its emulated CiA 402 drives "
                           f"(none in layout {self.layout.name} here: see hil.drive.can_emulate)")  # fmt: skip
        self._emcy_lo, self._emcy_hi = COB_EMCY_BASE + 1, COB_EMCY_BASE + max(self.layout.nodes, default=0)
        # live: truth to the recorder and the log's arrays to a spool as the run goes (flat memory)
        from ..recording.live import PLANT_SPOOL, PlantStream, side_of, truth_decimation_for

        self.stream = PlantStream(cfg, self.truth, out / PLANT_SPOOL, side_of("plant"), sync_rx=self.sync_rx,
                                  apply_wall=self.apply_wall, applied_t=self.core.applied_t,
                                  truth_decimation=truth_decimation_for(cfg, mode),
                                  apply_stamps=mode == "realtime",
                                  instants={"sample_t_ns": self.sample_t, "sample_seq": self.sample_seq,
                                            "applied_t_ns": self.applied_t, "applied_seq": self.applied_seq})  # fmt: skip

    # --- helpers

    def heartbeat(self, state: int = NMT_OPERATIONAL) -> None:
        if self.drives is not None:  # each drive announces its own NMT state
            for d in self.drives.drives:
                if d.nmt_state is not None:
                    self.send(self.layout.encode_heartbeat(d.node, d.nmt_state))
            return
        for node in self.layout.nodes:
            self.send(self.layout.encode_heartbeat(node, state))

    def send(self, msg: can.Message) -> None:
        if not self.dead:
            self.bus.send(msg)

    def _send_all(self, msgs, t: int | None = None) -> None:
        """Send the drives' frames (in lockstep as one burst where the bus takes one); t: the drives' time
        they were made at (an EMCY's event time)."""
        msgs = list(msgs)
        if self.mode == "lockstep" and not self.dead and len(msgs) > 1:
            common.send_all(self.bus, msgs)
        else:
            for m in msgs:
                self.send(m)
        if self.drives is not None:
            for m in msgs:
                if self._emcy_lo <= m.arbitration_id <= self._emcy_hi:
                    self._emcy_event(m, self._drive_t(None) if t is None else t)

    def _emcy_event(self, m: can.Message, t: int) -> None:
        """A drive's EMCY (its fault reaction, or a PDO it ignored) as an event of the trace, with the
        drive's statusword and error code (0x6041 / 0x603F) right after it: the fault reaction on record."""
        from ..drive.drive import STATUSWORD

        node = m.arbitration_id - COB_EMCY_BASE
        d = self.drives.drives[node - 1]
        code = int.from_bytes(bytes(m.data[0:2]), "little")
        sw = d.statusword
        state = next((name for name, bits in STATUSWORD.items() if bits and sw & 0x6F == bits & 0x6F), f"0x{sw:04X}")
        why = common.FAULT_EMCY.get(code)
        self.stream.event({"t_ns": t, "level": "fault" if why else "warning", "source": "plant", "kind": "drive_emcy",
                           "node": node, "cob_id": m.arbitration_id, "error_code": code, "statusword": sw,
                           "text": f"drive {node}: EMCY 0x{code:04X}{f' ({why})' if why else ''} at t = {t * 1e-9:.6f} s, "
                                   f"statusword 0x{sw:04X} ({state}), torque {d.target_torque_counts}"})  # fmt: skip
        self.stream.send_events(flush=True)  # now: rare, and a plant killed next must not lose it

    def _drive_t(self, msg: can.Message | None) -> int:
        """The drives' time of an event: the bus time (lockstep), the run clock (real time); 0 before the start."""
        if self.mode == "realtime":
            if self.start_mono is None:
                return 0
            return self._arrival(msg) if msg is not None else max(time.monotonic_ns() - self.start_mono, self.core.t_ns)
        return self.bus_time if self.bus_time is not None else 0

    def _actuate(self, t: int, force: bool = False) -> None:
        """Apply the drives' torque at t: always on a completed RPDO set (force: the calls `hil simulate`
        makes), otherwise when a drive changed it by itself (fault reaction, state change) between sets."""
        target = list(self.drives.target_torque_counts)
        if force or (target != self.applied and not self.cmd_seen):
            self.core.actuate(max(t, self.core.t_ns), target)
            self.applied = target

    def _on_time(self, t: int) -> None:
        """The drives' heartbeats and watchdogs at t; a fault reaction changes the torque now."""
        self._check_node_faults(t)
        if self.dead or self.stalled:
            return
        self._send_all(self.drives.on_time(t), t)
        self._actuate(t)

    def _check_node_faults(self, t: int) -> None:
        if self.fault_events.pending and self.fault_events.pending[0][0] <= t:
            for e in self.fault_events.due(t):
                self.stream.event(e)
            self.stream.send_events(flush=True)  # in the trace even if the next line kills this process
        if self.kill_at is not None and t >= self.kill_at:
            import os
            import signal

            os.kill(os.getpid(), signal.SIGKILL)  # injected: the plant process dies here
        if self.stall_window is not None and t >= self.stall_window[0]:
            a, b = self.stall_window
            if self.mode == "realtime":  # best effort: the process sleeps, its frames queue up (as SIGSTOP)
                self.stall_window = None
                time.sleep(max(0, b - t) * 1e-9)
            else:
                self.stalled = t < b
                if not self.stalled:
                    self.stall_window = None
        if self.bus_off_at is not None and t >= self.bus_off_at and not self.dead:
            self.dead = True
            self.anomalies.add("injected_bus_off", 0, t)

    def _arrival(self, msg: can.Message) -> int:
        """Plant time of a frame's arrival: kernel receive stamp mapped to CLOCK_MONOTONIC (real time)."""
        if msg.timestamp:
            mono = int(msg.timestamp * 1e9) - self.rt_offset
        else:
            mono = time.monotonic_ns()
        return max(mono - self.start_mono, self.core.t_ns)

    def _now(self, msg: can.Message) -> int | None:
        """The plant time a frame acts at; None before the run's time origin."""
        if self.mode == "realtime":
            return None if self.start_mono is None else self._arrival(msg)
        return self.bus_time

    def _event(self, times: array, seqs: array, t: int) -> None:
        times.append(t)
        seqs.append(self.seq)
        self.seq += 1

    def _sync_start(self, msg: can.Message, tnow: int) -> int | None:
        """A SYNC's plant time (None, counted, if it falls outside the run); an RPDO set left incomplete
        in the last period is dropped with it."""
        t = self._now(msg)
        if t is None or t < tnow:
            self.anomalies.add("sync_out_of_run", msg.arbitration_id, tnow)
            return None
        self.sync_rx.append(time.monotonic_ns())
        if self.cmd_seen and not self.cmd_seen <= self.rpdo_again:  # (a lone repeat is counted once, as a duplicate)
            self.anomalies.add("incomplete_command", msg.arbitration_id, t)
            self.cmd.reset()
            self.cmd_seen.clear()
        return t

    # --- event handler

    def on_frame(self, msg: can.Message) -> None:
        if self.stalled and msg.arbitration_id != COB_TIME:  # lockstep, injected stall: only the clock is read
            self.anomalies.add("stall_frames_ignored", msg.arbitration_id, self._drive_t(msg))
            return
        if self.faults:
            for m in self.faults.on_receive(self._drive_t(msg), msg):
                self._on_frame(m)
            if self.faults.events:
                for e in self.faults.take_events():
                    self.stream.event(e)
            return
        self._on_frame(msg)

    def _on_frame(self, msg: can.Message) -> None:
        if self.drives is not None:
            self._on_frame_402(msg)
            return
        self.frames_in += 1
        cid = msg.arbitration_id
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.anomalies.add("error_frame" if msg.is_error_frame else "extended_id" if msg.is_extended_id else "remote_frame",
                               cid, self.core.t_ns)  # fmt: skip
            return
        if cid == COB_TIME:
            if len(msg.data) != 8:
                self.anomalies.add("wrong_length", cid, self.core.t_ns)
                return
            t = self.layout.decode(msg).values["t_ns"]
            if self.mode == "realtime":
                if self.start_mono is None:
                    self.start_mono = t
            elif self.bus_time is not None and t < self.bus_time:
                self.anomalies.add("time_backwards", cid, self.core.t_ns)  # another run's TIME frame?
            else:
                self.bus_time = t
            return
        if cid == COB_SYNC:
            t = self._sync_start(msg, self.core.t_ns)
            if t is None:
                return
            held = self.core.held is not None
            pos, vel = self.core.on_sync(t)
            if held:
                self.apply_wall.append(time.monotonic_ns())
                self._event(self.applied_t, self.applied_seq, t)
            self._event(self.sample_t, self.sample_seq, t)
            if self.mode == "lockstep":
                common.send_all(self.bus, self.layout.encode_feedback(pos, vel))  # one burst on the local bus
            else:
                for m in self.layout.encode_feedback(pos, vel):
                    self.bus.send(m)
            return
        length = self.command_ids.get(cid)
        if length is not None:
            if len(msg.data) != length:
                self.anomalies.add("wrong_length", cid, self.core.t_ns)  # a real drive: EMCY 0x8210, ignored
                return
            if cid in self.cmd_seen:
                self.anomalies.add("duplicate_pdo", cid, self.core.t_ns)
                return
            t = self._now(msg)
            if t is None:
                self.anomalies.add("command_out_of_run", cid, self.core.t_ns)
                return
            self.cmd_seen.add(cid)
            if self.cmd.add(msg):
                counts = list(self.cmd.torque)
                self.cmd.reset()
                self.cmd_seen.clear()
                if self.core.on_command(t, counts):
                    self.apply_wall.append(time.monotonic_ns())
                    self._event(self.applied_t, self.applied_seq, t)
            return
        if cid == COB_NMT:
            if len(msg.data) != 2:
                self.anomalies.add("wrong_length", cid, self.core.t_ns)
                return
            if msg.data[1] not in (NMT_ALL_NODES, *self.layout.nodes):
                return  # addressed to another node
            if msg.data[0] == NMT_STOP:
                # obeyed from anyone (CAN has no sender address), as a CANopen drive does; a stop before the
                # run's last sample is not the firmware's end-of-run stop: an event, and the firmware sees
                # our heartbeat go to stopped
                t = self._now(msg)
                if t is None or t < self.last_sample_ns:
                    self.anomalies.add("nmt_stop_early", cid, self.core.t_ns)
                self.stopped = True
                self._announce_stopped()  # at once, as a drive's state change: the firmware must not wait for it
            # start / pre-operational / reset: the drives' bring-up (hil.drive.master) sends them, not counted
            return
        if cid - common.heartbeat_id(0) in self.layout.nodes:
            return  # our own heartbeats echoed by a bus that does that
        self.anomalies.add("unknown_id", cid, self.core.t_ns)

    def _on_frame_402(self, msg: can.Message) -> None:
        """A frame for the CiA 402 drives: the same robustness as the plain exchange (never a crash, every
        ignored frame counted by kind); the torque applied is always the drives' decision."""
        if self.dead:
            return
        self.frames_in += 1
        cid = msg.arbitration_id
        tnow = self.core.t_ns
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.anomalies.add("error_frame" if msg.is_error_frame else "extended_id" if msg.is_extended_id else "remote_frame",
                               cid, tnow)  # fmt: skip
            return
        if cid == COB_TIME:
            if len(msg.data) != 8:
                self.anomalies.add("wrong_length", cid, tnow)
                return
            t = self.layout.decode(msg).values["t_ns"]
            if self.mode == "realtime":
                if self.start_mono is None:
                    self.start_mono = t
                return
            if self.bus_time is not None and t < self.bus_time:
                self.anomalies.add("time_backwards", cid, tnow)  # another run's TIME frame?
                return
            self.bus_time = t
            self._on_time(t)
            return
        if cid == COB_SYNC:
            if self.mode == "realtime" and self.start_mono is None:
                # a master of the user's own (no TIME frame, e.g. python canopen): the first SYNC is t = 0
                self.start_mono = (int(msg.timestamp * 1e9) - self.rt_offset) if msg.timestamp else time.monotonic_ns()
            t = self._sync_start(msg, tnow)
            if t is None:
                return
            self.rpdo_period.clear()
            self.rpdo_again.clear()
            pos, vel = self.core.sample(t)  # SAMPLE: what the TPDOs of this SYNC carry
            self.drives.set_actuals(pos, vel, self.applied)
            out = self.drives.on_frame(t, msg)  # TPDOs; synchronous RPDO data takes effect
            if self.rpdo_held:
                self.rpdo_held = False
                self._actuate(t, force=True)
                self.apply_wall.append(time.monotonic_ns())
                self._event(self.applied_t, self.applied_seq, t)  # the plant's instants, as the plain path
            else:
                self._actuate(t)
            self._event(self.sample_t, self.sample_seq, t)  # (what `hil twin` replays)
            self._send_all(out, t)
            return
        length = self.command_ids.get(cid)
        if length is not None:
            t = self._now(msg)
            if t is None:
                self.anomalies.add("command_out_of_run", cid, tnow)
                return
            if len(msg.data) != length:  # malformed whenever it comes: the drive ignores it with EMCY 0x8210 / 0x8220
                self._send_all(self.drives.on_frame(t, msg), t)
                self.anomalies.add("wrong_length", cid, tnow)
                return
            if cid in self.rpdo_period:
                # a second RPDO of one id in one SYNC period: counted (CAN cannot tell a spoof from a late
                # command set), and taken as a CiA 301 drive does: a synchronous RPDO's buffer keeps the
                # last frame received before the SYNC (hil.schedule.Timeline holds the last set too)
                self.anomalies.add("duplicate_pdo", cid, tnow)
                self.rpdo_again.add(cid)
            self._send_all(self.drives.on_frame(t, msg), t)
            self.rpdo_period.add(cid)
            if cid in self.cmd_seen:
                return  # a repeat within an unfinished set: the drive holds the newer value, the set waits on
            self.cmd_seen.add(cid)
            if self.cmd.add(msg):
                self.cmd.reset()
                self.cmd_seen.clear()
                if self.cfg.bus.actuation == "next_sync":
                    self.rpdo_held = True
                else:
                    self._actuate(t, force=True)
                    self.apply_wall.append(time.monotonic_ns())
                    self._event(self.applied_t, self.applied_seq, self.core.t_ns)
            return
        if cid - common.heartbeat_id(0) in self.layout.nodes:
            return  # our own heartbeats echoed by a bus that does that
        if cid == COB_NMT or cid == self.master_hb or cid - COB_SDO_RX_BASE in self.layout.nodes:
            t = self._drive_t(msg)
            stop = cid == COB_NMT and len(msg.data) == 2 and msg.data[0] == NMT_STOP and msg.data[1] in (NMT_ALL_NODES, *self.layout.nodes)
            self._send_all(self.drives.on_frame(t, msg), t)
            if stop:
                self.stopped = True
                if t < self.last_release:  # stopped before the end: the drives' torque is off from now on
                    self.anomalies.add("nmt_stop_early", cid, t)
                    self._actuate(t, force=True)
            else:
                self._actuate(t)
            return
        self.anomalies.add("unknown_id", cid, tnow)

    # --- main loop

    def run(self) -> None:
        if self.drives is not None:
            self._send_all(self.drives.power_on(0))  # boot-up: NMT pre-operational, heartbeat 0x00
        else:
            self.heartbeat()
        sub = self.cfg.plant.substep_ns
        recv = self.bus.recv
        lockstep_timeout = self.cfg.run.lockstep_timeout_s
        end = self.cfg.duration_ns
        last_frame = time.monotonic()
        spin = self.mode == "realtime" and common.spin_allowed()
        period = self.cfg.lower_period_ns
        while not self.stopped:
            if self.mode == "realtime" and self.start_mono is not None:
                now_rel = time.monotonic_ns() - self.start_mono
                now = min(now_rel, end)  # the run ends at its duration
                grid = now - now % sub  # idle catch-up stays on the grid: no needless split steps
                t = self.core.t_ns
                if grid > t:
                    self.core.plant.advance_to(grid)
                    t = grid
                # wake at the next sub-step boundary to keep the integration current; poll where a frame is due
                wait = sub - (t % sub)
                if spin:
                    wait = min(wait, common.plant_poll_ns(now_rel, period, self.start_mono, self.sync_rx, self.apply_wall))
                msg = recv(max(0.0, wait * 1e-9))
                if msg is None and self.drives is not None and now >= self.next_on_time:
                    # heartbeats, watchdogs: T/8 apart, and only with no frame waiting, so a plant that was
                    # descheduled first reads the SYNCs that arrived (on time) meanwhile, then judges
                    self.next_on_time = now + self.on_time_every
                    self._on_time(max(now, self.core.t_ns))
            else:
                msg = recv(ANNOUNCE_S)
                if msg is None:
                    if self.bus_time is None and self.start_mono is None:
                        self.heartbeat()  # still waiting for the firmware: keep announcing ourselves
                    elif (self.mode == "lockstep" and not self.dead and not self.stalled  # stalled: it judges nothing
                          and time.monotonic() - last_frame > lockstep_timeout):
                        raise HilError(f"lockstep: no frame from the firmware for {lockstep_timeout:g} s "
                                       f"(at t = {self.core.t_ns * 1e-9:.6f} s): it stopped or died")  # fmt: skip
            if msg is not None:
                last_frame = time.monotonic()
                self.on_frame(msg)
                until = None
                if self.mode == "realtime" and self.start_mono is not None:
                    # the log's flush in small steps, done before the polling window of the next SYNC opens
                    rel = time.monotonic_ns() - self.start_mono
                    until = self.start_mono + common.sync_window_opens_ns(rel, period) - common.FLUSH_MARGIN_NS
                self.stream.after_frame(self.core.t_ns, msg.arbitration_id in self.command_ids, until)
        self.finish()

    def finish(self) -> None:
        end = self.cfg.duration_ns
        # interrupted: stay where the run stopped rather than drift open-loop to the duration
        if self.core.t_ns < end and not self.interrupted:
            self.core.finish(end)
        self._announce_stopped()

    def _announce_stopped(self) -> None:
        if self.announced_stopped:
            return
        self.announced_stopped = True
        try:
            if self.drives is None:
                self.heartbeat(NMT_STOPPED)
            else:
                self.heartbeat()  # the drives' states after the NMT stop
        except can.CanError:
            pass  # the bus is gone: the log still gets saved

    def scalars(self) -> dict:
        """The log's fields that are not spooled: counts, anomalies (injected faults, hard stops) and their
        events (the plant instants of every sample and actuation, which hil twin replays, are spooled: one
        array entry each per tick, 1.9 MiB a minute at 1 kHz when they were kept in memory)."""
        return {"frames_in": self.frames_in,
                "anomalies": {**self.anomalies.counts(self.bus), **self.faults.anomaly_counts(), **self._stops()},
                **self.anomalies.arrays()}  # fmt: skip

    def _stops(self) -> dict[str, int]:
        """Arrivals at a joint's hard stop, per joint (reported with the plant's bus anomalies)."""
        return {f"hard_stop_joint{j + 1}": n for j, n in enumerate(self.core.stop_events) if n}

    def log(self) -> PlantLog:
        """The whole log (read back from the spool after a final flush)."""
        self.stream.close()
        return PlantLog(**self.stream.arrays(), **self.scalars())

    def save_log(self, path: Path) -> None:
        """Final flush, then the log's footer (the arrays stay in the spool)."""
        self.stream.save(path, PlantLog, self.scalars())


def main(cfg: RunConfig, transport: str, channel: str, mode: str, out: Path, ready_fd: int | None,
         cpu: int | None = None, fifo: int | None = None) -> int:  # fmt: skip
    def stop(node):
        node.interrupted = True
        node.stopped = True

    node, bus = common.start_node("plant", cfg, transport, channel, mode, out,
                                  lambda bus: PlantNode(cfg, bus, mode, out), ready_fd, cpu, fifo, stop)  # fmt: skip
    try:
        node.run()
    finally:
        node.save_log(out / common.PLANT_LOG)
        bus.shutdown()
    return 0
