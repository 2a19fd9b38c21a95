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
from ..errors import HilError
from ..nodes import GroundTruth
from ..protocol.codec import (
    COB_NMT,
    COB_SYNC,
    COB_TIME,
    NMT_ALL_NODES,
    NMT_OPERATIONAL,
    NMT_STOP,
    NMT_STOPPED,
)
from ..protocol.layout import Collector
from ..results import PlantLog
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
        self.bus_time: int | None = None
        self.start_mono: int | None = None
        self.rt_offset = time.time_ns() - time.monotonic_ns()  # CLOCK_REALTIME - CLOCK_MONOTONIC
        # timing log (ns): SYNC arrivals, torque applications
        self.sync_rx = array("q")
        self.apply_wall = array("q")
        self.frames_in = 0
        self.anomalies = common.Anomalies()
        self.stopped = False
        self.interrupted = False  # stopped by a signal, not by an NMT stop
        # live: truth to the recorder and the log's arrays to a spool as the run goes (flat memory)
        from ..recording.live import PLANT_SPOOL, PlantStream, side_of, truth_decimation_for

        self.stream = PlantStream(cfg, self.truth, out / PLANT_SPOOL, side_of("plant"), sync_rx=self.sync_rx,
                                  apply_wall=self.apply_wall, applied_t=self.core.applied_t,
                                  truth_decimation=truth_decimation_for(cfg, mode))  # fmt: skip

    # --- helpers

    def heartbeat(self, state: int = NMT_OPERATIONAL) -> None:
        for node in self.layout.nodes:
            self.bus.send(self.layout.encode_heartbeat(node, state))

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

    # --- event handler

    def on_frame(self, msg: can.Message) -> None:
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
            t = self._now(msg)
            if t is None or t < self.core.t_ns:
                self.anomalies.add("sync_out_of_run", cid, self.core.t_ns)
                return
            self.sync_rx.append(time.monotonic_ns())
            if self.cmd_seen:  # an incomplete RPDO set of the last period: gone with this SYNC
                self.anomalies.add("incomplete_command", cid, t)
                self.cmd.reset()
                self.cmd_seen.clear()
            held = self.core.held is not None
            pos, vel = self.core.on_sync(t)
            if held:
                self.apply_wall.append(time.monotonic_ns())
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
            return
        if cid == COB_NMT:
            if len(msg.data) == 2 and msg.data[0] == NMT_STOP and msg.data[1] in (NMT_ALL_NODES, *self.layout.nodes):
                self.stopped = True
            return
        if cid - common.heartbeat_id(0) in self.layout.nodes:
            return  # our own heartbeats echoed by a bus that does that
        self.anomalies.add("unknown_id", cid, self.core.t_ns)

    # --- main loop

    def run(self) -> None:
        self.heartbeat()
        sub = self.cfg.plant.substep_ns
        recv = self.bus.recv
        lockstep_timeout = self.cfg.run.lockstep_timeout_s
        end = self.cfg.duration_ns
        last_frame = time.monotonic()
        while not self.stopped:
            if self.mode == "realtime" and self.start_mono is not None:
                now = min(time.monotonic_ns() - self.start_mono, end)  # the run ends at its duration
                grid = now - now % sub  # idle catch-up stays on the grid: no needless split steps
                t = self.core.t_ns
                if grid > t:
                    self.core.plant.advance_to(grid)
                    t = grid
                # wake at the next sub-step boundary to keep the integration current
                msg = recv(max(0.0, (sub - (t % sub)) * 1e-9))
            else:
                msg = recv(ANNOUNCE_S)
                if msg is None:
                    if self.bus_time is None and self.start_mono is None:
                        self.heartbeat()  # still waiting for the firmware: keep announcing ourselves
                    elif self.mode == "lockstep" and time.monotonic() - last_frame > lockstep_timeout:
                        raise HilError(f"lockstep: no frame from the firmware for {lockstep_timeout:g} s "
                                       f"(at t = {self.core.t_ns * 1e-9:.6f} s): it stopped or died")  # fmt: skip
            if msg is not None:
                last_frame = time.monotonic()
                self.on_frame(msg)
                self.stream.after_frame(self.core.t_ns, msg.arbitration_id in self.command_ids)
        self.finish()

    def finish(self) -> None:
        end = self.cfg.duration_ns
        # interrupted: stay where the run stopped rather than drift open-loop to the duration
        if self.core.t_ns < end and not self.interrupted:
            self.core.finish(end)
        try:
            self.heartbeat(NMT_STOPPED)
        except can.CanError:
            pass  # the bus is gone: the log still gets saved

    def scalars(self) -> dict:
        return {"frames_in": self.frames_in, "anomalies": self.anomalies.counts(self.bus)}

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
