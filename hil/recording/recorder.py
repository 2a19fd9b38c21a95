"""The recorder process of bus runs: a listener node on the bus plus a side-channel socket, writing one MCAP trace.

    hil recorder --out run/trace.mcap --transport socketcan --channel vcan0 \\
        --side /tmp/hil-run/side.sock --config CFG [--clock virtual|monotonic|time_origin] [--t0-ns N] [--ready-fd N]

It runs in its own process because an MCAP chunk flush blocks for 10-24 ms, which must never land in
a control loop. Two reader threads (bus frames, side-channel datagrams) feed a queue; the main thread
writes the trace, so a flush only delays writing, not receiving.

Memory stays bounded however slow the writing gets (a CPU-starved or stopped recorder): the queue holds
at most QUEUE_ITEMS items, of them at most SIDE_PENDING side datagrams; a full queue makes the reader
wait, so what cannot be taken waits where it is bounded and counted, never at a sender: bus frames in
the recorder's receive queue at the hub (`rx_queue` frames, RECORDER_RX_QUEUE by default; beyond it the
hub drops them for the recorder alone and counts them: the ``recorder`` metadata ``bus_frames_dropped``,
a warning event, the summary's bus.dropped_frames), side datagrams in the socket and the senders'
bounded backlogs (dropped and counted there: the ``side_channel`` metadata).

- Frames are recorded with `FrameRecorder` (the same path `hil simulate`'s trace uses). On the local bus
  the recorder is a bulk node (the hub sends its frames in stamped bursts) and reads them raw
  (`LocalBus.recv_raw`, `FrameRecorder.encoded_wire`: no can.Message per frame); other buses (socketcan,
  python-can's virtual) take the can.Message path. The writer thread takes what the readers queued every
  WRITE_WINDOW_S and writes it as one batch.
- Side-channel datagrams come from `SideChannel` clients (node telemetry, metadata, attachments).
- Ready handshake: once the bus is open, the socket bound and the file started, the recorder writes
  b"R\\n" to --ready-fd and closes it (`RecorderProcess.start` waits for it; no sleeps).
- Stop: SIGTERM, SIGINT or a b"S" datagram; the recorder drains both sources, writes the
  ``recorder`` / ``side_channel`` metadata (frame counts, drops per sender) and finalizes the file.
  A killed recorder leaves a trace readable up to its last flush (at most --flush-interval old).

log_time of frames (metadata ``run.time_base``):
  --clock virtual     lockstep runs: the t_ns of the last TIME frame seen on the bus (virtual ns), so a
                      lockstep trace lines up with `hil simulate`'s message for message;
  --clock monotonic   real-time runs: CLOCK_MONOTONIC ns since --t0-ns (the run start, shared by all
                      processes; default: the recorder's start). The interface's receive stamp
                      (CLOCK_REALTIME) is mapped onto CLOCK_MONOTONIC with the offset measured at start;
                      if that disagrees with the time the recorder got the frame by more than 1 s (the
                      wall clock stepped), the recorder's own receive time is used;
  --clock time_origin real-time `hil run`: monotonic as above, with t = 0 at the run start that the
                      firmware's first TIME frame carries (frames before it are held, logged at t = 0).
header.stamp of each frame is the interface's receive stamp as is. Side-channel messages carry the
log_time their sender gave (nodes use the same clock and t0).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can

from ..errors import HilError
from ..protocol.codec import COB_TIME
from ..transports.localbus import wire
from ..transports.localbus.bus import raw_message
from . import schemas as sc
from .bus import open_bus
from .frames import FrameRecorder
from .layouts import bitrates_for_config, layout_for_config, protocol_metadata, scaling_for_config
from .live import APPLY_TOPIC, SYNC_TX_KEY, LatencyJoin
from .meta import write_run_facts
from .side import column_rows, decode_datagram
from .writer import TraceWriter, encode_json, encode_json_rows

_FRAME, _SIDE, _FRAMES, _WIRE = 0, 1, 2, 3
QUEUE_ITEMS = 512  # bursts of frames + side datagrams read and not yet written, at most
SIDE_PENDING = 64  # side datagrams among them, at most (each up to RECV_SIZE; nodes batch ~32 KB)
TIMING_FW = sc.timing_topic("firmware")
CPU_PARTS = ("start", "frames", "side", "write", "other", "bus_reader", "side_reader")
_BURST = 512  # frames the bus reader hands over at most at once (QUEUE_ITEMS x _BURST frames: ~30 MB)
#: after a frame, the bus reader lets this long of traffic gather (in the hub's queue for it, which is
#: large: RECORDER_RX_QUEUE) before it reads it all: a few wake-ups per 100 ms instead of one per frame,
#: which on 2 CPUs took CPU from the control loops (lockstep ch5_fig5_4: the recorder was about half of
#: the whole run's CPU). The trace only gets its frames up to this much later. 5 ms and bursts of 16
#: frames (ch6_case_ii in real time: ~10k frames/s) were still ~1 wake-up per frame: the recorder took
#: 2.0-2.4 CPU s of a 5 s run (recording on/off 1.27-1.32x); 20 ms and 512: 1.1-1.3 CPU s (1.14-1.16x,
#: python -m tools.bench.realtime --only recording_cpu --repeat 2, load 3-5); 50 ms gained nothing more.
BURST_WINDOW_S = 0.02
#: the writer thread takes what the readers queued at most this often (the nodes' side datagrams come
#: every few ms: a wake-up, a queue hand-over and a small write batch each)
WRITE_WINDOW_S = 0.01
DRAIN_WAIT_S = 0.05  # at the stop, the bus reader takes frames until none came for this long
RECV_SIZE = 1 << 18  # largest side datagram accepted
RECORDER_CHUNK_SIZE = 1 << 20
_NOT_TIME = wire.F_EXT | wire.F_ERR | wire.F_RTR  # a TIME frame has none of these flags


class Recorder:
    def __init__(self, out: str | Path, *, transport: str | None = None, channel: str | None = None,
                 side_path: str | None = None, cfg=None, layout=None, scaling=None, clock: str = "monotonic",
                 t0_ns: int | None = None, mode: str | None = None, flush_interval_s: float = 0.5,
                 bus: can.BusABC | None = None, rx_queue: int | None = None, queue_items: int = QUEUE_ITEMS,
                 side_pending: int = SIDE_PENDING, config_text: str | None = None) -> None:  # fmt: skip
        """config_text: `hil.config.dump(cfg)` if the caller has it (the trace's config.resolved.yaml)"""
        if clock not in ("virtual", "monotonic", "time_origin"):
            raise ValueError(f"clock must be 'virtual', 'monotonic' or 'time_origin', got {clock!r}")
        # time_origin: CLOCK_MONOTONIC with t = 0 at the run start carried by the first TIME frame
        # (hil run's real-time firmware sends its start instant there); frames before it are held
        # and logged at t = 0
        self._early: list | None = [] if clock == "time_origin" else None
        self.out = Path(out)
        self.transport, self.channel = transport, channel
        self.side_path = side_path
        self.cfg = cfg
        self.config_text = config_text
        self.layout = layout if layout is not None else (layout_for_config(cfg) if cfg is not None else None)
        self.scaling = scaling if scaling is not None else (scaling_for_config(cfg) if cfg is not None else None)
        self.clock = clock
        self.t0_ns = time.monotonic_ns() if t0_ns is None else int(t0_ns)
        self.mode = mode or ("lockstep" if clock == "virtual" else "realtime")
        self.flush_interval_s = flush_interval_s
        self.bus = bus
        self._own_bus = bus is None
        self.sock: socket.socket | None = None
        self.writer: TraceWriter | None = None
        self.frames: FrameRecorder | None = None
        self.rx_queue = rx_queue  # frames the hub may hold for us (local bus; None: RECORDER_RX_QUEUE)
        self.q: queue.Queue = queue.Queue(maxsize=max(1, int(queue_items)))
        self._side_slots = threading.BoundedSemaphore(max(1, int(side_pending)))
        self._stop = threading.Event()  # stop requested
        self._threads_stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._vt = 0
        self._offset_ns = time.time_ns() - time.monotonic_ns()  # CLOCK_REALTIME - CLOCK_MONOTONIC
        self.side_messages = 0
        self.bad_datagrams = 0
        self.reports: dict[str, list[int]] = {}
        self.stats: dict[str, Any] = {}
        self.join = LatencyJoin()  # live real-time /timing/firmware rows + the plant's stamps -> latency_ns
        self._out: list[tuple[str, int, bytes]] = []  # (topic, log time, JSON) taken, written a batch at a time
        #: CPU s of this recorder by part (thread CPU time, time.thread_time), in the ``recorder`` metadata as
        #: ``cpu_s``: where a run's recording cost goes, measured by the run itself (see `cpu_report`)
        self.cpu: dict[str, float] = dict.fromkeys(CPU_PARTS, 0.0)

    # --- lifecycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the bus and the socket, start the file and the reader threads. Ready after this returns."""
        t_cpu = time.thread_time()
        try:
            self._start()
        finally:
            self.cpu["start"] += time.thread_time() - t_cpu

    def _start(self) -> None:
        if self.side_path:
            p = Path(self.side_path)
            if p.exists() or p.is_symlink():
                p.unlink()
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self.sock.bind(str(p))
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            except OSError:
                pass
            self.sock.settimeout(0.1)
        if self.bus is None and self.transport:
            from ..transports.localbus import RECORDER_RX_QUEUE

            # a queue deep enough that a chunk flush never costs frames (and never back-pressures anyone)
            rxq = self.rx_queue
            if rxq is None and self.cfg is not None:
                rxq = self.cfg.bus.recorder_rx_queue  # bus.recorder_rx_queue of the run's config
            rxq = RECORDER_RX_QUEUE if rxq is None else int(rxq)
            # bulk (the local bus): the hub sends our frames in bursts, each with its own stamp (other buses ignore it)
            self.bus = open_bus(self.transport, self.channel, name="recorder", rx_queue=rxq,
                                run_id=os.environ.get("HIL_RUN_ID"), bulk=True)  # fmt: skip
        # 1 MiB chunks: the writer keeps one index entry per chunk until the end (a 10-minute ch5_fig5_4 run
        # grew the recorder by 7.4 MiB with 256 KiB chunks); the flush interval still bounds what a crash loses
        w = self.writer = TraceWriter(self.out, layout=self.layout, flush_interval_s=self.flush_interval_s,
                                      chunk_size=RECORDER_CHUNK_SIZE)
        frame_id = str(self.channel if self.channel is not None else (self.transport or "bus"))
        self.frames = FrameRecorder(w, self.layout, self.scaling, frame_id)
        if self.layout is not None:
            rates = bitrates_for_config(self.cfg) if self.cfg is not None else (1_000_000, 1_000_000)
            w.metadata("protocol", protocol_metadata(self.layout, self.scaling, *rates))
        extra = {"clock": self.clock, "t0_monotonic_ns": str(self.t0_ns), "transport": str(self.transport),
                 "channel": str(self.channel), "frame_id": frame_id}
        time_base = {"virtual": "virtual", "monotonic": "monotonic", "time_origin": "monotonic since run start"}[self.clock]
        if self.cfg is not None:
            write_run_facts(w, self.cfg, mode=self.mode, time_base=time_base, extra=extra, config_text=self.config_text)
        else:
            w.metadata("run", {"mode": self.mode, "time_base": time_base, **extra})
        w.flush()
        if self.bus is not None:
            wire_ok = getattr(self.bus, "raw_receive", False) is True and hasattr(self.bus, "recv_raw")
            self._spawn(self._wire_loop if wire_ok else self._bus_loop, "recorder-bus")
        if self.sock is not None:
            self._spawn(self._side_loop, "recorder-side")

    def _spawn(self, target, name: str) -> None:
        part = {"recorder-bus": "bus_reader", "recorder-side": "side_reader"}[name]

        def counted() -> None:
            try:
                target()
            finally:
                self.cpu[part] = time.thread_time()  # the whole thread's CPU

        t = threading.Thread(target=counted, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def request_stop(self, *_args) -> None:
        self._stop.set()

    def run(self) -> None:
        """Write until a stop is requested (request_stop, a b"S" datagram), then finalize. What the readers
        queued meanwhile is taken at once and its messages written as one batch (`TraceWriter.write_many`)."""
        get, get_nowait, handle = self.q.get, self.q.get_nowait, self._handle
        self._run_cpu0 = time.thread_time()
        self._run_thread = threading.current_thread()
        try:
            while not self._stop.is_set():
                try:
                    item = get(timeout=0.2)
                except queue.Empty:
                    self.writer.maybe_flush()
                    continue
                # let the readers' items gather (a few side datagrams, a bus burst) before taking them all:
                # one wake-up and one write batch per window instead of per datagram
                if WRITE_WINDOW_S:
                    self._stop.wait(WRITE_WINDOW_S)
                handle(item)
                for _ in range(QUEUE_ITEMS):
                    try:
                        item = get_nowait()
                    except queue.Empty:
                        break
                    handle(item)
                self._write_out()
        finally:
            self.close()

    def _write_out(self) -> None:
        """Write the messages taken so far (in the order taken)."""
        if self._out:
            t_cpu = time.thread_time()
            out, self._out = self._out, []
            self.writer.write_many(out)
            self.cpu["write"] += time.thread_time() - t_cpu

    def close(self) -> dict[str, Any]:
        """Drain both sources, write the counts, finalize the trace, release bus and socket. Idempotent."""
        if self.writer is None or self.writer.finished:
            return self.stats
        self._threads_stop.set()
        idle_since = time.monotonic()
        while any(t.is_alive() for t in self._threads) and time.monotonic() - idle_since < 5.0:
            try:  # the readers drain their sources into a bounded queue: keep taking while they bring items
                self._handle(self.q.get(timeout=0.05))
                idle_since = time.monotonic()
            except queue.Empty:
                pass
            self._write_out()
        while True:
            try:
                item = self.q.get_nowait()
            except queue.Empty:
                break
            self._handle(item)
            self._write_out()
        if self._early:  # no run start seen: keep the frames on the recorder's own time base
            early, self._early = self._early, None
            for m, st in early:
                self._record(m, max(0, st - self._offset_ns - self.t0_ns), st)
        for tj, row in self.join.drain():
            self._out.append((TIMING_FW, tj, encode_json(row)))
        self._write_out()
        fr = self.frames
        rx_dropped = self._bus_frames_dropped()
        self.stats = {"frames": fr.frames, "undecoded_frames": fr.undecoded, "side_messages": self.side_messages,
                      "bad_datagrams": self.bad_datagrams, "bus_frames_dropped": rx_dropped}  # fmt: skip
        w = self.writer
        self.stats["cpu_s"] = self.cpu_report()
        if rx_dropped:
            w.write(sc.EVENT, self._now_log_ns(), {"level": "warning", "source": "recorder",
                                                   "text": f"the recorder's receive queue lost {rx_dropped} bus frames: "
                                                           f"the trace misses them (the run itself did not)"})  # fmt: skip
        w.metadata("recorder", {k: v if isinstance(v, str) else str(v) for k, v in self.stats.items()})
        side = {name: {"sent": s, "dropped": d} for name, (s, d) in self.reports.items()}
        w.metadata("side_channel", {name: f'{{"sent": {v["sent"]}, "dropped": {v["dropped"]}}}' for name, v in side.items()})
        dropped = sum(v["dropped"] for v in side.values())
        if dropped:
            w.write(sc.EVENT, self._now_log_ns(), {"level": "warning", "source": "recorder",
                                                   "text": f"side channel dropped {dropped} messages: {side}"})
        self.stats["side_channel"] = side
        w.finish()
        if self.sock is not None:
            self.sock.close()
            try:
                Path(self.side_path).unlink()
            except OSError:
                pass
        if self.bus is not None and self._own_bus:
            self.bus.shutdown()
        return self.stats

    def cpu_report(self) -> str:
        """`cpu` as JSON (CPU s, 4 decimals): ``start`` (bus, socket, file, run facts), ``frames`` (turning bus
        frames into messages), ``side`` (side datagrams: decoding, the latency join, JSON), ``write`` (MCAP
        records, chunks, compression), ``other`` (the rest of the writing thread: queue waits, idle flushes,
        the drain at the stop; not the file's index and summary, written after this), ``bus_reader`` / ``side_reader`` (those threads, whole, once they ended)."""
        cpu = dict(self.cpu)
        t0 = getattr(self, "_run_cpu0", None)
        if t0 is not None and threading.current_thread() is self._run_thread:
            cpu["other"] = max(0.0, time.thread_time() - t0 - cpu["frames"] - cpu["side"] - cpu["write"])
        return json.dumps({k: round(v, 4) for k, v in cpu.items()})

    def _bus_frames_dropped(self) -> int:
        """Bus frames our receive queue lost: the local bus's count in the last frame we got, or the hub's
        own count if it has a later one (frames dropped after the last one we read carry no header)."""
        n = int(getattr(self.bus, "rx_dropped", 0) or 0)
        node_id = getattr(self.bus, "node_id", None)
        if node_id is not None and self.channel is not None and str(self.transport) in ("local", "hil_local"):
            try:
                from ..transports.localbus import channel_nodes

                n = max([n] + [i.dropped for i in channel_nodes(str(self.channel)) if i.number == node_id])
            except Exception:  # noqa: BLE001 - the hub is gone: the last frame's count is all there is
                pass
        return n

    # --- reader threads ------------------------------------------------------------------------------

    def _bus_loop(self) -> None:
        bus, put, stop = self.bus, self.q.put, self._threads_stop
        mono = time.monotonic_ns
        window = BURST_WINDOW_S
        try:
            while not stop.is_set():
                msg = bus.recv(0.1)
                if msg is not None:
                    # the frames already waiting go with it, in one queue item: one wake-up of the writer
                    # per burst instead of per frame (a lockstep tick sends its frames back to back); put
                    # waits while the queue is full: the hub holds (or drops, counted) the rest
                    burst = [(msg, mono())]
                    if window:
                        time.sleep(window)
                    while len(burst) < _BURST and (m := bus.recv(0.0)) is not None:
                        burst.append((m, mono()))
                    put((_FRAMES, burst, None) if len(burst) > 1 else (_FRAME, msg, burst[0][1]))
            while (msg := bus.recv(0.0)) is not None:  # drain what arrived before the stop
                put((_FRAME, msg, mono()))
        except (can.CanError, OSError, ValueError) as e:
            put((_SIDE, None, repr(e)))

    def _wire_loop(self) -> None:
        """`_bus_loop` on a bus with a bulk receive (`LocalBus.recv_raw`): a burst's frames as raw tuples,
        no can.Message per frame (the local bus; socketcan and python-can's other buses take `_bus_loop`)."""
        recv, put, stop = self.bus.recv_raw, self.q.put, self._threads_stop
        mono = time.monotonic_ns
        window = BURST_WINDOW_S
        # recv_raw takes whole hub packets (up to wire.MAX_BURST frames each) until it has max_frames: asked
        # for room - MAX_BURST + 1 it returns at most room, so a queue item never holds more than _BURST
        # frames (the queue's bound: QUEUE_ITEMS x _BURST)
        first = _BURST - wire.MAX_BURST + 1
        try:
            while not stop.is_set():
                frames = recv(0.1, first)
                if frames:
                    if window:
                        time.sleep(window)  # as _bus_loop: let the burst gather
                    room = _BURST - len(frames)
                    if room >= wire.MAX_BURST:
                        frames += recv(0.0, room - wire.MAX_BURST + 1)
                    put((_WIRE, frames, mono()))
            # drain what arrived before the stop: until the socket stays empty for DRAIN_WAIT_S (the hub may
            # still be moving frames it queued for us into the socket, which a read of 0 s would miss)
            while frames := recv(DRAIN_WAIT_S, first):
                put((_WIRE, frames, mono()))
        except (can.CanError, OSError, ValueError) as e:
            put((_SIDE, None, repr(e)))

    def _side_loop(self) -> None:
        sock, put, stop, slots = self.sock, self.q.put, self._threads_stop, self._side_slots
        mono = time.monotonic_ns
        # received into one reused buffer and copied out at the datagram's size: sock.recv(RECV_SIZE) mallocs
        # 256 KiB per datagram (in this thread's glibc arena) and shrinks it to the ~32 KB received; the
        # datagrams the writer frees later leave holes too small for the next 256 KiB, so that arena grew in
        # 0.1-0.26 MiB steps for the whole run (malloc_info of a 5-minute ch5_fig5_4 recorder: 1.2 -> 2.5 MiB,
        # 90 % of it free)
        buf = bytearray(RECV_SIZE)
        view = memoryview(buf)
        recv_into = sock.recv_into
        while not stop.is_set():
            if not slots.acquire(timeout=0.1):  # SIDE_PENDING datagrams wait already: leave the rest in the socket
                continue
            try:
                n = recv_into(buf)
            except TimeoutError:
                slots.release()
                continue
            except OSError:
                slots.release()
                return
            put((_SIDE, bytes(view[:n]), mono()))
        sock.setblocking(False)
        while True:
            slots.acquire()  # the writer is draining now (close)
            try:
                n = recv_into(buf)
            except OSError:
                slots.release()
                return
            put((_SIDE, bytes(view[:n]), mono()))

    # --- writing ---------------------------------------------------------------------------------------

    def _now_log_ns(self) -> int:
        return self._vt if self.clock == "virtual" else time.monotonic_ns() - self.t0_ns

    def _handle(self, item) -> None:
        t_cpu = time.thread_time()
        try:
            self._handle_item(item)
        finally:
            self.cpu["side" if item[0] == _SIDE else "frames"] += time.thread_time() - t_cpu

    def _handle_item(self, item) -> None:
        kind, obj, extra = item
        if kind == _FRAME:
            self._frame(obj, extra)
            return
        if kind == _WIRE:
            self._wire_frames(obj, extra)
            return
        if kind == _FRAMES:
            for msg, mono_ns in obj:
                self._frame(msg, mono_ns)
            return
        if obj is not None:
            self._side_slots.release()
        if obj is None:  # a reader thread failed
            self._out.append((sc.EVENT, self._now_log_ns(), encode_json({"level": "error", "source": "recorder",
                                                                         "text": f"bus reader stopped: {extra}"})))
        else:
            self._side(obj)

    def _flush_joined(self, joined: list) -> None:
        """Take the joined /timing/firmware rows (t, row) gathered so far, in their place (emptied)."""
        if joined:
            self._out.extend(zip([TIMING_FW] * len(joined), [t for t, _ in joined],
                                 encode_json_rows([r for _, r in joined])))  # fmt: skip
            joined.clear()

    def _record(self, msg: can.Message, log_time: int, stamp_ns: int) -> None:
        out = self._out
        for topic, data in self.frames.encoded(msg, stamp_ns):
            out.append((topic, log_time, data))

    def _wire_frames(self, frames: list[tuple[int, int, bytes, int]], recv_mono_ns: int) -> None:
        """A burst from `_wire_loop`: each frame's log time as `_frame` gives it, its messages built a
        burst at a time (`FrameRecorder.encoded_wire`). header.stamp is the kernel's stamp in ns, exact."""
        if self._early is not None:  # before the run start: frame by frame, as can.Messages (a few frames)
            i = 0
            while i < len(frames) and self._early is not None:
                self._frame(raw_message(*frames[i]), recv_mono_ns)
                i += 1
            frames = frames[i:]
            if not frames:
                return
        times = []
        if self.clock == "virtual":
            vt = self._vt
            for arb, fl, data, _st in frames:
                if arb == COB_TIME and not fl & _NOT_TIME and len(data) == 8:
                    vt = int.from_bytes(data, "little")
                times.append(vt)
            self._vt = vt
        else:
            recv = recv_mono_ns - self.t0_ns
            off = self._offset_ns + self.t0_ns
            for f in frames:
                mapped = f[3] - off
                t = mapped if abs(mapped - recv) < 1_000_000_000 else recv
                times.append(t if t > 0 else 0)
        out = self._out
        for msgs, t in zip(self.frames.encoded_wire(frames), times, strict=True):
            for topic, data in msgs:
                out.append((topic, t, data))

    def _frame(self, msg: can.Message, recv_mono_ns: int) -> None:
        stamp_ns = round((msg.timestamp or 0.0) * 1e9)
        if self.clock == "virtual":
            if msg.arbitration_id == COB_TIME and not msg.is_extended_id and len(msg.data) == 8 \
                    and not msg.is_error_frame and not msg.is_remote_frame:  # fmt: skip
                self._vt = int.from_bytes(msg.data, "little")
            log_time = self._vt
        else:
            if self._early is not None:
                if msg.arbitration_id == COB_TIME and not msg.is_extended_id and len(msg.data) == 8:
                    self.t0_ns = int.from_bytes(msg.data, "little")
                    early, self._early = self._early, None
                    for m, st in early:
                        self._record(m, 0, st)
                else:
                    self._early.append((msg, stamp_ns))
                    return
            recv = recv_mono_ns - self.t0_ns
            mapped = stamp_ns - self._offset_ns - self.t0_ns
            log_time = max(0, mapped if abs(mapped - recv) < 1_000_000_000 else recv)
        self._record(msg, log_time, stamp_ns)

    def _side(self, data: bytes) -> None:
        try:
            kind, content = decode_datagram(data)
        except (ValueError, EOFError, TypeError):
            self.bad_datagrams += 1
            return
        w = self.writer
        try:
            if kind == "B":
                join, out = self.join, self._out
                joined: list = []  # /timing/firmware rows the join let go: encoded together
                n = 0
                for rec in content:
                    if len(rec) == 4:  # rows as columns (SideChannel.send_columns)
                        topic, times, names, cols = rec
                        rows = column_rows(times, names, cols)
                        n += len(rows)
                        if topic == TIMING_FW and SYNC_TX_KEY in names:
                            for t, row in zip(times, rows):
                                joined += join.firmware(t, row)
                            continue
                        self._flush_joined(joined)
                        out.extend(zip([topic] * len(rows), times, encode_json_rows(rows)))
                        continue
                    topic, t, payload = rec
                    n += 1
                    if topic == APPLY_TOPIC:  # the plant's stamps for the live latency: joined, not written
                        joined += join.plant(payload)
                        continue
                    if topic == TIMING_FW and SYNC_TX_KEY in payload:
                        joined += join.firmware(t, payload)
                        continue
                    self._flush_joined(joined)
                    out.append((topic, t, encode_json(payload)))
                self._flush_joined(joined)
                self.side_messages += n
            elif kind == "D":
                name, values = content
                w.metadata(name, values)
            elif kind == "A":
                name, media_type, blob, t = content
                self._write_out()  # the attachment's place among the messages
                w.attach(name, media_type, blob, t)
            elif kind == "R":
                name, sent, dropped = content
                acc = self.reports.setdefault(str(name), [0, 0])
                acc[0] += int(sent)
                acc[1] += int(dropped)
            elif kind == "S":
                self._stop.set()
        except (ValueError, TypeError):
            self.bad_datagrams += 1


def run_recorder(out: str | Path, *, ready_fd: int | None = None, on_ready=None, install_signals: bool = True,
                 **kwargs) -> dict[str, Any]:  # fmt: skip
    """Start a Recorder, signal ready (fd and/or callback), record until stopped; returns its counts."""
    rec = Recorder(out, **kwargs)
    # the reader threads must get the GIL quickly while the writer encodes and flushes chunks: the
    # kernel queues only net.unix.max_dgram_qlen (10) side datagrams
    sys.setswitchinterval(0.0005)
    if install_signals and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, rec.request_stop)
        signal.signal(signal.SIGINT, rec.request_stop)
    try:
        rec.start()
    except BaseException:
        rec.close()
        raise
    if ready_fd is not None:
        os.write(ready_fd, b"R\n")
        os.close(ready_fd)
    if on_ready is not None:
        on_ready(rec)
    rec.run()
    return rec.stats


class RecorderProcess:
    """The recorder as a child process, for launchers:

        rec = RecorderProcess.start(out, transport="socketcan", channel="vcan0", side_path=p, config=cfg_path,
                                    clock="virtual")
        ...                      # run the nodes; they use SideChannel(p)
        rec.stop()               # SIGTERM, wait: the trace is finalized
    """

    def __init__(self, proc: subprocess.Popen | _ForkedRecorder, out: Path, errfile) -> None:
        self.proc = proc
        self.out = out
        self._err = errfile  # the recorder's stderr (a file, not a pipe: a full pipe would block it)

    def stderr_text(self) -> str:
        self._err.seek(0)
        return self._err.read().decode(errors="replace")

    @classmethod
    def start(cls, out: str | Path, *, transport: str | None = None, channel: str | None = None,
              side_path: str | None = None, config: str | None = None, clock: str = "monotonic",
              t0_ns: int | None = None, mode: str | None = None, timeout: float = 20.0,
              fork: bool | None = None, loaded_config=None, config_text: str | None = None) -> RecorderProcess:  # fmt: skip
        """fork: the recorder forked from this process (True), a fresh `python -m hil recorder` (False), or
        (None) forked where that is safe (`can_fork`) unless HIL_RECORDER_START=spawn. Forked, it skips the
        interpreter start and the imports this process has already made (~0.37 CPU s of ~1.1 s per 5 s run),
        and with `loaded_config` (the RunConfig `config` was written from) and `config_text` (its dump) it
        also skips reading and checking the file again (`inherited_config`)."""
        argv = ["recorder", "--out", str(out), "--clock", clock]
        for flag, v in (("--transport", transport), ("--channel", channel), ("--side", side_path),
                        ("--config", config), ("--t0-ns", t0_ns), ("--mode", mode)):
            if v is not None:
                argv += [flag, str(v)]
        if fork is None:
            fork = can_fork()
        r, w = os.pipe()
        err = tempfile.TemporaryFile()
        try:
            if fork:
                inherit = (str(config), loaded_config, config_text) if config is not None and loaded_config is not None else None
                proc = _ForkedRecorder.start([*argv, "--ready-fd", str(w)], w, err.fileno(), inherit)
            else:
                # one BLAS thread: the recorder does no linear algebra, and OpenBLAS's thread start at numpy's
                # import costs ~0.05 CPU s (measured: python -c "import numpy" 0.12 -> 0.08 s)
                env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1"),
                       "MALLOC_ARENA_MAX": os.environ.get("MALLOC_ARENA_MAX", MALLOC_ARENAS)}
                proc = subprocess.Popen([sys.executable, "-m", "hil", *argv, "--ready-fd", str(w)], pass_fds=(w,),
                                        stderr=err, env=env)  # fmt: skip
        finally:
            os.close(w)
        try:
            ready, _, _ = select.select([r], [], [], timeout)
            line = os.read(r, 16) if ready else b""
        finally:
            os.close(r)
        if line != b"R\n":
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)
            err.seek(0)
            text = err.read().decode(errors="replace").strip().splitlines()
            err.close()
            why = text[-1] if text else (f"no ready signal within {timeout:g} s" if not ready else "exited")
            raise HilError(f"recorder did not start: {why}")
        return cls(proc, Path(out), err)

    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM and wait for the trace to be finalized; returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.returncode not in (0, None):
            text = self.stderr_text().strip()
            if text:
                print(text, file=sys.stderr)
        return self.proc.returncode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def __del__(self) -> None:
        err = getattr(self, "_err", None)
        if err is not None:
            err.close()


