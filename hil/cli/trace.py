"""hil trace info|plot|export|replay|compare: review recorded runs (the trace.mcap every run writes).

    hil trace info TRACE                 channels, frames per id, rates, jitter, SYNC->TPDO->RPDO latency,
                                         bus load, overruns, summary metrics and the bound
    hil trace plot TRACE [--out DIR]     PNG figures: ||e(t)|| (and ||e'(t)||) vs the bounds with overruns and
                                         missed feedback marked, commanded / applied torques with their 40 ms
                                         average, switching gain, timing histograms
    hil trace export TRACE --format log|asc|blf|csv|trc [-o FILE] [--skip-fd]
                                         standard CAN logs (python-can writers); trc cannot carry CAN FD
    hil trace replay TRACE [--transport T] [--channel CH]            frames back on a bus at recorded timing
    hil trace compare A B                same timeline? largest divergence per signal (exit 1 if they differ)

Status messages ("wrote ...", notes) go to stderr; stdout carries only the report (info, compare) or,
with --json, exactly one JSON document.
A truncated trace (a run that crashed or was killed) is read up to where it stops; a note says where.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..errors import HilError


def add_parser(sub) -> None:
    p = sub.add_parser("trace", help="review recorded traces (info, plot, export, replay, compare)",
                       description=__doc__, formatter_class=_raw())  # fmt: skip
    tsub = p.add_subparsers(dest="trace_command", metavar="TOOL")
    tsub.required = True

    q = tsub.add_parser("info", help="what is in a trace, and how the bus behaved")
    q.add_argument("trace", help="trace file (.mcap)")
    q.add_argument("--json", action="store_true", help="print the report as JSON")
    q.set_defaults(func=run_info)

    q = tsub.add_parser("plot", help="PNG figures of a trace")
    q.add_argument("trace")
    q.add_argument("--out", type=Path, default=None, help="output directory (default: <trace dir>/plots)")
    q.set_defaults(func=run_plot)

    q = tsub.add_parser("export", help="the frames as a candump .log, .asc, .blf, .csv or .trc file")
    q.add_argument("trace")
    q.add_argument("--format", required=True, choices=("log", "asc", "blf", "csv", "trc"),
                   help="log, asc, blf carry CAN FD; csv of an FD trace: python-can's seven columns plus "
                        "fd,brs,esi; trc cannot carry FD (see --skip-fd)")  # fmt: skip
    q.add_argument("-o", "--output", type=Path, default=None, help="file to write (default: TRACE with the format's suffix)")
    q.add_argument("--time", choices=("log", "stamp"), default="log",
                   help="timestamps: log_time (default) or the bus receive stamps")
    q.add_argument("--channel", default=None, help="channel name written to .log/.csv (default: the trace's)")
    q.add_argument("--skip-fd", action="store_true",
                   help="leave out the CAN FD frames (needed for trc, which cannot carry FD; says how many)")
    q.set_defaults(func=run_export)

    q = tsub.add_parser("replay", help="send the frames on a bus at their recorded timing")
    q.add_argument("trace")
    q.add_argument("--transport", default="auto",
                   help="auto | socketcan | local | virtual | any python-can interface (default auto)")
    q.add_argument("--channel", default=None, help="bus channel (default vcan0 / hil0)")
    q.add_argument("--speed", type=float, default=1.0, help="time scale: 2 = twice as fast (default 1)")
    q.add_argument("--time", choices=("log", "stamp"), default="log", help="timing from log_time or bus stamps")
    q.set_defaults(func=run_replay)

    q = tsub.add_parser("compare", help="do two runs follow the same timeline? largest divergence per signal")
    q.add_argument("a")
    q.add_argument("b")
    q.add_argument("--tol", type=float, default=0.0, help="absolute tolerance per signal (default 0: exact)")
    q.add_argument("--timing", action="store_true", help="also compare /timing/* (host scheduling)")
    q.add_argument("--all", action="store_true", help="list every signal, not only diverging ones")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=run_compare)


def _raw():
    import argparse  # noqa: PLC0415

    return argparse.RawDescriptionHelpFormatter


def _say(text: str) -> None:
    """A status message: stderr (stdout carries only the report or the --json document)."""
    print(text, file=sys.stderr)


def _read(path: str):
    from ..recording import read_trace  # noqa: PLC0415

    trace = read_trace(path)
    if trace.note:
        print(f"hil: note: {trace.note}", file=sys.stderr)
    return trace


def run_info(args) -> int:
    from ..trace.info import format_info, info  # noqa: PLC0415

    r = info(_read(args.trace))
    print(json.dumps(r, indent=2, default=str) if args.json else format_info(r))
    return 0


def run_plot(args) -> int:
    from ..trace.plot import plot_all  # noqa: PLC0415

    trace = _read(args.trace)
    out = args.out if args.out is not None else Path(args.trace).resolve().parent / "plots"
    written = plot_all(trace, out)
    if not written:
        raise HilError(f"{args.trace}: nothing to plot (no truth, firmware or timing messages)")
    _say(f"wrote {', '.join(str(p) for p in written)}")
    return 0


def run_export(args) -> int:
    from ..trace.export import export_trace  # noqa: PLC0415

    trace = _read(args.trace)
    out = args.output if args.output is not None else Path(args.trace).with_suffix("." + args.format)
    r = export_trace(trace, args.format, out, time=args.time, channel=args.channel, skip_fd=args.skip_fd)
    left = f" (left out {r.left_out_fd} CAN FD frames of {r.total})" if r.left_out_fd else ""
    _say(f"wrote {r.written} frames to {out}{left}")
    return 0


def run_replay(args) -> int:
    from ..recording.bus import open_bus  # noqa: PLC0415
    from ..trace.replay import replay  # noqa: PLC0415

    if not args.speed > 0:
        raise _InputError(f"--speed must be positive, got {args.speed}")
    trace = _read(args.trace)
    bus = open_bus(args.transport, args.channel)
    try:
        n = replay(trace, bus, speed=args.speed, time=args.time)
    finally:
        bus.shutdown()
    _say(f"replayed {n} frames on {args.transport} {args.channel or ''}".rstrip())
    return 0


def run_compare(args) -> int:
    from ..trace.compare import compare, format_compare  # noqa: PLC0415

    r = compare(_read(args.a), _read(args.b), tol=args.tol, include_timing=args.timing)
    print(json.dumps(r, indent=2, default=str) if args.json else format_compare(r, all_signals=args.all))
    return 0 if r["same"] else 1


class _InputError(HilError):
    exit_status = 2
