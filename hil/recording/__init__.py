"""Run recording: one MCAP trace per run (`trace.mcap`), Foxglove-ready JSON channels.

    record_simulation(out_dir, cfg, ts, summary)   the trace of a `hil simulate` run (called by simulate())
    TraceWriter(path)                              MCAP writer with the trace's channels and schemas
    read_trace(path)                               reader tolerant of truncated files (all trace tools use it)
    BusRunRecording.start(out_dir, cfg, ...)       the recorder process around a `hil run` (see `bus_run`)
    hil recorder ...                               the recorder process itself (see `recorder`)
    SideChannel(path)                              non-blocking telemetry client for the nodes
    live.PlantStream / live.FirmwareStream         the nodes' channels streamed while a bus run goes, and
                                                   their log arrays spooled (flat memory; see `live`)

Channel list and payloads: `hil.recording.schemas`.
"""

from __future__ import annotations

import gc
from pathlib import Path
from typing import Any

from .layouts import fit_layout, layout_for_config
from .writer import TraceWriter

# imported on first use (PEP 562): `hil simulate` needs none of them (the recorder process, the bus
# transports, the reader: ~40 ms of its start-up)
_LAZY = {"BusRunRecording": "bus_run", "SideChannel": "side", "Trace": "reader", "TraceError": "reader",
         "read_trace": "reader"}  # fmt: skip


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib  # noqa: PLC0415

    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value

TRACE_NAME = "trace.mcap"


def record_simulation(out_dir: str | Path, cfg, ts: dict[str, Any], summary: dict[str, Any], **options) -> Path:
    """Write out_dir/trace.mcap for a `hil simulate` run (ts and summary as hil.simulate makes them).

    options: `write_simulation_trace`'s truth_decimation (default: `from_run.truth_decimation_for`: one
    ground-truth sample per lower-loop period unless run.trace_truth_decimation says otherwise) and
    chunk_size.
    """
    from .from_run import truth_decimation_for, write_simulation_trace  # noqa: PLC0415

    if "truth_decimation" not in options:
        options["truth_decimation"] = truth_decimation_for(cfg)

    layout = layout_for_config(cfg)
    notes = []
    if len(ts["fw_t_ns"]):
        layout, note = fit_layout(layout, int(abs(ts["pos_counts"]).max()), int(abs(ts["vel_counts"]).max()),
                                  int(abs(ts["torque_counts"]).max()))
        if note:
            notes.append(note)
    path = Path(out_dir) / TRACE_NAME
    # the trace holds every message's bytes in lists at once and makes no reference cycles: collections
    # over them are pure cost (as in hil.simulate, which pauses the collector for the whole run)
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        write_simulation_trace(path, cfg, ts, summary, layout, notes=notes, **options)
    finally:
        if was_enabled:
            gc.enable()
    return path


__all__ = ["TRACE_NAME", "BusRunRecording", "SideChannel", "Trace", "TraceError", "TraceWriter", "read_trace", "record_simulation"]
