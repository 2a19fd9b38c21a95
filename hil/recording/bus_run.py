"""Recording a bus run (`hil run`): the recorder process around the two nodes, then the run's channels.

    rec = BusRunRecording.start(out_dir, cfg, transport=transport, channel=channel, mode=mode)
    ...                                # spawn plant and firmware, wait, collect ts and summary
    rec.finish(ts, summary, events=...)  # truth / internals / timing / summary + attachments, events, finalize
    # on any failure path instead:  rec.stop()   (finalizes what was recorded so far)

start() returns once the recorder is listening (explicit handshake), so start it after the local bus
hub and before the nodes: the trace then has every frame, heartbeats included. Lockstep runs record
with the virtual clock (log_time = the TIME frames' t_ns, identical to `hil simulate`'s trace);
real-time runs with CLOCK_MONOTONIC since `t0_ns` (the moment start() was called unless given).
finish() sends the non-frame channels over the side channel (blocking: it is after the run) with
`hil.recording.from_run.send_run_channels`; for a real-time run pass `origin_monotonic_ns`, the
CLOCK_MONOTONIC instant of the run's t = 0 (the firmware's first TIME frame), so the plant's and
firmware's times land on the recorder's time base, and `timing` rows with measured per-cycle values.
Events (`/run/event`: level, source, text, and any further fields) are logged at their `t_ns` (run time,
moved by the same offset) if they carry one, else at the end of the run.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from . import schemas as sc
from .from_run import _end_ns, send_run_channels, truth_decimation_for
from .recorder import RecorderProcess
from .side import SideChannel

TRACE_NAME = "trace.mcap"


def _send_as_columns(side: SideChannel, messages: Iterable[tuple[str, int, dict[str, Any]]], offset: int) -> None:
    """(topic, log_time, payload) messages, each run of one topic and one set of keys as a column record
    (`SideChannel.send_columns`: the same trace messages as `send` one by one; e.g. a real-time run's
    /plant/instants, one per tick)."""
    key, times, rows = None, [], []

    def out() -> None:
        if rows:
            names = key[1]
            side.send_columns(key[0], times, names, [[r[n] for r in rows] for n in names])

    for topic, t, payload in messages:
        k = (topic, tuple(payload))
        if k != key:
            out()
            key, times, rows = k, [], []
        times.append(int(t) + offset)
        rows.append(payload)
    out()


class BusRunRecording:
    def __init__(self, proc: RecorderProcess, cfg, workdir: Path, t0_ns: int, path: Path) -> None:
        self.proc = proc
        self.cfg = cfg
        self.workdir = workdir
        self.t0_ns = t0_ns
        self.path = path
        self.side_path = str(workdir / "side.sock")

    @classmethod
    def start(cls, out_dir: str | Path, cfg, *, transport: str, channel: str | None, mode: str,
              t0_ns: int | None = None, timeout: float = 120.0) -> BusRunRecording:  # fmt: skip
        from ..config import dump  # noqa: PLC0415

        # a short private directory: AF_UNIX socket paths are limited to 107 bytes
        work = Path(tempfile.mkdtemp(prefix="hil-rec-"))
        cfg_file = work / "config.resolved.yaml"
        text = dump(cfg)
        cfg_file.write_text(text)  # what this run uses, CLI overrides included
        out = Path(out_dir) / TRACE_NAME
        t0 = time.monotonic_ns() if t0_ns is None else int(t0_ns)
        try:
            proc = RecorderProcess.start(out, transport=transport, channel=channel, side_path=str(work / "side.sock"),
                                         config=str(cfg_file), clock="virtual" if mode == "lockstep" else "time_origin",
                                         t0_ns=t0, mode=mode, timeout=timeout, loaded_config=cfg,
                                         config_text=text)  # fmt: skip
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise
        return cls(proc, cfg, work, t0, out)

    def finish(self, ts: dict[str, Any], summary: dict[str, Any], *, timing: Iterable[dict[str, Any]] | None = None,
               origin_monotonic_ns: int | None = None, truth_decimation: int | None = None,
               events: Iterable[dict[str, Any]] = (), live: bool = False,
               also: Iterable[str] = (), messages: Iterable[tuple[str, int, dict[str, Any]]] = (),
               columns: Iterable[tuple[str, list[int], tuple[str, ...], list[list[Any]]]] = ()) -> Path:  # fmt: skip
        """Send the run's channels, attachments and events, then finalize the trace; returns its path.
        `live`: the nodes streamed /plant/truth, /firmware/internals and /timing/firmware while the run
        went (`hil.recording.live`): only the summary, attachments and events are sent here. `messages`:
        (topic, log_time, payload) sent as they are; `columns`: (topic, log times, names, columns) records sent
        with `SideChannel.send_columns` after them (e.g. /plant/instants: `report.plant_instant_columns`, a
        lazy iterable, consumed a record at a time). `truth_decimation` of what is sent here (None:
        `truth_decimation_for`, as the plant streams it live)."""
        if truth_decimation is None:
            truth_decimation = truth_decimation_for(self.cfg)  # the same rule in every mode
        offset = 0 if origin_monotonic_ns is None else int(origin_monotonic_ns) - self.t0_ns
        try:
            with SideChannel(self.side_path, "launcher", blocking=True) as side:
                send_run_channels(side, self.cfg, ts, summary, timing=timing, time_offset_ns=offset,
                                  truth_decimation=truth_decimation,
                                  topics={sc.SUMMARY, *also} if live else None)  # fmt: skip
                _send_as_columns(side, messages, offset)
                for topic, times, names, cols in columns:
                    side.send_columns(topic, [t + offset for t in times] if offset else times, names, cols)
                end = _end_ns(self.cfg, summary) + offset
                for e in events:
                    e = dict(e)
                    t = e.pop("t_ns", None)  # an event of the run's time line (a node's ignored frame) ...
                    side.send(sc.EVENT, end if t is None else max(0, int(t) + offset), e)  # ... else at the end
        finally:
            self.stop()
        return self.path

    def finish_events(self, events: Iterable[dict[str, Any]]) -> Path:
        """A run that produced no results: record why, then finalize the frames recorded so far."""
        try:
            with SideChannel(self.side_path, "launcher", blocking=True) as side:
                for e in events:
                    side.send(sc.EVENT, 0, dict(e))
        finally:
            self.stop()
        return self.path

    def stop(self) -> int | None:
        """Finalize the trace with what it has (SIGTERM, wait); idempotent. Returns the recorder's exit status."""
        if self.proc is None:
            return None
        try:
            return self.proc.stop()
        finally:
            self.proc = None
            shutil.rmtree(self.workdir, ignore_errors=True)