# one glibc malloc arena for the reader threads and the writer: with one per thread, each reader's arena kept
# the high-water mark of its bursts as free memory the writer could not reuse (1-2 MiB more RSS, reached at
# random in the first minutes: a 5-minute ch5_fig5_4 run fit +0.47 -> +0.09 MiB/min). They allocate holding
# the GIL nearly always: little lock contention. A spawned recorder gets it as MALLOC_ARENA_MAX, a forked
# one by mallopt before its threads start (glibc reads the variable at its own start only)
MALLOC_ARENAS = "1"
START_ENV = "HIL_RECORDER_START"  # "spawn": always a fresh interpreter (e.g. to compare the two starts)


#: in a forked recorder: (config path, RunConfig, dump) of the run, already loaded and checked by the parent
_INHERITED: tuple | None = None


def inherited_config(path: str | None) -> tuple | None:
    """(RunConfig, its dump or None) the parent of this forked recorder loaded and wrote to `path`, or None
    (not forked, or another file): the same object `hil.config.load(path)` would build again (0.02-0.05 CPU s
    here of YAML and checks, the reference's limits sampled), with the user's config path in it, not the copy's."""
    if _INHERITED is None or path is None or _INHERITED[0] != str(path):
        return None
    return _INHERITED[1], _INHERITED[2]


