"""Live streaming of a bus node's samples: to the recorder (trace channels) and to the node's log spool.

    stream = PlantStream(cfg, truth, out / "plant.log.d", side_path, sync_rx=..., apply_wall=...)
    ...                                     # the loop: after each actuation / at the end of each tick
    stream.maybe_flush(t_ns)                # cheap unless FLUSH_NS of run time passed since the last flush
                                            # (the plant: stream.after_frame(t_ns, actuated))
    ...
    stream.save(out / "plant.log.npz", PlantLog, scalars)   # final flush, the log's footer, side channel closed

Each flush takes what the node recorded since the last one (the GroundTruth sink, the FirmwareCore's
logs, the node's timing arrays), appends it to the node's `hil.results.Spool` (so the node's memory does
not grow with the run) and sends it to the recorder over the node's `SideChannel` (non-blocking: what
the recorder cannot take is dropped and counted, never waited for). The payloads are those of
`hil.recording.from_run.channel_events` (the same computation, row by row), so a lockstep bus run's
trace equals `hil simulate`'s; a node killed with SIGKILL leaves a trace with its channels up to its
last flush (at most FLUSH_NS of run time old, plus what the side channel's backlog still held).

Channels: the plant streams /plant/truth (the GroundTruth samples, which plant.record_decimation thins,
thinned again by `truth_decimation_for`: by default one per lower-loop period in every mode, as in
`hil simulate`'s trace; the trace's metadata ``plant_stream`` says the total); the firmware streams /firmware/internals and
/timing/firmware (lockstep: the lockstep model of `from_run.lockstep_timing`; real time: the measured
per-cycle lateness, overrun count, missed feedback and compute time, and the per-tick sensor-to-actuation
latency_ns, which needs both nodes' stamps: the firmware's rows carry their SYNC send stamp, the plant
streams the instant each SYNC's torque took effect (`APPLY_TOPIC`, an internal message, never written)
and the recorder joins the two (`LatencyJoin`) with the rule of `hil.runtime.report.latency_by_tick`,
so a live row's latency_ns equals the end-of-run one).

Events: both nodes stream their /run/event records (each injected fault, `hil.faults.fault_event`) with
the next flush, or at once (`send_events(flush=True)`) before a fault that kills the node; without a
recorder they are kept in `kept_events` (the in-process runner sends them at the end).

The recorder's socket comes from the environment (`SIDE_ENV`, set by `hil run` for its nodes); without it
the node only spools (a node started by hand, an untraced run).
"""

from __future__ import annotations

import dataclasses
import os
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from ..nodes import TELEMETRY_KEYS
from ..results import Spool, TruthSeries, read_spool, save_spooled
from . import schemas as sc
from .from_run import _INTERNALS, _TRUTH, TRUTH_DECIMATION_ENV, truth_decimation_for  # noqa: F401  (re-exported)
from .side import SideChannel, SideChannelError, send_columns
from .writer import _finite

SIDE_ENV = "HIL_SIDE_SOCKET"
PLANT_SPOOL = "plant.log.d"  # next to the footers plant.log.npz / firmware.log.npz (hil.runtime.common)
FIRMWARE_SPOOL = "firmware.log.d"
STALL_FLUSHES = 20  # the plant flushes without an actuation after this many flush intervals
FLUSH_NS = 5_000_000  # run time between flushes: a few ticks, so one flush is a few hundred microseconds of work

APPLY_TOPIC = "/_hil/plant_apply"  # plant -> recorder: per SYNC index, the instant its torque was applied
SYNC_TX_KEY = "_sync_tx_mono"  # in the firmware's live real-time /timing rows until the recorder joins them
SYNC_I_KEY = "_sync_i"  # with it: the row's SYNC index (the i-th SYNC sent), so a lost datagram shifts nothing
JOIN_HOLD = 4096  # rows the recorder holds for the plant's stamps at most (then written without latency_ns)

