"""The plant process (`hil plant CONFIG`): every joint's drive in one process.

Lockstep: time comes from the bus. TIME(t) sets the bus time; at SYNC the plant integrates to it,
(applies a command held for the SYNC in synchronous mode,) samples the encoders and answers with
the TPDOs; a complete set of RPDOs takes effect at the latest TIME (on receipt) or at the next SYNC.
It never integrates on its own, so its calls into PlantCore are exactly those of `hil simulate`.

Real time: t = CLOCK_MONOTONIC - start, where start comes in the first TIME frame. The plant keeps
its integration current while idle (it wakes at every sub-step boundary) and integrates up to the
actual arrival time of each frame (its kernel receive timestamp) before acting on it.

Both: phase order per event is read (frame) -> update (integrate, apply/sample) -> write (TPDOs).
An NMT stop from the firmware ends the run: integrate to the duration, save the logs, exit.
"""

from __future__ import annotations

import time
from array import array
from pathlib import Path

import can

from .. import compose
from ..config import RunConfig
from ..nodes import GroundTruth
from ..protocol.codec import COB_SYNC, COB_TIME
from ..protocol.layout import Collector
from . import common


class PlantNode:
    def __init__(self, cfg: RunConfig, bus: can.BusABC, mode: str, out: Path) -> None:
        self.cfg = cfg
        self.bus = bus
        self.mode = mode
        self.out = out
        self.layout = common.layout_of(cfg, reuse=True)
        self.truth = GroundTruth(cfg.raw["plant"]["record_decimation"])
        self.core = compose.plant_of(cfg, self.truth)
        self.at_sync = cfg.bus["actuation"] == "next_sync"
        self.cmd = Collector(self.layout, "command")
        self.command_ids = {f.cob_id for f in self.layout.command_frames}
        self.bus_time: int | None = None
        self.pending: list[int] | None = None
        self.start_mono: int | None = None
        self.rt_offset = time.time_ns() - time.monotonic_ns()  # CLOCK_REALTIME - CLOCK_MONOTONIC
        # timing log (ns): SYNC counter and its arrival, torque application instants
        self.sync_rx = array("q")
        self.sync_counter = array("H")
        self.apply_t = array("q")
        self.apply_wall = array("q")
        self.frames_in = 0
        self.stopped = False
        self.interrupted = False  # stopped by a signal, not by the firmware's NMT stop

    # --- helpers

    def heartbeat(self, state: int = common.NMT_STATE_OPERATIONAL) -> None:
        for node in self.layout.nodes:
            self.bus.send(can.Message(arbitration_id=0x700 + node, data=[state], is_extended_id=False))

    def _arrival(self, msg: can.Message) -> int:
        """Plant time of a frame's arrival: kernel receive stamp mapped to CLOCK_MONOTONIC (real time)."""
        if msg.timestamp:
            mono = int(msg.timestamp * 1e9) - self.rt_offset
        else:
            mono = time.monotonic_ns()
        return max(mono - self.start_mono, self.core.plant.t_ns)

    def _apply(self, t: int, counts) -> None:
        self.core.apply(t, counts)
        self.apply_t.append(t)
        self.apply_wall.append(time.monotonic_ns())

    # --- event handlers

    def on_frame(self, msg: can.Message) -> None:
        self.frames_in += 1
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame:
            return
        if cid == COB_TIME:
            t = self.layout.decode(msg).values["t_ns"]
            if self.mode == "realtime":
                if self.start_mono is None:
                    self.start_mono = t
            else:
                self.bus_time = t
            return
        if cid == COB_SYNC:
            t = self._now(msg)
            if t is None:
                return
            self.sync_rx.append(time.monotonic_ns())
            self.sync_counter.append(msg.data[0] if msg.data else 0)
            if self.pending is not None:
                self._apply(t, self.pending)
                self.pending = None
            pos, vel = self.core.sample(t)
            for m in self.layout.encode_feedback(pos, vel):
                self.bus.send(m)
            return
        if cid in self.command_ids:
            if self.cmd.add(msg):
                counts = list(self.cmd.torque)
                self.cmd.reset()
                t = self._now(msg)
                if t is None:
                    return
                if self.at_sync:
                    self.pending = counts
                else:
                    self._apply(t, counts)
            return
        if cid == common.NMT_COB and msg.data and msg.data[0] == common.NMT_STOP:
            self.stopped = True

    def _now(self, msg: can.Message) -> int | None:
        if self.mode == "realtime":
            if self.start_mono is None:
                return None  # no time origin yet: a stray frame before the run
            return self._arrival(msg)
        if self.bus_time is None:
            raise RuntimeError("lockstep: SYNC or RPDO before any TIME frame")
        return self.bus_time

    # --- main loop

    def run(self) -> None:
        self.heartbeat()
        sub = self.cfg.substep_ns
        recv = self.bus.recv
        while not self.stopped:
            if self.mode == "realtime" and self.start_mono is not None:
                now = time.monotonic_ns() - self.start_mono
                grid = now - now % sub  # idle catch-up stays on the grid: no needless split steps
                t = self.core.plant.t_ns
                if grid > t:
                    self.core.plant.advance_to(grid)
                    t = grid
                # wake at the next sub-step boundary to keep the integration current
                timeout = max(0.0, (sub - (t % sub)) * 1e-9)
                msg = recv(timeout)
            else:
                msg = recv(0.2)
                if msg is None and self.bus_time is None and self.start_mono is None:
                    self.heartbeat()  # still waiting for the firmware: keep announcing ourselves
            if msg is not None:
                self.on_frame(msg)
        self.finish()

    def finish(self) -> None:
        end = self.cfg.duration_ns
        # interrupted: stay where the run stopped rather than drift open-loop to the duration
        if self.core.plant.t_ns < end and not self.interrupted:
            self.core.finish(end)
        self.heartbeat(common.NMT_STATE_STOPPED)
        self.save()

    def save(self) -> None:
        tr = self.truth
        common.save(
            self.out / "plant.pkl",
            {
                "truth": {"t_ns": tr.t_ns, "q": tr.q, "dq": tr.dq, "u": tr.u},
                "applied": self.core.applied,
                "sync_rx_mono": list(self.sync_rx),
                "sync_counter": list(self.sync_counter),
                "apply_t": list(self.apply_t),
                "apply_mono": list(self.apply_wall),
                "start_mono": self.start_mono,
                "frames_in": self.frames_in,
            },
        )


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
        bus.shutdown()
    return 0