def can_fork() -> bool:
    """Fork the recorder from this process? Only on Linux, from a process with no other Python thread (a
    fork copies just the calling thread: a lock another thread held would stay held in the child), and
    unless HIL_RECORDER_START=spawn."""
    return (sys.platform.startswith("linux") and threading.active_count() == 1
            and os.environ.get(START_ENV, "fork") != "spawn")  # fmt: skip


class _ForkedRecorder:
    """The part of subprocess.Popen that RecorderProcess and `hil run` use, for a recorder forked from this
    process: the child runs `hil recorder ARGV` (the same parser, errors and exit status as the command)
    and leaves with os._exit, so nothing of this process (atexit handlers, buffered output, the caller's
    stack) runs twice."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self.args = "hil recorder (forked)"

    @classmethod
    def start(cls, argv: list[str], keep_fd: int, err_fd: int, inherit: tuple | None = None) -> _ForkedRecorder:
        """inherit: (config path, RunConfig, its dump or None) for `inherited_config` in the child."""
        for f in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                f.flush()  # else what they buffered would be written twice
        pid = os.fork()
        if pid:
            return cls(pid)
        rc = 1
        try:
            global _INHERITED
            _INHERITED = inherit
            rc = _forked_main(argv, keep_fd, err_fd)
        except SystemExit as e:  # argparse's errors
            rc = e.code if isinstance(e.code, int) else 1
        except BaseException:  # noqa: BLE001  (the child must never return into its parent's stack)
            with contextlib.suppress(Exception):
                import traceback  # noqa: PLC0415

                traceback.print_exc()
        finally:
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os._exit(rc)

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:
                self.returncode = 0 if self.returncode is None else self.returncode  # reaped elsewhere
                return self.returncode
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        delay = 0.0005
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(delay)
            delay = min(delay * 2, 0.05)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _forked_main(argv: list[str], keep_fd: int, err_fd: int) -> int:
    """In the forked child: the state a fresh `python -m hil recorder` would start from, then the command."""
    import gc  # noqa: PLC0415

    from ..runtime import lifeline  # noqa: PLC0415

    # the parent's objects are never collected here: a cycle of its garbage holding a descriptor number would
    # otherwise close, when collected, whatever the recorder has opened under that number since; and the
    # collector does not walk (and copy on write) the parent's heap
    gc.freeze()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGCHLD):
        signal.signal(sig, signal.SIG_DFL)  # not the parent's handlers (run_recorder installs its own)
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 0)
    os.dup2(devnull, 1)  # a `--json` parent's stdout is its one document
    os.dup2(err_fd, 2)
    # none of the parent's descriptors (its bus sockets, pipes, files): a pipe end held here would keep the
    # parent from ever seeing its EOF
    os.closerange(3, keep_fd)
    os.closerange(keep_fd + 1, os.sysconf("SC_OPEN_MAX") if hasattr(os, "sysconf") else 4096)
    # fresh stdio objects: the parent's may hold locks some other thread of it had taken
    sys.stdin = open(0, closefd=False)  # noqa: SIM115
    sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    _set_name(b"hil-recorder")
    _set_arena_max(os.environ.get("MALLOC_ARENA_MAX", MALLOC_ARENAS))
    lifeline.hold()  # dies with its parent, as the spawned recorder does
    from ..cli import main  # noqa: PLC0415

    return main(argv)


def _set_name(name: bytes) -> None:
    """The thread's name (/proc/PID/comm, what top and ps -o comm show): a forked recorder keeps its
    parent's command line."""
    import ctypes  # noqa: PLC0415

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(15, ctypes.c_char_p(name[:15]), 0, 0, 0)  # PR_SET_NAME


def _set_arena_max(value: str) -> None:
    """glibc's M_ARENA_MAX for this process from now on (what MALLOC_ARENA_MAX sets at a process's start;
    a value glibc would ignore is ignored)."""
    import ctypes  # noqa: PLC0415

    with contextlib.suppress(OSError, AttributeError, ValueError):
        n = int(value)
        if n > 0:
            ctypes.CDLL(None).mallopt(-8, ctypes.c_int(n))  # M_ARENA_MAX