_TRUTH_COLS = {key: name for name, key in _TRUTH}  # ts key -> trace field
_INTERNAL_COLS = {key[3:]: name for name, key in _INTERNALS}  # telemetry key -> trace field


def side_of(name: str, path: str | None = None) -> SideChannel | None:
    """The node's side channel to the recorder (`path`, else $HIL_SIDE_SOCKET), or None without a recorder."""
    path = path if path is not None else os.environ.get(SIDE_ENV)
    if not path:
        return None
    try:
        return SideChannel(path, name)
    except SideChannelError:
        return None  # the recorder is gone (it died): the supervisor reports that; the node keeps spooling


def _take(a: array) -> np.ndarray:
    out = np.frombuffer(a, dtype=np.int64).copy() if len(a) else np.zeros(0, np.int64)
    del a[:]
    return out


def _exhaust(steps):
    """Run a generator of steps to its end; its return value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


class _Stream:
    def __init__(self, spool_dir: Path, kind: str, side: SideChannel | None, flush_ns: int) -> None:
        self.spool = Spool(spool_dir, kind)
        self.side = side
        self.flush_ns = int(flush_ns)
        self.next_ns = 0
        self.closed = False
        self.events: list[dict[str, Any]] = []  # /run/event payloads (with t_ns) to go out with the next flush
        self.kept_events: list[dict[str, Any]] = []  # without a recorder: kept for the caller (in-process runs)
        self._pending: tuple | None = None  # a started flush's second step (`_start_flush`)
        self._steps = None  # a flush in progress in small steps (`_advance`: real time, in the ticks' slack)

    def event(self, payload: dict[str, Any]) -> None:
        """A /run/event of this node (e.g. `hil.faults.fault_event`), with its `t_ns` (run time); it goes
        to the recorder with the next flush (`send_events`), ahead of that flush's samples."""
        self.events.append(payload)

    def send_events(self, flush: bool = False) -> None:
        """Send the queued events now (flush: hand them to the kernel too, e.g. before the node kills itself)."""
        if not self.events:
            return
        events, self.events = self.events, []
        side = self.side
        if side is None:
            self.kept_events.extend(events)
            return
        for e in events:
            e = dict(e)
            side.send(sc.EVENT, max(0, int(e.pop("t_ns", 0))), e)
        if flush:
            side.flush()

    # A flush goes in two steps that a node may run at two moments of its loop (`_start_flush`, then
    # `_finish_flush`): the spool (the log's arrays), then what goes to the recorder. A whole flush took
    # longer than a node's slack in a 0.5 ms tick (see PlantStream.after_frame, FirmwareStream.maybe_flush).

    def _spool_steps(self):
        """The first step as a generator that yields between its parts: the logs since the last flush into
        the spool; returns the second step's input."""
        raise NotImplementedError

    def _send_steps(self, *part):
        """The second step as a generator: `_spool_steps`' output to the recorder."""
        raise NotImplementedError

    def _spool_part(self) -> tuple:
        return _exhaust(self._spool_steps())

    def _send_part(self, *part) -> None:
        _exhaust(self._send_steps(*part))

    def _flush_steps(self):
        """A whole flush as a generator of small steps (each a few tens of us)."""
        part = yield from self._spool_steps()
        yield from self._send_steps(*part)

    def _advance(self, until_ns: int) -> None:
        """Run the flush in progress while CLOCK_MONOTONIC is before until_ns (at least one step)."""
        steps = self._steps
        while True:
            try:
                next(steps)
            except StopIteration:
                self._steps = None
                return
            if time.monotonic_ns() >= until_ns:
                return

    def _start_flush(self, t_ns: int) -> None:
        self._pending = self._spool_part()
        self.next_ns = t_ns + self.flush_ns

    def _finish_flush(self) -> bool:
        """Complete a flush in progress (in steps, or its second step); False if none was."""
        if self._steps is not None:
            steps, self._steps = self._steps, None
            _exhaust(steps)
            return True
        if self._pending is None:
            return False
        part, self._pending = self._pending, None
        self._send_part(*part)
        return True

    def maybe_flush(self, t_ns: int) -> None:
        """A whole flush if FLUSH_NS of run time passed since the last one."""
        if t_ns >= self.next_ns:
            self.flush()
            self.next_ns = t_ns + self.flush_ns

    def flush(self) -> None:
        """Both steps now (and the second step of a started flush first)."""
        self._finish_flush()
        self._send_part(*self._spool_part())

    def close(self) -> tuple[int, int]:
        """Final flush (unless the spool was closed: its log is saved), then the side channel is closed (its
        backlog may wait now: this is after the loop). Returns the side channel's (sent, dropped)."""
        if self.closed:
            return 0, 0
        if not self.spool.closed:
            self.flush()
        self.closed = True
        return self.side.close() if self.side is not None else (0, 0)

    def save(self, path: Path, kind: type, scalars: dict[str, Any]) -> None:
        """The node's end: a final flush, the log's footer (so a node killed while the side channel's
        backlog drains still leaves its log), then the side channel closed."""
        self.flush()
        save_spooled(path, kind, self.spool, scalars)
        self.close()

    def arrays(self) -> dict[str, np.ndarray]:
        return read_spool(self.spool.dir, self.spool.kind)


class PlantStream(_Stream):
    """/plant/truth, and the plant log's arrays (truth, SYNC arrival and actuation stamps)."""

    def __init__(self, cfg, truth, spool_dir: Path, side: SideChannel | None, *, sync_rx: array, apply_wall: array,
                 applied_t: list | None = None, truth_decimation: int = 1, flush_ns: int = FLUSH_NS,
                 apply_stamps: bool = False, instants: dict[str, array] | None = None) -> None:  # fmt: skip
        """applied_t: PlantCore.applied_t (no log field: only emptied at each flush, it grows by one int per
        command). truth_decimation: every how many samples go to the trace (`truth_decimation_for`).
        apply_stamps: stream the application stamps (`APPLY_TOPIC`) for the recorder's latency join (real
        time: the firmware's live rows have measured SYNC stamps; lockstep rows carry the modelled latency).
        instants: more int64 arrays of the log (by field name) emptied into the spool at each flush."""
        super().__init__(spool_dir, "PlantLog", side, flush_ns)
        if truth_decimation < 1:
            raise ValueError(f"truth_decimation must be >= 1, got {truth_decimation}")
        self.decimation = int(truth_decimation)
        self._seen = 0  # samples so far: the decimation phase carries across flushes (0, d, 2d, ...)
        if side is not None:  # before the loop: may wait briefly
            side.metadata("plant_stream", {"truth_decimation": str(cfg.plant.record_decimation * self.decimation),
                                           "flush_ns": str(self.flush_ns)})  # fmt: skip
        self.applied_t = applied_t
        self.truth = truth
        self.n = cfg.n
        self.ref = TruthSeries(cfg)
        self.sync_rx, self.apply_wall = sync_rx, apply_wall
        self._n_sync = 0  # SYNCs received before this chunk (the global index of the chunk's first one)
        self._applied: dict[int, int] = {}  # SYNC index -> the last application after it (not final yet)
        self._final = False
        self._said_below = 0  # the last final_below sent
        self.apply_stamps = bool(apply_stamps)
        self.instants = dict(instants or {})

    def save(self, path: Path, kind: type, scalars: dict[str, Any]) -> None:
        self._final = True
        super().save(path, kind, scalars)

    def close(self) -> tuple[int, int]:
        self._final = True
        return super().close()

    def _apply_message(self, rx: np.ndarray, ap: np.ndarray) -> dict[str, Any] | None:
        """The stamps for `LatencyJoin`: each application matched to the last SYNC received before it (its
        global index), as `hil.runtime.report.latency_by_tick` does; a SYNC's entry goes out once a later
        SYNC came (no later application can be matched to it), or at the end."""
        base = self._n_sync
        if ap.size:
            idx = np.searchsorted(rx, ap, side="right") - 1 + base
            for i, a in zip(idx.tolist(), ap.tolist()):
                if i >= 0:
                    self._applied[i] = a
        self._n_sync = base + int(rx.size)
        final_below = self._n_sync if self._final else self._n_sync - 1
        done = sorted(i for i in self._applied if i < final_below)
        if not done and final_below <= self._said_below:
            return None  # nothing new to say (e.g. no SYNC yet)
        self._said_below = final_below
        return {"i": done, "apply_mono": [self._applied.pop(i) for i in done], "final_below": final_below}

    def after_frame(self, t_ns: int, actuated: bool, until_ns: int | None = None) -> None:
        """The plant's call after each frame: flush after an actuation (the next SYNC is a period away) once
        FLUSH_NS passed; after any frame once STALL_FLUSHES intervals passed without one (no commands
        coming: the memory stays bounded all the same).

        A flush goes in two steps, after two actuations: the spool (the log's arrays) now, the side
        channel's messages after the next actuation. Measured in a ch6_case_ii real-time run (0.5 ms
        ticks, flush every 5 ms): a whole flush took p50 260 / p99 376 us, about half each; at an
        actuation ~220 us after its SYNC, all of it at once ran into the next SYNC.

        until_ns (real time: CLOCK_MONOTONIC at which the plant must be ready for the next SYNC): the flush
        goes in small steps after the actuations instead, while the clock is before until_ns (at least one
        step each time): each of the two steps above, whole, still delayed the plant's handling of the
        SYNC after it (p50 109 against 80 us, one period in ten, 5 s ch6 run)."""
        # a started flush goes on after an actuation (or once overdue); a new one starts after an actuation
        # once due, or after any frame once STALL_FLUSHES intervals are overdue
        go_on = actuated or t_ns >= self.next_ns
        due = t_ns >= self.next_ns and (actuated or t_ns >= self.next_ns + STALL_FLUSHES * self.flush_ns)
        if until_ns is not None:
            if self._steps is None and self._pending is not None:
                self._finish_flush()  # a flush the whole-flush path started
            if self._steps is not None:
                if go_on:
                    self._advance(until_ns)
                return
            if due:
                self.next_ns = t_ns + self.flush_ns
                self._steps = self._flush_steps()
                self._advance(until_ns)
            return
        if self._pending is not None:
            if go_on:
                self._finish_flush()
            return
        if due:
            self._start_flush(t_ns)

    def _spool_steps(self):
        """The first step of a flush, in parts: the drained truth and stamps (taken at once) into the spool;
        returns what the second step sends."""
        self.send_events(flush=True)
        t, q, dq, u = self.truth.drain()
        rx, ap = _take(self.sync_rx), _take(self.apply_wall)
        instants = {name: _take(a) for name, a in self.instants.items()}
        if self.applied_t is not None:
            self.applied_t.clear()
        yield
        n, sp = self.n, self.spool
        t = np.asarray(t, dtype=np.int64)
        q = np.asarray(q, dtype=float).reshape(-1, n)
        sp.append("t_ns", t, np.int64)
        sp.append("q", q, float)
        yield
        dq = np.asarray(dq, dtype=float).reshape(-1, n)
        u = np.asarray(u, dtype=float).reshape(-1, n)
        sp.append("dq", dq, float)
        sp.append("u", u, float)
        yield
        sp.append("sync_rx_mono", rx, np.int64)
        sp.append("apply_mono", ap, np.int64)
        for name, a in instants.items():
            sp.append(name, a, np.int64)
        sp.sync()
        yield
        return t, q, dq, u, rx, ap

    def _send_steps(self, t, q, dq, u, rx, ap):
        """The second step, in parts: the application stamps and the (decimated) truth to the recorder."""
        side = self.side
        if side is not None and self.apply_stamps:
            msg = self._apply_message(rx, ap)
            if msg is not None:
                side.send(APPLY_TOPIC, 0, msg)
            yield
        m = t.size
        first = (-self._seen) % self.decimation  # the first index of this chunk on the decimation grid
        self._seen += m
        if side is None or first >= m:
            return
        if self.decimation > 1:
            sel = slice(first, None, self.decimation)
            t, q, dq, u = t[sel], q[sel], dq[sel], u[sel]
        cols = {"q": q, "dq": dq, "u_applied": u, **self.ref(t, q, dq)}
        yield
        send_columns(side, sc.TRUTH, t.tolist(), [_TRUTH_COLS[k] for k in cols], [v.tolist() for v in cols.values()])
        side.flush()


class FirmwareStream(_Stream):
    """/firmware/internals and /timing/firmware, and the firmware log's arrays."""

    def __init__(self, cfg, node, spool_dir: Path, side: SideChannel | None, *, flush_ns: int = FLUSH_NS) -> None:
        super().__init__(spool_dir, "FirmwareLog", side, flush_ns)
        self.node = node
        self.core = node.core
        self.n = len(node.core.actuators)
        bound = dataclasses.asdict(node.design.bound)
        self.eb, self.vb = _finite(bound.get("error_bound")), _finite(bound.get("velocity_bound"))
        self.lockstep = node.mode == "lockstep"
        self.d = cfg.computation_delay_ns
        self.T = cfg.lower_period_ns
        self.prev_k = -1
        self.rows_sent = 0  # real-time /timing rows streamed so far: the next one's SYNC index

    def maybe_flush(self, t_ns: int, until_ns: int | None = None) -> None:
        """After a tick's commands went out: a due flush goes in two steps on two ticks, the spool (the log's
        arrays) on this one, the rows for the recorder on the next (a whole flush took p50 209 / p99 269 us
        in a ch6_case_ii real-time run, on 0.5 ms ticks whose feedback comes back ~0.2 ms after the SYNC).

        until_ns (real time: CLOCK_MONOTONIC by which the loop must be back for its next tick): the flush
        goes in small steps (`_flush_steps`: the logs taken, each field into the spool, the rows for the
        recorder) as the ticks' slack allows, at least one step per tick. Whole, its spool step took p50
        210 / p99 344 us there (twenty-odd writes and the arrays built for them) and was in 154 of the 200
        overrunning ticks of a 5 s run; with the writes alone deferred the arrays' building (p50 98 us) still
        overran the ~100 us of slack a tick has here."""
        if until_ns is None:
            if not self._finish_flush() and t_ns >= self.next_ns:
                self._start_flush(t_ns)
            return
        if self._steps is None:
            if self._pending is not None:  # a flush started by the whole-flush path: its rows now
                self._finish_flush()
                return
            if t_ns < self.next_ns:
                return
            self.next_ns = t_ns + self.flush_ns
            self._steps = self._flush_steps()
        self._advance(until_ns)

    def _spool_steps(self):
        """The first step of a flush, in parts: the logs since the last one taken at once, then each group of
        fields built and written into the spool; returns the second step's input."""
        self.send_events(flush=True)
        core, node, sp, n = self.core, self.node, self.spool, self.n
        ks, ts, tel = core.log_k, core.log_t, core.log_telemetry
        pos, vel, cmd = core.log_pos, core.log_vel, core.log_cmd
        core.log_k, core.log_t, core.log_telemetry = [], [], []
        core.log_pos, core.log_vel, core.log_cmd = [], [], []
        # the node's timing arrays taken at once too (the same ticks as the core's logs)
        tick_k = _take(node.tick_k)
        lateness = _take(node.lateness)
        computed = _take(node.computed_k)
        compute = _take(node.compute_lower)
        sync_tx = _take(node.sync_tx)
        compute_upper = _take(node.compute_upper)
        yield
        cmd_a = np.asarray(cmd, dtype=np.int64).reshape(-1, n)
        sp.append("k", ks, np.int64)
        sp.append("t_ns", ts, np.int64)
        yield
        sp.append("pos", np.asarray(pos, dtype=np.int64).reshape(-1, n), np.int64)
        sp.append("vel", np.asarray(vel, dtype=np.int64).reshape(-1, n), np.int64)
        sp.append("cmd", cmd_a, np.int64)
        yield
        telemetry: dict[str, list] = {}
        for key in TELEMETRY_KEYS:  # as FirmwareLog.of: a key present in every sample
            vals = [d.get(key) for d in tel]
            if vals and all(v is not None for v in vals):
                a = np.asarray(vals, dtype=float)
                sp.append(f"telemetry.{key}", a, float)
                telemetry[key] = a.tolist()
                yield
        sp.append("tick_k", tick_k, np.int64)
        sp.append("sync_tx_mono", sync_tx, np.int64)
        sp.append("lateness_ns", lateness, np.int64)
        yield
        sp.append("computed_k", computed, np.int64)
        sp.append("compute_lower_ns", compute, np.int64)
        sp.append("compute_upper_ns", compute_upper, np.int64)
        sp.sync()
        yield
        return ks, ts, cmd_a, telemetry, tick_k, lateness, computed, compute, sync_tx

    def _send_steps(self, ks, ts, cmd_a, telemetry, tick_k, lateness, computed, compute, sync_tx):
        """The second step: /firmware/internals and /timing/firmware rows to the recorder (a yield between)."""
        node = self.node
        side = self.side
        if side is None:
            return
        # rows as columns (SideChannel.send_columns: the same messages as one dict per row); a None value
        # is left out of a row's JSON as before (a bound the design does not give, a tick not computed)
        m = len(ks)
        ks, ts = list(ks), list(ts)
        names = ["k", *(_INTERNAL_COLS[k] for k in telemetry), "torque_counts"]
        cols = [ks, *telemetry.values(), cmd_a.tolist()]
        for name, bound in (("error_bound", self.eb), ("velocity_bound", self.vb)):
            if bound is not None:  # a None member is left out of the JSON anyway
                names.append(name)
                cols.append([bound] * m)
        send_columns(side, sc.INTERNALS, ts, names, cols)
        yield
        topic = sc.timing_topic("firmware")
        if self.lockstep and getattr(node, "timeline", None) is not None:
            pass  # timing models: the modelled instants of every tick come at the end (from_run, as hil simulate)
        elif self.lockstep:  # the lockstep model (from_run.lockstep_timing)
            d = self.d
            send_columns(side, topic, ts, ("k", "lateness_ns", "compute_ns", "latency_ns", "overrun"),
                              (ks, [0] * m, [d] * m, [d] * m, [False] * m))  # fmt: skip
        else:  # measured, per executed tick (report.timing_rows; the recorder joins the plant's latency)
            comp = dict(zip(computed.tolist(), compute.tolist()))
            T = self.T
            k_all = tick_k.tolist()
            tx = sync_tx.tolist() if sync_tx.size == tick_k.size else [None] * tick_k.size
            overrun = [k - p - 1 for k, p in zip(k_all, [self.prev_k, *k_all[:-1]])]
            if k_all:
                self.prev_k = k_all[-1]
            first, self.rows_sent = self.rows_sent, self.rows_sent + len(k_all)
            send_columns(side, topic, [k * T for k in k_all],
                              ("k", "lateness_ns", "overrun", "missed_feedback", "compute_ns", SYNC_TX_KEY, SYNC_I_KEY),
                              (k_all, lateness.tolist(), overrun, [k not in comp for k in k_all],
                               [comp.get(k) for k in k_all], tx, list(range(first, self.rows_sent))))  # fmt: skip
        side.flush()


class LatencyJoin:
    """The recorder's join of the firmware's live real-time /timing rows (each with its SYNC send stamp,
    `SYNC_TX_KEY`, the i-th row = the i-th SYNC sent) and the plant's `APPLY_TOPIC` messages (SYNC index ->
    the instant its torque was applied): latency_ns = applied - sent, as `report.latency_by_tick`.

        join = LatencyJoin()
        for t, row in join.firmware(t, row): write(...)   # a row goes out once its latency is known,
        for t, row in join.plant(msg): write(...)         # or known to be absent (no torque applied
        for t, row in join.drain(): write(...)            # after that SYNC), in order; drain at the end

    At most `hold` rows wait (a plant that streams nothing: they go out without latency_ns, counted in
    `unjoined`), and at most `max_stamps` plant stamps wait for their rows (a firmware that stopped
    streaming: the oldest go), so the recorder's memory stays bounded."""

    def __init__(self, hold: int = JOIN_HOLD, max_stamps: int = 4 * JOIN_HOLD) -> None:
        from collections import deque

        self.hold = int(hold)
        self.max_stamps = int(max_stamps)
        self.rows: deque = deque()  # (index, log_time, row, sent) in order
        self.n_rows = 0  # firmware rows seen (the next one's SYNC index)
        self.next_out = 0  # the index of the next row to go out
        self.applied: dict[int, int] = {}
        self.final_below = 0  # the plant says: no more stamps for SYNC indices below this
        self.joined = 0
        self.unjoined = 0

    def firmware(self, t: int, row: dict[str, Any]) -> list[tuple[int, dict[str, Any]]]:
        sent = row.pop(SYNC_TX_KEY, None)
        # the row's own SYNC index where it says it: a datagram of rows the side channel dropped (a starved
        # recorder) must not pair every later row with another SYNC's stamp (counting gave negative latencies)
        i = row.pop(SYNC_I_KEY, None)
        i = self.n_rows if i is None or int(i) < self.n_rows else int(i)
        self.rows.append((i, t, row, sent))
        self.n_rows = i + 1
        return self._ready()

    def plant(self, msg: dict[str, Any]) -> list[tuple[int, dict[str, Any]]]:
        for i, a in zip(msg.get("i", ()), msg.get("apply_mono", ())):
            if int(i) >= self.next_out:
                self.applied[int(i)] = int(a)
        self.final_below = max(self.final_below, int(msg.get("final_below", 0)))
        return self._ready()

    def drain(self) -> list[tuple[int, dict[str, Any]]]:
        return self._ready(everything=True)

    def _forget(self, i: int) -> None:
        """Drop the stamps of the rows next_out .. i - 1, which never came (a datagram of rows the side channel
        dropped) and never will (a later row with a smaller index is taken as the next one): kept, they stayed
        until max_stamps pushed them out: up to 1.7 MiB (108 B a stamp; a loaded 5-minute ch5_fig5_4 run dropped 24k rows)."""
        applied = self.applied
        if i - self.next_out <= len(applied):
            for j in range(self.next_out, i):
                applied.pop(j, None)
        else:
            for j in [j for j in applied if j < i]:
                del applied[j]

    def _ready(self, everything: bool = False) -> list[tuple[int, dict[str, Any]]]:
        out, rows, applied = [], self.rows, self.applied
        while rows:
            i, t, row, sent = rows[0]
            a = applied.pop(i, None)
            if a is None and i >= self.final_below and not everything and len(rows) <= self.hold:
                break
            rows.popleft()
            if i > self.next_out and applied:
                self._forget(i)
            if a is not None and sent is not None:
                row["latency_ns"] = a - int(sent)
                self.joined += 1
            elif i >= self.final_below:
                self.unjoined += 1  # the plant's stamps never came (in time)
            out.append((t, row))
            self.next_out = i + 1
        if len(applied) > self.max_stamps:  # stamps for rows that will not come (a firmware that stopped streaming)
            for i in sorted(applied)[: len(applied) - self.max_stamps]:
                del applied[i]
        return out
